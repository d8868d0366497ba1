"""The safety layer: any torque command in, a safe torque out, with the reason for every intervention.

>>> from tether.robots import load
>>> from tether.safety import SafetyLayer, SafetyConfig
>>> layer = SafetyLayer(load("panda"), SafetyConfig(), dt=0.001)
>>> cmd = layer.filter(q, dq, tau_cmd)   # cmd.tau: safe torque; cmd.report: what happened

safety knows nothing about MuJoCo or CAN: it sees a Pinocchio model and states.
"""

from .cartesian import SafetyPlanes, TcpSpeedLimit
from .config import STOP_CAUSES, SafetyConfig, SafetyPlane
from .constraints import (
    Bounds,
    CollisionRows,
    JointConstraint,
    PositionBarrier,
    RowConstraint,
    Rows,
    SelfCollisionBarrier,
    TickState,
    TorqueLimit,
    TorqueRateLimit,
    VelocityBarrier,
)
from .kernels import approach_bound, stopping_margin, velocity_bound
from .layer import SafeCommand, SafetyLayer, SafetyReport, StopState

__all__ = [
    "STOP_CAUSES",
    "Bounds",
    "CollisionRows",
    "JointConstraint",
    "PositionBarrier",
    "RowConstraint",
    "Rows",
    "SafeCommand",
    "SafetyConfig",
    "SafetyLayer",
    "SafetyPlane",
    "SafetyPlanes",
    "SafetyReport",
    "SelfCollisionBarrier",
    "StopState",
    "TcpSpeedLimit",
    "TickState",
    "TorqueLimit",
    "TorqueRateLimit",
    "VelocityBarrier",
    "approach_bound",
    "stopping_margin",
    "velocity_bound",
]
