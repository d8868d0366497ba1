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

Then a small motion per joint (:func:`check_map_in_motion`): the ``hold`` PD steps each joint by
``step_rad`` (away from its nearer limit), every torque through the layer, and the speed the joint
reaches is compared with what the model predicts for the torques sent (their change from the rest
hold, integrated through M^-1). A ``gear_ratio`` off by r scales the reading and the torque alike,
so the joint moves about r^2 x the prediction: a ratio outside ``motion_tolerance`` names the joint
and the gear that would explain it. This also covers a vertical axis, which the rest check cannot see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tether.robots.errors import TetherError

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.runtime.backend import Backend
    from tether.runtime.loop import Clock
    from tether.safety import SafetyLayer

__all__ = ["MapCheckError", "MapCheckResult", "check_map", "check_map_at_rest", "check_map_in_motion"]

#: offsets tried per joint when fitting the residual (rad)
_OFFSETS = np.linspace(-1.0, 1.0, 401)
#: rad/s: a predicted speed below this is not judged (a few steps of an MIT velocity reading)
MOTION_VISIBLE_RAD_S = 0.05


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
    fit_error: np.ndarray  # per joint, how far the best offset leaves the residual (per tau_max; inf: not fitted)
    motion_ratio: np.ndarray | None = None  # per joint, the speed reached / the model's prediction (NaN: not seen)


def check_map(backend: Backend, layer: SafetyLayer, clock: Clock, *, settle_s: float = 0.3,
              runaway_rad: float = 0.05, offset_tolerance_rad: float = 0.1, step_rad: float = 0.03,
              seconds_per_joint: float = 0.15, motion_tolerance: float = 1.6) -> MapCheckResult:
    """The whole start-up check (module doc): the rest hold (a runaway is named at once), the motion
    per joint (a gear error), then the rest hold's zero-offset verdict (a gear error also shifts the
    gravity residual: the motion names the cause first). MapCheckError names the joint."""
    rest = check_map_at_rest(backend, layer, clock, settle_s=settle_s, runaway_rad=runaway_rad,
                             offset_tolerance_rad=None)
    rest.motion_ratio = check_map_in_motion(backend, layer, clock, rest.residual_nm, step_rad=step_rad,
                                            seconds_per_joint=seconds_per_joint, tolerance=motion_tolerance)
    _offset_verdict(backend.robot, rest, offset_tolerance_rad)
    return rest


def check_map_at_rest(backend: Backend, layer: SafetyLayer, clock: Clock, *, settle_s: float = 0.3,
                      runaway_rad: float = 0.05, offset_tolerance_rad: float | None = 0.1) -> MapCheckResult:
    """Hold the arm for ``settle_s`` through ``layer`` and the control tick; MapCheckError names a
    joint whose map disagrees with the model (module doc; ``offset_tolerance_rad`` None: the zero
    offset is fitted, not judged). The backend is enabled and left enabled."""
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
                                      f"{(k + 1) / clock.rate_hz:.2f} s): is its direction flipped? (A gear_ratio "
                                      "or zero_offset that misplaces a joint the arm carries moves it too)")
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
    result = MapCheckResult(k + 1, moved, residual, offsets, tuple(unobservable), fits)
    if offset_tolerance_rad is not None:
        _offset_verdict(robot, result, offset_tolerance_rad)
    return result


def _offset_verdict(robot: Robot, result: MapCheckResult, offset_tolerance_rad: float) -> None:
    """MapCheckError when the rest hold's best-fitting zero offset is beyond the tolerance."""
    fits = result.fit_error
    best = int(np.argmin(fits))
    offset = result.offset_rad[best]
    if np.isfinite(fits[best]) and abs(offset) > offset_tolerance_rad:
        raise MapCheckError(robot.joint_names[best],
                            f"held at rest, the arm needs {np.round(result.residual_nm, 2).tolist()} Nm the model "
                            f"does not explain: that is a zero offset of {offset:+.2f} rad on this joint (check "
                            "zero_offset, direction and gear_ratio)")


def check_map_in_motion(backend: Backend, layer: SafetyLayer, clock: Clock, rest_residual_nm: np.ndarray, *,
                        step_rad: float = 0.03, seconds_per_joint: float = 0.15,
                        tolerance: float = 1.6) -> np.ndarray:
    """Step each joint by ``step_rad`` with the ``hold`` PD through ``layer`` and the control tick,
    and compare the speed it reaches with the model's prediction for the torques sent, less the
    rest hold's ``rest_residual_nm`` (what the model did not explain at rest: a gravity error is
    no motion). Returns the ratio per joint (NaN where the motion was too small to see);
    MapCheckError names a joint whose ratio is beyond ``tolerance`` either way (module doc)."""
    from tether.policies.builtin import PDPolicy
    from tether.runtime.tick import ControlTick

    robot = backend.robot
    names = robot.joint_names
    n = max(2, round(seconds_per_joint * clock.rate_hz))
    dt = 1.0 / clock.rate_hz
    residual = np.asarray(rest_residual_nm, dtype=float)
    hold = robot.damping * dt  # the damping acts over the held period, as the layer models it
    ratios = np.full(robot.nv, np.nan)
    state = backend.read()
    for i in range(robot.nv):
        start = robot.joint_positions(state.q).copy()
        lo, hi = robot.limits.q_min[i], robot.limits.q_max[i]
        sign = 1.0 if not np.isfinite(hi) or hi - start[i] >= start[i] - lo else -1.0
        target = start.copy()
        target[i] += sign * step_rad
        tick = ControlTick(backend, PDPolicy(robot, target, name="map-check"), layer, realtime=clock.realtime)
        dq0, predicted, measured, expected = None, 0.0, 0.0, 0.0
        clock.start()
        try:
            for k in range(n):
                cmd = tick.run(k, clock.now())
                s = tick.state
                if layer.stop_state is not None:
                    raise MapCheckError(names[i], f"the check's motion stopped: {layer.stop_state.reason}")
                if s is None:
                    continue
                state = s  # the next joint's step starts where this one ends
                if dq0 is None:
                    dq0 = s.dq[i]
                elif abs(s.dq[i] - dq0) > abs(measured):  # the fastest yet: the torques sent before it
                    measured, expected = s.dq[i] - dq0, predicted
                # what the torque sent this tick does over the period, by the model
                M = robot.mass_matrix(s.q) + np.diag(hold)
                rhs = (np.asarray(cmd.tau, dtype=float) - residual - robot.nonlinear_effects(s.q, s.dq)
                       - robot.damping * s.dq)
                predicted += np.linalg.solve(M, rhs)[i] * dt
                clock.wait()
        finally:
            clock.stop()
        if max(abs(expected), abs(measured)) < MOTION_VISIBLE_RAD_S:  # too small to tell from the reading's steps
            continue
        ratio = measured / expected if expected != 0.0 else math.copysign(math.inf, measured)
        ratios[i] = ratio
        if ratio < 0:
            raise MapCheckError(names[i], f"moved against the torque sent ({measured:+.3f} rad/s where the model "
                                          f"predicts {expected:+.3f}): is its direction flipped?")
        if not 1.0 / tolerance <= ratio <= tolerance:
            raise MapCheckError(names[i], f"stepped by {step_rad:g} rad, it reached {measured:+.3f} rad/s where the "
                                          f"model predicts {expected:+.3f} for the torques sent ({ratio:.2f}x): a "
                                          f"gear_ratio off by about {np.sqrt(ratio):.2f}x (reading and torque both "
                                          "scale with it)? Check gear_ratio, and the motor model's torque range")
    return ratios
