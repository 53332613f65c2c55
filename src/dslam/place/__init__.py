"""Place recognition around the models: describing sequences, and the ORB bag-of-words baseline.

The NetVLAD network itself lives in :mod:`dslam.models.netvlad`; the metrics in
:mod:`dslam.eval.place`.
"""
from dslam.place.bow import BowConfig, BowVocabulary, bow_l1_score, orb_descriptors, train_binary_words
from dslam.place.describe import (
    ImageDescriber,
    describe_sequence,
    describe_sequence_to_file,
    load_describer,
    save_descriptors,
)

__all__ = [
    "BowConfig",
    "BowVocabulary",
    "ImageDescriber",
    "bow_l1_score",
    "describe_sequence",
    "describe_sequence_to_file",
    "load_describer",
    "orb_descriptors",
    "save_descriptors",
    "train_binary_words",
]
