"""`tether safety defaults`: every SafetyConfig key with its default, unit and meaning, as a TOML file.

The comments come from SafetyConfig's own source (its ``#:`` field comments and trailing ``#``
comments), so the printed file follows the class as it changes. Keys whose default is "none"
(computed from the robot, or off) are written commented out, with the default described.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import re

from tether.tools.cli import EXIT_OK, emit_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("safety", help="the safety layer's configuration (`tether safety defaults`)",
                       description="Print the safety layer's configuration. `--safety-config FILE` on deploy, "
                                   "fuzz, hil and train takes such a file.")
    ss = p.add_subparsers(dest="safety_command", metavar="ACTION")
    d = ss.add_parser("defaults", help="print every key with its default and a comment, as TOML",
                      description="Print the full [safety] TOML with each key's default and a comment: "
                                  "`tether safety defaults > safety.toml`, edit, pass --safety-config safety.toml.")
    d.add_argument("--json", action="store_true", help="print the defaults as one JSON object instead")
    d.set_defaults(func=run_defaults)
    p.set_defaults(func=lambda args: (p.print_help(), EXIT_OK)[1])


def field_comments(cls: type) -> dict[str, str]:
    """{field: its comment} from the class source: the ``#:`` block above a field (shared by the fields
    declared right after it, as ``hold_stiffness`` and ``hold_damping`` are) and a trailing ``#``."""
    names = {f.name for f in dataclasses.fields(cls)}
    comments: dict[str, str] = {}
    block: list[str] = []
    shared = ""
    for line in inspect.getsource(cls).splitlines():
        stripped = line.strip()
        if stripped.startswith("#:"):
            block.append(stripped[2:].strip())
            continue
        m = re.match(r"\s+(\w+)\s*:", line)
        if m and m.group(1) in names:
            if block:
                shared, block = " ".join(block), []
            trailing = line.split("  # ", 1)[1].strip() if "  # " in line else ""
            comments[m.group(1)] = " ".join(filter(None, [shared, trailing]))
        elif not stripped:
            shared, block = "", []
    return comments


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(v)


def defaults_toml() -> str:
    """The [safety] table of SafetyConfig's defaults, a comment per key (loads back as SafetyConfig())."""
    from tether.safety import SafetyConfig

    cfg = SafetyConfig()
    comments = field_comments(SafetyConfig)
    out = ["# tether safety configuration: every key with its default (`tether safety defaults`).",
           "# Pass a file like this with --safety-config FILE; keys left out keep these defaults.", "", "[safety]"]
    tables: list[tuple[str, dict[str, object], str]] = []
    for f in dataclasses.fields(SafetyConfig):
        value = getattr(cfg, f.name)
        comment = comments.get(f.name, "")
        if isinstance(value, dict):
            tables.append((f.name, value, comment))
            continue
        for line in _wrap(comment):
            out.append(f"# {line}")
        if value is None or (isinstance(value, tuple | list) and not value):
            out.append(f"# {f.name} = ...   (default: none)")
        else:
            out.append(f"{f.name} = {_toml_value(value)}")
    for name, table, comment in tables:
        out += ["", *[f"# {line}" for line in _wrap(comment)], f"[safety.{name}]"]
        out += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    out += ["", "# A safety plane (as many tables as planes): the points stay `margin` m on the side of `normal`",
            "# (base frame); `frames` defaults to the end-effector frame and the elbow and wrist links.",
            "# [[safety.planes]]", '# name = "table"', "# point = [0.0, 0.0, 0.0]     # m",
            "# normal = [0.0, 0.0, 1.0]", "# margin = 0.02               # m", '# frames = ["panda_hand_tcp"]']
    return "\n".join(out) + "\n"


def _wrap(text: str, width: int = 100) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width) if text else []


def run_defaults(args: argparse.Namespace) -> int:
    if args.json:
        from tether.safety import SafetyConfig

        emit_json({"safety": dataclasses.asdict(SafetyConfig())})
        return EXIT_OK
    print(defaults_toml(), end="")
    return EXIT_OK
