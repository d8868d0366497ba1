"""Finding robots: tether's built-in configs and example-robot-data's loaders."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from .config import RobotConfig, builtin_config_names, builtin_config_path
from .errors import RobotDescriptionError, UnknownRobotError
from .model import Robot
from .urdf import guess_package_dirs

#: Robots tether supports and tests by name (each has a config in robots/configs/).
SUPPORTED = ("panda", "ur5", "ur10", "z1", "so101", "double_pendulum")


def _erd_robots() -> dict[str, Any]:
    try:
        from example_robot_data.robots_loader import ROBOTS
    except ImportError:  # the loaders are a separate distribution since example-robot-data 4.4
        return {}
    return dict(ROBOTS)


def available() -> list[str]:
    """Every name :func:`load` accepts: tether's configs, then example-robot-data's loaders."""
    return sorted(set(builtin_config_names()) | set(_erd_robots()))


def erd_paths(loader: str) -> tuple[Path, Path | None, list[Path], str | None]:
    """URDF, SRDF, package dirs and reference posture of an example-robot-data loader.

    Reads the loader's declared file names rather than running it: the loaders build a Pinocchio
    model of their own (so101 with a free-flyer base), which tether does not want.
    """
    robots = _erd_robots()
    if loader not in robots:
        raise UnknownRobotError(loader, available())
    from example_robot_data.utils import getModelPath

    cls = robots[loader]
    if not cls.urdf_filename:
        raise RobotDescriptionError(loader, "this example-robot-data robot is described by SDF only; tether reads URDF")
    sub = os.path.join(cls.path, cls.urdf_subpath, cls.urdf_filename)
    try:
        model_dir = Path(getModelPath(sub)).resolve()
    except OSError as exc:
        raise RobotDescriptionError(sub, f"example-robot-data files not found: {exc}") from None
    urdf = model_dir / sub
    srdf = model_dir / cls.path / cls.srdf_subpath / cls.srdf_filename if cls.srdf_filename else None
    package_dirs = [(model_dir / ".." / "..").resolve()]
    return urdf, srdf, package_dirs, cls.ref_posture


def load(name: str | None = None, *, urdf: str | Path | None = None, srdf: str | Path | None = None,
         config: str | Path | Mapping[str, Any] | RobotConfig | None = None,
         package_dirs: list[str | Path] | None = None) -> Robot:
    """Load a robot by name (tether config or example-robot-data loader), or from your own files.

    ``load("panda")``; ``load(urdf="arm.urdf", srdf="arm.srdf", config="arm.toml")``. ``config`` (a
    TOML path, a dict of the same shape, or a RobotConfig) replaces the built-in config.
    """
    if name is not None and urdf is None and config is None and is_robot_file(name):
        return load_file(name, srdf=srdf, package_dirs=package_dirs)
    cfg = _as_config(config, name)
    if urdf is not None:
        urdf_path = Path(urdf)
        srdf_path = Path(srdf) if srdf is not None else None
        pkg = [Path(p) for p in (package_dirs or [])] + list(cfg.package_dirs if cfg else ())
        pkg += guess_package_dirs(urdf_path)
        if cfg is None:
            cfg = RobotConfig(name=name or urdf_path.stem)
        return Robot(cfg, urdf_path, srdf_path, pkg)
    if cfg is None:
        if name is None:
            raise TypeError("load() needs a robot name or urdf=PATH")
        path = builtin_config_path(name)
        if path is not None:
            cfg = RobotConfig.from_toml(path)
        elif name in _erd_robots():
            cfg = RobotConfig(name=name, loader=name)
        else:
            raise UnknownRobotError(name, available())
    if cfg.urdf is not None:
        pkg = [Path(p) for p in (package_dirs or [])] + list(cfg.package_dirs)
        pkg += guess_package_dirs(cfg.urdf)
        return Robot(cfg, cfg.urdf, cfg.srdf, pkg)
    urdf_path, srdf_path, pkg, ref = erd_paths(cfg.loader or cfg.name)
    if srdf is not None:
        srdf_path = Path(srdf)
    return Robot(cfg, urdf_path, srdf_path, pkg + [Path(p) for p in (package_dirs or [])], ref_posture=ref)


#: file suffixes ``--robot`` (and :func:`load`) read as a robot description or a robot TOML
ROBOT_FILE_SUFFIXES = (".urdf", ".toml")


def is_robot_file(spec: str | Path) -> bool:
    """Whether ``spec`` names a file (a URDF or a robot TOML) rather than a robot by name."""
    s = str(spec)
    return s.lower().endswith(ROBOT_FILE_SUFFIXES) or os.sep in s or Path(s).is_file()


def load_file(path: str | Path, *, srdf: str | Path | None = None,
              package_dirs: list[str | Path] | None = None) -> Robot:
    """A robot from a URDF (``arm.urdf``, named after the file) or a robot TOML (``arm.toml``)."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise RobotDescriptionError(str(path), "no such file (--robot takes a robot name, a URDF path or a "
                                               "robot TOML; see `tether robots`)")
    if path.suffix.lower() == ".toml":
        cfg = RobotConfig.from_toml(path)
        if cfg.urdf is None and cfg.loader is None:
            from .errors import ConfigError

            raise ConfigError("robot.urdf", "a robot TOML needs robot.urdf (or robot.loader, an "
                                            "example-robot-data name)", str(path))
        return load(cfg.name, config=cfg, srdf=srdf, package_dirs=package_dirs)
    if path.suffix.lower() != ".urdf":
        raise RobotDescriptionError(str(path), f"unknown robot file type '{path.suffix}' (expected .urdf or .toml)")
    return load(urdf=path, srdf=srdf, package_dirs=package_dirs)


def _as_config(config: str | Path | Mapping[str, Any] | RobotConfig | None, name: str | None) -> RobotConfig | None:
    if config is None or isinstance(config, RobotConfig):
        return config
    if isinstance(config, Mapping):
        return RobotConfig.from_dict(dict(config), source="<dict>")
    return RobotConfig.from_toml(config)
