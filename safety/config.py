"""SafetyConfig: every parameter of the safety layer, with its unit and default.

Loads from TOML (a ``[safety]`` table or a bare file of the same keys)::

    [safety]
    torque_rate_max = 1000.0        # Nm/s, one value or a list per joint
    collision_min_distance = 0.01   # m
    [safety.stop_category]
    invalid_command = 2
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from tether.robots.errors import ConfigError

#: Causes of a stop, each with a configurable IEC 60204-1 category.
STOP_CAUSES = ("invalid_command", "invalid_state", "watchdog", "infeasible", "outside_safe_set", "model_mismatch",
               "fault", "user", "overrun")


@dataclass(frozen=True)
class SafetyPlane:
    """A Cartesian safety plane (base frame): the points ``frames`` (frame origins; empty: the
    end-effector frame and the elbow and wrist links) stay ``margin`` m on the side of ``normal``
    of the plane through ``point``."""

    point: tuple[float, float, float]  # m
    normal: tuple[float, float, float]  # toward the safe side (any length > 0)
    name: str = "plane"
    frames: tuple[str, ...] = ()
    margin: float = 0.02  # m

    def __post_init__(self) -> None:
        key = f"safety.planes.{self.name}"
        for what in ("point", "normal"):
            v = getattr(self, what)
            if (not isinstance(v, tuple | list) or len(v) != 3
                    or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
                raise ConfigError(f"{key}.{what}", f"{v!r} must be 3 finite numbers (m)")
            object.__setattr__(self, what, tuple(float(x) for x in v))
        if math.hypot(*self.normal) < 1e-9:
            raise ConfigError(f"{key}.normal", "must not be zero")
        if not isinstance(self.name, str) or not self.name or ":" in self.name:
            raise ConfigError("safety.planes.name", f"{self.name!r} must be a non-empty name without ':'")
        if not isinstance(self.frames, tuple | list) or not all(isinstance(f, str) and f for f in self.frames):
            raise ConfigError(f"{key}.frames", f"{self.frames!r} must be a list of frame names")
        object.__setattr__(self, "frames", tuple(self.frames))
        if (not isinstance(self.margin, int | float) or isinstance(self.margin, bool) or not math.isfinite(self.margin)
                or self.margin < 0):
            raise ConfigError(f"{key}.margin", f"{self.margin!r} must be a non-negative distance (m)")

    @property
    def unit_normal(self) -> tuple[float, float, float]:
        n = math.hypot(*self.normal)
        return (self.normal[0] / n, self.normal[1] / n, self.normal[2] / n)


@dataclass(frozen=True)
class SafetyConfig:
    """Parameters of :class:`tether.safety.SafetyLayer` (units in each comment)."""

    #: Fraction of the robot's torque limit the layer may command, (0, 1]. Applied on top of the
    #: robot config's derating.
    torque_derating: float = 1.0
    #: Fraction of the robot's velocity limit used as the velocity bound, (0, 1].
    velocity_derating: float = 1.0
    #: rad (m): the position barrier keeps joints inside [q_min + margin, q_max - margin].
    position_margin: float = 0.0
    #: Fraction of v_max the velocity barrier keeps in reserve for the one-tick prediction error
    #: (torque held for a whole period while M(q) and h(q, dq) change) and for the compromises of
    #: crowded states; None = 1 % per ms of control period (4 % at 250 Hz, 1 % at 1 kHz).
    velocity_margin: float | None = None
    #: Nm/s, one value or one per joint; None = 100 * tau_max per second (0 to tau_max in 10 ms).
    #: libfranka uses 1000 Nm/s.
    torque_rate_max: float | tuple[float, ...] | None = None
    #: Fraction (0, 1] of the deceleration the torque limits allow at the current state that the
    #: barriers plan with; the rest is headroom for model error and for the state changing while braking.
    braking_fraction: float = 0.5
    #: A barrier missed by more than this fraction of its planned braking deceleration (when no
    #: torque in the box meets it) counts as infeasible and triggers the 'infeasible' stop.
    infeasible_tolerance: float = 0.1
    #: rad/s^2 cap on the planned braking deceleration (None = no cap beyond the torque limits).
    braking_deceleration_max: float | None = None
    #: m: pairs closer than this get a collision constraint.
    collision_influence_distance: float = 0.1
    #: m: the collision barrier keeps every checked pair at least this far apart.
    collision_min_distance: float = 0.01
    #: Fraction (0, 1] of the pair's approach deceleration (from the joints' braking) the barrier plans with.
    #: That deceleration assumes every joint's torque turned to pulling the pair apart, which the joints'
    #: own barriers and the rate bound seldom leave, hence less than braking_fraction.
    collision_braking_fraction: float = 0.3
    #: At most this many nearest pairs get a constraint per tick.
    collision_max_pairs: int = 6
    #: Turn the self-collision barrier off (for robots without collision geometry, or benchmarks).
    self_collision: bool = True
    #: s: `filter` not called for longer than this is a watchdog fault (None = no watchdog).
    watchdog_timeout: float | None = 0.05
    #: rad/s: the stop controller considers the robot at rest below this speed on every joint.
    rest_velocity: float = 0.01
    #: s: category 1 turns the torque off (brakes on) this long after reaching rest.
    brake_settle_time: float = 0.05
    #: position gain (1/s^2) and damping (1/s) of the category-2 hold, scaled by M(q).
    hold_stiffness: float = 900.0
    hold_damping: float = 60.0
    #: Tolerances before a state counts as outside the safe set (and the layer stops).
    position_tolerance: float = 1e-3  # rad (m)
    velocity_tolerance: float = 0.02  # fraction of v_max
    #: Cartesian safety planes (``[[safety.planes]]`` tables: point, normal, name, frames, margin).
    planes: tuple[SafetyPlane, ...] = ()
    #: m/s: the end effector's linear speed limit (None = no limit).
    tcp_speed_max: float | None = None
    #: the frame whose speed ``tcp_speed_max`` limits (None = the robot's end-effector frame).
    tcp_frame: str | None = None
    # The declared robustness envelope: the barriers hold for every arm (or twin) that differs from
    # the model by no more than this (see SafetyLayer.set_disturbance for how it enters them).
    #: Fraction: the arm's link masses and inertias may differ from the model's by up to this (+-).
    model_mass_error: float = 0.25
    #: kg: a payload at the end-effector frame the model does not carry (None: the robot's rated
    #: payload, its config's ``payload_kg``; 0 where that is unknown).
    payload_max_kg: float | None = None
    #: Control periods between computing a torque and the arm applying it (a CAN or network hop);
    #: the barriers hold the torque for this many periods plus one (sample-and-hold).
    latency_ticks: int = 1
    #: The barriers hold each torque for the latency and a whole period (the damping acting over it,
    #: the position moving by up to the period at the end speed). False: as if it acted only at the
    #: instant it is computed (continuous time; for comparisons: the guarantee needs True).
    sample_and_hold: bool = True
    #: rad (m): bound on a position reading's noise; and the reading's quantisation step.
    q_noise: float = 3e-4
    q_quantum: float = 4e-4
    #: rad/s (m/s): bound on a velocity reading's noise; and its quantisation step.
    dq_noise: float = 1.5e-2
    dq_quantum: float = 5e-3
    #: Fraction: the joints' viscous damping and dry friction may differ from the model's by up to
    #: this (+-); plus up to ``friction_error_nm`` Nm (N) of friction the model does not have.
    friction_error: float = 1.0
    friction_error_nm: float = 0.05
    #: kg: the payload the arm carries, declared (as arm makers let users set the load): the layer's
    #: Pinocchio model carries it at ``payload_com`` (a 3 cm solid sphere). At most the robot's
    #: rated payload (robot.payload_kg). The twin's actual payload is the twin's own (deploy
    #: --twin-payload, fuzz --mismatch payload_kg): a wrong declaration is a model mismatch.
    payload_kg: float = 0.0
    #: m: the declared payload's centre of mass in the end-effector frame.
    payload_com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Hz: bandwidth of the momentum observer (safety/observer.py) that estimates the generalized
    #: torque the model does not explain; the barriers plan with the estimate (0: no observer).
    observer_bandwidth_hz: float = 30.0
    #: Fraction: an estimate more than (1 + this) x the declared envelope (model_mass_error of the
    #: model's torques, friction_error of its damping and friction, an actual payload between
    #: model_mass_error less than the declared one and payload_max_kg, 2 % of the torque limit) on a joint ...
    mismatch_margin: float = 0.2
    #: ... for this many ticks in a row stops the robot (cause ``model_mismatch``).
    mismatch_ticks: int = 20
    #: IEC 60204-1 stop category per cause (0 torque off + brakes, 1 brake then off, 2 brake then hold).
    stop_category: dict[str, int] = field(default_factory=lambda: {
        "invalid_command": 2, "invalid_state": 1, "watchdog": 1, "infeasible": 2,
        "outside_safe_set": 1, "model_mismatch": 1, "fault": 1, "user": 2, "overrun": 2,
    })

    def __post_init__(self) -> None:
        def frac(key: str, v: float) -> None:
            if not (isinstance(v, int | float) and 0.0 < v <= 1.0):
                raise ConfigError(f"safety.{key}", f"{v!r} must be a fraction in (0, 1]")

        def nonneg(key: str, v: float | None, allow_none: bool = False, positive: bool = False) -> None:
            if v is None and allow_none:
                return
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v < 0 or (
                    positive and v == 0):
                raise ConfigError(f"safety.{key}", f"{v!r} must be a {'positive' if positive else 'non-negative'} "
                                  "finite number")

        for k in ("torque_derating", "velocity_derating", "braking_fraction", "collision_braking_fraction"):
            frac(k, getattr(self, k))
        for k in ("infeasible_tolerance", "position_margin", "position_tolerance", "velocity_tolerance",
                  "brake_settle_time",
                  "hold_stiffness", "hold_damping"):
            nonneg(k, getattr(self, k))
        for k in ("model_mass_error", "q_noise", "q_quantum", "dq_noise", "dq_quantum", "friction_error",
                  "friction_error_nm"):
            nonneg(k, getattr(self, k))
        if self.model_mass_error >= 1.0:
            raise ConfigError("safety.model_mass_error", f"{self.model_mass_error!r} must be below 1 (a fraction)")
        nonneg("payload_max_kg", self.payload_max_kg, allow_none=True)
        if not isinstance(self.sample_and_hold, bool):
            raise ConfigError("safety.sample_and_hold", f"{self.sample_and_hold!r} must be true or false")
        if (not isinstance(self.latency_ticks, int) or isinstance(self.latency_ticks, bool)
                or not 0 <= self.latency_ticks <= 100):
            raise ConfigError("safety.latency_ticks", f"{self.latency_ticks!r} must be an integer in 0..100")
        for k in ("collision_influence_distance", "rest_velocity"):
            nonneg(k, getattr(self, k), positive=True)
        nonneg("collision_min_distance", self.collision_min_distance)
        nonneg("watchdog_timeout", self.watchdog_timeout, allow_none=True, positive=True)
        nonneg("braking_deceleration_max", self.braking_deceleration_max, allow_none=True, positive=True)
        if self.velocity_margin is not None and not (isinstance(self.velocity_margin, int | float)
                                                     and 0.0 <= self.velocity_margin < 0.5):
            raise ConfigError("safety.velocity_margin", f"{self.velocity_margin!r} must be a fraction in [0, 0.5)")
        if not self.collision_influence_distance > self.collision_min_distance:
            raise ConfigError("safety.collision_influence_distance",
                              "must be larger than collision_min_distance")
        if not isinstance(self.collision_max_pairs, int) or self.collision_max_pairs < 1:
            raise ConfigError("safety.collision_max_pairs", f"{self.collision_max_pairs!r} must be an integer >= 1")
        nonneg("tcp_speed_max", self.tcp_speed_max, allow_none=True, positive=True)
        if self.tcp_frame is not None and (not isinstance(self.tcp_frame, str) or not self.tcp_frame):
            raise ConfigError("safety.tcp_frame", f"{self.tcp_frame!r} must be a frame name")
        if not isinstance(self.planes, tuple | list) or not all(isinstance(p, SafetyPlane) for p in self.planes):
            raise ConfigError("safety.planes", "expected a list of SafetyPlane")
        object.__setattr__(self, "planes", tuple(self.planes))
        plane_names = [p.name for p in self.planes]
        if len(set(plane_names)) != len(plane_names):
            raise ConfigError("safety.planes.name", f"plane names must differ, got {plane_names}")
        nonneg("payload_kg", self.payload_kg)
        com = self.payload_com
        if (not isinstance(com, tuple | list) or len(com) != 3
                or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in com)):
            raise ConfigError("safety.payload_com", f"{com!r} must be 3 finite numbers (m, end-effector frame)")
        object.__setattr__(self, "payload_com", tuple(float(x) for x in com))
        nonneg("observer_bandwidth_hz", self.observer_bandwidth_hz)
        nonneg("mismatch_margin", self.mismatch_margin)
        if not isinstance(self.mismatch_ticks, int) or isinstance(self.mismatch_ticks, bool) or self.mismatch_ticks < 1:
            raise ConfigError("safety.mismatch_ticks", f"{self.mismatch_ticks!r} must be an integer >= 1")
        rate = self.torque_rate_max
        if rate is not None:
            vals = rate if isinstance(rate, tuple | list) else (rate,)
            for v in vals:
                nonneg("torque_rate_max", v, positive=True)
        for cause, cat in self.stop_category.items():
            if cause not in STOP_CAUSES:
                raise ConfigError(f"safety.stop_category.{cause}", f"unknown cause (causes: {', '.join(STOP_CAUSES)})")
            if cat not in (0, 1, 2) or isinstance(cat, bool):
                raise ConfigError(f"safety.stop_category.{cause}", f"{cat!r} is not a stop category (0, 1 or 2)")
        missing = set(STOP_CAUSES) - set(self.stop_category)
        if missing:
            defaults = SafetyConfig.__dataclass_fields__["stop_category"].default_factory()  # type: ignore[misc]
            object.__setattr__(self, "stop_category", {**{c: defaults[c] for c in missing}, **self.stop_category})

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str | None = None) -> SafetyConfig:
        data = dict(data.get("safety", data))
        names = {f.name for f in fields(cls)}
        for k in data:
            if k not in names:
                raise ConfigError(f"safety.{k}", f"unknown key (allowed: {', '.join(sorted(names))})", source)
        if isinstance(data.get("payload_com"), list):
            data["payload_com"] = tuple(data["payload_com"])
        if isinstance(data.get("torque_rate_max"), list):
            data["torque_rate_max"] = tuple(data["torque_rate_max"])
        if "planes" in data:
            data["planes"] = _planes(data["planes"], source)
        if "stop_category" in data and not isinstance(data["stop_category"], dict):
            raise ConfigError("safety.stop_category", "expected a table cause = category", source)
        try:
            return cls(**data)
        except ConfigError as exc:
            raise ConfigError(exc.key, exc.problem, source) from None
        except TypeError as exc:
            raise ConfigError("safety", str(exc), source) from None

    @classmethod
    def from_toml(cls, path: str | Path) -> SafetyConfig:
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as exc:
            raise ConfigError("<file>", f"cannot read: {exc.strerror}", str(path)) from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("<file>", f"not valid TOML: {exc}", str(path)) from None
        return cls.from_dict(data, source=str(path))

    def with_(self, **changes: Any) -> SafetyConfig:
        return replace(self, **changes)


def _planes(raw: object, source: str | None) -> tuple[SafetyPlane, ...]:
    """``[[safety.planes]]`` tables as SafetyPlanes (named plane0, plane1, ... unless named)."""
    if not isinstance(raw, list):
        raise ConfigError("safety.planes", "expected a list of tables ([[safety.planes]])", source)
    keys = {f.name for f in fields(SafetyPlane)}
    out = []
    for i, table in enumerate(raw):
        if not isinstance(table, dict):
            raise ConfigError(f"safety.planes[{i}]", "expected a table", source)
        unknown = sorted(set(table) - keys)
        if unknown:
            raise ConfigError(f"safety.planes[{i}].{unknown[0]}", f"unknown key (allowed: {', '.join(sorted(keys))})",
                              source)
        missing = [k for k in ("point", "normal") if k not in table]
        if missing:
            raise ConfigError(f"safety.planes[{i}].{missing[0]}", "missing", source)
        try:
            out.append(SafetyPlane(**{"name": f"plane{i}", **table}))
        except ConfigError as exc:
            raise ConfigError(exc.key, exc.problem, source) from None
    return tuple(out)
