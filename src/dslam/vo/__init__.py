"""Visual odometry: the CNN pose net run over a sequence (:mod:`dslam.vo.cnn`) and the classical
ORB baseline (:mod:`dslam.vo.classical`)."""

#: The rotation (degrees) above which the pose CNN's answer for a pair is refined by de-rotation
#: (:mod:`dslam.vo.cnn`), in ``dslam vo run``, the agents and the pipeline benchmark; chosen on the
#: validation sequences (``docs/training.md``).
DEFAULT_REFINE_ABOVE_DEG = 0.5
