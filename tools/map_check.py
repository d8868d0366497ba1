"""Start-up check of a motor map against the arm: a gravity check at rest, before the control loop.

For ``settle_s`` the arm holds where it is (gravity compensation + the M(q)-scaled PD of the
``hold`` policy, every torque through the safety layer and the one control tick). With a right map
the model explains the torque that holds it: the PD's share is friction and quantisation. A wrong
map shows either way:

- a flipped ``direction`` turns that joint's feedback positive: it runs away from where it started
  (the check stops at ``runaway_rad``, a small motion), and the joint that ran farthest is named;
- a ``zero_offset`` (or a gear error) makes the model's gravity wrong: at rest the PD holds the
  difference, ``g(q_true) - g(q_read)``. For each joint the offset that best explains that residual
  is fitted (``g(q_read - delta e_i) - g(q_read)``); the joint whose offset explains it, by more than
  ``offset_tolerance_rad``, is named.

A joint whose gravity torque does not depend on its own angle or on the joints it carries (a
vertical axis) cannot show a zero offset at rest: the check says nothing about it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tether.robots.errors import TetherError

if TYPE_CHECKING:
    from tether.runtime.backend import Backend
    from tether.runtime.loop import Clock
    from tether.safety import SafetyLayer

__all__ = ["MapCheckError", "MapCheckResult", "check_map_at_rest"]

#: offsets tried per joint when fitting the residual (rad)
_OFFSETS = np.linspace(-1.0, 1.0, 401)


class MapCheckError(TetherError):
    """The motor map disagrees with the arm: ``joint`` and ``reason``."""

    def __init__(self, joint: str, reason: str) -> None:
        self.joint, self.reason = joint, reason
        super().__init__(f"motor map check: {joint}: {reason}")


@dataclass
class MapCheckResult:
    ticks: int
    moved_rad: np.ndarray  # per joint, the largest move from the start (rad)
    residual_nm: np.ndarray  # per joint, the torque at rest the model does not explain (Nm)
    offset_rad: np.ndarray  # per joint, the zero offset that best explains the residual (rad)
    unobservable: tuple[str, ...]  # joints whose zero offset gravity at rest cannot show


def check_map_at_rest(backend: Backend, layer: SafetyLayer, clock: Clock, *, settle_s: float = 0.3,
                      runaway_rad: float = 0.05, offset_tolerance_rad: float = 0.1) -> MapCheckResult:
    """Hold the arm for ``settle_s`` through ``layer`` and the control tick; MapCheckError names a
    joint whose map disagrees with the model (module doc). The backend is enabled and left enabled."""
    from tether.policies.builtin import PDPolicy
    from tether.runtime.tick import ControlTick

    robot = backend.robot
    state = backend.read()
    q0 = robot.joint_positions(state.q).copy()
    tick = ControlTick(backend, PDPolicy(robot, q0, name="map-check"), layer, realtime=clock.realtime)
    n = max(1, round(settle_s * clock.rate_hz))
    moved = np.zeros(robot.nv)
    clock.start()
    try:
        for k in range(n):
            cmd = tick.run(k, clock.now())
            if tick.state is not None:
                moved = np.maximum(moved, np.abs(robot.joint_positions(tick.state.q) - q0))
            if layer.stop_state is not None or moved.max() > runaway_rad:
                break
            clock.wait()
    finally:
        clock.stop()
    names = robot.joint_names
    if layer.stop_state is not None and moved.max() <= runaway_rad:
        raise MapCheckError("arm", f"the hold stopped: {layer.stop_state.reason}")
    if moved.max() > runaway_rad:
        i = int(np.argmax(moved))
        raise MapCheckError(names[i], f"ran {moved[i]:.3f} rad away while held (over {runaway_rad:g} rad in "
                                      f"{(k + 1) / clock.rate_hz:.2f} s): is its direction flipped?")
    q = tick.state.q  # type: ignore[union-attr]
    g_read = robot.gravity(q)
    residual = np.asarray(cmd.tau, dtype=float) - g_read
    positions = robot.joint_positions(q)
    fits = np.full(robot.nv, np.inf)
    offsets = np.zeros(robot.nv)
    unobservable = []
    scale = np.maximum(np.asarray(layer.tau_max, dtype=float), 1e-9)
    for i in range(robot.nv):
        shifted = np.tile(positions, (len(_OFFSETS), 1))
        shifted[:, i] -= _OFFSETS
        g = np.array([robot.gravity(robot.configuration(p)) for p in shifted]) - g_read
        if np.max(np.abs(g) / scale) < 1e-3:  # no gravity through this joint's angle
            unobservable.append(names[i])
            continue
        err = np.linalg.norm((g - residual) / scale, axis=1)
        j = int(np.argmin(err))
        fits[i], offsets[i] = err[j], _OFFSETS[j]
    best = int(np.argmin(fits))
    if np.isfinite(fits[best]) and abs(offsets[best]) > offset_tolerance_rad:
        raise MapCheckError(names[best], f"held at rest, the arm needs {np.round(residual, 2).tolist()} Nm the model "
                                         f"does not explain: that is a zero offset of {offsets[best]:+.2f} rad on "
                                         "this joint (check zero_offset, direction and gear_ratio)")
    return MapCheckResult(k + 1, moved, residual, offsets, tuple(unobservable))
