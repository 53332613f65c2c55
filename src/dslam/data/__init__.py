"""Datasets and files: the sequence layouts (KITTI odometry, EuRoC / ASL, KITTI raw; ``sequence.open_sequence``),
ROS bags imported to KITTI layout (``rosbag``), the networks' view of a camera (``view``), trajectories,
reference data."""
