"""Viewer layouts (Rerun blueprints), one per kind of recording, and reading a file's layout back.

A run (``deploy``, ``hil``, ``fuzz``) opens on the arm framed from its bounding box beside plots that
each answer one question: each joint's q against its limits, tau_safe against +-tau_max, tau_cmd on
a clipped axis of its own, which constraints acted (only those that ever did, by the kinds seen in
the run's constraint names), the nearest collision distance against the influence and minimum
distances, the events, and the run's summary as a document. A training run opens on its curves on
the ``step`` timeline. The recorder sends a run's layout once more when it closes, since only then
is it known which constraints acted and where the arm went; the viewer shows the last layout sent.

:func:`read_blueprint` reads the views back from a file (what the tests and ``inspect`` check).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

RUN_KINDS: tuple[str, ...] = ("deploy", "hil", "fuzz")
TRAINING_KIND = "training"

#: static-free limit lines: one row at the first and one at the last tick, a series per bound
Q_LIMITS_ENTITY = "/limits/q"  # q_min of each joint, then q_max of each joint
TAU_LIMITS_ENTITY = "/limits/tau"  # -tau_max of each joint, then +tau_max of each joint
DISTANCE_LIMITS_ENTITY = "/limits/collision_distance"  # influence distance, minimum distance
SUMMARY_ENTITY = "/meta/summary"

#: how far past the largest torque limit the tau_cmd plot's axis reaches (a policy's command can be
#: orders of magnitude beyond it, which would flatten every other line)
TAU_CMD_AXIS_SCALE = 1.5
#: metres of padding around the link origins' bounding box (the links' own volume)
BBOX_PAD_M = 0.12
#: the eye's distance from the box's centre, in half-diagonals of the box
EYE_DISTANCE_RADII = 1.45
#: a per-joint plot's axis reaches this share of the limit range past each limit
LIMIT_AXIS_PAD = 0.08


@dataclass
class Camera:
    """Where the 3D view looks from and at, and the box it frames (robot root frame, m)."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]

    def as_dict(self) -> dict[str, list[float]]:
        return {"position": list(self.position), "target": list(self.target), "bbox_min": list(self.bbox_min),
                "bbox_max": list(self.bbox_max)}


def robot_camera(robot: Any, positions: np.ndarray, pad_m: float = BBOX_PAD_M) -> Camera | None:
    """A camera framing every frame origin of ``robot``'s Pinocchio model over the postures
    ``positions`` (rows of controlled joint positions), from the front-right and above.

    None where the robot has no Pinocchio model (a bare description)."""
    import pinocchio as pin

    model = getattr(robot, "model", None)
    to_q = getattr(robot, "configuration", None)
    if model is None or to_q is None or not len(positions):
        return None
    data = model.createData()
    points = []
    for p in np.asarray(positions, dtype=np.float64).reshape(len(positions), -1):
        if not np.isfinite(p).all():
            continue
        pin.framesForwardKinematics(model, data, to_q(p))
        points.extend(np.asarray(f.translation).copy() for f in data.oMf)
    if not points:
        return None
    pts = np.array(points)
    lo, hi = pts.min(axis=0) - pad_m, pts.max(axis=0) + pad_m
    center = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    # the box's half-diagonal bounds every posture at once; one posture fills much less of it, so the
    # eye sits closer than the whole sphere would need
    direction = np.array([1.0, -0.8, 0.55])
    eye = center + direction / np.linalg.norm(direction) * EYE_DISTANCE_RADII * radius
    return Camera(tuple(map(float, eye)), tuple(map(float, center)), tuple(map(float, lo)), tuple(map(float, hi)))


def _one_series(n: int, k: int, copies: int = 1) -> list[bool]:
    return [i == k for i in range(n)] * copies


def _series_view(name: str, paths: Sequence[str], **kwargs: Any) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=[f"+ {p}" for p in paths], **kwargs)


