"""The built-in controllers selectable by name, and the policy spec that picks one or a trained artifact.

Each is a :class:`tether.runtime.policy.Policy` (the interface the runtime runs).

Built-ins (``make_policy(spec, robot, rate_hz, seed)``):

- ``zero``: no torque at all (the arm falls; the safety layer brakes it at the limits).
- ``hold``: gravity compensation + PD to the robot's home posture (= ``pd:home``).
- ``pd:<target>``: gravity compensation + PD to a reference configuration (``pd:neutral``) or to
  comma-separated joint positions in rad/m (``pd:0,-0.5,0,-2,0,1.5,0.8``); ``pd:<target>@<wn>`` sets
  the closed-loop natural frequency in rad/s (default ``PD_NATURAL_FREQUENCY``): lower it where the
  state reaches the controller late (a loaded bus), since the derivative term then loses its phase.
- ``sine``: every joint sweeps a sine around home whose amplitude goes 25 % past the farther joint
  limit, at its own frequency, asking for 1.5 x v_max: velocity, position, collision, torque limits bind.
- ``random``: seeded uniform torques within +-tau_max, a new draw every 50 ms.
- ``excite``: identification sweeps (``tether identify``): every joint follows a seeded Fourier series
  around home (the ``EXCITE_HARMONICS`` of ``EXCITE_BASE_HZ``) kept inside its position range
  and below half its v_max, faded in over ``EXCITE_RAMP_S``, tracked by the M(q)-scaled PD; the
  safety layer filters it like any policy's torque.

PD gains are set as a closed-loop natural frequency, scaled by the mass matrix:
``tau = g(q) + M(q) (wn^2 (q_ref - q) + 2 zeta wn (dq_ref - dq))``, so the same gains give the same
(critically damped) response on a 1 kg SO-101 and a 30 kg UR10.

A directory spec is a trained artifact: ``make_policy`` loads it with
:func:`tether.policies.artifact.load_policy` (an :class:`~tether.policies.deploy.ArtifactPolicy`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from tether.robots.errors import TetherError
from tether.runtime.policy import Observation, Policy

if TYPE_CHECKING:
    from tether.robots import Robot

#: closed-loop natural frequency (rad/s) and damping ratio of the built-in PD controllers
PD_NATURAL_FREQUENCY = 20.0
PD_DAMPING_RATIO = 1.0
#: the sine sweep goes this far past the farther limit (fraction of the distance home -> limit)
SINE_OVERSHOOT = 0.25
#: a random policy holds each draw for this long (s): white torque noise at 1 kHz would only
#: exercise the torque-rate limit
RANDOM_HOLD_S = 0.05

#: excite: fundamental frequency (Hz), harmonics, fade-in (s), share of the range to home's nearer
#: limit and of v_max the sweep may use, and the largest amplitude (rad) of any joint
EXCITE_BASE_HZ = 0.25
#: octaves apart, each with an equal share of the speed: accelerations up to 4 Hz tell latency
#: (a delay) from viscous friction (a velocity term), which a narrow band leaves collinear
EXCITE_HARMONICS = (1, 2, 4, 8, 16)
EXCITE_RAMP_S = 1.0
EXCITE_RANGE_FRACTION = 0.5
EXCITE_SPEED_FRACTION = 0.5
EXCITE_MAX_AMPLITUDE_RAD = 0.6

BUILTIN_SPECS = ("zero", "hold", "pd:<target>", "sine", "random", "excite")


class PolicySpecError(TetherError, ValueError):
    """A policy spec that names nothing tether can run."""


class ZeroPolicy(Policy):
    name = "zero"

    def __init__(self, robot: Robot) -> None:
        self._zero = np.zeros(robot.nv)

    def act(self, obs: Observation) -> np.ndarray:
        return self._zero.copy()


def _angle_error(robot: Robot) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """target - position per DOF, wrapped to (-pi, pi] for continuous joints."""
    continuous = np.array([j.kind == "continuous" for j in robot.joints], dtype=bool)
    if not continuous.any():
        return np.subtract

    def err(target: np.ndarray, pos: np.ndarray) -> np.ndarray:
        e = target - pos
        e[continuous] = (e[continuous] + math.pi) % (2 * math.pi) - math.pi
        return e

    return err


class PDPolicy(Policy):
    """Gravity compensation + M(q)-scaled PD to a fixed joint-position target (rad/m)."""

    def __init__(self, robot: Robot, target_positions: np.ndarray, name: str = "pd",
                 natural_frequency: float = PD_NATURAL_FREQUENCY, damping_ratio: float = PD_DAMPING_RATIO) -> None:
        self.robot = robot
        self.target = np.array(target_positions, dtype=float)
        if self.target.shape != (robot.nv,):
            raise PolicySpecError(f"PD target has {self.target.size} values, {robot.name} has {robot.nv} joints")
        self.kp = natural_frequency**2  # 1/s^2
        self.kd = 2.0 * damping_ratio * natural_frequency  # 1/s
        self.name = name
        self._err = _angle_error(robot)
        self._zero = np.zeros(robot.nv)

    def act(self, obs: Observation) -> np.ndarray:
        r = self.robot
        e = self._err(self.target, r.joint_positions(obs.q))
        # g(q) + M(q) qdd_des: Newton-Euler at zero velocity (one pass; armature included)
        return r.inverse_dynamics(obs.q, self._zero, self.kp * e - self.kd * obs.dq)


class SinePolicy(Policy):
    """Joint sweeps around home that reach past each joint's limits, tracked by the M(q)-scaled PD.

    Joint i follows ``home_i + A_i sin(w_i t)`` with A_i = (1 + SINE_OVERSHOOT) x the distance from
    home to the farther limit (pi for unbounded joints) and w_i (rad/s) chosen so that the
    reference's peak speed A_i w_i is ``speed_fraction`` x v_max_i, less 5 % per joint index
    (distinct frequencies: the joints do not all reach their limits at once). With the default 1.5
    the reference asks for more than v_max and goes past both position limits: the velocity and
    position barriers, the collision barrier and the torque limits all bind; on a Panda every joint
    reaches a position limit within ~3.5 s.
    """

    name = "sine"

    def __init__(self, robot: Robot, speed_fraction: float = 1.5,
                 natural_frequency: float = PD_NATURAL_FREQUENCY) -> None:
        self.robot = robot
        home = robot.joint_positions(robot.home)
        lo, hi = robot.limits.q_min, robot.limits.q_max
        reach = np.where(np.isfinite(lo) & np.isfinite(hi), np.maximum(hi - home, home - lo), math.pi)
        self.center = home
        self.amplitude = (1.0 + SINE_OVERSHOOT) * reach
        self.omega = speed_fraction * robot.limits.v_max / self.amplitude * (1.0 - 0.05 * np.arange(robot.nv))
        self.kp = natural_frequency**2
        self.kd = 2.0 * natural_frequency
        self._continuous = np.array([j.kind == "continuous" for j in robot.joints], dtype=np.bool_)
        self._zero = np.zeros(robot.nv)
        self._ref = (np.empty(robot.nv), np.empty(robot.nv))  # act's scratch: the reference at its tick

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(positions rad/m, velocities rad/s) of the sweep at time t (s)."""
        q_ref, dq_ref = np.empty(self.robot.nv), np.empty(self.robot.nv)
        _sine_reference(float(t), self.center, self.amplitude, self.omega, q_ref, dq_ref)
        return q_ref, dq_ref

    def act(self, obs: Observation) -> np.ndarray:
        r = self.robot
        # qdd_des = kp (q_ref - q) + kd (dq_ref - dq), in one compiled call (a dozen NumPy
        # operations on 7-vectors cost a call each)
        qdd = np.empty(r.nv)
        _sine_pd(float(obs.time), self.center, self.amplitude, self.omega, r.joint_positions(obs.q), obs.dq,
                 self.kp, self.kd, self._continuous, *self._ref, qdd)
        # g(q) + M(q) qdd_des: Newton-Euler at zero velocity (one pass; armature included)
        return r.inverse_dynamics(obs.q, self._zero, qdd)


