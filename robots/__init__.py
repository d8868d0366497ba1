"""Robot descriptions: one URDF (+ SRDF) gives the Pinocchio model and the MuJoCo twin.

>>> from tether.robots import load
>>> robot = load("panda")
>>> robot.joint_names, robot.limits.tau_max, robot.gravity(robot.home)
"""

from .catalog import SUPPORTED, available, load
from .collision import CollisionPair, PairDistance, SelfCollisionModel
from .config import JointOverride, RobotConfig
from .errors import (
    ConfigError,
    MissingLimitError,
    RobotDescriptionError,
    RobotError,
    RobotWarning,
    TetherError,
    UnknownRobotError,
)
from .model import JointInfo, JointLimits, Robot

__all__ = [
    "SUPPORTED",
    "CollisionPair",
    "ConfigError",
    "JointInfo",
    "JointLimits",
    "JointOverride",
    "MissingLimitError",
    "PairDistance",
    "Robot",
    "RobotConfig",
    "RobotDescriptionError",
    "RobotError",
    "RobotWarning",
    "SelfCollisionModel",
    "TetherError",
    "UnknownRobotError",
    "available",
    "load",
]
