"""Robot configuration: where a robot's description comes from and tether's overrides on it.

A config is a TOML file (built-in ones live in ``robots/configs/``). Every key is checked for its type
and unit range, and an error names the key. Example::

    [robot]
    name = "panda"
    loader = "panda"                  # an example-robot-data loader, or: urdf = "...", srdf = "..."
    ee_frame = "panda_hand_tcp"
    home = "default"                  # a reference configuration (SRDF group_state or below)
    payload_kg = 3.0                  # rated payload (kg); `deploy --payload` above it is refused

    [joints]
    controlled = []                        # when given: exactly these joints are controlled, the rest locked
    lock = { panda_finger_joint1 = 0.0 }   # held at a value (m or rad); gripper and mimic joints
    include = []                           # joints locked by default that should be controlled

    [limits]
    torque_derating = 1.0             # fraction of the URDF effort limit, (0, 1]
    velocity_derating = 1.0           # fraction of the URDF velocity limit, (0, 1]
    position_margin = 0.0             # rad (m for prismatic), taken off both ends of [q_min, q_max]

    [limits.joint.panda_joint1]       # per-joint values replacing the URDF's (before derating)
    tau_max = 87.0                    # Nm (N for prismatic)
    v_max = 2.175                     # rad/s (m/s)
    q_min = -2.8973                   # rad (m)
    q_max = 2.8973

    [dynamics]
    armature = 0.1                    # kg m^2 reflected rotor inertia, one value or a table per joint
    damping = 0.0                     # N m s/rad viscous damping (URDF's <dynamics> when omitted)
    friction = 0.0                    # N m dry friction (URDF's <dynamics> when omitted)

    [reference_configurations]        # extra postures, in joint_names order (rad / m)
    ready = [0.0, -0.5, 0.0, -2.0, 0.0, 1.5, 0.8]

    [collision]
    disable = [["link_a", "link_b"]]  # extra link pairs never checked
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError


def read_toml(path: str | Path, what: str, error: Callable[[str], Exception]) -> dict[str, Any]:
    """The TOML document at ``path``, or ``error("<what> '<path>': no such file / not valid TOML (...)")``."""
    file = Path(path)
    if not file.is_file():
        raise error(f"{what} {str(path)!r}: no such file")
    try:
        return tomllib.loads(file.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{what} {str(path)!r}: not valid TOML ({exc})") from None

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


@dataclass(frozen=True)
class JointOverride:
    """Per-joint values replacing the URDF's. ``None`` keeps the URDF value."""

    q_min: float | None = None
    q_max: float | None = None
    v_max: float | None = None
    tau_max: float | None = None


