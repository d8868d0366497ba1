"""`tether robots init URDF`: a robot TOML written from what a URDF (and an SRDF beside it) says.

Every value found is written as a key; every value tether needs but the description lacks is written
as a commented-out key with ``MISSING`` and what to put there, so that loading the file names the
first one still missing (a controlled joint without an effort, velocity or position limit is refused).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

from .urdf import MOVABLE_TYPES, guess_package_dirs, read_srdf, read_urdf


def _toml_str(s: str | Path) -> str:
    return json.dumps(str(s))  # a JSON string is a valid TOML basic string


def _find_srdf(urdf: Path) -> Path | None:
    here = urdf.resolve().parent
    for cand in (here / f"{urdf.stem}.srdf", here.parent / "srdf" / f"{urdf.stem}.srdf"):
        if cand.is_file():
            return cand
    found = sorted(here.parent.glob("srdf/*.srdf")) + sorted(here.glob("*.srdf"))
    return found[0] if len(found) == 1 else None


def robot_toml(urdf: str | Path, srdf: str | Path | None = None, package_dirs: list[Path] | None = None,
               name: str | None = None) -> str:
    """The text of a robot TOML for ``urdf`` (see :mod:`tether.robots.config` for every key)."""
    urdf = Path(urdf).expanduser()
    pkg = list(package_dirs) if package_dirs else guess_package_dirs(urdf)
    desc = read_urdf(urdf, pkg)
    srdf_path = Path(srdf) if srdf is not None else _find_srdf(urdf)
    states: dict[str, dict[str, float]] = {}
    if srdf_path is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            states = read_srdf(srdf_path, desc).group_states
    movable = [j for j in desc.joints.values() if j.type in MOVABLE_TYPES]
    mimic = [j.name for j in movable if j.mimic is not None]
    controlled = [j for j in movable if j.mimic is None]
    child_links = {j.child for j in desc.joints.values()}
    parents = {j.parent for j in desc.joints.values()}
    leaves = [ln for ln in desc.links if ln in child_links and ln not in parents]
    out = [
        f"# tether robot config for {urdf.name}, written by `tether robots init`.",
        "# Use it with --robot THIS_FILE on any command. Keys marked MISSING are values the description",
        "# lacks: tether refuses a controlled joint without an effort, velocity or position limit.",
        "",
        "[robot]",
        f"name = {_toml_str(name or desc.robot_name or urdf.stem)}",
        f"urdf = {_toml_str(urdf.resolve())}",
    ]
    if srdf_path is not None:
        out.append(f"srdf = {_toml_str(srdf_path.resolve())}")
    else:
        out.append('# srdf = "arm.srdf"            # none found: no disabled collision pairs, no named postures')
    out.append("package_dirs = [" + ", ".join(_toml_str(p) for p in pkg) + "]  # where package:// URIs resolve")
    if leaves:
        out.append(f"ee_frame = {_toml_str(leaves[-1])}  # the last leaf link; any frame of the model may go here")
    def inside(values: dict[str, float]) -> bool:
        joints = desc.joints
        return all(joints[n].lower is None or joints[n].upper is None or joints[n].lower <= v <= joints[n].upper
                   for n, v in values.items() if n in joints)

    usable = [n for n, values in states.items() if inside(values)]
    if usable:
        out.append(f"home = {_toml_str(usable[0])}  # SRDF group_states: {', '.join(states)}")
    elif states:
        out.append(f"# home = {_toml_str(next(iter(states)))}  # every SRDF group_state ({', '.join(states)}) is "
                   "outside the URDF's position limits")
    else:
        out.append('# home = "ready"                 # a [reference_configurations] name (default: all zeros)')
    out.append("# payload_kg = 0.0               # MISSING: the arm's rated payload (kg); deploy --payload "
               "above it is refused")
    out += ["", "[joints]",
            "controlled = [" + ", ".join(_toml_str(j.name) for j in controlled) + "]"]
    if mimic:
        out.append(f"# mimic joints follow their leader and are locked: {', '.join(mimic)}")
    out += ["", "[limits]",
            "torque_derating = 1.0     # fraction of tau_max the safety layer allows, (0, 1]",
            "velocity_derating = 1.0   # fraction of v_max, (0, 1]",
            "position_margin = 0.0     # rad (m), taken off both ends of every position range"]
    for j in controlled:
        unit = "m" if j.type == "prismatic" else "rad"
        torque = "N" if j.type == "prismatic" else "Nm"
        out += ["", f"[limits.joint.{_toml_key(j.name)}]  # {j.type}"]
        if j.type != "continuous":
            for key, val in (("q_min", j.lower), ("q_max", j.upper)):
                out.append(f"{key} = {val!r}" if val is not None else
                           f"# {key} = 0.0   # MISSING: the URDF gives no position limit ({unit})")
        out.append(f"v_max = {j.velocity!r}" if j.velocity is not None else
                   f"# v_max = 0.0   # MISSING: the URDF gives no velocity limit ({unit}/s)")
        out.append(f"tau_max = {j.effort!r}" if j.effort is not None else
                   f"# tau_max = 0.0   # MISSING: the URDF gives no effort limit; the actuator's rated "
                   f"torque ({torque})")
    if not states:
        out += ["", "[reference_configurations]  # named postures, one value per controlled joint, in order",
                "# ready = [" + ", ".join("0.0" for _ in controlled) + "]"]
    return "\n".join(out) + "\n"


def _toml_key(name: str) -> str:
    bare = all(c.isalnum() or c in "_-" for c in name)
    return name if bare else _toml_str(name)
