"""Robot descriptions: one URDF (+ SRDF) gives the Pinocchio model and the MuJoCo twin.

>>> from tether.robots import load
>>> robot = load("panda")
>>> robot.joint_names, robot.limits.tau_max, robot.gravity(robot.home)
"""

import os as _os
import sys as _sys

if _sys.platform.startswith("linux") and not (_os.environ.get("DISPLAY") or _os.environ.get("WAYLAND_DISPLAY")):
    # headless: MuJoCo (imported below, reading this once) renders through EGL instead of a window system
    _os.environ.setdefault("MUJOCO_GL", "egl")

from .catalog import SUPPORTED, available, load  # noqa: E402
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
