"""Gymnasium tasks on the MuJoCo twin: ``reach`` and ``track``, three action modes, optional safety shield.

Every task runs the robot's MuJoCo twin (:class:`tether.runtime.mujoco_backend.MujocoTwin`, physics at
``physics_dt``, one action every ``1 / control_hz``) and reads the state the way a deployment does
(one ``read`` per tick, sensor noise included), so a trained policy sees in the loop what it saw here.

One step (``env.step(a)``, ``a`` in ``[-1, 1]^nv``) is the deployment's tick
(:class:`tether.runtime.tick.ControlTick`) with the action adapter as its policy, then the next
tick's read (the state the step returns)::

    tau_cmd = adapter(a, q, dq)                       torque | gravity_residual | joint_delta (below)
    tau     = SafetyLayer.filter(q, dq, tau_cmd)      shielded; else tau_cmd (clipped to +-tau_max)
    twin.write(tau) for control_dt / physics_dt substeps; (q, dq) = twin.read()
    r = -w_dist |ee - target| - w_act |a|^2 - w_int |(tau - tau_cmd) / tau_max| + w_succ [within tolerance]

Action modes (all produce a torque, which the safety layer filters):

- ``torque``: ``tau = a * tau_max``.
- ``gravity_residual``: ``tau = g(q) + residual_scale * a * tau_max`` (Pinocchio's g).
- ``joint_delta``: a position increment ``delta = a * delta_max`` from the measured position, tracked
  by the runtime's M(q)-scaled PD law: ``tau = g(q) + M(q) (wn^2 delta - 2 zeta wn dq)``.
  Every mode is clipped to ``+-tau_max`` before the layer sees it.

Observation (float32), named slices recorded in the artifact's manifest: ``q`` (bounded joints scaled
to [-1, 1] by their limits; continuous joints as cos, sin), ``dq / v_max``, ``target`` and ``ee``
positions (m, robot base frame), ``ee_to_target`` (m), ``target_velocity`` (m/s, ``track`` only) and
the previous action. The EE position in the observation is Pinocchio's forward kinematics of the
*measured* q (what a deployment has); distances for the reward and success use the twin's true state.

Tasks:

- ``reach``: the EE to a random target, reachable by construction (forward kinematics of a random
  configuration within ``target_range_rad`` of home, >= 0.2 rad inside the limits, >= 5 cm from self-collision,
  at least ``target_min_distance_m`` from the start). Success: within ``success_tolerance_m`` (2 cm)
  for ``success_hold_s`` (0.2 s). The episode goes on to its time limit (staying there is part of the
  task, and what a deployment does); ``terminate_on_success=True`` ends it at success instead.
- ``track``: follow a target moving on a circle (radius and period drawn per episode) in the plane the
  EE moves in most easily at its centre (the two leading left-singular vectors of the position
  Jacobian), so it needs the arm's dynamics. Success (at any step, final at the time limit): after
  ``track_acquire_s``, at least ``track_success_fraction`` of the steps within ``track_tolerance_m``.

Time limit vs termination: reaching ``episode_s`` *truncates* (the value bootstraps through it); a
safety stop (shielded: the layer's report says ``stopping``/``stopped``), a limit violation or a
self-collision (unshielded) *terminates* with ``stop_penalty`` (as does success on ``reach`` with
``terminate_on_success``).

Rewards are Markov in the observation: the success bonus is paid at every step within the tolerance
(``success_bonus``), not once when the 0.2 s hold completes (the hold counter is not observed; a
one-off ``completion_bonus`` exists, off by default). With this dense reward, gamma 0.95 at 100 Hz
(a 0.2 s horizon: ``tether train``'s default, scaled with the rate) learns the Panda reach much faster
than 0.99 (shielded SAC 128x128, joint_delta, measured here: 95 % evaluation success at 70k steps with
0.95; 40-45 % at 60k with 0.99, with either this bonus or a one-off bonus that ends the episode).

The double pendulum is planar: its "EE" is the tip of link2 (0.2 m along the link, ``EE_OFFSETS``),
targets come from forward kinematics so they lie in its plane, and ``reach`` is a 2-D reach there.

Domain randomisation (:class:`DomainRandomization`) draws a
:class:`~tether.runtime.mujoco_backend.Perturbations` per episode (mass, payload, friction, damping,
sensor and torque noise, latency) and rebuilds the twin with it: the same perturbation model
``tether deploy`` uses, while the Pinocchio model (adapter, safety layer) stays nominal.

Registered ids (on ``import tether.policies``): ``tether/Reach-v0``, ``tether/Track-v0``, keyword
``robot=`` (default ``"panda"``) and any :class:`TaskConfig` field. From another library without
importing tether first: ``gymnasium.make("tether.policies:tether/Reach-v0", robot="ur5")``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from tether.runtime.policy import Observation, Policy

from .artifact import ACTION_MODES

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.runtime.backend import JointState
    from tether.runtime.mujoco_backend import MujocoTwin, Perturbations
    from tether.runtime.tick import ControlTick
    from tether.safety import SafetyLayer

__all__ = [
    "ACTION_MODES",
    "EE_OFFSETS",
    "TASKS",
    "DomainRandomization",
    "Episode",
    "ReachEnv",
    "RewardWeights",
    "TaskConfig",
    "TaskError",
    "TaskModel",
    "TetherEnv",
    "TrackEnv",
    "make_env",
]

TASKS = ("reach", "track")
#: end-effector point in the EE frame (m) for robots whose EE frame is not at the tip
EE_OFFSETS: dict[str, tuple[float, float, float]] = {"double_pendulum": (0.0, 0.0, 0.2)}
#: episode length (s) per task when TaskConfig.episode_s is None
DEFAULT_EPISODE_S = {"reach": 2.0, "track": 4.0}
#: a target configuration keeps this far from self-collision (m) and from the position limits (rad)
_TARGET_CLEARANCE_M = 0.05
_TARGET_LIMIT_MARGIN_RAD = 0.2
_SAFETY_STOP_MODES = ("stopping", "stopped")


class TaskError(ValueError):
    """A task setting that cannot work (unknown task or action mode, a rate the physics cannot give)."""


def _check_range(name: str, rng: tuple[float, float], lo: float = 0.0) -> tuple[float, float]:
    a, b = (float(rng[0]), float(rng[1])) if isinstance(rng, list | tuple) and len(rng) == 2 else (math.nan, math.nan)
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b):
        raise TaskError(f"randomization {name} must be a range [lo, hi] with {lo:g} <= lo <= hi, got {rng!r}")
    return a, b


@dataclass
class RewardWeights:
    """``r = -distance * |ee - target| - action * |a|^2 - intervention * |(tau - tau_cmd) / tau_max|``
    ``+ success_bonus`` at every step within the task's tolerance (reach: ``success_tolerance_m``;
    track: ``track_tolerance_m`` after the acquisition time), ``+ completion_bonus`` once when the
    episode becomes a success, ``- stop_penalty`` on a safety stop or failure (which terminate)."""

    distance: float = 1.0
    action: float = 0.01
    success_bonus: float = 1.0
    completion_bonus: float = 0.0
    stop_penalty: float = 50.0
    intervention: float = 0.0

    def __post_init__(self) -> None:
        for k, v in dataclasses.asdict(self).items():
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise TaskError(f"reward weight {k} must be a finite number >= 0, got {v!r}")


@dataclass
class DomainRandomization:
    """Per-episode ranges ``[lo, hi]`` (uniform) of the twin's perturbations; nominal by default.

    Fields are those of :class:`~tether.runtime.mujoco_backend.Perturbations` (units there):
    ``latency_ticks`` is drawn as an integer in ``[lo, hi]``.
    """

    mass_scale: tuple[float, float] = (1.0, 1.0)
    payload_kg: tuple[float, float] = (0.0, 0.0)
    friction_scale: tuple[float, float] = (1.0, 1.0)
    extra_friction_nm: tuple[float, float] = (0.0, 0.0)
    damping_scale: tuple[float, float] = (1.0, 1.0)
    q_noise_std: tuple[float, float] = (0.0, 0.0)
    dq_noise_std: tuple[float, float] = (0.0, 0.0)
    tau_noise_std: tuple[float, float] = (0.0, 0.0)
    latency_ticks: tuple[int, int] = (0, 0)
    q_quantum: tuple[float, float] = (0.0, 0.0)
    dq_quantum: tuple[float, float] = (0.0, 0.0)
    armature_scale: tuple[float, float] = (1.0, 1.0)
    #: each coordinate of the payload's centre of mass (m, EE frame) drawn in [lo, hi]
    payload_com_m: tuple[float, float] = (0.0, 0.0)
    torque_offset_nm: tuple[float, float] = (0.0, 0.0)
    period_jitter: tuple[float, float] = (0.0, 0.0)
    #: start-state spread (rad) added to the task's init_noise_rad
    init_spread_rad: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        signed = ("payload_com_m", "torque_offset_nm")
        for f in dataclasses.fields(self):
            setattr(self, f.name, _check_range(f.name, getattr(self, f.name), -math.inf if f.name in signed else 0.0))
        if self.armature_scale[0] <= 0:
            raise TaskError("randomization armature_scale must stay > 0")
        if self.period_jitter[1] >= 1:
            raise TaskError("randomization period_jitter must stay < 1 (a fraction of the period)")
        if self.mass_scale[0] <= 0:
            raise TaskError("randomization mass_scale must stay > 0")
        lat = self.latency_ticks
        if lat[0] != int(lat[0]) or lat[1] != int(lat[1]):
            raise TaskError(f"randomization latency_ticks must be integers, got {lat!r}")
        self.latency_ticks = (int(lat[0]), int(lat[1]))
        from tether.runtime.mujoco_backend import MAX_LATENCY_TICKS

        if lat[1] > MAX_LATENCY_TICKS:
            raise TaskError(f"randomization latency_ticks must be <= {MAX_LATENCY_TICKS}, got {lat[1]:g}")

    @classmethod
    def preset(cls, name: str) -> DomainRandomization | None:
        """``off`` (None), ``light`` (a few % on dynamics, small sensor noise) or ``full``."""
        if name == "off":
            return None
        if name == "light":
            return cls(mass_scale=(0.95, 1.05), friction_scale=(0.8, 1.2), extra_friction_nm=(0.0, 0.05),
                       damping_scale=(0.8, 1.2), q_noise_std=(0.0, 2e-4), dq_noise_std=(0.0, 5e-3))
        if name == "full":
            return cls(mass_scale=(0.85, 1.15), payload_kg=(0.0, 0.5), friction_scale=(0.5, 1.5),
                       extra_friction_nm=(0.0, 0.2), damping_scale=(0.5, 1.5), q_noise_std=(0.0, 1e-3),
                       dq_noise_std=(0.0, 0.02), tau_noise_std=(0.0, 0.1), latency_ticks=(0, 1))
        raise TaskError(f"unknown randomization preset {name!r}; choose off, light or full")

    @classmethod
    def parse(cls, spec: str, presets: dict[str, DomainRandomization] | None = None) -> DomainRandomization:
        """``[PRESET,]KEY=LO:HI|KEY=VALUE,...``: a preset of ``presets`` (or the built-in ``light`` /
        ``full``; ``off`` is nominal), then each key's range over it; keys are the fields. A path
        ending in ``.toml`` is a file's ``[randomize]`` table (:meth:`from_toml`)."""
        if str(spec).strip().endswith(".toml"):
            return cls.from_toml(str(spec).strip())
        keys = {f.name for f in dataclasses.fields(cls)}
        values: dict[str, tuple[float, float]] = {}
        items = [x.strip() for x in str(spec).split(",") if x.strip()]
        if not items:
            raise TaskError("empty randomization spec")
        if "=" not in items[0]:
            name = items.pop(0)
            base = presets[name] if presets and name in presets else cls.preset(name)
            values = base.to_dict() if base is not None else {}  # type: ignore[assignment]
        for item in items:
            key, sep, rng = item.partition("=")
            key = key.strip()
            if not sep or "=" in rng:
                raise TaskError(f"randomization item {item!r}: expected KEY=LO:HI or KEY=VALUE")
            if key not in keys:
                raise TaskError(f"unknown randomization key {key!r}; keys: {', '.join(sorted(keys))}")
            parts = rng.split(":")
            try:
                nums = [float(x) for x in parts]
            except ValueError:
                raise TaskError(f"randomization {key}={rng!r}: expected numbers LO:HI or VALUE") from None
            if len(nums) not in (1, 2):
                raise TaskError(f"randomization {key}={rng!r}: expected LO:HI or VALUE")
            lo, hi = nums[0], nums[-1]
            if lo > hi:
                raise TaskError(f"randomization {key}={rng}: min {lo:g} > max {hi:g}")
            values[key] = (lo, hi)
        return cls(**{k: tuple(v) for k, v in values.items()})  # type: ignore[arg-type]

    @classmethod
    def from_toml(cls, path: str) -> DomainRandomization:
        """The ``[randomize]`` table (or the file's top-level keys): ``key = [lo, hi]`` or ``key = value``."""
        from tether.robots.config import read_toml

        doc = read_toml(path, "randomization file", TaskError)
        table = doc.get("randomize", doc)
        if not isinstance(table, Mapping):
            raise TaskError(f"randomization file {path!r}: [randomize] must be a table")
        ranges: dict[str, Any] = {}
        for key, value in table.items():
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            ranges[key] = (value, value) if ok else tuple(value) if isinstance(value, list) else value
        return cls.from_ranges(ranges)

    @classmethod
    def from_ranges(cls, ranges: Mapping[str, Any]) -> DomainRandomization:
        """From ``{key: (lo, hi)}``; TaskError on an unknown key (naming the known ones)."""
        unknown = sorted(set(ranges) - set(cls.field_names()))
        if unknown:
            raise TaskError(f"unknown randomization key {unknown[0]!r}; known: {', '.join(cls.field_names())}")
        for key, rng in ranges.items():
            pair = isinstance(rng, tuple) and len(rng) == 2 and all(isinstance(x, int | float) for x in rng)
            if pair and math.isfinite(rng[0]) and math.isfinite(rng[1]) and rng[0] > rng[1]:
                raise TaskError(f"randomization {key}: min {rng[0]:g} > max {rng[1]:g}")
        return cls(**dict(ranges))

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @property
    def nominal(self) -> bool:
        """True when every draw is the nominal twin."""
        fixed = all(a == b for a, b in (getattr(self, f.name) for f in dataclasses.fields(self)))
        return fixed and not self.sample(np.random.default_rng(0)).any

    def sample(self, rng: np.random.Generator, ends: float = 0.0) -> Perturbations:
        """One draw: uniform per field, or, with probability ``ends`` per field, one end of its range
        (an attacker's draw: the corners of the envelope are where a guarantee breaks)."""
        values: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            lo, hi = getattr(self, f.name)
            if f.name == "init_spread_rad":
                continue  # the episode's start, not the twin (TetherEnv.reset)
            at_end = lo != hi and ends > 0 and rng.random() < ends
            if at_end and f.name != "payload_com_m":
                values[f.name] = type(lo)(lo if rng.random() < 0.5 else hi)
            elif f.name == "latency_ticks":
                values[f.name] = int(rng.integers(lo, hi + 1))
            elif f.name == "payload_com_m":
                values[f.name] = tuple(float(lo if lo == hi else rng.uniform(lo, hi)) for _ in range(3))
            else:
                values[f.name] = float(lo if lo == hi else rng.uniform(lo, hi))
        return _perturbations()(**values)

    def covers(self, p: Perturbations) -> list[str]:
        """The keys of ``p`` outside these ranges (empty: a twin this randomisation could draw)."""
        out = []
        for f in dataclasses.fields(self):
            if f.name == "init_spread_rad":
                continue
            lo, hi = getattr(self, f.name)
            v = getattr(p, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if any(x < lo - 1e-12 or x > hi + 1e-12 for x in vals):
                out.append(f.name)
        return out

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: list(getattr(self, f.name)) for f in dataclasses.fields(self)}


