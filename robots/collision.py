"""Self-collision model: SRDF-filtered link pairs on convex hulls, with distances and closest points.

Pairs are chosen per link pair, the way MoveIt's setup assistant does:
- links on the same moving body, or on a parent/child pair of moving bodies, never pair (their
  geometry meets at the joint by construction; MuJoCo filters the same pairs);
- pairs the SRDF disables (or the robot config's ``collision.disable``) are dropped;
- where the description disables nothing (no SRDF, or an SRDF without ``disable_collisions``),
  all other pairs are kept except those already touching at the home posture ("default" collisions),
  which are reported in ``auto_disabled``.

Meshes are replaced by their convex hulls: ~40x cheaper than raw meshes and conservative (a hull
contains its mesh), simplified to at most 128 vertices within 0.5 mm and inflated by the exact
deviation. The hull is computed with qhull from the mesh vertices (``convexHull``);
coal 3.0's ``buildConvexRepresentation`` keeps every vertex and its GJK then returns wrong
distances (0.51 m for two UR10 links that overlap by 3.7 cm), which the twin agreement test catches.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import coal
import numpy as np
import pinocchio as pin
from scipy.spatial import ConvexHull

if TYPE_CHECKING:
    from .model import Robot


#: A simplified hull may lie inside the true hull by up to this much (m); it is inflated by the
#: exact deviation (a swept-sphere radius) so that it stays conservative.
HULL_TOLERANCE_M = 5e-4
HULL_MAX_VERTICES = 128
_HULL_CACHE = Path(os.environ.get("TETHER_CACHE", Path.home() / ".cache" / "tether")) / "hulls"


def simplified_hull_vertices(vertices: np.ndarray, tol: float = HULL_TOLERANCE_M,
                             max_vertices: int = HULL_MAX_VERTICES) -> tuple[np.ndarray, float]:
    """A subset of the convex hull's vertices whose hull is within ``tol`` (m) of the true hull.

    Returns (points, deviation): the largest distance (m) of a true-hull vertex outside the
    simplified hull. Grows the set from the extreme points, adding per iteration the worst
    outlier of each facet still violated (a batched quickhull). Mesh hulls of CAD parts have
    thousands of vertices (so101: up to 4880), which makes GJK ~5x slower for no safety gain.
    """
    hull = vertices[ConvexHull(vertices).vertices]
    if len(hull) <= 32:
        return hull, 0.0
    centre = hull.mean(0)
    idx = [int(np.argmin(hull[:, k])) for k in range(3)] + [int(np.argmax(hull[:, k])) for k in range(3)]
    idx += [int(i) for i in np.argsort(-np.linalg.norm(hull - centre, axis=1))[:4]]
    idx = list(dict.fromkeys(idx))
    while True:
        eq = ConvexHull(hull[idx]).equations
        outside = hull @ eq[:, :3].T + eq[:, 3]  # (points, facets): signed distance beyond each facet
        worst = outside.max(1)
        if worst.max() <= tol or len(idx) >= max_vertices:
            return hull[idx], max(float(worst.max()), 0.0)
        violated = outside.max(0) > tol
        cand = np.unique(np.argmax(np.where(outside > tol, outside, -np.inf), axis=0)[violated])
        cand = cand[np.argsort(-worst[cand])][:8]
        idx += [int(i) for i in cand if int(i) not in idx]


def convex_hull(mesh: coal.BVHModelBase) -> coal.ConvexBase:
    """The (simplified, inflated) convex hull of a mesh's vertices, in the mesh's frame.

    Computed with qhull from the vertices; cached on disk by vertex hash (plain .npy, no pickle).
    """
    vertices = np.ascontiguousarray(np.asarray(mesh.vertices(), dtype=float))
    key = hashlib.sha256(vertices.tobytes()).hexdigest()[:32]
    cache = _HULL_CACHE / f"{key}-{HULL_TOLERANCE_M:g}-{HULL_MAX_VERTICES}.npy"
    try:
        stored = np.load(cache, allow_pickle=False)
        points, radius = stored[:-1], float(stored[-1, 0])
    except (OSError, ValueError, IndexError):
        points, radius = simplified_hull_vertices(vertices)
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_suffix(f".{os.getpid()}.tmp.npy")
            np.save(tmp, np.vstack([points, [radius, 0.0, 0.0]]), allow_pickle=False)
            os.replace(tmp, cache)
        except OSError:
            pass  # a read-only home only costs the recomputation
    pts = coal.StdVec_Vec3s()
    for p in points:
        pts.append(p)
    hull = coal.Convex.convexHull(pts, False, "")
    if radius > 0:
        hull.setSweptSphereRadius(radius)
    return hull


@dataclass(frozen=True)
class CollisionPair:
    """A checked pair of collision geometries; ``name`` is ``link_a~link_b``."""

    index: int
    name: str
    link_a: str
    link_b: str
    geom_a: str
    geom_b: str
    joint_a: int  # Pinocchio joint carrying geometry a (0 = the fixed base)
    joint_b: int


@dataclass(frozen=True)
class PairDistance:
    """Distance (m, negative when penetrating) and world closest points of one pair."""

    pair: CollisionPair
    distance: float
    point_a: np.ndarray
    point_b: np.ndarray
    normal: np.ndarray  # unit vector from a towards b

    @property
    def name(self) -> str:
        return self.pair.name

    def as_dict(self) -> dict[str, object]:
        return {
            "pair": self.pair.name,
            "distance_m": float(self.distance),
            "point_a": [float(x) for x in self.point_a],
            "point_b": [float(x) for x in self.point_b],
        }


class SelfCollisionModel:
    """Distances between the robot's own links (see the module doc for which pairs are checked)."""

    def __init__(self, robot: Robot, pairs: list[CollisionPair] | None = None) -> None:
        self.robot = robot
        model = robot.model
        src = robot.geometry_model
        gm = pin.GeometryModel()
        for go in src.geometryObjects:
            geo = go.geometry
            if isinstance(geo, coal.BVHModelBase):
                geo = convex_hull(geo)
            obj = pin.GeometryObject(go.name, int(go.parentJoint), int(go.parentFrame), go.placement, geo)
            gm.addGeometryObject(obj)
        self.geometry_model = gm
        self.auto_disabled: list[str] = []
        if pairs is None:
            pairs = self._choose_pairs(robot, gm)
        for p in pairs:
            gm.addCollisionPair(pin.CollisionPair(gm.getGeometryId(p.geom_a), gm.getGeometryId(p.geom_b)))
        self.pairs: list[CollisionPair] = pairs
        self.geometry_data = pin.GeometryData(gm)
        for req in self.geometry_data.distanceRequests:
            req.enable_signed_distance = True
        self._data = model.createData()
        # References into GeometryData's result vector: reading min_distance through them is cheaper
        # than iterating distanceResults afresh, which builds a proxy per pair.
        self._results = [self.geometry_data.distanceResults[i] for i in range(len(pairs))]
        self.distances = np.full(len(pairs), math.inf)
        self._clearance: tuple[tuple[int, int], np.ndarray] | None = None

    @staticmethod
    def _link(model: pin.Model, go: pin.GeometryObject) -> str:
        return model.frames[int(go.parentFrame)].name

    def _choose_pairs(self, robot: Robot, gm: pin.GeometryModel) -> list[CollisionPair]:
        model = robot.model
        parents = model.parents
        disabled = robot.disabled_link_pairs
        objs = list(gm.geometryObjects)
        candidates: list[tuple[str, str, str, str, int, int]] = []
        for i in range(len(objs)):
            for k in range(i + 1, len(objs)):
                a, b = objs[i], objs[k]
                ja, jb = int(a.parentJoint), int(b.parentJoint)
                if ja == jb or parents[ja] == jb or parents[jb] == ja:
                    continue
                la, lb = self._link(model, a), self._link(model, b)
                if frozenset((la, lb)) in disabled:
                    continue
                candidates.append((la, lb, a.name, b.name, ja, jb))
        pairs = [CollisionPair(n, f"{c[0]}~{c[1]}", *c) for n, c in enumerate(candidates)]
        if robot.srdf_has_collision_info:
            return pairs
        # No collision info in the description: drop link pairs already in contact at home.
        trial = SelfCollisionModel(robot, pairs=pairs)
        d = trial.compute(robot.home)
        touching = {frozenset((p.link_a, p.link_b)) for p, x in zip(pairs, d, strict=True) if x <= 0.0}
        self.auto_disabled = sorted("~".join(sorted(s)) for s in touching)
        kept = [c for c in candidates if frozenset((c[0], c[1])) not in touching]
        return [CollisionPair(n, f"{c[0]}~{c[1]}", *c) for n, c in enumerate(kept)]

    def sampled_clearance(self, samples: int = 1000, seed: int = 0) -> np.ndarray:
        """Smallest distance (m) of each pair over random configurations within the limits.

        A pair that never comes closer than c (structurally close links, e.g. two wrist links on
        either side of a short one) cannot keep a clearance larger than c everywhere; the safety
        layer uses this to lower such a pair's required clearance. Negative: the pair can collide.
        Cached per model (deterministic for a seed).
        """
        key = (samples, seed)
        if self._clearance is not None and self._clearance[0] == key:
            return self._clearance[1]
        rng = np.random.default_rng(seed)
        out = np.full(len(self.pairs), np.inf)
        for _ in range(samples):
            out = np.minimum(out, self.compute(self.robot.random_configuration(rng)))
        self._clearance = (key, out)
        return out

    @property
    def link_pairs(self) -> set[frozenset[str]]:
        """The checked pairs, by link name."""
        return {frozenset((p.link_a, p.link_b)) for p in self.pairs}

    def compute(self, q: np.ndarray) -> np.ndarray:
        """Signed distances (m) of every pair at configuration q; also kept for :meth:`result`."""
        m, d, gm, gd = self.robot.model, self._data, self.geometry_model, self.geometry_data
        pin.forwardKinematics(m, d, q)
        pin.updateGeometryPlacements(m, d, gm, gd)
        if self.pairs:
            pin.computeDistances(gm, gd)
            self.distances = np.array([r.min_distance for r in self._results])
        return self.distances

    def result(self, index: int) -> PairDistance:
        """Closest points of pair ``index`` from the last :meth:`compute`."""
        r = self._results[index]
        pa, pb = np.array(r.getNearestPoint1()), np.array(r.getNearestPoint2())
        n = np.array(r.normal)
        norm = np.linalg.norm(n)
        n = n / norm if norm > 0 else n
        return PairDistance(self.pairs[index], float(r.min_distance), pa, pb, n)

    def nearest(self, q: np.ndarray, k: int = 1, max_distance: float = math.inf) -> list[PairDistance]:
        """The k nearest pairs at q (closest first), limited to those within ``max_distance`` (m)."""
        d = self.compute(q)
        if not len(d):
            return []
        k = min(k, len(d))
        idx = np.argpartition(d, k - 1)[:k] if k < len(d) else np.arange(len(d))
        idx = idx[np.argsort(d[idx])]
        return [self.result(int(i)) for i in idx if d[i] <= max_distance]

    def in_collision(self, q: np.ndarray) -> bool:
        d = self.compute(q)
        return bool(len(d) and d.min() <= 0.0)