@njit(cache=True)
def _sine_reference(t, center, amplitude, omega, q_ref, dq_ref):  # noqa: ANN001,ANN202
    """SinePolicy's sweep at time t: ``center + amplitude sin(omega t)`` and its rate, into q_ref, dq_ref."""
    for i in range(center.shape[0]):
        ph = omega[i] * t
        q_ref[i] = center[i] + amplitude[i] * math.sin(ph)
        dq_ref[i] = amplitude[i] * omega[i] * math.cos(ph)


@njit(cache=True)
def _sine_pd(t, center, amplitude, omega, positions, dq, kp, kd, continuous, q_ref, dq_ref, out):  # noqa: ANN001,ANN202
    """SinePolicy's PD acceleration toward the sweep at t into ``out`` (continuous joints: the
    error wrapped to [-pi, pi)); q_ref, dq_ref: scratch, the sweep."""
    _sine_reference(t, center, amplitude, omega, q_ref, dq_ref)
    for i in range(center.shape[0]):
        e = q_ref[i] - positions[i]
        if continuous[i]:
            e = (e + math.pi) % (2 * math.pi) - math.pi
        out[i] = kp * e + kd * (dq_ref[i] - dq[i])


class ExcitePolicy(Policy):
    """Fourier-series joint sweeps for system identification; see the module doc.

    Joint i follows ``home_i + e(t) sum_k a_ik sin(k w t + phi_ik)``: ``e`` a smooth fade-in from 0
    (the arm starts at rest at home), ``a_ik`` and ``phi_ik`` seeded, scaled so that the sweep stays
    within ``EXCITE_RANGE_FRACTION`` of the distance to home's nearer limit and its peak speed below
    ``EXCITE_SPEED_FRACTION`` x v_max. Several harmonics per joint excite inertia, friction and
    viscous terms at many speeds (a single sine would leave them collinear).
    """

    name = "excite"

    def __init__(self, robot: Robot, seed: int = 0, natural_frequency: float = PD_NATURAL_FREQUENCY) -> None:
        self.robot = robot
        rng = np.random.default_rng(seed)
        home = robot.joint_positions(robot.home)
        lo, hi = robot.limits.q_min, robot.limits.q_max
        room = np.where(np.isfinite(lo) & np.isfinite(hi), np.minimum(hi - home, home - lo), math.pi)
        k = np.array(EXCITE_HARMONICS, dtype=float)
        self.omega = 2 * math.pi * EXCITE_BASE_HZ * k  # rad/s per harmonic
        a = rng.uniform(0.5, 1.0, (robot.nv, len(k))) / k
        self.phase = rng.uniform(0, 2 * math.pi, a.shape)
        reach = np.minimum(EXCITE_RANGE_FRACTION * np.maximum(room, 0.0), EXCITE_MAX_AMPLITUDE_RAD)
        speed = EXCITE_SPEED_FRACTION * np.asarray(robot.limits.v_max, dtype=float)
        scale = np.minimum(reach / a.sum(axis=1), speed / (a * self.omega).sum(axis=1))
        self.amplitude = a * scale[:, None]
        self.center = home
        self.kp = natural_frequency**2
        self.kd = 2.0 * natural_frequency
        self._err = _angle_error(robot)
        self._zero = np.zeros(robot.nv)

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions, velocities, accelerations) of the sweep at time t (s)."""
        x = min(max(t / EXCITE_RAMP_S, 0.0), 1.0)
        e, de = x * x * (3 - 2 * x), (6 * x * (1 - x) / EXCITE_RAMP_S if x < 1 else 0.0)  # smoothstep fade-in
        dde = (6 - 12 * x) / EXCITE_RAMP_S**2 if x < 1 else 0.0
        ph = self.omega * t + self.phase
        s = (self.amplitude * np.sin(ph)).sum(axis=1)
        ds = (self.amplitude * self.omega * np.cos(ph)).sum(axis=1)
        dds = -(self.amplitude * self.omega**2 * np.sin(ph)).sum(axis=1)
        return self.center + e * s, de * s + e * ds, dde * s + 2 * de * ds + e * dds

    def act(self, obs: Observation) -> np.ndarray:
        r = self.robot
        q_ref, dq_ref, ddq_ref = self.reference(float(obs.time))
        qdd = ddq_ref + self.kp * self._err(q_ref, r.joint_positions(obs.q)) + self.kd * (dq_ref - obs.dq)
        # M(q) qdd_des + C(q, dq) dq + g(q) of the nominal model (the sweep's own feed-forward)
        return r.inverse_dynamics(obs.q, obs.dq, qdd)


class RandomPolicy(Policy):
    """Seeded uniform torques in [-tau_max, tau_max], a new draw every ``hold_s`` seconds."""

    name = "random"

    def __init__(self, robot: Robot, rate_hz: float, seed: int = 0, hold_s: float = RANDOM_HOLD_S) -> None:
        self.tau_max = np.array(robot.limits.tau_max, dtype=float)
        self.seed = int(seed)
        self.every = max(1, round(hold_s * rate_hz))  # ticks per draw
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._tau = np.zeros_like(self.tau_max)

    def act(self, obs: Observation) -> np.ndarray:
        if obs.tick % self.every == 0:
            self._tau = self._rng.uniform(-self.tau_max, self.tau_max)
        return self._tau.copy()


# ------------------------------------------------------------------------ specs

def _pd_natural_frequency(spec: str) -> tuple[str, float]:
    """``pd:<target>@<wn>`` -> (``pd:<target>``, wn in rad/s); without ``@`` the default."""
    if "@" not in spec:
        return spec, PD_NATURAL_FREQUENCY
    target_spec, raw = spec.rsplit("@", 1)
    try:
        wn = float(raw)
    except ValueError:
        wn = math.nan
    if not (math.isfinite(wn) and wn > 0):
        raise PolicySpecError(f"policy '{spec}': natural frequency '{raw}' must be a number > 0 (rad/s)")
    return target_spec, wn


def _pd_target(spec: str, robot: Robot) -> tuple[np.ndarray, str]:
    arg = spec.split(":", 1)[1].strip()
    refs = robot.reference_configurations
    if arg in refs or arg == "home":
        q = robot.home if arg == "home" else refs[arg]
        return robot.joint_positions(q), f"pd-{arg}"
    try:
        values = [float(x) for x in arg.split(",")]
    except ValueError:
        raise PolicySpecError(
            f"policy '{spec}': '{arg}' is neither a reference configuration of {robot.name} "
            f"({', '.join(['home', *refs])}) nor {robot.nv} comma-separated joint positions") from None
    if len(values) != robot.nv:
        raise PolicySpecError(f"policy '{spec}': expected {robot.nv} finite joint positions (rad/m, "
                              f"{', '.join(robot.joint_names)}), got {len(values)}")
    bad = [robot.joint_names[i] for i, v in enumerate(values) if not math.isfinite(v)]
    if bad:
        raise PolicySpecError(f"policy '{spec}': joint positions must be finite, not for {', '.join(bad)}")
    return np.array(values), "pd-custom"


def _artifact_policy(path: Path, robot: Robot, rate_hz: float, seed: int) -> Policy:
    """A trained artifact's policy (imported here: the artifact loader pulls in safetensors)."""
    from .artifact import load_policy

    return load_policy(path, robot=robot, rate_hz=rate_hz, seed=seed)