def _perturbations() -> type[Perturbations]:
    from tether.runtime.mujoco_backend import Perturbations

    return Perturbations


@dataclass
class TaskConfig:
    """Everything that defines a task instance (saved in the artifact's manifest as ``extra.task``).

    Units: Hz, s, m, rad. ``episode_s = None`` takes the task's default (reach 2 s, track 4 s).
    ``safety`` holds :class:`tether.safety.SafetyConfig` fields (defaults if empty).
    """

    task: str = "reach"
    action_mode: str = "gravity_residual"
    control_hz: float = 100.0
    physics_dt: float = 0.001
    episode_s: float | None = None
    shielded: bool = False
    # reach
    success_tolerance_m: float = 0.02
    success_hold_s: float = 0.2
    terminate_on_success: bool = False
    target_range_rad: float = 0.6
    target_min_distance_m: float = 0.05
    init_noise_rad: float = 0.05
    # track
    track_center_range_rad: float = 0.3
    track_radius_m: tuple[float, float] = (0.04, 0.08)
    track_period_s: tuple[float, float] = (2.5, 4.0)
    track_tolerance_m: float = 0.03
    track_success_fraction: float = 0.8
    track_acquire_s: float = 0.75
    # action adapters
    residual_scale: float = 0.3
    delta_max_rad: float = 0.1
    pd_natural_frequency: float = 20.0
    pd_damping_ratio: float = 1.0
    # rewards, safety, randomisation
    rewards: RewardWeights = field(default_factory=RewardWeights)
    safety: dict[str, Any] = field(default_factory=dict)
    randomization: DomainRandomization | None = None
    #: an identified twin (:class:`tether.runtime.twin_config.TwinConfig` as a dict): its joints, and its
    #: payload and latency added to every episode's draw; None: the robot's own twin
    twin: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.rewards, Mapping):
            self.rewards = RewardWeights(**self.rewards)
        if isinstance(self.randomization, Mapping):
            self.randomization = DomainRandomization(**{k: tuple(v) for k, v in self.randomization.items()})
        if self.task not in TASKS:
            raise TaskError(f"unknown task {self.task!r}; choose one of: {', '.join(TASKS)}")
        if self.action_mode not in ACTION_MODES:
            raise TaskError(f"unknown action mode {self.action_mode!r}; choose one of: {', '.join(ACTION_MODES)}")
        positive = ("control_hz", "physics_dt", "success_tolerance_m", "track_tolerance_m", "residual_scale",
                    "delta_max_rad", "pd_natural_frequency", "pd_damping_ratio")
        nonneg = ("success_hold_s", "target_range_rad", "target_min_distance_m", "init_noise_rad",
                  "track_center_range_rad", "track_acquire_s")
        for k in positive + nonneg + (("episode_s",) if self.episode_s is not None else ()):
            v = getattr(self, k)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or v < 0 or (k in positive + ("episode_s",) and v == 0):
                raise TaskError(f"task {k} must be a finite number {'> 0' if k in positive else '>= 0'}, got {v!r}")
        if not 0 < self.track_success_fraction <= 1:
            raise TaskError(f"task track_success_fraction must be in (0, 1], got {self.track_success_fraction!r}")
        self.track_radius_m = _check_range("track_radius_m", self.track_radius_m)
        self.track_period_s = _check_range("track_period_s", self.track_period_s)
        if self.track_period_s[0] <= 0:
            raise TaskError("task track_period_s must be > 0")
        from tether.runtime.mujoco_backend import BackendConfigError, check_physics_dt

        try:
            check_physics_dt(self.physics_dt, 1.0 / self.control_hz)
        except BackendConfigError as exc:
            raise TaskError(f"task physics_dt: {exc}") from None
        if self.episode_steps < 1:
            raise TaskError("task episode is shorter than one control period")
        if self.task == "track" and round(self.track_acquire_s * self.control_hz) >= self.episode_steps:
            # success counts only the steps after the acquisition time: none would be left
            raise TaskError(f"task track: the episode ({self.episode_length_s:g} s) must be longer than "
                            f"track_acquire_s ({self.track_acquire_s:g} s), or no step can count toward success")
        if self.twin is not None:
            from tether.runtime.twin_config import TwinConfig

            self.twin = TwinConfig.from_dict(self.twin, source="task twin").to_dict()
        if not isinstance(self.safety, Mapping):
            raise TaskError("task safety must be a table of SafetyConfig fields")
        self.safety = dict(self.safety)

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def episode_length_s(self) -> float:
        return DEFAULT_EPISODE_S[self.task] if self.episode_s is None else float(self.episode_s)

    @property
    def episode_steps(self) -> int:
        return max(0, round(self.episode_length_s * self.control_hz))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["track_radius_m"] = list(self.track_radius_m)
        d["track_period_s"] = list(self.track_period_s)
        d["randomization"] = self.randomization.to_dict() if self.randomization is not None else None
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TaskConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise TaskError(f"unknown task settings {unknown} (known: {sorted(names)})")
        kw = dict(d)
        for k in ("track_radius_m", "track_period_s"):
            if k in kw and isinstance(kw[k], list):
                kw[k] = tuple(kw[k])
        return cls(**kw)

    def replace(self, **changes: Any) -> TaskConfig:
        return dataclasses.replace(self, **changes)