def _per_joint_grid(title: str, quantity_entity: str, limits_entity: str | None, joints: Sequence[str],
                    unit: str, bounds: tuple[Sequence[float], Sequence[float]] | None = None) -> rrb.Grid:
    """One small plot per joint: its series of ``quantity_entity`` and its two bounds, on an axis
    from just below the lower bound to just above the upper one (``bounds``: per joint)."""
    nj = len(joints)
    views = []
    for k, joint in enumerate(joints):
        axis = None
        if bounds is not None and all(math.isfinite(float(b[k])) for b in bounds):
            lo, hi = float(bounds[0][k]), float(bounds[1][k])
            pad = LIMIT_AXIS_PAD * (hi - lo)
            axis = rrb.ScalarAxis(range=(lo - pad, hi + pad), zoom_lock=False)
        overrides: dict[str, Any] = {quantity_entity: rr.SeriesLines.from_fields(visible_series=_one_series(nj, k))}
        paths = [quantity_entity]
        if limits_entity is not None:
            paths.append(limits_entity)
            overrides[limits_entity] = rr.SeriesLines.from_fields(visible_series=_one_series(nj, k, 2))
        views.append(_series_view(f"{joint} {unit}", paths, overrides=overrides, axis_y=axis,
                                  plot_legend=rrb.PlotLegend(visible=False)))
    return rrb.Grid(*views, name=title, grid_columns=2 if nj > 4 else 1)


def activity_masks(constraint_names: Sequence[str], acted: Sequence[str]) -> dict[str, list[bool]]:
    """Per constraint kind (the name's prefix before the first ':') that has a constraint in
    ``acted``: which of that kind's series (in ``constraint_names`` order) to show."""
    from .recorder import constraint_kind

    acted_set = set(acted)
    by_kind: dict[str, list[bool]] = {}
    for c in constraint_names:
        by_kind.setdefault(constraint_kind(c), []).append(c in acted_set)
    return {kind: mask for kind, mask in by_kind.items() if any(mask)}


