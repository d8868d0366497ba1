"""Meshes MuJoCo cannot read (COLLADA ``.dae`` and the other formats Pinocchio reads through assimp),
converted once into a cache so that the twin is built from the same geometry Pinocchio loads.

MuJoCo decodes STL, OBJ and MSH only. A URDF's other meshes are loaded with trimesh (pycollada for
``.dae``; Pinocchio's own reader, coal, where trimesh finds no triangles), flattened into one triangle
mesh in the file's own frame and units, and written as binary
STL under ``$TETHER_CACHE_DIR/meshes`` (default ``~/.cache/tether/meshes``), named by the SHA-256 of the
source file: a changed mesh gets a new entry, an unchanged one is never converted twice.

A recording draws each visual mesh file decimated (:func:`viewer_mesh`: quadric decimation to a
triangle budget per file, each part's material colour kept), cached the same way as ``.npz`` arrays.
"""

from __future__ import annotations

import functools
import hashlib
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import RobotDescriptionError

#: mesh suffixes MuJoCo's compiler decodes itself (compared lower-case)
MUJOCO_MESH_SUFFIXES = (".stl", ".obj", ".msh")


def cache_dir() -> Path:
    """Where converted meshes live (``TETHER_CACHE_DIR`` or ``XDG_CACHE_HOME``/tether, then ~/.cache/tether)."""
    root = os.environ.get("TETHER_CACHE_DIR")
    if root:
        return Path(root).expanduser() / "meshes"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "tether" / "meshes"