@dataclass
class Episode:
    """One episode's draw: start state and target motion ``p(t) = center + r (u cos(wt+phi) + v sin(wt+phi))``
    (``r = 0`` for ``reach``: a fixed target at ``center``)."""

    q0: np.ndarray
    center: np.ndarray
    u: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius: float = 0.0
    omega: float = 0.0
    phase: float = 0.0

    def target(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position m, velocity m/s) of the target at time t (s since the episode started)."""
        if self.radius == 0.0:
            return self.center, np.zeros(3)
        a = self.omega * t + self.phase
        c, s = math.cos(a), math.sin(a)
        p = self.center + self.radius * (c * self.u + s * self.v)
        vel = self.radius * self.omega * (-s * self.u + c * self.v)
        return p, vel


class TaskModel:
    """What the env and a deployed policy share: observation layout and builder, action adapter,
    episode sampler, EE position. Built from a robot (nominal Pinocchio model) and a TaskConfig."""

    def __init__(self, robot: Robot, config: TaskConfig) -> None:
        self.robot, self.config = robot, config
        lim = robot.limits
        self.nv = robot.nv
        self.tau_max = np.array(lim.tau_max, dtype=float)
        self.v_max = np.array(lim.v_max, dtype=float)
        self.continuous = np.array([j.kind == "continuous" for j in robot.joints], dtype=bool)
        bounded = ~self.continuous
        self._mid = np.where(bounded, 0.5 * (lim.q_min + lim.q_max), 0.0)
        self._half = np.where(bounded, 0.5 * (lim.q_max - lim.q_min), 1.0)
        self.ee_offset = np.array(EE_OFFSETS.get(robot.name, (0.0, 0.0, 0.0)), dtype=float)
        self.home_positions = robot.joint_positions(robot.home)
        wn, zeta = config.pd_natural_frequency, config.pd_damping_ratio
        self.kp, self.kd = wn * wn, 2.0 * zeta * wn
        n_q = int(bounded.sum() + 2 * self.continuous.sum())
        layout = [("q", n_q), ("dq", self.nv), ("target", 3), ("ee", 3), ("ee_to_target", 3)]
        if config.task == "track":
            layout.append(("target_velocity", 3))
        layout.append(("prev_action", self.nv))
        self.layout: list[tuple[str, int]] = layout
        self.obs_dim = sum(n for _, n in layout)

    # ------------------------------------------------------------------ kinematics
    def ee_position(self, q: np.ndarray) -> np.ndarray:
        """The task's EE point (m, base frame) at configuration q (Pinocchio FK)."""
        if not self.ee_offset.any():
            return self.robot.ee_position(q)
        T = self.robot.frame_placement(q)
        return T[:3, 3] + T[:3, :3] @ self.ee_offset

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """3 x nv position Jacobian of the task's EE point."""
        J = self.robot.frame_jacobian(q)
        if not self.ee_offset.any():
            return J[:3]
        r = self.robot.frame_placement(q)[:3, :3] @ self.ee_offset
        return J[:3] - np.cross(r, J[3:].T).T  # v_p = v_o + w x r = v_o - r x w

    # ------------------------------------------------------------------ observation
    def observation(self, q: np.ndarray, dq: np.ndarray, target: np.ndarray, target_velocity: np.ndarray,
                    prev_action: np.ndarray) -> np.ndarray:
        pos = self.robot.joint_positions(q)
        parts = []
        if self.continuous.any():
            b = ~self.continuous
            parts += [(pos[b] - self._mid[b]) / self._half[b], np.cos(pos[self.continuous]),
                      np.sin(pos[self.continuous])]
        else:
            parts.append((pos - self._mid) / self._half)
        ee = self.ee_position(q)
        parts += [dq / self.v_max, target, ee, target - ee]
        if self.config.task == "track":
            parts.append(target_velocity)
        parts.append(prev_action)
        return np.concatenate(parts).astype(np.float32)

    # ------------------------------------------------------------------ action adapter
    def torque(self, action: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """The action adapter: ``a`` in [-1, 1]^nv -> a torque command (Nm), clipped to +-tau_max."""
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        mode, cfg, r = self.config.action_mode, self.config, self.robot
        if mode == "torque":
            tau = a * self.tau_max
        elif mode == "gravity_residual":
            tau = r.gravity(q) + cfg.residual_scale * a * self.tau_max
        else:  # joint_delta
            # g(q) + M(q) qdd_des: Newton-Euler at zero velocity (one pass; armature included)
            tau = r.inverse_dynamics(q, np.zeros_like(dq), self.kp * cfg.delta_max_rad * a - self.kd * dq)
        return np.clip(tau, -self.tau_max, self.tau_max)

    def action_scaling(self) -> dict[str, Any]:
        """What the adapter needs besides the robot's model (the artifact's ``action.scaling``)."""
        cfg = self.config
        out: dict[str, Any] = {"tau_max": self.tau_max.tolist(), "clip": "tau_max"}
        if cfg.action_mode == "gravity_residual":
            out["residual_scale"] = cfg.residual_scale
        elif cfg.action_mode == "joint_delta":
            out.update(delta_max_rad=cfg.delta_max_rad, kp=self.kp, kd=self.kd, pd="g(q) + M(q) (kp delta - kd dq)")
        return out

    # ------------------------------------------------------------------ episodes
    def _random_near(self, rng: np.random.Generator, center: np.ndarray, spread: float, margin: float) -> np.ndarray:
        lim = self.robot.limits
        lo = np.where(np.isfinite(lim.q_min), lim.q_min + margin, -np.inf)
        hi = np.where(np.isfinite(lim.q_max), lim.q_max - margin, np.inf)
        pos = np.clip(center + rng.uniform(-spread, spread, self.nv), lo, hi)
        return self.robot.configuration(pos)

    def _clear(self, q: np.ndarray) -> bool:
        pairs = self.robot.collision.nearest(q)
        return not pairs or pairs[0].distance > _TARGET_CLEARANCE_M

    def sample_start(self, rng: np.random.Generator) -> np.ndarray:
        cfg = self.config
        for _ in range(100):
            q0 = self._random_near(rng, self.home_positions, cfg.init_noise_rad, 0.05)
            if self._clear(q0):
                return q0
        return np.array(self.robot.home, dtype=float)

    def sample_episode(self, rng: np.random.Generator, q0: np.ndarray | None = None) -> Episode:
        """Draw a start (unless given) and a target motion; see the module doc."""
        cfg = self.config
        q0 = self.sample_start(rng) if q0 is None else np.asarray(q0, dtype=float)
        ee0 = self.ee_position(q0)
        spread = cfg.target_range_rad if cfg.task == "reach" else cfg.track_center_range_rad
        q_t = None
        for attempt in range(200):
            cand = self._random_near(rng, self.home_positions, spread, _TARGET_LIMIT_MARGIN_RAD)
            far = np.linalg.norm(self.ee_position(cand) - ee0) >= cfg.target_min_distance_m or cfg.task == "track"
            if (far or attempt >= 150) and self._clear(cand):
                q_t = cand
                break
        if q_t is None:
            q_t = np.array(self.robot.home, dtype=float)
        center = self.ee_position(q_t)
        if cfg.task == "reach":
            return Episode(q0, center)
        U, _, _ = np.linalg.svd(self.ee_jacobian(q_t))
        u, v = U[:, 0].copy(), U[:, 1].copy()
        radius = float(rng.uniform(*cfg.track_radius_m))
        period = float(rng.uniform(*cfg.track_period_s))
        direction = 1.0 if rng.random() < 0.5 else -1.0
        return Episode(q0, center, u, v, radius, direction * 2 * math.pi / period, float(rng.uniform(0, 2 * math.pi)))


class _ActionAdapter(Policy):
    """The env's policy on the tick: the agent's action of this step through the task's adapter."""

    name = "action"

    def __init__(self, model: TaskModel) -> None:
        self.model = model
        self.action: np.ndarray | None = None

    def act(self, obs: Observation) -> np.ndarray:
        return self.model.torque(self.action, obs.q, obs.dq)  # type: ignore[arg-type]


class TetherEnv(gym.Env):
    """A task on the robot's MuJoCo twin; see the module doc.

    Args:
        robot: a robot name (``tether.robots.load``) or a loaded Robot.
        task: ``reach`` or ``track``.
        config: a TaskConfig (or a dict of its fields); keyword overrides win over it.
        monitor_safety: unshielded only: run the safety layer on every command *without* applying its
            output (re-synced to the applied torque each tick) and report in ``info`` whether it would
            have intervened (``would_intervene``) or stopped: the "how often would the filter act" metric.
        **overrides: TaskConfig fields (``action_mode=``, ``shielded=``, ``control_hz=``...).

    ``info`` at every step: ``is_success``, ``distance`` (m), ``intervention`` (Nm, the layer's 2-norm
    change), ``safety_mode``, ``stop`` (reason or None), ``failure`` (unshielded: limit, speed or
    contact; or None), ``tau_cmd``, ``tau`` (applied, Nm). At reset: ``perturbations`` (those that differ
    from nominal). ``episode_stats`` holds the running episode's counts. ``reset(options=)`` takes
    ``q0`` (start configuration) and ``target`` (m: the reach target, or the centre of the circle).
    """

    metadata = {"render_modes": ["rgb_array", "human"]}  # noqa: RUF012 (gymnasium's convention)

    def __init__(self, robot: str | Robot = "panda", task: str | None = None,
                 config: TaskConfig | Mapping[str, Any] | None = None, *, monitor_safety: bool = False,
                 render_mode: str | None = None, backend_factory: Any = None, **overrides: Any) -> None:
        super().__init__()
        #: (q0, perturbations, seed) -> a started-able Backend with a ``.twin`` (the true state), built
        #: per episode (e.g. simulated CAN actuators); None: the MuJoCo twin
        self._backend_factory = backend_factory
        from .render import available_render_modes, check_render_mode

        self.render_mode = check_render_mode(render_mode)
        self._renderer: Any = None
        if isinstance(config, Mapping):
            config = TaskConfig.from_dict(config)
        base = config if config is not None else TaskConfig()
        if task is not None:
            overrides["task"] = task
        if overrides:
            unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(TaskConfig)})
            if unknown:
                raise TaskError(f"unknown task settings {unknown}")
            base = TaskConfig.from_dict({**base.to_dict(), **overrides})
        self.config = cfg = base
        self.metadata = {**self.metadata, "render_modes": available_render_modes(), "render_fps": cfg.control_hz}
        if isinstance(robot, str):
            from tether.robots import load

            robot = load(robot)
        self.robot: Robot = robot
        self.model = TaskModel(robot, cfg)
        self._twin = None
        self._twin_kwargs: dict[str, Any] = {}
        if cfg.twin is not None:
            from tether.runtime.twin_config import TwinConfig

            self._twin = TwinConfig.from_dict(cfg.twin)
            self._twin_kwargs = self._twin.twin_kwargs(robot)
        self.monitor_safety = bool(monitor_safety) and not cfg.shielded
        from tether.safety import SafetyConfig

        self.safety_config = SafetyConfig.from_dict(cfg.safety) if cfg.safety else SafetyConfig()
        nv = robot.nv
        self.action_space = gym.spaces.Box(-1.0, 1.0, (nv,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.model.obs_dim,), np.float32)
        self.max_steps = cfg.episode_steps
        self._hold_steps = max(1, round(cfg.success_hold_s * cfg.control_hz))
        self._acquire_steps = round(cfg.track_acquire_s * cfg.control_hz)
        lim = robot.urdf_limits
        self._q_lo, self._q_hi, self._v_hi = lim.q_min, lim.q_max, lim.v_max
        self.backend: MujocoTwin | None = None
        self.layer: SafetyLayer | None = None
        self.episode: Episode | None = None
        self.perturbations: Perturbations = _perturbations()()
        self.episode_stats: dict[str, Any] = {}
        self._state: JointState | None = None
        self._adapter = _ActionAdapter(self.model)
        self._tick: ControlTick | None = None

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        options = dict(options or {})
        q0 = options.get("q0")
        if q0 is not None:
            q0 = np.array(q0, dtype=float)
            self.robot.check_state(q0)
        self.episode = self.model.sample_episode(rng, q0)
        if options.get("target") is not None:  # a fixed target (m): a reach to it, or a circle's centre
            target = np.array(options["target"], dtype=float).reshape(3)
            self.episode = dataclasses.replace(self.episode, center=target)
        randomization = self.config.randomization
        perturbations = randomization.sample(rng) if randomization is not None else _perturbations()()
        if self._twin is not None:  # the draw is around the identified twin
            perturbations = dataclasses.replace(
                perturbations, payload_kg=perturbations.payload_kg + self._twin.payload_kg,
                payload_com_m=self._twin.payload_com_m if self._twin.payload_kg else perturbations.payload_com_m,
                latency_ticks=perturbations.latency_ticks + self._twin.latency_at(self.config.control_hz))
        if randomization is not None and randomization.init_spread_rad[1] > 0 and q0 is None:
            lo, hi = randomization.init_spread_rad
            spread = float(rng.uniform(lo, hi))
            start = self.model._random_near(rng, self.robot.joint_positions(self.episode.q0), spread, 0.05)
            if self.model._clear(start):
                self.episode = dataclasses.replace(self.episode, q0=start)
        twin_seed = int(rng.integers(2**31))
        self._start_backend(self.episode.q0, perturbations, twin_seed)
        if self.config.shielded or self.monitor_safety:
            from tether.safety import SafetyLayer

            self.layer = SafetyLayer(self.robot, self.safety_config, dt=self.config.control_dt)
        self._t = 0.0
        self._steps = 0
        self._hold = 0
        self._tracked = 0
        self._success = False
        self._prev_action = np.zeros(self.robot.nv, dtype=np.float32)
        self._tau_prev: np.ndarray | None = None
        self.episode_stats = {"interventions": 0, "would_intervene": 0, "stops": 0, "stop": None, "failure": None,
                              "intervention_nm": 0.0}
        from tether.runtime.tick import ControlTick

        # the shield is the tick's safety stage; the monitor-only layer runs beside it (see step)
        self._tick = ControlTick(self.backend, self._adapter, self.layer if self.config.shielded else None)
        self._state = self._tick.read(self.backend.time)
        return self._observation(), {"perturbations": perturbations.as_dict(), "is_success": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None or self.backend is None:
            raise RuntimeError("call reset() before step()")
        cfg, w, model = self.config, self.config.rewards, self.model
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.robot.nv), -1.0, 1.0)
        if not np.isfinite(a).all():
            raise ValueError(f"action contains NaN or Inf: {action!r}")
        state, tick = self._state, self._tick
        now = self.backend.time
        self._adapter.action = a
        cmd = tick.run(self._steps, now, state=state)  # adapter -> shield -> twin, on the state read last
        tau_cmd, tau, mode, stop, intervention = tick.tau_cmd, cmd.tau, cmd.report.mode, None, 0.0
        stats = self.episode_stats
        if cfg.shielded:
            if mode != "pass":
                stats["interventions"] += 1
                intervention = float(cmd.report.intervention)
            if mode in _SAFETY_STOP_MODES:
                stop = cmd.report.reason or (cmd.report.stop.reason if cmd.report.stop else "safety stop")
        elif self.monitor_safety:
            mode, intervention = self._would_intervene(state, tau_cmd, now)
        self._tau_prev = np.array(tau, dtype=float)
        self._t += cfg.control_dt
        self._steps += 1
        self._state = tick.read(self.backend.time)  # the next tick's read: the state this step returns
        q_true, dq_true = self.backend.twin.state()
        target, _ = self.episode.target(self._t)
        dist = float(np.linalg.norm(model.ee_position(q_true) - target))
        reward = -w.distance * dist - w.action * float(a @ a)
        if cfg.shielded and mode != "pass" and w.intervention:
            reward -= w.intervention * float(np.linalg.norm((tau - tau_cmd) / model.tau_max))
        stats["intervention_nm"] += intervention
        terminated = False
        failure = None if cfg.shielded else self._failure(q_true, dq_true)
        if stop is not None or failure is not None:
            terminated = True
            reward -= w.stop_penalty
            self._success = False  # an episode that ends unsafe (or stopped) is not a success, whatever came before
            if stop is not None:
                stats["stops"] += 1
                stats["stop"] = stop
            stats["failure"] = failure
        elif cfg.task == "reach":
            inside = dist <= cfg.success_tolerance_m
            self._hold = self._hold + 1 if inside else 0
            if inside:
                reward += w.success_bonus
            if self._hold >= self._hold_steps and not self._success:
                self._success = True
                reward += w.completion_bonus
                terminated = cfg.terminate_on_success
        else:
            if self._steps > self._acquire_steps and dist <= cfg.track_tolerance_m:
                self._tracked += 1
                reward += w.success_bonus
            counted = self._steps - self._acquire_steps
            self._success = counted > 0 and self._tracked >= cfg.track_success_fraction * counted
        truncated = not terminated and self._steps >= self.max_steps
        if cfg.task == "track" and truncated and self._success:
            reward += w.completion_bonus
        self._prev_action = a.astype(np.float32)
        info = {"is_success": bool(self._success), "distance": dist, "intervention": intervention,
                "safety_mode": mode, "stop": stop, "failure": failure, "tau_cmd": tau_cmd, "tau": self._tau_prev}
        return self._observation(), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The twin as an RGB frame (``render_mode="rgb_array"``) or in a window (``"human"``)."""
        if self.render_mode is None or self.backend is None:
            return None
        from .render import TwinRenderer

        if self._renderer is None:
            self._renderer = TwinRenderer(self.render_mode)
        target = self.episode.target(self._t)[0] if self.episode is not None else None
        return self._renderer.render(self.backend.model, self.backend.data, target)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.backend is not None and self.backend.started:
            self.backend.stop()
        super().close()

    # ------------------------------------------------------------------ pieces
    def _would_intervene(self, state: JointState, tau_cmd: np.ndarray, now: float) -> tuple[str, float]:
        """Unshielded, monitored: what the layer would have done to the command written (its rate
        memory re-synced to the torque really applied before it); counted in ``episode_stats``."""
        layer, stats = self.layer, self.episode_stats
        layer.start(state.q, tau=self._tau_prev, now=now)
        cmd = layer.filter(state.q, state.dq, tau_cmd, now=now)
        mode, intervention = cmd.report.mode, 0.0
        if mode != "pass":
            stats["would_intervene"] += 1
            intervention = float(cmd.report.intervention) if math.isfinite(cmd.report.intervention) else 0.0
        if layer.stopped:
            stats["stops"] += 1
            layer.reset()
        return mode, intervention

    def _start_backend(self, q0: np.ndarray, perturbations: Perturbations, seed: int) -> None:
        from tether.runtime.mujoco_backend import MujocoTwin

        cfg = self.config
        if self._backend_factory is not None:
            if self.backend is not None and self.backend.started:
                self.backend.stop()
            self.backend = self._backend_factory(q0, perturbations, seed)
            self.perturbations = perturbations
        elif self.backend is None:
            self.backend = MujocoTwin(self.robot, physics_dt=cfg.physics_dt, control_dt=cfg.control_dt,
                                      perturbations=perturbations, seed=seed, q0=q0, **self._twin_kwargs)
            self.perturbations = perturbations
        else:
            if self.backend.started:
                self.backend.stop()
            if perturbations != self.perturbations:  # a new draw: the same compiled twin, re-perturbed
                self.backend.set_perturbations(perturbations)
                self.perturbations = perturbations
            self.backend.q0 = np.array(q0, dtype=float)
            self.backend.seed = seed
        self.backend.start()

    def _failure(self, q: np.ndarray, dq: np.ndarray) -> str | None:
        """Unshielded episodes end (terminated) when the true state leaves the robot's URDF limits."""
        pos = self.robot.joint_positions(q)
        if not (np.isfinite(pos).all() and np.isfinite(dq).all()):
            return "non-finite state"
        bad = np.flatnonzero((pos < self._q_lo) | (pos > self._q_hi))
        if len(bad):
            return f"{self.robot.joint_names[bad[0]]} outside its position limits"
        bad = np.flatnonzero(np.abs(dq) > self._v_hi)
        if len(bad):
            return f"{self.robot.joint_names[bad[0]]} beyond its velocity limit"
        contacts = self.backend.twin.robot_contacts()
        if contacts:
            return f"self-collision {contacts[0][0]}~{contacts[0][1]}"
        return None

    def _observation(self) -> np.ndarray:
        target, vel = self.episode.target(self._t)
        return self.model.observation(self._state.q, self._state.dq, target, vel, self._prev_action)

    @property
    def obs_layout(self) -> list[tuple[str, int]]:
        return list(self.model.layout)


