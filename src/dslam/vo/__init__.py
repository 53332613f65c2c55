"""Visual odometry baselines that need no learned model (the CNN odometry lives in ``models``)."""