def mujoco_readable(mesh_path: str | Path) -> Path:
    """``mesh_path`` itself if MuJoCo reads it, else its cached STL conversion (made on first use)."""
    src = Path(mesh_path)
    if src.suffix.lower() in MUJOCO_MESH_SUFFIXES:
        return src
    st = src.stat()
    return _converted(str(src.resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4096)
def _converted(path: str, mtime_ns: int, size: int) -> Path:
    """The cached STL of one source file version (memoised: twins are built often, files rarely change)."""
    src = Path(path)
    digest = hashlib.sha256(src.read_bytes()).hexdigest()[:32]
    out = cache_dir() / f"{digest}.stl"
    if out.is_file():
        return out
    try:
        import trimesh
    except ImportError:
        raise RobotDescriptionError(str(src), "MuJoCo cannot read this mesh format and trimesh (which converts "
                                              "it) is not installed: pip install trimesh pycollada") from None
    try:
        mesh = trimesh.load(str(src), force="mesh", process=False)
    except Exception:  # trimesh raises whatever its format reader raises; Pinocchio's reader may still read it
        mesh = None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        mesh = _read_with_coal(src, trimesh)
    if mesh is None:
        raise RobotDescriptionError(str(src), "cannot convert this mesh for the MuJoCo twin: neither trimesh nor "
                                              "Pinocchio's mesh reader finds triangles in it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(mesh.export(file_type="stl"))
    tmp.replace(out)  # atomic: a concurrent build never reads half a file
    return out


def _read_with_coal(src: Path, trimesh: object) -> object | None:
    """The mesh as Pinocchio reads it (coal's assimp loader), for files trimesh reads no triangles from
    (a COLLADA scene whose nodes pycollada does not instantiate)."""
    try:
        import coal
    except ImportError:
        return None
    try:
        bvh = coal.MeshLoader().load(str(src), np.ones(3))
    except Exception:  # coal raises RuntimeError/ValueError from assimp
        return None
    if bvh.num_tris == 0:
        return None
    faces = np.array([[t[0], t[1], t[2]] for t in (bvh.tri_indices(i) for i in range(bvh.num_tris))])
    return trimesh.Trimesh(np.asarray(bvh.vertices()), faces, process=False)  # type: ignore[attr-defined]


def with_mujoco_meshes(urdf_xml: str) -> str:
    """The URDF XML with every mesh filename MuJoCo cannot decode pointing at its converted copy."""
    root = ET.fromstring(urdf_xml)
    changed = False
    for el in root.iter("mesh"):
        name = el.attrib.get("filename", "")
        if name and Path(name).suffix.lower() not in MUJOCO_MESH_SUFFIXES and Path(name).is_file():
            el.attrib["filename"] = str(mujoco_readable(name))
            changed = True
    return ET.tostring(root, encoding="unicode") if changed else urdf_xml


#: triangles per mesh file in a recording's 3D view: a viewer draws a link a few hundred pixels
#: across, and the CAD meshes' tens of thousands of triangles cost a software renderer every frame
VIEWER_MESH_TRIANGLES = 3000
#: a part (one material of a mesh file) keeps at least this many triangles, or all it has
VIEWER_MIN_PART_TRIANGLES = 32


@dataclass(frozen=True)
class ViewerMesh:
    """One mesh file as a recording draws it: decimated triangles in the file's frame and units, with
    each part's colour per vertex (RGBA bytes)."""

    positions: np.ndarray  # (n, 3) float32, m (the file's units)
    normals: np.ndarray  # (n, 3) float32
    triangles: np.ndarray  # (m, 3) uint32
    colors: np.ndarray  # (n, 4) uint8
    source_triangles: int


def viewer_mesh(mesh_path: str | Path, max_triangles: int = VIEWER_MESH_TRIANGLES) -> ViewerMesh:
    """``mesh_path`` decimated to about ``max_triangles`` (quadric decimation, fast-simplification through
    trimesh), its parts' colours kept; made once per file version and budget, cached as ``.npz``."""
    src = Path(mesh_path)
    st = src.stat()
    return _viewer_mesh(str(src.resolve()), st.st_mtime_ns, st.st_size, int(max_triangles))


@functools.lru_cache(maxsize=1024)
def _viewer_mesh(path: str, mtime_ns: int, size: int, max_triangles: int) -> ViewerMesh:
    src = Path(path)
    digest = hashlib.sha256(src.read_bytes()).hexdigest()[:32]
    out = cache_dir() / "viewer" / f"{digest}-{max_triangles}.npz"
    if out.is_file():
        with np.load(out, allow_pickle=False) as z:
            return ViewerMesh(z["positions"], z["normals"], z["triangles"], z["colors"], int(z["source_triangles"]))
    mesh = _decimated(src, max_triangles)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, positions=mesh.positions, normals=mesh.normals, triangles=mesh.triangles, colors=mesh.colors,
             source_triangles=mesh.source_triangles)
    tmp.replace(out)  # atomic: a concurrent recorder never reads half a file
    return mesh


def _decimated(src: Path, max_triangles: int) -> ViewerMesh:
    import trimesh

    try:
        loaded = trimesh.load(str(src), process=False)
    except Exception:  # trimesh raises whatever its format reader raises; Pinocchio's reader may still read it
        loaded = None
    # parts in the file's frame (a scene's node transforms applied), each with its material's colour
    parts = list(loaded.dump()) if isinstance(loaded, trimesh.Scene) else [loaded] if loaded is not None else []
    parts = [p for p in parts if isinstance(p, trimesh.Trimesh) and len(p.faces)]
    if not parts:
        coal_mesh = _read_with_coal(src, trimesh)
        if coal_mesh is None:
            raise RobotDescriptionError(str(src), "cannot draw this mesh: neither trimesh nor Pinocchio's mesh "
                                                  "reader finds triangles in it")
        parts = [coal_mesh]
    total = sum(len(p.faces) for p in parts)
    area = sum(float(p.area) for p in parts) or 1.0
    positions, normals, triangles, colors = [], [], [], []
    offset = 0
    for part in parts:
        color = _part_color(part)
        # a part's share of the budget: half by its triangles, half by its area (a large flat part
        # drawn with few triangles in the file still needs them where a curved one has many)
        share = 0.5 * (len(part.faces) / total + float(part.area) / area)
        target = max(VIEWER_MIN_PART_TRIANGLES, round(max_triangles * share))
        if len(part.faces) > target:
            part = part.copy()
            part.merge_vertices()  # COLLADA repeats a vertex per face: unmerged, decimation removes whole faces
            part = part.simplify_quadric_decimation(face_count=target)
        positions.append(np.asarray(part.vertices, dtype=np.float32))
        normals.append(np.asarray(part.vertex_normals, dtype=np.float32))
        triangles.append(np.asarray(part.faces, dtype=np.uint32) + offset)
        colors.append(np.broadcast_to(color, (len(part.vertices), 4)))
        offset += len(part.vertices)
    return ViewerMesh(np.concatenate(positions), np.concatenate(normals), np.concatenate(triangles),
                      np.ascontiguousarray(np.concatenate(colors), dtype=np.uint8), total)


def _part_color(part: object) -> np.ndarray:
    """The RGBA bytes a part is drawn in: its material's main colour, else its first face colour."""
    visual = getattr(part, "visual", None)
    material = getattr(visual, "material", None)
    main = getattr(material, "main_color", None)
    if main is None and getattr(visual, "kind", None) in ("face", "vertex"):
        main = np.asarray(visual.face_colors)[0]
    return np.asarray(main if main is not None else (200, 200, 200, 255), dtype=np.uint8)[:4]