def run_blueprint(info: Mapping[str, Any], *, kind: str = "deploy", acted: Sequence[str] | None = (),
                  camera: Camera | None = None, tau_max: Sequence[float] | None = None,
                  q_bounds: tuple[Sequence[float], Sequence[float]] | None = None,
                  limits: bool = False) -> rrb.Blueprint:
    """The layout of a deploy, HIL or fuzz recording (``info``: the recorder's run info).

    ``acted``: the constraints that were ever active (the only ones the activity plots show; None:
    not known yet, every kind's plot); ``q_bounds``: (q_min, q_max) per joint, the q plots' axes;
    ``limits``: the recording has the limit lines (:data:`Q_LIMITS_ENTITY` ...)."""
    from .recorder import EVENTS_ENTITY, RUN_INFO_ENTITY, SAFETY_SERIES, TIMING_ENTITY, constraint_activity_entity
    from .recorder import joint_series_entity as joint_entity

    joints = [str(j) for j in info.get("joint_names", [])]
    robot = str(info.get("robot") or "robot")
    views_3d: list[rrb.View] = []
    root = info.get("robot_entity")
    if root:
        eye = None
        if camera is not None:
            eye = rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=camera.position, look_target=camera.target,
                                    eye_up=(0.0, 0.0, 1.0))
        views_3d.append(rrb.Spatial3DView(
            name=f"{robot} ({kind})", origin=root, eye_controls=eye,
            overrides={f"{root}/collision_geometries": rrb.EntityBehavior(visible=False)}))

    tau_bounds = None
    if tau_max is not None and len(tau_max) == len(joints):
        tau_bounds = ([-abs(float(t)) for t in tau_max], [abs(float(t)) for t in tau_max])
    if q_bounds is not None and not all(len(b) == len(joints) for b in q_bounds):
        q_bounds = None
    plots: list[rrb.View | rrb.Container] = [
        _per_joint_grid("q vs limits", joint_entity("q"), Q_LIMITS_ENTITY if limits else None, joints, "q [rad]",
                        q_bounds),
        _per_joint_grid("tau_safe vs tau_max", joint_entity("tau_safe"), TAU_LIMITS_ENTITY if limits else None,
                        joints, "tau_safe [Nm]", tau_bounds),
    ]
    cmd_axis = None
    if tau_max is not None and len(tau_max):
        top = TAU_CMD_AXIS_SCALE * float(np.max(np.abs(tau_max)))
        cmd_axis = rrb.ScalarAxis(range=(-top, top), zoom_lock=False)
    plots.append(_series_view("tau_cmd [Nm] (axis clipped to 1.5 tau_max)" if cmd_axis else "tau_cmd [Nm]",
                              [joint_entity("tau_cmd")], axis_y=cmd_axis))
    plots.append(_series_view("dq [rad/s]", [joint_entity("dq")]))

    masks = activity_masks(info.get("constraint_names", []), acted or ())
    middle: list[rrb.View | rrb.Container] = []
    if acted is None:
        middle.append(_series_view("constraint activity (the run's end shows only those that acted)",
                                   ["/safety/active/**"], axis_y=rrb.ScalarAxis(range=(-0.05, 1.05), zoom_lock=True)))
    elif masks:
        # one plot per kind, each showing only its constraints that acted (hover a line for its
        # name; the summary's table and the events list them too)
        acted_views = [_series_view(
            f"{k}: {sum(m)} of {len(m)} acted", [constraint_activity_entity(k)],
            overrides={constraint_activity_entity(k): rr.SeriesLines.from_fields(visible_series=m)},
            axis_y=rrb.ScalarAxis(range=(-0.05, 1.05), zoom_lock=True), plot_legend=rrb.PlotLegend(visible=False))
            for k, m in masks.items()]
        middle.append(acted_views[0] if len(acted_views) == 1 else
                      rrb.Grid(*acted_views, name=f"constraints that acted ({len(acted or ())})"))
    influence = info.get("collision_influence_distance_m")
    dist_axis = None
    if influence:
        dist_axis = rrb.ScalarAxis(range=(0.0, 1.5 * float(influence)), zoom_lock=False)
    dist_paths = [SAFETY_SERIES["nearest_distance"]] + ([DISTANCE_LIMITS_ENTITY] if limits and influence else [])
    middle.append(_series_view("nearest collision distance [m]", dist_paths, axis_y=dist_axis))

    bottom = rrb.Tabs(
        _series_view("intervention |tau_safe - tau_cmd| [Nm], stop state",
                     [SAFETY_SERIES["intervention_norm"], SAFETY_SERIES["stop_state"]]),
        _series_view("timing [us]", [TIMING_ENTITY], plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop)),
    )
    right = rrb.Vertical(rrb.Tabs(*plots), rrb.Horizontal(*middle), bottom, row_shares=[4, 2.2, 1.3])
    left = rrb.Vertical(
        *views_3d,
        rrb.Tabs(rrb.TextDocumentView(name="summary", origin=SUMMARY_ENTITY),
                 rrb.TextDocumentView(name="run info", origin=RUN_INFO_ENTITY)),
        rrb.TextLogView(name="events", origin=EVENTS_ENTITY),
        row_shares=[3, 1.6, 1.4] if views_3d else [1.6, 1.4],
    )
    # the time panel collapsed to its play bar: the plots get the height
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[1, 1.25]),
                         rrb.TimePanel(timeline="sim_time", state="collapsed"), collapse_panels=True)


