"""Tiny model configurations shared by the tests (fast on one CPU thread)."""
from pathlib import Path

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


def int8_exact_here() -> bool:
    """Whether ONNX Runtime's int8 convolutions are exact on this CPU.

    On x86-64 with AVX2 or AVX-512 but without VNNI, ONNX Runtime multiplies uint8 activations by
    int8 weights with ``VPMADDUBSW``, which adds pairs of products in int16 and saturates (its
    quantization guide says so). The shipped nets stay exact there (their activations are small:
    the shipped int8 pose net gives the same KITTI 09 trajectory on such a machine), but the two
    steps of fine-tuning in test_quant_finetune (and the random tiny nets of test_quant_ptq) leave a tiny net with large activations, whose ONNX
    outputs then differ from torch's by hundreds of steps (440 seen on an AMD EPYC without VNNI).
    """
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64"):
        return True
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return True
    return "avx512_vnni" in flags or "avx_vnni" in flags or "avx2" not in flags
