"""A twin configuration file (``--twin-config twin.toml``): the MuJoCo twin's joint dynamics, payload
and command latency, as ``tether identify`` fits them to a recorded arm.

::

    [twin]
    robot = "panda"
    rate_hz = 500.0              # the rate latency_ticks counts at (other rates: the same seconds)
    latency_ticks = 1
    payload_kg = 1.5
    payload_com_m = [0.0, 0.0, 0.04]   # end-effector frame

    [twin.joints.panda_joint1]
    armature = 0.1               # kg m^2 (reflected rotor inertia)
    damping = 0.3                # Nm s/rad (viscous friction)
    friction = 0.4               # Nm (Coulomb friction; MuJoCo's frictionloss)

A joint not listed keeps the robot's own values. The file changes the twin only (deploy, train,
eval and hil): the Pinocchio model the safety layer uses stays the robot's.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tether.robots.config import read_toml
from tether.robots.errors import TetherError

if TYPE_CHECKING:
    from tether.robots import Robot

    from .mujoco_backend import Perturbations

__all__ = ["JOINT_KEYS", "TwinConfig", "TwinConfigError"]

#: per-joint keys -> the ``robot.twin`` argument each sets
JOINT_KEYS = {"armature": "armature", "damping": "damping", "friction": "frictionloss"}


class TwinConfigError(TetherError, ValueError):
    """A twin configuration that cannot be applied (unknown key or joint, another robot, a bad number)."""


def _finite(value: Any, what: str, *, nonneg: bool = True) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (nonneg and value < 0):
        raise TwinConfigError(f"twin config {what} must be a finite number{' >= 0' if nonneg else ''}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class TwinConfig:
    """What a twin config file sets; see the module doc. ``joints[name][key]`` with JOINT_KEYS keys."""

    robot: str
    rate_hz: float
    latency_ticks: int = 0
    payload_kg: float = 0.0
    payload_com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joints: dict[str, dict[str, float]] = field(default_factory=dict)

    # ------------------------------------------------------------------ reading and writing
    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "twin config") -> TwinConfig:
        t = d.get("twin", d)
        if not isinstance(t, Mapping):
            raise TwinConfigError(f"{source}: [twin] must be a table")
        known = {"robot", "rate_hz", "latency_ticks", "payload_kg", "payload_com_m", "joints"}
        unknown = sorted(set(t) - known)
        if unknown:
            raise TwinConfigError(f"{source}: unknown key {unknown[0]!r} in [twin] (known: {', '.join(sorted(known))})")
        if not isinstance(t.get("robot"), str):
            raise TwinConfigError(f"{source}: [twin] needs robot = \"<name>\"")
        rate = _finite(t.get("rate_hz"), "rate_hz")
        if rate <= 0:
            raise TwinConfigError(f"{source}: rate_hz must be > 0")
        lat = t.get("latency_ticks", 0)
        if isinstance(lat, bool) or not isinstance(lat, int) or lat < 0:
            raise TwinConfigError(f"{source}: latency_ticks must be an integer >= 0, got {lat!r}")
        com = t.get("payload_com_m", [0.0, 0.0, 0.0])
        if not isinstance(com, list) or len(com) != 3:
            raise TwinConfigError(f"{source}: payload_com_m must be [x, y, z] (m), got {com!r}")
        joints: dict[str, dict[str, float]] = {}
        for name, table in dict(t.get("joints", {})).items():
            if not isinstance(table, Mapping):
                raise TwinConfigError(f"{source}: [twin.joints.{name}] must be a table")
            bad = sorted(set(table) - set(JOINT_KEYS))
            if bad:
                raise TwinConfigError(f"{source}: unknown key {bad[0]!r} for joint {name} "
                                      f"(known: {', '.join(JOINT_KEYS)})")
            joints[name] = {k: _finite(v, f"{name}.{k}") for k, v in table.items()}
        return cls(robot=t["robot"], rate_hz=rate, latency_ticks=int(lat),
                   payload_kg=_finite(t.get("payload_kg", 0.0), "payload_kg"),
                   payload_com_m=tuple(_finite(c, "payload_com_m", nonneg=False) for c in com),  # type: ignore[arg-type]
                   joints=joints)

    @classmethod
    def load(cls, path: str | Path) -> TwinConfig:
        return cls.from_dict(read_toml(path, "--twin-config", TwinConfigError), source=str(path))

    def to_dict(self) -> dict[str, Any]:
        return {"robot": self.robot, "rate_hz": self.rate_hz, "latency_ticks": self.latency_ticks,
                "payload_kg": self.payload_kg, "payload_com_m": list(self.payload_com_m),
                "joints": {j: dict(v) for j, v in self.joints.items()}}

    def to_toml(self) -> str:
        lines = ["# written by tether identify: the twin's parameters fitted to recorded runs", "[twin]",
                 f'robot = "{self.robot}"', f"rate_hz = {self.rate_hz!r}", f"latency_ticks = {self.latency_ticks}",
                 f"payload_kg = {self.payload_kg!r}",
                 f"payload_com_m = [{', '.join(repr(float(c)) for c in self.payload_com_m)}]"]
        for name, table in self.joints.items():
            lines += ["", f"[twin.joints.{name}]"] + [f"{k} = {float(v)!r}" for k, v in table.items()]
        return "\n".join(lines) + "\n"

    # ------------------------------------------------------------------ applying
    def check_robot(self, robot: Robot) -> None:
        if self.robot != robot.name:
            raise TwinConfigError(f"the twin config is for robot {self.robot!r}, not {robot.name!r}")
        unknown = sorted(set(self.joints) - set(robot.joint_names))
        if unknown:
            raise TwinConfigError(f"the twin config names joint {unknown[0]!r}, which {robot.name} does not have")

    def latency_at(self, rate_hz: float) -> int:
        """The command latency in ticks of ``rate_hz`` (the same seconds as identified)."""
        return round(self.latency_ticks * rate_hz / self.rate_hz)

    def twin_kwargs(self, robot: Robot) -> dict[str, np.ndarray]:
        """``robot.twin`` arguments (armature, damping, frictionloss per joint)."""
        self.check_robot(robot)
        base = {"armature": robot.armature, "damping": robot.damping, "frictionloss": robot.friction}
        out: dict[str, np.ndarray] = {}
        for key, arg in JOINT_KEYS.items():
            values = np.array(base[arg], dtype=float)
            for i, name in enumerate(robot.joint_names):
                if key in self.joints.get(name, {}):
                    values[i] = self.joints[name][key]
            out[arg] = values
        return out

    def perturbations(self, rate_hz: float, base: Perturbations | None = None) -> Perturbations:
        """``base`` (nominal by default) with this file's payload and latency (at ``rate_hz``)."""
        from .mujoco_backend import Perturbations

        return replace(base or Perturbations(), payload_kg=self.payload_kg, payload_com_m=self.payload_com_m,
                       latency_ticks=self.latency_at(rate_hz))