@dataclass(frozen=True)
class RobotConfig:
    """Where a robot's description comes from, and tether's overrides on it (units in the module doc)."""

    name: str
    loader: str | None = None
    urdf: Path | None = None
    srdf: Path | None = None
    package_dirs: tuple[Path, ...] = ()
    ee_frame: str | None = None
    home: str | None = None
    payload_kg: float | None = None
    controlled: tuple[str, ...] = ()
    lock: dict[str, float | None] = field(default_factory=dict)
    include: tuple[str, ...] = ()
    lock_mimic: bool = True
    torque_derating: float = 1.0
    velocity_derating: float = 1.0
    position_margin: float = 0.0
    joint_overrides: dict[str, JointOverride] = field(default_factory=dict)
    armature: float | dict[str, float] = 0.0
    damping: float | dict[str, float] | None = None
    friction: float | dict[str, float] | None = None
    reference_configurations: dict[str, tuple[float, ...]] = field(default_factory=dict)
    collision_disable: tuple[tuple[str, str], ...] = ()
    source: str | None = None  # the file it was read from, for messages

    @classmethod
    def from_toml(cls, path: str | Path) -> RobotConfig:
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise ConfigError("<file>", f"cannot read config: {exc.strerror}", str(path)) from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("<file>", f"not valid TOML: {exc}", str(path)) from None
        return cls.from_dict(data, source=str(path), base_dir=path.parent)

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], source: str | None = None, base_dir: Path | None = None
    ) -> RobotConfig:
        r = _Reader(data, source)
        r.only(data, "", {"robot", "joints", "limits", "dynamics", "reference_configurations", "collision"})
        robot = r.table(data, "robot", required=True)
        r.only(robot, "robot", {"name", "loader", "urdf", "srdf", "package_dirs", "ee_frame", "home",
                                  "payload_kg"})
        name = r.string(robot, "robot.name", required=True)
        loader = r.string(robot, "robot.loader")
        urdf = r.path(robot, "robot.urdf", base_dir)
        srdf = r.path(robot, "robot.srdf", base_dir)
        if loader is not None and urdf is not None:
            raise ConfigError("robot.urdf", "give either robot.loader or robot.urdf, not both", source)
        package_dirs = tuple(
            _resolve(p, base_dir) for p in r.str_list(robot, "robot.package_dirs")
        )

        joints = r.table(data, "joints")
        r.only(joints, "joints", {"controlled", "lock", "include", "lock_mimic"})
        controlled = tuple(r.str_list(joints, "joints.controlled"))
        lock_tbl = r.table(joints, "joints.lock")
        lock: dict[str, float | None] = {}
        for jn, v in lock_tbl.items():
            lock[jn] = r.number_value(v, f"joints.lock.{jn}")
        include = tuple(r.str_list(joints, "joints.include"))
        lock_mimic = r.boolean(joints, "joints.lock_mimic", default=True)

        limits = r.table(data, "limits")
        r.only(limits, "limits", {"torque_derating", "velocity_derating", "position_margin", "joint"})
        torque_derating = r.number(limits, "limits.torque_derating", 1.0, lo=0.0, hi=1.0, lo_open=True)
        velocity_derating = r.number(limits, "limits.velocity_derating", 1.0, lo=0.0, hi=1.0, lo_open=True)
        position_margin = r.number(limits, "limits.position_margin", 0.0, lo=0.0, hi=1.0)
        overrides: dict[str, JointOverride] = {}
        for jn, tbl in r.table(limits, "limits.joint").items():
            key = f"limits.joint.{jn}"
            if not isinstance(tbl, dict):
                raise ConfigError(key, f"expected a table, got {type(tbl).__name__}", source)
            r.only(tbl, key, {"q_min", "q_max", "v_max", "tau_max"})
            o = JointOverride(
                q_min=r.number(tbl, f"{key}.q_min", None),
                q_max=r.number(tbl, f"{key}.q_max", None),
                v_max=r.number(tbl, f"{key}.v_max", None, lo=0.0, lo_open=True),
                tau_max=r.number(tbl, f"{key}.tau_max", None, lo=0.0, lo_open=True),
            )
            if o.q_min is not None and o.q_max is not None and not o.q_min < o.q_max:
                raise ConfigError(f"{key}.q_min", f"q_min {o.q_min} must be below q_max {o.q_max}", source)
            overrides[jn] = o

        dyn = r.table(data, "dynamics")
        r.only(dyn, "dynamics", {"armature", "damping", "friction"})
        armature = r.scalar_or_table(dyn, "dynamics.armature", 0.0)
        damping = r.scalar_or_table(dyn, "dynamics.damping", None)
        friction = r.scalar_or_table(dyn, "dynamics.friction", None)

        refs: dict[str, tuple[float, ...]] = {}
        for rn, vals in r.table(data, "reference_configurations").items():
            key = f"reference_configurations.{rn}"
            if not isinstance(vals, list) or not all(_is_number(v) for v in vals):
                raise ConfigError(key, "expected a list of numbers (rad or m, in joint_names order)", source)
            refs[rn] = tuple(float(v) for v in vals)

        coll = r.table(data, "collision")
        r.only(coll, "collision", {"disable"})
        disable_raw = coll.get("disable", [])
        if not isinstance(disable_raw, list) or not all(
            isinstance(p, list) and len(p) == 2 and all(isinstance(s, str) for s in p) for p in disable_raw
        ):
            raise ConfigError("collision.disable", "expected a list of [link, link] pairs", source)
        disable = tuple((p[0], p[1]) for p in disable_raw)

        return cls(
            name=name,
            loader=loader,
            urdf=urdf,
            srdf=srdf,
            package_dirs=package_dirs,
            ee_frame=r.string(robot, "robot.ee_frame"),
            home=r.string(robot, "robot.home"),
            payload_kg=r.number(robot, "robot.payload_kg", None, lo=0.0),
            controlled=controlled,
            lock=lock,
            include=include,
            lock_mimic=lock_mimic,
            torque_derating=torque_derating,
            velocity_derating=velocity_derating,
            position_margin=position_margin,
            joint_overrides=overrides,
            armature=armature if armature is not None else 0.0,
            damping=damping,
            friction=friction,
            reference_configurations=refs,
            collision_disable=disable,
            source=source,
        )


