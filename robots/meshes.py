"""Meshes MuJoCo cannot read (COLLADA ``.dae`` and the other formats Pinocchio reads through assimp),
converted once into a cache so that the twin is built from the same geometry Pinocchio loads.

MuJoCo decodes STL, OBJ and MSH only. A URDF's other meshes are loaded with trimesh (pycollada for
``.dae``; Pinocchio's own reader, coal, where trimesh finds no triangles), flattened into one triangle
mesh in the file's own frame and units, and written as binary
STL under ``$TETHER_CACHE_DIR/meshes`` (default ``~/.cache/tether/meshes``), named by the SHA-256 of the
source file: a changed mesh gets a new entry, an unchanged one is never converted twice.
"""

from __future__ import annotations

import functools
import hashlib
import os
import xml.etree.ElementTree as ET
from pathlib import Path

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
    import numpy as np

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
