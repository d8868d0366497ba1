"""URDF/SRDF reading: one parsed description, with file paths resolved and tether's limits written in.

Pinocchio and the MuJoCo twin are both built from the XML this module produces, so they cannot
disagree about which meshes, limits or joints a robot has.
"""

from __future__ import annotations

import math
import os
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from .errors import RobotDescriptionError, RobotWarning

MOVABLE_TYPES = {"revolute", "continuous", "prismatic"}
KNOWN_TYPES = MOVABLE_TYPES | {"fixed", "floating", "planar"}


@dataclass
class UrdfJoint:
    """One <joint> of a URDF. Limits are ``None`` where the URDF gives none (or gives lower == upper)."""

    name: str
    type: str
    parent: str
    child: str
    lower: float | None = None
    upper: float | None = None
    effort: float | None = None
    velocity: float | None = None
    damping: float = 0.0
    friction: float = 0.0
    mimic: tuple[str, float, float] | None = None  # (leader, multiplier, offset)
    element: ET.Element | None = field(default=None, repr=False)


@dataclass
class UrdfDescription:
    """A parsed URDF whose mesh paths are absolute and whose XML tether may edit before building."""

    path: Path
    tree: ET.ElementTree
    robot_name: str
    joints: dict[str, UrdfJoint]
    links: list[str]
    missing_visual_meshes: list[str]

    def joint_order(self) -> list[str]:
        return list(self.joints)

    def to_string(self) -> str:
        return ET.tostring(self.tree.getroot(), encoding="unicode")


def resolve_uri(uri: str, urdf_dir: Path, package_dirs: list[Path]) -> Path | None:
    """Resolve ``package://pkg/rest``, ``file://`` or a relative path to an existing file, else None."""
    if uri.startswith("package://"):
        rest = uri[len("package://") :]
        pkg, _, sub = rest.partition("/")
        search = list(package_dirs) + [Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(":") if p]
        for d in search:
            for cand in (d / pkg / sub, d / sub if d.name == pkg else None):
                if cand is not None and cand.is_file():
                    return cand.resolve()
        return None
    if uri.startswith("file://"):
        uri = uri[len("file://") :]
    p = Path(uri)
    if not p.is_absolute():
        p = urdf_dir / p
    return p.resolve() if p.is_file() else None


def guess_package_dirs(urdf: str | Path) -> list[Path]:
    """Folders that the URDF's ``package://NAME/...`` URIs resolve against, found among its ancestors.

    A ROS description's meshes live in a package folder NAME somewhere above the URDF; the folder
    holding NAME is a package dir. The URDF's parent's parent (and one above) come last, as a guess.
    """
    path = Path(urdf).resolve()
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return []
    packages = {m.split("/", 1)[0] for m in re.findall(r"package://([^\"'\s]+)", text)}
    found: list[Path] = []
    for pkg in sorted(packages):
        for anc in path.parents:
            cand = anc.parent if anc.name == pkg else anc if (anc / pkg).is_dir() else None
            if cand is not None:
                if cand not in found:
                    found.append(cand)
                break
    for extra in (path.parent.parent, path.parent.parent.parent):
        if extra not in found:
            found.append(extra)
    return found


def _float_attr(el: ET.Element | None, attr: str, path: Path, what: str) -> float | None:
    if el is None or attr not in el.attrib:
        return None
    try:
        x = float(el.attrib[attr])
    except ValueError:
        raise RobotDescriptionError(str(path), f"{what}: {attr}='{el.attrib[attr]}' is not a number") from None
    if not math.isfinite(x):
        raise RobotDescriptionError(str(path), f"{what}: {attr}='{el.attrib[attr]}' is not finite")
    return x


