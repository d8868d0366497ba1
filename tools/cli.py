"""The `tether` command line.

Each subcommand lives in its own module of this package with a ``register(subparsers)`` function;
modules import heavy libraries (torch, mujoco, rerun) inside their handlers so that ``--help`` is
instant. Every subcommand that reports takes ``--json`` and then prints exactly one JSON object on
stdout (progress and messages go to stderr).

Exit codes: 0 success; 1 the command ran and found a failure (a violation, a broken bound);
2 bad input (unknown robot, malformed file, bad argument), reported in one line without traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import warnings
from collections.abc import Sequence
from typing import Any

#: subcommand modules, in the order `tether --help` lists them
COMMAND_MODULES = (
    "tether.tools.robots_cmd",
    "tether.tools.fuzz_cmd",
    "tether.tools.deploy_cmd",
    "tether.tools.inspect_cmd",
    "tether.tools.train_cmd",
    "tether.tools.sweep_cmd",
    "tether.tools.hil_cmd",
    "tether.tools.identify_cmd",
    "tether.tools.safety_cmd",
    "tether.tools.export_cmd",
    "tether.tools.warmup_cmd",
    "tether.tools.bench_cmd",
)

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


class CommandError(Exception):
    """A bad argument found by a handler: printed as one line, exit 2."""


def emit_json(obj: Any) -> None:
    """Print one JSON object on stdout (NaN/inf become null: JSON has no such numbers)."""
    print(json.dumps(_json_safe(obj), indent=None, separators=(",", ":"), allow_nan=False))


def _json_safe(obj: Any) -> Any:
    import math

    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _json_safe(obj.tolist())
    if hasattr(obj, "item"):
        return _json_safe(obj.item())
    return obj


def info(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _safety_commands() -> frozenset[str]:
    from tether.tools.warmup_cmd import SAFETY_COMMANDS

    return SAFETY_COMMANDS


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    """A warning as one line on stderr (not Python's file:line form with the source line)."""
    print(f"tether: warning: {message}", file=sys.stderr, flush=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tether",
        description="Train torque policies in a MuJoCo twin, run them behind a safety layer, inspect every tick.",
    )
    from tether.tools import __version__

    parser.add_argument("--version", action="version", version=f"tether {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # a command not written yet
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_OK if args.command is None else EXIT_BAD_INPUT
    from tether.robots.errors import TetherError

    warnings.showwarning = _warning_line
    try:
        if args.command in _safety_commands():
            from tether.tools.warmup_cmd import ensure_kernels

            ensure_kernels()  # a fresh install compiles the safety kernels once: say so, not look hung
        code = args.func(args)
    except (TetherError, CommandError) as exc:
        print(f"tether {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"tether {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return _stdout_closed(EXIT_OK)
    try:
        sys.stdout.flush()  # a reader that went away (`| head`) shows here at the latest
    except BrokenPipeError:
        return _stdout_closed(int(code or 0))
    return int(code or 0)


def _stdout_closed(code: int) -> int:
    """The reader of stdout went away (``tether inspect x.rrd | head``): what it read was all it
    wanted, so no traceback; stdout goes to /dev/null so that the interpreter's own flush at exit
    does not raise again."""
    import os

    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return code


if __name__ == "__main__":
    # `python -m tether.tools.cli`: run the package's module, whose CommandError the commands raise
    from tether.tools.cli import main as package_main

    sys.exit(package_main())
