"""High-level path following: reference paths, the Stanley controller and a kinematic cart model."""

from pamp.control.config import (
    DEFAULT_GOAL_TOLERANCE,
    STOP_COMMAND,
    V_CMD_MAX,
    V_CMD_MIN,
    YAW_RATE_CMD_MAX,
    YAW_RATE_CMD_MIN,
    CartPose,
    StanleyConfig,
)
from pamp.control.kinematic_cart import KinematicCart
from pamp.control.paths import (
    BeatPath,
    CirclePath,
    ClosestPointTracker,
    GraphPath,
    GraphPiece,
    ParametricPath,
    PiecewiseGraphPath,
    PlanarPath,
    RiverPath,
    SincPath,
    StraightPath,
    evaluation_paths,
)
from pamp.control.stanley import CommandSource, StanleyController, StanleyStep

__all__ = [
    "BeatPath",
    "CartPose",
    "CirclePath",
    "ClosestPointTracker",
    "CommandSource",
    "DEFAULT_GOAL_TOLERANCE",
    "GraphPath",
    "GraphPiece",
    "KinematicCart",
    "ParametricPath",
    "PiecewiseGraphPath",
    "PlanarPath",
    "RiverPath",
    "STOP_COMMAND",
    "SincPath",
    "StanleyConfig",
    "StanleyController",
    "StanleyStep",
    "StraightPath",
    "V_CMD_MAX",
    "V_CMD_MIN",
    "YAW_RATE_CMD_MAX",
    "YAW_RATE_CMD_MIN",
    "evaluation_paths",
]