def training_blueprint() -> rrb.Blueprint:
    """The layout of a ``training.rrd``: the curves on the ``step`` timeline, the summary, the run info."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                _series_view("return (episodes, evaluation mean)", ["/train/return", "/eval/mean_return"]),
                _series_view("success rate (evaluation)", ["/eval/success_rate", "/train/success"],
                             axis_y=rrb.ScalarAxis(range=(-0.05, 1.05), zoom_lock=False)),
                _series_view("safety interventions (per episode)", ["/train/interventions",
                                                                    "/eval/interventions_per_episode"]),
            ),
            rrb.Vertical(
                _series_view("losses", ["/train/loss/**"]),
                _series_view("steps/s", ["/train/steps_per_s"]),
                rrb.Tabs(rrb.TextDocumentView(name="summary", origin=SUMMARY_ENTITY),
                         rrb.TextDocumentView(name="run info", origin="/meta/run_info")),
            ),
        ),
        rrb.TimePanel(timeline="step", state="collapsed"),
        collapse_panels=True,
    )


# ------------------------------------------------------------------------ reading a layout back


@dataclass
class ViewInfo:
    """One view of a blueprint as the file holds it."""

    kind: str  # rerun's class identifier: "3D", "TimeSeries", "TextLog", "TextDocument", ...
    name: str
    origin: str
    contents: list[str]
    #: entity -> the visible_series override (which of its named series the view shows)
    visible_series: dict[str, list[bool]] = field(default_factory=dict)
    eye_position: tuple[float, ...] | None = None
    eye_target: tuple[float, ...] | None = None
    y_range: tuple[float, float] | None = None

    @property
    def entities(self) -> list[str]:
        """The entity paths (or patterns) this view includes."""
        return [c[2:].strip() if c.startswith("+ ") else c for c in self.contents if not c.startswith("- ")]


def _first(rb: Any, column: str) -> Any:
    if column not in rb.schema.names:
        return None
    values = [v for v in rb.column(column).to_pylist() if v is not None]
    return values[-1] if values else None


def read_blueprint(path: str | Path) -> list[ViewInfo]:
    """The views of the last layout (blueprint store) in a recording file, in no particular order."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    stores = reader.blueprints()
    if not stores:
        return []

    def newest_row(store: Any) -> bytes:  # row ids are TUIDs: time-ordered bytes
        ids = [max(c.to_record_batch().column("rerun.controls.RowId").to_pylist() or [b""])
               for c in reader.store(store=store).stream()]
        return max(ids or [b""])

    # the layout sent last is the one the viewer shows (the recorder sends a run's again at close)
    views: dict[str, dict[str, Any]] = {}
    for chunk in reader.store(store=max(stores, key=newest_row)).stream():
        ent = str(chunk.entity_path)
        if not ent.startswith("/view/"):
            continue
        parts = ent.split("/")
        vid, rest = parts[2], "/".join(parts[3:])
        v = views.setdefault(vid, {"contents": [], "visible_series": {}})
        rb = chunk.to_record_batch()
        if rest == "":
            v["kind"] = (_first(rb, "ViewBlueprint:class_identifier") or [""])[0]
            v["name"] = (_first(rb, "ViewBlueprint:display_name") or [""])[0]
            v["origin"] = (_first(rb, "ViewBlueprint:space_origin") or [""])[0]
        elif rest == "ViewContents":
            v["contents"] = list(_first(rb, "ViewContents:query") or [])
        elif rest.startswith("ViewContents/overrides/"):
            mask = _first(rb, "SeriesLines:visible_series")
            if mask is not None:
                target = "/" + rest[len("ViewContents/overrides/"):]
                target = target.rsplit("/visualizers", 1)[0] if "/visualizers" in target else target
                v["visible_series"][target] = [bool(x) for x in mask]
        elif rest == "EyeControls3D":
            pos, look = _first(rb, "EyeControls3D:position"), _first(rb, "EyeControls3D:look_target")
            v["eye_position"] = tuple(pos[0]) if pos else None
            v["eye_target"] = tuple(look[0]) if look else None
        elif rest == "ScalarAxis":
            rng = _first(rb, "ScalarAxis:range")
            if rng:
                r0 = rng[0]
                v["y_range"] = (float(r0[0]), float(r0[1])) if isinstance(r0, list | tuple) else tuple(map(float, rng))
    out = []
    for v in views.values():
        if "kind" not in v:
            continue
        out.append(ViewInfo(kind=v["kind"], name=v["name"], origin=v["origin"], contents=v["contents"],
                            visible_series=v["visible_series"], eye_position=v.get("eye_position"),
                            eye_target=v.get("eye_target"), y_range=v.get("y_range")))
    return out
