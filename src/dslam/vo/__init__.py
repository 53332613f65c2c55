"""Visual odometry: the CNN pose net run over a sequence (:mod:`dslam.vo.cnn`) and the classical
ORB baseline (:mod:`dslam.vo.classical`)."""

#: The rotation (degrees) above which the pose CNN's answer for a pair is refined by de-rotation
#: (:mod:`dslam.vo.cnn`) in the robots' keyframe VO (``dslam vo run``, the agents, the pipeline
#: benchmark): there the answer is only the tracking's start, and refining above 1.5 instead of
#: 0.5 degree left the validation figures as they were for a second net run on far fewer pairs
#: (``docs/vo.md``, "Cost").
DEFAULT_REFINE_ABOVE_DEG = 1.5
#: The threshold of the pose net alone (``--vo posenet``), chosen on the validation sequences
#: (``docs/training.md``).
POSENET_REFINE_ABOVE_DEG = 0.5


def default_refine_above_deg(vo: str = "keyframe") -> float:
    """The de-rotation threshold of a VO (``"keyframe"``: :data:`DEFAULT_REFINE_ABOVE_DEG`,
    ``"posenet"``: :data:`POSENET_REFINE_ABOVE_DEG`)."""
    if vo not in ("keyframe", "posenet"):
        raise ValueError(f"vo must be 'keyframe' or 'posenet', got {vo!r}")
    return DEFAULT_REFINE_ABOVE_DEG if vo == "keyframe" else POSENET_REFINE_ABOVE_DEG
