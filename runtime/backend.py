"""The backend interface: what the control loop talks to (the MuJoCo twin now, a CAN bus later).

Lifecycle, in the style of ros2_control's hardware interfaces::

    backend.start()            # connect / enable (motor mode on, twin reset): nothing moves yet
    state = backend.read()     # once per tick: JointState(q, dq, tau_measured, stamp)
    backend.write(tau, brake)  # once per tick: the safe torque (Nm) and whether brakes are engaged
    backend.stop()             # leave the hardware safe (torque off, brakes on) and disconnect

The backend does not know the control rate: the loop owns timing. A backend that needs the period
(the twin steps its physics between ticks) implements :class:`PeriodicBackend` and the loop tells it.

Failures of the hardware path (a motor that stopped answering, a bus error, a motor's error flag)
raise :class:`BackendFault` from ``read`` or ``write``; the loop turns it into
``SafetyLayer.fault(reason)``, so a fault is a stop with a reason, never a crash.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from tether.robots.errors import TetherError

if TYPE_CHECKING:
    from tether.robots import Robot


class BackendFault(TetherError):
    """A hardware-path fault raised by ``read``/``write``; ``motor`` names the joint or motor when known."""

    def __init__(self, reason: str, motor: str | None = None, sent: bool = False) -> None:
        self.reason = reason
        self.motor = motor
        self.sent = sent  # the tick's command reached the hardware before the fault was raised
        super().__init__(f"{motor}: {reason}" if motor else reason)


class BackendStateError(TetherError):
    """A lifecycle call out of order (``read`` before ``start``, ``write`` after ``stop``)."""


@dataclass(frozen=True, slots=True)
class JointState:
    """One reading of the robot, joints in ``robot.joint_names`` order.

    q: configuration (length nq, rad/m; continuous joints as (cos, sin)), dq: velocities (nv, rad/s
    or m/s), tau_measured: the actuators' measured torque (nv, Nm), stamp: backend time (s).
    """

    q: np.ndarray
    dq: np.ndarray
    tau_measured: np.ndarray
    stamp: float


class Backend(ABC):
    """Base of every backend. Subclasses implement the four lifecycle calls and ``robot``/``time``."""

    @property
    @abstractmethod
    def robot(self) -> Robot:
        """The robot model whose joint order every vector follows."""

    @property
    @abstractmethod
    def time(self) -> float:
        """The backend's time (s): simulated time for the twin, bus time for hardware."""

    @property
    @abstractmethod
    def started(self) -> bool:
        """True between ``start`` and ``stop``."""

    @abstractmethod
    def start(self) -> None:
        """Connect and enable; afterwards ``read`` returns states. Calling it twice is an error."""

    @abstractmethod
    def read(self) -> JointState:
        """The current state (may raise :class:`BackendFault`)."""

    @abstractmethod
    def write(self, tau: np.ndarray, brake: bool = False) -> None:
        """Apply ``tau`` (Nm, length nv) until the next write; ``brake`` engages the brakes
        (may raise :class:`BackendFault`)."""

    @abstractmethod
    def stop(self) -> None:
        """Torque off, brakes on, disconnect. Idempotent; never raises for a backend already stopped."""

    #: True right after the ``write`` that enabled the hardware (a handshake with a timeout of its own):
    #: the control tick then starts the layer's watchdog anew. A backend without one leaves it False.
    enabled_now: bool = False

    @property
    def untrusted(self) -> np.ndarray | None:
        """Per joint, True where the backend knows the reading is bad (frozen after a fault; see
        ``SafetyLayer.mark_unknown``); None: every reading is trusted."""
        return None

    @property
    def name(self) -> str:
        return type(self).__name__

    def __enter__(self) -> Backend:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


@runtime_checkable
class PeriodicBackend(Protocol):
    """A backend that needs the control period (s), e.g. to step physics between ticks.

    ``advance(periods)``: the loop skipped ``periods`` whole periods after an overrun; a simulated
    plant keeps running meanwhile with the last command (hardware does so by itself).
    """

    control_dt: float | None

    def set_control_period(self, dt: float) -> None: ...

    def advance(self, periods: int) -> None: ...
