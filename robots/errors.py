"""Typed errors shared by every tether package.

Every error names what is wrong (the robot, the file, the config key, the joint, the limit) so that
the command line can print one clear line instead of a traceback.
"""

from __future__ import annotations


class TetherError(Exception):
    """Base class of every error tether raises on purpose."""


class ConfigError(TetherError, ValueError):
    """A configuration value of the wrong type, unit range or name. ``key`` is its dotted name."""

    def __init__(self, key: str, problem: str, source: str | None = None) -> None:
        self.key = key
        self.problem = problem
        self.source = source
        where = f" in {source}" if source else ""
        super().__init__(f"config key '{key}'{where}: {problem}")


class RobotError(TetherError):
    """Base class of robot-description errors."""


class UnknownRobotError(RobotError, KeyError):
    """A robot name that neither tether's configs nor example-robot-data's loaders know."""

    def __init__(self, name: str, available: list[str]) -> None:
        self.name = name
        self.available = available
        super().__init__(name)

    def __str__(self) -> str:
        return f"unknown robot '{self.name}'; available: {', '.join(self.available)}"


class RobotDescriptionError(RobotError):
    """A missing or malformed URDF/SRDF/mesh file. ``path`` names the file."""

    def __init__(self, path: str, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}")


class MissingLimitError(RobotError):
    """A controlled joint without the limit a safety-wrapped robot needs (effort, velocity, position)."""

    def __init__(self, robot: str, joint: str, limit: str) -> None:
        self.robot = robot
        self.joint = joint
        self.limit = limit
        super().__init__(
            f"robot '{robot}': joint '{joint}' has no {limit} limit in its URDF; a robot without it cannot "
            f"be safety-wrapped. Supply one in a robot TOML: [limits.joint.{joint}] {limit_key(limit)} = ... "
            "(`tether robots init URDF > arm.toml` writes one)"
        )


def limit_key(limit: str) -> str:
    return {"effort": "tau_max", "velocity": "v_max", "position": "q_min / q_max"}.get(limit, limit)


class RobotWarning(UserWarning):
    """Something in a description tether skipped (printed as one line by the command line)."""
