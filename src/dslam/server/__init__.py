"""The map server's algorithms, free of any transport.

* :mod:`~dslam.server.index`: faiss index over all robots' place codes (cosine distance).
* :mod:`~dslam.server.candidates`: loop candidates (threshold + sequence consistency).
* :mod:`~dslam.server.verify`: relative pose from the pose CNN, verified (forward-backward,
  plausibility, photometric).
* :mod:`~dslam.server.graph`: the GTSAM pose graph with GNC / TLS outlier rejection.
* :mod:`~dslam.server.merge`: :class:`MapServer` (message handlers as method calls) and the
  offline merge behind ``dslam merge``.
* :mod:`~dslam.server.synthetic`: synthetic scenes (routes, drifting odometry, place codes) for
  tests and benchmarks.

Importing this package loads numpy only; faiss, GTSAM and torch are imported where used.
"""
from dslam.server.candidates import CandidateConfig, CandidateDetector, CandidateStats, LoopCandidate
from dslam.server.graph import GraphConfig, LoopConstraint, PoseGraphResult, optimise_pose_graph
from dslam.server.index import Neighbour, PlaceIndex, RobotId
from dslam.server.merge import (
    ImageRequest,
    LoopRecord,
    LoopStatus,
    MapServer,
    MapUpdate,
    RobotInput,
    ServerConfig,
    load_codes,
    merge_offline,
    run_merge,
    write_merge_outputs,
)
from dslam.server.verify import (
    DepthFn,
    PoseEstimator,
    Verification,
    VerifyConfig,
    estimator_from_pose_net,
    verify_candidate,
)

__all__ = [
    "CandidateConfig",
    "CandidateDetector",
    "CandidateStats",
    "DepthFn",
    "GraphConfig",
    "ImageRequest",
    "LoopCandidate",
    "LoopConstraint",
    "LoopRecord",
    "LoopStatus",
    "MapServer",
    "MapUpdate",
    "Neighbour",
    "PlaceIndex",
    "PoseEstimator",
    "PoseGraphResult",
    "RobotId",
    "RobotInput",
    "ServerConfig",
    "Verification",
    "VerifyConfig",
    "estimator_from_pose_net",
    "load_codes",
    "merge_offline",
    "optimise_pose_graph",
    "run_merge",
    "verify_candidate",
    "write_merge_outputs",
]