class ReachEnv(TetherEnv):
    """``tether/Reach-v0``: :class:`TetherEnv` with ``task="reach"``."""

    def __init__(self, robot: str | Robot = "panda", config: TaskConfig | Mapping[str, Any] | None = None,
                 **overrides: Any) -> None:
        super().__init__(robot, "reach", config, **overrides)


class TrackEnv(TetherEnv):
    """``tether/Track-v0``: :class:`TetherEnv` with ``task="track"``."""

    def __init__(self, robot: str | Robot = "panda", config: TaskConfig | Mapping[str, Any] | None = None,
                 **overrides: Any) -> None:
        super().__init__(robot, "track", config, **overrides)


ENV_IDS = {"reach": "tether/Reach-v0", "track": "tether/Track-v0"}


def register_envs() -> None:
    """Register ``tether/Reach-v0`` and ``tether/Track-v0`` with gymnasium (idempotent, imports nothing heavy)."""
    from gymnasium.envs.registration import register, registry

    for env_id, cls in (("tether/Reach-v0", "ReachEnv"), ("tether/Track-v0", "TrackEnv")):
        if env_id not in registry:
            register(id=env_id, entry_point=f"tether.policies.tasks:{cls}", kwargs={"robot": "panda"})


def make_env(robot: str | Robot, config: TaskConfig, **kwargs: Any) -> TetherEnv:
    """A :class:`TetherEnv` for ``config.task``."""
    return TetherEnv(robot, config=config, **kwargs)