def make_policy(spec: str, robot: Robot, rate_hz: float, seed: int = 0) -> Policy:
    """A policy from its spec: a built-in name (see the module doc) or a trained-artifact directory."""
    spec = str(spec).strip()
    if spec == "zero":
        return ZeroPolicy(robot)
    if spec == "hold":
        return PDPolicy(robot, robot.joint_positions(robot.home), name="hold")
    if spec.startswith("pd:"):
        target_spec, wn = _pd_natural_frequency(spec)
        target, name = _pd_target(target_spec, robot)
        return PDPolicy(robot, target, name=name, natural_frequency=wn)
    if spec == "sine":
        return SinePolicy(robot)
    if spec == "random":
        return RandomPolicy(robot, rate_hz, seed)
    if spec == "excite":
        return ExcitePolicy(robot, seed)
    if spec and Path(spec).is_dir():
        return _artifact_policy(Path(spec), robot, rate_hz, seed)
    hint = " (pd needs a target: pd:home, pd:neutral or joint positions)" if spec == "pd" else ""
    raise PolicySpecError(f"unknown policy '{spec}'{hint}; choose one of: {', '.join(BUILTIN_SPECS)}, "
                          "or a trained-artifact directory")


def policy_label(spec: str) -> str:
    """A file-name-safe label of a spec (``pd:home`` -> ``pd-home``, a directory -> its name)."""
    spec = str(spec).strip()
    if spec.startswith("pd:"):
        arg = spec[3:]
        return "pd-" + (arg if arg.replace("_", "").isalnum() else "custom")
    if spec and Path(spec).is_dir():
        return Path(spec).resolve().name or "artifact"
    return "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in spec) or "policy"
