"""Datasets and files: the KITTI odometry layout, trajectories, reference data."""
