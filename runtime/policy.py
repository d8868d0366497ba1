"""The policy interface the runtime runs: an :class:`Observation` in, a torque command out.

A policy maps an :class:`Observation` to a torque command (Nm, ``robot.joint_names`` order). It is
allowed to be wrong: whatever it returns (NaN, the wrong shape, an exception, a late answer) goes
through the tick's guard and the safety layer, never straight to the robot.

The runtime takes any object with this protocol (``reset()`` and ``act(observation)``); the
built-in controllers and trained artifacts live in :mod:`tether.policies`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from tether.robots import Robot


@dataclass(frozen=True, slots=True)
class Observation:
    """What a policy sees at one tick: the state read this tick, in ``robot.joint_names`` order.

    q: configuration (nq; rad/m), dq: velocities (nv; rad/s), tau_measured: measured joint torques (Nm),
    time: the loop clock's time (s since the run started), tick: the tick index. The control loop
    hands a policy copies of the state: writing into them changes nothing the safety layer sees.
    """

    q: np.ndarray
    dq: np.ndarray
    tau_measured: np.ndarray
    time: float
    tick: int
    robot: Robot


class Policy(ABC):
    """Observation -> torque command (Nm, length nv). ``reset`` is called before every run."""

    #: a short name for logs and file names
    name: str = "policy"

    def reset(self) -> None:  # noqa: B027 (optional hook: most policies have no state)
        """Forget everything from a previous run (called by the loop before its first tick)."""

    @abstractmethod
    def act(self, obs: Observation) -> np.ndarray:
        """The torque command for this tick (Nm, ``robot.joint_names`` order)."""
