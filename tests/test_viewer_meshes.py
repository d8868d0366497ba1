"""The recordings' viewer meshes: each visual mesh file decimated to a triangle budget, close to the
file's surface, its parts' colours kept, logged once where rerun's URDF importer put the file.
Real meshes (example-robot-data's Panda COLLADA files), real .rrd files read back."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import trimesh  # a dependency of tether (the viewer meshes are decimated with it): no skip
from scipy.spatial import cKDTree
from test_recorder import PANDA_JOINTS, urdf_robot

from tether.robots.meshes import VIEWER_MESH_TRIANGLES, VIEWER_MIN_PART_TRIANGLES, viewer_mesh
from tether.runtime.recorder import Recorder
from tether.runtime.recording import read_recording


def _visual_files(robot) -> list[Path]:
    from tether.runtime.recorder import _absolute_mesh_urdf

    text, _, _ = _absolute_mesh_urdf(Path(robot.urdf_path), robot.package_dirs)
    files = {Path(m.get("filename")) for v in ET.fromstring(text).iter("visual") for m in v.iter("mesh")}
    return sorted(files)


def _surface_distances(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 3000) -> np.ndarray:
    """Distance from n points on a's surface to b's surface, to within b's sample spacing (dense samples)."""
    pts, _ = trimesh.sample.sample_surface(a, n, seed=1)
    dense, _ = trimesh.sample.sample_surface(b, 200_000, seed=2)
    return cKDTree(dense).query(pts)[0]


def test_panda_visual_meshes_are_decimated_to_the_budget_close_to_their_files() -> None:
    robot = urdf_robot("panda")
    files = _visual_files(robot)
    assert len(files) == 10  # link0-7, hand, finger (both fingers draw finger.dae)
    source = drawn = 0
    for path in files:
        m = viewer_mesh(path)
        loaded = trimesh.load(str(path), process=False)
        parts = [p for p in (loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]) if len(p.faces)]
        original = trimesh.util.concatenate(parts)
        assert m.source_triangles == len(original.faces)
        budget = VIEWER_MESH_TRIANGLES + VIEWER_MIN_PART_TRIANGLES * len(parts)  # a small part keeps its few
        assert len(m.triangles) <= max(m.source_triangles, budget)
        assert m.positions.dtype == np.float32 and m.triangles.dtype == np.uint32 and m.colors.dtype == np.uint8
        assert len(m.positions) == len(m.normals) == len(m.colors) and m.triangles.max() < len(m.positions)
        # every part's colour is drawn (the dark joint caps, the white shells)
        assert {tuple(c) for c in m.colors} == {tuple(int(x) for x in p.visual.material.main_color) for p in parts}
        decimated = trimesh.Trimesh(m.positions.astype(np.float64), m.triangles, process=False)
        diagonal = float(np.linalg.norm(original.extents))
        np.testing.assert_allclose(decimated.bounds, original.bounds, atol=0.02 * diagonal)
        # no part of the file's surface is far from the drawn one, nor the other way round
        for d in (_surface_distances(original, decimated), _surface_distances(decimated, original)):
            assert np.percentile(d, 99) < 0.025 * diagonal and d.max() < 0.04 * diagonal, (path.name, d.max())
        source += m.source_triangles
        drawn += len(m.triangles)
    assert source > 130_000 and drawn < source / 4


def test_a_recording_draws_the_decimated_meshes_where_the_files_were(tmp_path: Path) -> None:
    robot = urdf_robot("panda")
    sizes, assets = {}, {}
    for name, budget in (("files", None), ("viewer", VIEWER_MESH_TRIANGLES)):
        path = tmp_path / f"{name}.rrd"
        with Recorder(robot, rate_hz=100, path=path, mesh_triangles=budget) as rec:
            for k in range(5):
                q = np.full(len(PANDA_JOINTS), 0.1 * k)
                rec.append(k, k / 100, q, q, q, q, None, 0.0, None, None, {"policy": 1.0}, 0)
        data = read_recording(path)
        sizes[name], assets[name] = path.stat().st_size, data.assets
        assert rec.mesh_assets == rec.mesh_count == 20  # 11 visual + 9 collision meshes
        if budget is not None:
            assert data.info["mesh_triangle_budget"] == budget
            assert data.info["mesh_triangles_source"] > 130_000
            assert data.info["mesh_triangles_drawn"] < data.info["mesh_triangles_source"] / 4
    # the same mesh entities (their frames and poses are the importer's), the visual ones a fraction of the bytes
    assert assets["viewer"].keys() == assets["files"].keys()
    visual = [e for e in assets["files"] if "/visual_geometries/" in e]
    assert len(visual) == 11
    assert sum(assets["viewer"][e] for e in visual) < sum(assets["files"][e] for e in visual) / 5
    assert sizes["files"] - sizes["viewer"] > 5e6