def read_urdf(path: str | Path, package_dirs: list[Path]) -> UrdfDescription:
    """Parse a URDF, resolve every mesh to an absolute path and collect its joints.

    Raises RobotDescriptionError naming the file for a missing file, malformed XML, a non-<robot>
    root, an unknown joint type, a joint naming an unknown link, or a collision mesh not found.
    """
    path = Path(path)
    if not path.is_file():
        raise RobotDescriptionError(str(path), "URDF file not found")
    try:
        tree = ET.parse(path)
    except ET.ParseError as exc:
        raise RobotDescriptionError(str(path), f"malformed URDF XML: {exc}") from None
    root = tree.getroot()
    if root.tag != "robot":
        raise RobotDescriptionError(str(path), f"root element is <{root.tag}>, expected <robot>")
    links = [el.attrib.get("name", "") for el in root.findall("link")]
    if not links:
        raise RobotDescriptionError(str(path), "URDF has no <link>")
    link_set = set(links)
    urdf_dir = path.parent
    missing_visual: list[str] = []
    for link in root.findall("link"):
        for kind in ("collision", "visual"):
            for el in link.findall(f"{kind}/geometry/mesh"):
                uri = el.attrib.get("filename", "")
                found = resolve_uri(uri, urdf_dir, package_dirs)
                if found is None:
                    if kind == "collision":
                        dirs = ", ".join(str(d) for d in package_dirs) or "none"
                        raise RobotDescriptionError(
                            str(path),
                            f"collision mesh '{uri}' of link '{link.attrib.get('name')}' not found "
                            f"(package dirs: {dirs})",
                        )
                    missing_visual.append(uri)
                    continue
                el.attrib["filename"] = str(found)

    joints: dict[str, UrdfJoint] = {}
    for el in root.findall("joint"):
        name = el.attrib.get("name")
        jtype = el.attrib.get("type")
        if not name:
            raise RobotDescriptionError(str(path), "a <joint> has no name")
        what = f"joint '{name}'"
        if jtype not in KNOWN_TYPES:
            raise RobotDescriptionError(str(path), f"{what} has unknown type '{jtype}'")
        parent_el, child_el = el.find("parent"), el.find("child")
        if parent_el is None or child_el is None:
            raise RobotDescriptionError(str(path), f"{what} lacks <parent> or <child>")
        parent, child = parent_el.attrib.get("link", ""), child_el.attrib.get("link", "")
        for ln in (parent, child):
            if ln not in link_set:
                raise RobotDescriptionError(str(path), f"{what} names unknown link '{ln}'")
        lim = el.find("limit")
        lower = _float_attr(lim, "lower", path, what)
        upper = _float_attr(lim, "upper", path, what)
        if lower is not None and upper is not None and not lower < upper:
            lower = upper = None  # lower == upper is how exporters write "no limit"
        effort = _float_attr(lim, "effort", path, what)
        velocity = _float_attr(lim, "velocity", path, what)
        dyn = el.find("dynamics")
        mimic_el = el.find("mimic")
        mimic = None
        if mimic_el is not None:
            mimic = (
                mimic_el.attrib.get("joint", ""),
                _float_attr(mimic_el, "multiplier", path, what) or 1.0,
                _float_attr(mimic_el, "offset", path, what) or 0.0,
            )
        joints[name] = UrdfJoint(
            name=name,
            type=jtype,
            parent=parent,
            child=child,
            lower=lower,
            upper=upper,
            effort=effort if effort and effort > 0 else None,
            velocity=velocity if velocity and velocity > 0 else None,
            damping=_float_attr(dyn, "damping", path, what) or 0.0,
            friction=_float_attr(dyn, "friction", path, what) or 0.0,
            mimic=mimic,
            element=el,
        )
    for j in joints.values():
        if j.mimic is not None and j.mimic[0] not in joints:
            raise RobotDescriptionError(str(path), f"joint '{j.name}' mimics unknown joint '{j.mimic[0]}'")
    return UrdfDescription(
        path=path,
        tree=tree,
        robot_name=root.attrib.get("name", path.stem),
        joints=joints,
        links=links,
        missing_visual_meshes=missing_visual,
    )


def write_limits(j: UrdfJoint, q_min: float, q_max: float, v_max: float, tau_max: float) -> None:
    """Write tether's limits into the joint's <limit> element (both engines read them from there)."""
    assert j.element is not None
    lim = j.element.find("limit")
    if lim is None:
        lim = ET.SubElement(j.element, "limit")
    if j.type != "continuous":
        lim.attrib["lower"] = repr(float(q_min))
        lim.attrib["upper"] = repr(float(q_max))
    lim.attrib["effort"] = repr(float(tau_max))
    lim.attrib["velocity"] = repr(float(v_max))


@dataclass
class SrdfDescription:
    path: Path | None
    group_states: dict[str, dict[str, float]]
    disabled_pairs: set[frozenset[str]]


def read_srdf(path: str | Path | None, urdf: UrdfDescription) -> SrdfDescription:
    """Parse the SRDF's group states and disabled collision pairs (names checked against the URDF)."""
    if path is None:
        return SrdfDescription(None, {}, set())
    path = Path(path)
    if not path.is_file():
        raise RobotDescriptionError(str(path), "SRDF file not found")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise RobotDescriptionError(str(path), f"malformed SRDF XML: {exc}") from None
    if root.tag != "robot":
        raise RobotDescriptionError(str(path), f"root element is <{root.tag}>, expected <robot>")
    links = set(urdf.links)
    states: dict[str, dict[str, float]] = {}
    ignored: dict[str, list[str]] = {}
    for gs in root.findall("group_state"):
        name = gs.attrib.get("name")
        if not name:
            raise RobotDescriptionError(str(path), "a <group_state> has no name")
        values: dict[str, float] = {}
        for jel in gs.findall("joint"):
            jn = jel.attrib.get("name", "")
            if jn not in urdf.joints or urdf.joints[jn].type not in MOVABLE_TYPES:
                # SRDFs written for a whole robot name joints its sub-models (an arm of a humanoid) lack
                ignored.setdefault(name, []).append(jn)
                continue
            v = _float_attr(jel, "value", path, f"group_state '{name}' joint '{jn}'")
            if v is None:
                raise RobotDescriptionError(str(path), f"group_state '{name}' joint '{jn}' has no value")
            values[jn] = v
        states[name] = values
    for name, names in ignored.items():
        shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        warnings.warn(f"{path.name}: group_state '{name}' names {len(names)} joint(s) that {urdf.path.name} "
                      f"does not move ({shown}); ignored", RobotWarning, stacklevel=2)
    disabled: set[frozenset[str]] = set()
    unknown_links: set[str] = set()
    for dc in root.findall("disable_collisions"):
        a, b = dc.attrib.get("link1", ""), dc.attrib.get("link2", "")
        missing = {a, b} - links
        if missing:  # a pair of links outside this (sub-)model can never collide in it
            unknown_links |= missing
            continue
        disabled.add(frozenset((a, b)))
    if unknown_links:
        shown = ", ".join(sorted(unknown_links)[:4]) + (f" and {len(unknown_links) - 4} more"
                                                        if len(unknown_links) > 4 else "")
        warnings.warn(f"{path.name}: disable_collisions names {len(unknown_links)} link(s) that "
                      f"{urdf.path.name} lacks ({shown}); those pairs ignored", RobotWarning, stacklevel=2)
    return SrdfDescription(path, states, disabled)