def builtin_config_path(name: str) -> Path | None:
    """The built-in config file for ``name``, if tether ships one."""
    p = CONFIG_DIR / f"{name}.toml"
    return p if p.is_file() else None


def builtin_config_names() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def _resolve(p: str, base_dir: Path | None) -> Path:
    path = Path(p).expanduser()
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    return path


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


class _Reader:
    """Typed access to a parsed TOML table; every failure names the dotted key."""

    def __init__(self, data: dict[str, Any], source: str | None) -> None:
        self.data = data
        self.source = source

    def only(self, tbl: dict[str, Any], where: str, allowed: set[str]) -> None:
        for k in tbl:
            if k not in allowed:
                key = f"{where}.{k}" if where else k
                raise ConfigError(key, f"unknown key (allowed: {', '.join(sorted(allowed))})", self.source)

    def table(self, tbl: dict[str, Any], key: str, required: bool = False) -> dict[str, Any]:
        leaf = key.rsplit(".", 1)[-1]
        if leaf not in tbl:
            if required:
                raise ConfigError(key, "missing required table", self.source)
            return {}
        v = tbl[leaf]
        if not isinstance(v, dict):
            raise ConfigError(key, f"expected a table, got {type(v).__name__}", self.source)
        return v

    def string(self, tbl: dict[str, Any], key: str, required: bool = False) -> str | None:
        leaf = key.rsplit(".", 1)[-1]
        if leaf not in tbl:
            if required:
                raise ConfigError(key, "missing required key", self.source)
            return None
        v = tbl[leaf]
        if not isinstance(v, str) or not v:
            raise ConfigError(key, f"expected a non-empty string, got {v!r}", self.source)
        return v

    def path(self, tbl: dict[str, Any], key: str, base_dir: Path | None) -> Path | None:
        s = self.string(tbl, key)
        return None if s is None else _resolve(s, base_dir)

    def str_list(self, tbl: dict[str, Any], key: str) -> list[str]:
        leaf = key.rsplit(".", 1)[-1]
        v = tbl.get(leaf, [])
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise ConfigError(key, f"expected a list of strings, got {v!r}", self.source)
        return v

    def boolean(self, tbl: dict[str, Any], key: str, default: bool) -> bool:
        leaf = key.rsplit(".", 1)[-1]
        v = tbl.get(leaf, default)
        if not isinstance(v, bool):
            raise ConfigError(key, f"expected true or false, got {v!r}", self.source)
        return v

    def number_value(self, v: Any, key: str) -> float:
        if not _is_number(v) or not math.isfinite(float(v)):
            raise ConfigError(key, f"expected a finite number, got {v!r}", self.source)
        return float(v)

    def number(
        self,
        tbl: dict[str, Any],
        key: str,
        default: float | None,
        lo: float | None = None,
        hi: float | None = None,
        lo_open: bool = False,
    ) -> Any:
        leaf = key.rsplit(".", 1)[-1]
        if leaf not in tbl:
            return default
        x = self.number_value(tbl[leaf], key)
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise ConfigError(key, f"{x} is out of range (must be {'>' if lo_open else '>='} {lo})", self.source)
        if hi is not None and x > hi:
            raise ConfigError(key, f"{x} is out of range (must be <= {hi})", self.source)
        return x

    def scalar_or_table(
        self, tbl: dict[str, Any], key: str, default: float | None
    ) -> float | dict[str, float] | None:
        leaf = key.rsplit(".", 1)[-1]
        if leaf not in tbl:
            return default
        v = tbl[leaf]
        if isinstance(v, dict):
            out = {}
            for jn, x in v.items():
                out[jn] = self.number_value(x, f"{key}.{jn}")
                if out[jn] < 0:
                    raise ConfigError(f"{key}.{jn}", f"{x} must be >= 0", self.source)
            return out
        x = self.number_value(v, key)
        if x < 0:
            raise ConfigError(key, f"{x} must be >= 0", self.source)
        return x
