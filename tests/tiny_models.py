"""Tiny model configurations shared by the tests (fast on one CPU thread)."""
from dslam.models.encoders import EncoderConfig
from dslam.models.netvlad import PlaceConfig

#: Image size of the tiny place-recognition tests.
TINY_WIDTH, TINY_HEIGHT = 160, 48

#: A two-stage encoder, 4 clusters, PCA to 3-D: enough to exercise every stage of NetVLAD.
TINY_PLACE_CONFIG = PlaceConfig(
    encoder=EncoderConfig(name="tiny", stages=((8,), (16,)), first_stride=2),
    height=TINY_HEIGHT,
    width=TINY_WIDTH,
    num_clusters=4,
    dim=3,
)
