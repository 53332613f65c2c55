"""dslam: multi-robot monocular visual SLAM in which every perception component is a CNN."""

__version__ = "0.1.0"
