"""One Rerun recording per run: the robot in 3D, per-tick series in column batches, events, a blueprint.

Why the design is what it is (rerun-sdk 0.41):

- ``rr.log`` per tick costs more than a 1 kHz period allows, so ticks go into preallocated numpy
  buffers and are sent with ``send_columns``, one call per entity and batch. A call costs about the
  same whatever its length or width (2000 rows of one joint's q or of all 7), so the number of
  entities is what counts.
  Hence one entity per quantity with a named series per joint (``/joints/q`` ...), one for the stage
  times (``/timing``), one per constraint kind for the activity (``/safety/active/position`` ...),
  sent as its changes only: a steady-state Panda batch is about twenty calls (one entity per joint
  and quantity and per constraint would be several times as many). Spread
  it over the loop's slack time with ``deferred_send=True`` + :meth:`Recorder.service`. A batch is
  8 s of ticks for a file, at most 4000 (``FILE_BATCH_S``, ``FILE_BATCH_TICKS``), 1000 ticks for a
  live viewer (it shows a batch once sent). Longer batches cost less per tick (`tether bench loop`
  measures the logging overhead), but a native crash or SIGKILL loses what is not sent
  yet (a signal or an exception flushes it), and a slack-time send of a longer batch takes longer:
  4000 rows is what the real-time loop at 1 kHz sends within its overrun goal.
- The robot comes from rerun's own URDF importer (``rr.urdf.UrdfTree``, the one behind
  ``log_file_from_path``). It resolves ``package://`` only through ``ROS_PACKAGE_PATH`` as
  ``root/<pkg>/<rest>``, so the URDF is rewritten with absolute mesh paths first (same resolution
  rules as ``tether.robots``, no process-wide env change). The importer logs geometry under
  ``/robot/<urdf name>/{visual,collision}_geometries/<link>/...`` with ``CoordinateFrame`` = link name,
  and (unless disabled) every joint at q = 0 as static rows on ``/tf_static``. We disable those and log
  each joint ourselves on ``/transforms/<joint>`` (``Transform3D`` with ``parent_frame`` = parent link,
  ``child_frame`` = child link): static for fixed/locked joints, temporal for moving ones, so no frame
  has two sources and nothing static shadows a temporal transform. Each visual mesh file the importer
  embeds is replaced by a ``Mesh3D`` of it decimated for viewing (``mesh_triangles`` per file), at the
  importer's entity: CAD meshes are most of a file's bytes and of a viewer's work per frame.
- The layout (:mod:`tether.runtime.layouts`) is sent twice: with the sinks (every constraint kind,
  the camera on the home posture: what a live viewer or a file cut off before close shows) and at
  close, built from the run (only the constraints that acted, the camera on where the arm went), with
  the limit lines and the summary document. The per-batch bookkeeping for it runs in the send jobs,
  in pieces, never in ``append``. ``log_bytes_per_tick`` is the file's growth past its static part
  (meshes, run info, first layout) per tick, measured before the closing layout is written.
- Analytics: 0.41 has no ``RERUN_ANALYTICS=0``. The viewer *and* the CLI (even ``rerun rrd verify``)
  read ``$XDG_CONFIG_HOME/rerun/analytics.json``; when it is missing they print a disclaimer and write it
  with ``analytics_enabled: true`` (the ``CI`` env var stops sending but the file is still written).
  Only ``FORCE_RERUN_ANALYTICS`` is read from the environment (to force it on). The SDK in this process
  (file sink, gRPC client) does not touch analytics. So every ``rerun`` process tether starts gets
  :func:`rerun_env`: ``XDG_CONFIG_HOME`` pointing at a tether-owned directory whose analytics.json says
  disabled. The user's own config is never read or written.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import importlib.metadata
import importlib.util
import json
import logging
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import uuid
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlparse

import numba
import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from tether.robots.meshes import VIEWER_MESH_TRIANGLES

from .tick import STAGES  # the tick defines its stages and their order

log = logging.getLogger(__name__)

APPLICATION_ID = "tether"
#: rows of a batch per slack-time piece of the closing summary's bookkeeping
NOTE_ROWS = 1000
#: ticks per column batch with a live viewer, and seconds of ticks per batch for a file only
LIVE_BATCH_TICKS = 1000
FILE_BATCH_S = 8.0
FILE_BATCH_TICKS = 4000
LOOPBACK_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})
DEFAULT_STOP_STATES: tuple[str, ...] = ("running", "stopping", "stopped")

# Entity roots (readers in recording.py use the same helpers).
ROBOT_ROOT = "robot"
EVENTS_ENTITY = "/events"
RUN_INFO_ENTITY = "/meta/run_info"
REGISTRY_ENTITY = "/meta/registry"

# Stop events are text log lines in this exact form, so the summary can be rebuilt from the recording.
_STOP_FORMAT = "stop category={category}{cause}: {reason}"
#: groups: category, cause (None in recordings written before causes were logged), reason
STOP_EVENT_RE = re.compile(r"^stop category=(\d+)(?: cause=([\w-]+))?: (.*)$", re.DOTALL)
#: stop causes that are the run's own doing (its end, an interrupt), not a problem: logged as INFO
ORDINARY_STOP_CAUSES = frozenset({"user"})
#: events of a constraint's first activity in a run (the rest of its activity is in /safety/active/<kind>)
FIRST_ACTIVE_PREFIX = "constraint first active"
VIOLATION_PREFIX = "violation"
OVERRUN_PREFIX = "overrun"
# past MAX_EVENTS_PER_KIND events of a kind the loop logs one line with the count of the rest
_UNLOGGED_FORMAT = "{n} more {kind} events not logged one by one"
UNLOGGED_EVENTS_RE = re.compile(r"^(\d+) more (\w+) events not logged one by one$")


def format_unlogged_events(n: int, kind: str) -> str:
    """The event line that counts ``n`` events of ``kind`` not logged one by one."""
    return _UNLOGGED_FORMAT.format(n=n, kind=kind)

_PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
]


class RobotDescription(Protocol):
    """What the recorder needs from a robot (``tether.robots.Robot`` has it)."""

    urdf_path: Path
    package_dirs: list[Path]
    joint_names: list[str]
    locked_joints: dict[str, float]
    name: str


# --------------------------------------------------------------------------- entity paths


def entity_path(*parts: str) -> str:
    """An absolute entity path from unescaped parts (``:``, ``~``, spaces are escaped by rerun)."""
    return "/" + "/".join(rr.escape_entity_path_part(str(p)) for p in parts)


#: the per-joint series: one entity per quantity, one scalar per joint in each row (in the
#: recording's ``joint_names`` order, each a named series in the viewer)
JOINT_QUANTITIES: tuple[str, ...] = ("q", "dq", "tau_cmd", "tau_safe")


def joint_series_entity(quantity: str) -> str:
    """``q`` -> ``/joints/q``: every joint's q per tick (a Scalars row of ``len(joint_names)``)."""
    return entity_path("joints", quantity)


def constraint_kind(name: str) -> str:
    """``position:panda_joint4:upper`` -> ``position``: a recording's activity series go by kind."""
    return name.split(":", 1)[0]


def constraint_activity_entity(kind: str) -> str:
    """``position`` -> ``/safety/active/position``: 1.0 (active) / 0.0 per constraint of that kind in
    each row, in the recording's ``constraint_names`` order, a row only where one of them changed."""
    return entity_path("safety", "active", kind)


#: the loop's stage times per tick (us): a Scalars row of the recording's ``stages`` and ``total``
TIMING_ENTITY = "/timing"


def transform_entity(joint: str) -> str:
    return entity_path("transforms", joint)


SAFETY_SERIES = {
    "intervention_norm": entity_path("safety", "intervention_norm"),
    "nearest_distance": entity_path("safety", "nearest_distance"),
    "nearest_pair": entity_path("safety", "nearest_pair"),
    "stop_state": entity_path("safety", "stop_state"),
}


def format_stop_event(category: int, reason: str, cause: str | None = None) -> str:
    return _STOP_FORMAT.format(category=int(category), cause=f" cause={cause}" if cause else "", reason=reason)


def stop_event_level(category: int, cause: str | None) -> str:
    """INFO for a stop the run asked for (its end, an interrupt), ERROR for category 0 (torque off at
    once) or a fault, WARN for any other stop (infeasible, watchdog, an invalid command or state)."""
    if cause in ORDINARY_STOP_CAUSES:
        return "INFO"
    return "ERROR" if int(category) == 0 or cause == "fault" else "WARN"


# --------------------------------------------------------------------------- rerun processes


def _tether_version() -> str:
    try:
        return importlib.metadata.version("tether")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _analytics_config_home() -> Path:
    """A tether-owned XDG_CONFIG_HOME holding ``rerun/analytics.json`` with analytics disabled."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    candidates = [cache / "tether" / "rerun-config", Path(tempfile.gettempdir()) / f"tether-rerun-{os.getuid()}"]
    for home in candidates:
        cfg = home / "rerun" / "analytics.json"
        try:
            if not cfg.is_file() or json.loads(cfg.read_text()).get("analytics_enabled") is not False:
                cfg.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
                # Every field rerun's serde struct requires; the data dir is never created when disabled.
                body = {"analytics_enabled": False, "analytics_id": "tether-disabled", "metadata": {},
                        "config_file_path": str(cfg), "data_dir_path": str(home / "rerun" / "analytics-data")}
                tmp = cfg.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_text(json.dumps(body))
                tmp.replace(cfg)
            return home
        except (OSError, ValueError):
            continue
    raise OSError("no writable directory for tether's rerun analytics config")


def rerun_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for a ``rerun`` child process (viewer or CLI) with analytics off.

    On Linux rerun's config dir follows ``XDG_CONFIG_HOME``: point it at tether's own directory.
    Elsewhere (macOS/Windows ignore XDG) fall back to ``CI=1``, which at least stops sending.
    """
    env = dict(os.environ if base is None else base)
    env.pop("FORCE_RERUN_ANALYTICS", None)
    env["RERUN_APP_ONLY"] = "true"  # what rr.spawn sets: the viewer skips its SDK-side opt-in
    if sys.platform.startswith("linux") or "bsd" in sys.platform:
        env["XDG_CONFIG_HOME"] = str(_analytics_config_home())
    else:
        env["CI"] = env.get("CI") or "1"
    return env


def rerun_executable() -> list[str]:
    """The ``rerun`` CLI shipped in the rerun-sdk wheel (not whatever is first on PATH)."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.submodule_search_locations:
        for loc in spec.submodule_search_locations:
            exe = Path(loc) / ("rerun.exe" if os.name == "nt" else "rerun")
            if exe.is_file() and os.access(exe, os.X_OK):
                return [str(exe)]
    found = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def check_loopback_url(url: str) -> str:
    """Reject viewer URLs that are not on this machine (tether never streams off-host)."""
    parsed = urlparse(url)
    if parsed.scheme not in ("rerun", "rerun+http", "rerun+https"):
        raise ValueError(f"viewer url must be rerun+http://127.0.0.1:PORT/proxy, got {url!r}")
    if parsed.hostname not in LOOPBACK_HOSTS:
        raise ValueError(f"viewer url must point at 127.0.0.1 (loopback only), got host {parsed.hostname!r}")
    return url


def _port_open(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def spawn_viewer(port: int = 9876, *, memory_limit: str = "75%", wait_s: float = 10.0) -> str:
    """Start a native viewer bound to 127.0.0.1 (rr.spawn binds 0.0.0.0) and return its proxy URL.

    An already listening viewer on ``port`` is reused, as ``rr.spawn`` does.
    """
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _port_open(port):
        return url
    cmd = [*rerun_executable(), "--port", str(port), "--bind", "127.0.0.1", "--memory-limit", memory_limit,
           "--expect-data-soon"]
    # Own session: a Ctrl-C meant for the controller must not take the viewer down. Its stderr goes
    # to a file, not a pipe: a long-lived viewer would block on a full pipe nobody reads.
    with tempfile.TemporaryFile() as errlog:
        proc = subprocess.Popen(cmd, env=rerun_env(), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=errlog, start_new_session=True)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:  # e.g. no display: say why instead of waiting out the timeout
                errlog.seek(0)
                text = re.sub(r"\x1b\[[0-9;]*m", "", errlog.read().decode(errors="replace"))
                lines = text.strip().splitlines()
                errors = [ln for ln in lines if "ERROR" in ln or "panicked" in ln or "rror:" in ln] or lines
                raise RuntimeError(f"rerun viewer exited with code {proc.returncode}: {' | '.join(errors[-2:])}")
            if _port_open(port):
                return url
            time.sleep(0.05)
        proc.terminate()  # ours, and it never became usable
    raise RuntimeError(f"rerun viewer did not start listening on 127.0.0.1:{port} within {wait_s:.0f} s")


# --------------------------------------------------------------------------- URDF


def _resolve_mesh(uri: str, urdf_dir: Path, package_dirs: Sequence[Path]) -> Path | None:
    """Same rules as tether.robots: ``root/<pkg>/<rest>``, or ``root/<rest>`` when root is the package."""
    if uri.startswith("package://"):
        pkg, _, sub = uri[len("package://"):].partition("/")
        roots = list(package_dirs) + [Path(p) for p in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if p]
        for d in roots:
            for cand in (d / pkg / sub, d / sub if d.name == pkg else None):
                if cand is not None and cand.is_file():
                    return cand.resolve()
        return None
    p = Path(uri[len("file://"):] if uri.startswith("file://") else uri)
    p = p if p.is_absolute() else urdf_dir / p
    return p.resolve() if p.is_file() else None


def _absolute_mesh_urdf(urdf_path: Path, package_dirs: Sequence[Path]) -> tuple[str, int, list[str]]:
    """The URDF text with every mesh filename made absolute; also the mesh count and unresolved URIs."""
    tree = ET.parse(urdf_path)
    n, missing = 0, []
    for mesh in tree.getroot().iter("mesh"):
        uri = mesh.get("filename")
        if not uri:
            continue
        n += 1
        found = _resolve_mesh(uri, urdf_path.parent, package_dirs)
        if found is None:
            missing.append(uri)
        else:
            mesh.set("filename", str(found))
    return ET.tostring(tree.getroot(), encoding="unicode"), n, missing


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions, broadcasting over leading axes."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class _MovingJoint:
    """A joint whose transform follows a controlled joint; vectorised FK of its origin * motion."""

    def __init__(self, joint: rr.urdf.UrdfJoint, source: int, multiplier: float, offset: float) -> None:
        self.name = joint.name
        self.source, self.multiplier, self.offset = source, multiplier, offset
        self.prismatic = joint.joint_type == "prismatic"
        zero = joint.compute_transform(0.0, clamp=False)  # origin pose, in rerun's own rpy convention
        self.q0 = np.asarray(zero.quaternion.as_arrow_array().to_pylist()[0], dtype=np.float64)
        self.t0 = np.asarray(zero.translation.as_arrow_array().to_pylist()[0], dtype=np.float64)
        axis = np.asarray(joint.axis, dtype=np.float64)
        self.axis = axis / (np.linalg.norm(axis) or 1.0)
        self.r0_axis = _quat_to_matrix(self.q0) @ self.axis
        self.parent, self.child = joint.parent_link, joint.child_link
        # q0 * (axis sin(v/2), cos(v/2)) = sin(v/2) * (q0 * (axis, 0)) + cos(v/2) * q0: two constants.
        self.q_axis = _quat_mul(self.q0, np.append(self.axis, 0.0))
        self._frames: dict[int, tuple[pa.Array, pa.Array]] = {}

    def poses(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(translations (n, 3), quaternions xyzw (n, 4)) for joint values (rad or m)."""
        n = len(values)
        if self.prismatic:
            return self.t0 + np.outer(values, self.r0_axis), np.broadcast_to(self.q0, (n, 4))
        half = 0.5 * values
        return np.broadcast_to(self.t0, (n, 3)), np.outer(np.sin(half), self.q_axis) + np.outer(np.cos(half), self.q0)

    def frames(self, n: int) -> tuple[pa.Array, pa.Array]:
        """(parent_frame, child_frame) columns of n rows (cached: n is the same batch after batch)."""
        if n not in self._frames:
            self._frames[n] = (pa.array([self.parent] * n, pa.utf8()), pa.array([self.child] * n, pa.utf8()))
        return self._frames[n]


# --------------------------------------------------------------------------- column helpers


class _ArrowBatch:
    """Minimal ``rr.ComponentBatchLike`` over a ready pyarrow array (skips the archetype converters,
    which cost more than the send itself per Scalars column)."""

    __slots__ = ("_array", "_descriptor")

    def __init__(self, array: pa.Array, descriptor: rr.ComponentDescriptor) -> None:
        self._array, self._descriptor = array, descriptor

    def as_arrow_array(self) -> pa.Array:
        return self._array

    def component_descriptor(self) -> rr.ComponentDescriptor:
        return self._descriptor


_SCALARS = rr.Scalars.descriptor_scalars()
_T_TRANSLATION = rr.Transform3D.descriptor_translation()
_T_QUATERNION = rr.Transform3D.descriptor_quaternion()
_T_PARENT = rr.Transform3D.descriptor_parent_frame()
_T_CHILD = rr.Transform3D.descriptor_child_frame()


def _time_columns(ticks: Sequence[int] | np.ndarray, sim_s: Sequence[float] | np.ndarray) -> list[rr.TimeColumn]:
    """The two timelines: ``tick`` (sequence; the buffers hold it as a float, exact below 2^53) and
    ``sim_time`` (duration; float seconds -> ns)."""
    return [rr.TimeColumn("tick", sequence=np.asarray(ticks, dtype=np.int64)),
            rr.TimeColumn("sim_time", duration=sim_s)]


def _scalar_column(values: pa.Array, offsets: np.ndarray) -> rr.ComponentColumn:
    """Scalars, row r being ``values[offsets[r]:offsets[r + 1]]``."""
    return rr.ComponentColumn(_SCALARS, _ArrowBatch(values, _SCALARS), offsets=offsets)


def _scalar_rows(values: np.ndarray, unit_offsets: np.ndarray) -> rr.ComponentColumn:
    """A Scalars column of ``values``: (rows,) one value per row, or (rows, k) k values per row (k
    named series); ``unit_offsets``: 0, 1, 2, ... (at least rows + 1 of them)."""
    k = 1 if values.ndim == 1 else values.shape[1]
    offsets = unit_offsets[: values.shape[0] + 1]
    return _scalar_column(pa.array(values.ravel()), offsets if k == 1 else offsets * np.int32(k))


class _Buffers:
    """One preallocated batch of ticks: a tick is one contiguous float64 row (tick, sim_time, q, dq,
    tau_cmd, tau_safe, the 4 safety values, the stage times and their total), written by one
    compiled call (:func:`_write_tick`), plus its row of constraint activity. The named fields are
    column views of ``rows``."""

    def __init__(self, capacity: int, n_joints: int, n_constraints: int, n_stages: int) -> None:
        self.n = 0
        self.row0 = 0  # run-wide index of row 0 (transform decimation stays aligned across batches)
        nj = n_joints
        self.rows = np.zeros((capacity, 2 + 4 * nj + 4 + n_stages + 1))
        self.tick = self.rows[:, 0]
        self.sim = self.rows[:, 1]
        self.q, self.dq, self.tau_cmd, self.tau_safe = (self.rows[:, 2 + k * nj: 2 + (k + 1) * nj] for k in range(4))
        # intervention_norm, nearest_distance, nearest_pair, stop_state
        self.safety = self.rows[:, 2 + 4 * nj: 6 + 4 * nj]
        self.stage = self.rows[:, 6 + 4 * nj:]  # stages..., total
        self.active = np.zeros((capacity, n_constraints), dtype=bool)


@numba.njit(cache=True, nogil=True)
def _write_tick(rows: np.ndarray, active: np.ndarray, i: int, tick: float, sim_s: float, q: np.ndarray,
                dq: np.ndarray, tau_cmd: np.ndarray, tau_safe: np.ndarray, mask: np.ndarray, norm: float,
                dist: float, pair: float, state: float, stages: tuple) -> bool:  # type: ignore[type-arg]
    """Row ``i`` of a batch (the layout of :class:`_Buffers`) in one call (a dozen numpy
    assignments would cost several times more). False (nothing written) where a length does not fit: a
    vector of another length than q, a mask of another length than the batch's, or stage times
    other than one per stage, optionally with their total.

    Compiled only for the types :meth:`Recorder._warm_append` gives it (then compilation is
    off: see there), so the types need no check in Python: any other raises TypeError."""
    nj = q.shape[0]
    n_stage = rows.shape[1] - 6 - 4 * nj  # the stages and their total
    if (i >= rows.shape[0] or dq.shape[0] != nj or tau_cmd.shape[0] != nj or tau_safe.shape[0] != nj
            or not n_stage - 1 <= len(stages) <= n_stage or mask.shape[0] != active.shape[1]):
        return False
    r = rows[i]
    r[0] = tick
    r[1] = sim_s
    for j in range(nj):
        r[2 + j] = q[j]
        r[2 + nj + j] = dq[j]
        r[2 + 2 * nj + j] = tau_cmd[j]
        r[2 + 3 * nj + j] = tau_safe[j]
    o = 2 + 4 * nj
    r[o] = norm
    r[o + 1] = dist
    r[o + 2] = pair
    r[o + 3] = state
    o += 4
    for j in range(n_stage):
        r[o + j] = stages[j] if j < len(stages) else np.nan
    for j in range(active.shape[1]):
        active[i, j] = mask[j]
    return True


@numba.njit(cache=True, nogil=True)
def _activity_stats(active: np.ndarray, lo: int, hi: int, counts: np.ndarray, first_row: np.ndarray) -> int:
    """One pass over rows ``lo:hi`` of a batch's activity: adds each constraint's active rows to
    ``counts``, sets ``first_row`` (-1: not active in these rows) and returns the rows with any
    constraint active."""
    nc = active.shape[1]
    first_row[:] = -1
    rows_any = 0
    for i in range(lo, hi):
        row_any = False
        for j in range(nc):
            if active[i, j]:
                counts[j] += 1
                row_any = True
                if first_row[j] < 0:
                    first_row[j] = i
        if row_any:
            rows_any += 1
    return rows_any


# --------------------------------------------------------------------------- recorder


class Recorder:
    """Records one run to Rerun. Not thread-safe: call it from the control loop's thread.

    ``append`` only copies into preallocated buffers (a few us). Every ``capacity`` ticks the batch is
    sent with ``send_columns``: at once (``deferred_send=False``), or, with ``deferred_send=True``, a
    second buffer takes the next ticks while the full one is sent piecewise by :meth:`service` in the
    loop's slack time; if it fills before those sends are done, a spare buffer (at most
    ``max_batches`` in all) takes the ticks, and only past that is the backlog sent at once
    (``inline_drains`` counts it), so nothing is lost and the tick is not stalled by a slow send.
    ``close`` sends what is left and finalises the file; it is idempotent. ``capacity`` (ticks per
    batch) defaults to ``LIVE_BATCH_TICKS`` with a viewer and ``FILE_BATCH_S`` seconds of ticks, at
    most ``FILE_BATCH_TICKS``, for a file only (a send costs about the same for 1000 rows or 4000).
    """

    def __init__(
        self,
        robot: RobotDescription,
        *,
        rate_hz: float,
        constraint_names: Sequence[str] = (),
        path: str | Path | None = None,
        capacity: int | None = None,
        transform_rate_hz: float = 50.0,
        spawn: bool = False,
        connect_url: str | None = None,
        viewer_port: int = 9876,
        recording_id: str | None = None,
        run_info: Mapping[str, Any] | None = None,
        stages: Sequence[str] = STAGES,
        deferred_send: bool = False,
        log_robot: bool = True,
        max_batches: int = 8,
        mesh_triangles: int | None = VIEWER_MESH_TRIANGLES,
    ) -> None:
        if rate_hz <= 0 or not math.isfinite(rate_hz):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if capacity is None:
            # Each send costs about the same whatever its length (one Rerun chunk per entity and
            # batch), so a tick's share falls with the batch's length. A viewer shows a batch once it
            # is sent, so a live one gets ~1 s batches.
            live = spawn or connect_url is not None
            capacity = LIVE_BATCH_TICKS if live else max(LIVE_BATCH_TICKS,
                                                          min(FILE_BATCH_TICKS, round(FILE_BATCH_S * rate_hz)))
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if len(set(constraint_names)) != len(constraint_names):
            raise ValueError("constraint names must be unique")
        if path is None and not spawn and connect_url is None:
            raise ValueError("Recorder needs a path (.rrd), spawn=True or a connect_url")
        self.robot_name = str(robot.name)
        self.joint_names = [str(j) for j in robot.joint_names]
        self.locked_joints = {str(k): float(v) for k, v in dict(robot.locked_joints).items()}
        self.constraint_names = [str(c) for c in constraint_names]
        self.stages = tuple(stages)
        self.rate_hz = float(rate_hz)
        self.capacity = int(capacity)
        self.path = Path(path) if path is not None else None
        self.recording_id = recording_id or str(uuid.uuid4())
        self.deferred_send = bool(deferred_send)
        self.mesh_triangles = None if mesh_triangles is None else int(mesh_triangles)
        self._decimation = max(1, round(self.rate_hz / transform_rate_hz)) if transform_rate_hz > 0 else 0
        self._closed = False
        self._dropped = 0
        self._rows_total = 0
        self._jobs: deque[Callable[[], None]] = deque()
        self._unit_offsets = np.arange(self.capacity + 1, dtype=np.int32)
        nj, nc = len(self.joint_names), len(self.constraint_names)
        self._shape = (self.capacity, nj, nc, len(self.stages))
        self._buffers = [_Buffers(*self._shape) for _ in range(2 if deferred_send else 1)]
        self._active = self._buffers[0]
        self._free: deque[_Buffers] = deque(self._buffers[1:])  # neither filling nor waiting to be sent
        self.max_batches = max(2, int(max_batches))
        self.inline_drains = 0  # full batches that had to send the backlog at once (no spare buffer)
        self._stage_index = {s: i for i, s in enumerate(self.stages)}
        # entity paths of the per-tick series (escaped once, not every batch)
        self._joint_entities = [joint_series_entity(q) for q in JOINT_QUANTITIES]
        kinds: dict[str, list[int]] = {}
        for i, c in enumerate(self.constraint_names):
            kinds.setdefault(constraint_kind(c), []).append(i)
        self._activity_groups = [(constraint_activity_entity(kind), np.array(cols)) for kind, cols in kinds.items()]
        self._stage_index["total"] = len(self.stages)
        self._stage_lengths = (len(self.stages), len(self.stages) + 1)
        self._no_mask = np.zeros(nc, dtype=bool)
        self._loop_types = True  # the appends so far came as the types the row writer is compiled for
        self._warm_append()
        # Names that arrive as strings per tick are stored as small integer codes (cheap dict lookup).
        self.pair_names = [c.split(":", 1)[1] for c in self.constraint_names if c.startswith("collision:")]
        self._pair_codes: dict[Any, int] = {None: -1}
        for i, p in enumerate(self.pair_names):
            self._pair_codes[p] = i
            self._pair_codes[f"collision:{p}"] = i
        self.stop_state_names: dict[int, str] = {}  # only names actually seen: raw int codes stay unnamed
        self._stop_codes: dict[Any, int] = {}
        self._registry_dirty = False
        self.viewer_url: str | None = None
        self.mesh_count = 0
        self.mesh_assets = 0
        self._viewer_meshes: list[tuple[str, rr.Mesh3D]] = []  # (entity, decimated visual), logged once
        self.mesh_triangles_drawn = 0  # triangles of the visual meshes as logged (decimated or not)
        self.mesh_triangles_source = 0  # the same meshes' triangles in their files
        self.missing_meshes: list[str] = []
        self.urdf_robot_name: str | None = None
        self._moving: list[_MovingJoint] = []
        self._last_active = np.full(len(self.constraint_names), -1, dtype=np.int8)  # -1: nothing sent yet
        self._robot_chunks: list[rr.chunk.Chunk] = []
        # What the closing layout and summary need, gathered batch by batch in the send jobs
        self.kind = str((run_info or {}).get("kind", "deploy"))
        self._robot = robot
        self._run_info = dict(run_info or {})
        self._ever_active = np.zeros(nc, dtype=bool)
        self._active_ticks = np.zeros(nc, dtype=np.int64)
        self._first_active_tick = np.full(nc, -1, dtype=np.int64)
        self._first_row = np.full(nc, -1, dtype=np.int64)
        # compiled (or loaded from numba's cache) now, not in the first batch's slack-time send
        _activity_stats(np.zeros((1, nc), dtype=bool), 0, 1, np.zeros(nc, dtype=np.int64), self._first_row)
        self._postures: list[np.ndarray] = []  # a few rows of q per batch: the 3D view's bounding box
        self._stops: list[dict[str, Any]] = []
        self._intervention_ticks = 0
        self._constraint_ticks = 0
        self._min_distance: tuple[float, int, int] | None = None  # (m, tick, pair code)
        self._tick_span: list[float] = []  # first tick, first sim time, last tick, last sim time
        self._static_bytes: int | None = None
        self.log_bytes_per_tick: float | None = None  # file growth per tick past the static part (close)
        self.camera: Any = None  # the 3D view's camera of the closing layout (layouts.Camera)

        self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
        # Everything that can reject the arguments runs before the file or viewer is opened.
        static_joints: list[tuple[rr.urdf.UrdfJoint, float]] = []
        if log_robot:
            tree = self._load_urdf(Path(robot.urdf_path), [Path(p) for p in robot.package_dirs])
            static_joints = self._classify_joints(tree)
        self.blueprint = self._blueprint()
        self._open_sinks(spawn, connect_url, viewer_port)
        with contextlib.suppress(Exception):  # a display name only
            self._rec.send_recording_name(f"{self.robot_name} @ {self.rate_hz:g} Hz")
        self._log_static(robot, static_joints, run_info or {})
        if self.path is not None:  # the robot's meshes and the run info: what each tick's bytes add to
            self._rec.flush(timeout_sec=10.0)
            with contextlib.suppress(OSError):
                self._static_bytes = self.path.stat().st_size
        # the first time columns and scalar column of a process cost rerun / pyarrow's set-up: here,
        # not in the first batch's sends in the loop's slack (a stall of several periods)
        _scalar_column(pa.array(np.zeros(1)), self._unit_offsets[:2])
        _time_columns(np.zeros(1, dtype=np.int64), np.zeros(1))

    # ------------------------------------------------------------------ setup
    def _open_sinks(self, spawn: bool, connect_url: str | None, viewer_port: int) -> None:
        url = check_loopback_url(connect_url) if connect_url is not None else None
        if spawn and url is None:
            url = spawn_viewer(viewer_port)
        try:
            if self.path is not None:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            if self.path is not None and url is not None:
                self._rec.set_sinks(rr.FileSink(self.path), rr.GrpcSink(url), default_blueprint=self.blueprint)
            elif self.path is not None:
                self._rec.save(self.path, default_blueprint=self.blueprint)
            else:
                self._rec.connect_grpc(url, default_blueprint=self.blueprint)
        except (OSError, RuntimeError) as exc:
            raise OSError(f"cannot write the recording to {self.path}: {exc}") from None
        self.viewer_url = url

    def _load_urdf(self, urdf_path: Path, package_dirs: list[Path]) -> rr.urdf.UrdfTree:
        text, self.mesh_count, self.missing_meshes = _absolute_mesh_urdf(urdf_path, package_dirs)
        if self.missing_meshes:
            log.warning("%d mesh(es) of %s not found under %s: %s", len(self.missing_meshes), urdf_path.name,
                        [str(p) for p in package_dirs], self.missing_meshes[:3])
        with tempfile.TemporaryDirectory(prefix="tether-urdf-") as tmp:
            resolved = Path(tmp) / urdf_path.name
            resolved.write_text(text)
            tree = rr.urdf.UrdfTree.from_file_path(resolved, entity_path_prefix=ROBOT_ROOT)
            # Geometry only; joint transforms are ours (see module docstring). Meshes are read while
            # streaming, so collect before the temporary file goes away.
            self._robot_chunks = tree.stream(include_joint_transforms=False).to_chunks()
        if self.mesh_triangles is not None:
            self._robot_chunks = self._decimate_visuals(self._robot_chunks, text)
        self.mesh_assets = len(self._viewer_meshes) + sum(
            1 for c in self._robot_chunks if "Asset3D:blob" in c.to_record_batch().schema.names)
        self.urdf_robot_name = tree.name
        return tree

    def _decimate_visuals(self, chunks: list[rr.chunk.Chunk], urdf_text: str) -> list[rr.chunk.Chunk]:
        """The importer's chunks less each visual mesh file (an ``Asset3D`` of the file's bytes), which goes
        to ``_viewer_meshes`` as a ``Mesh3D`` of it decimated to ``mesh_triangles``
        (:func:`tether.robots.meshes.viewer_mesh`): drawn alike, a fraction of the bytes and of a
        viewer's work per frame. A file it cannot read is kept as it is."""
        from tether.robots.meshes import viewer_mesh

        by_digest: dict[str, Path] = {}  # the importer embeds each file's bytes: find its file by them
        for visual in ET.fromstring(urdf_text).iter("visual"):
            for mesh in visual.iter("mesh"):
                path = Path(mesh.get("filename", ""))
                if path.is_file():
                    by_digest.setdefault(hashlib.sha256(path.read_bytes()).hexdigest(), path)
        out = []
        for chunk in chunks:
            rb = chunk.to_record_batch()
            path = None
            if "/visual_geometries/" in chunk.entity_path and "Asset3D:blob" in rb.schema.names and rb.num_rows == 1:
                blob = np.asarray(rb.column("Asset3D:blob").flatten().flatten())
                path = by_digest.get(hashlib.sha256(blob.tobytes()).hexdigest())
            if path is None:
                out.append(chunk)
                continue
            try:
                m = viewer_mesh(path, self.mesh_triangles)
            except Exception as exc:  # noqa: BLE001 - any reader error: the file is drawn as it is
                log.warning("mesh %s logged as it is (not decimated: %s)", path, exc)
                out.append(chunk)
                continue
            self.mesh_triangles_drawn += len(m.triangles)
            self.mesh_triangles_source += m.source_triangles
            self._viewer_meshes.append((chunk.entity_path, rr.Mesh3D(
                vertex_positions=m.positions, vertex_normals=m.normals, vertex_colors=m.colors,
                triangle_indices=m.triangles)))
        return out

    def _classify_joints(self, tree: rr.urdf.UrdfTree) -> list[tuple[rr.urdf.UrdfJoint, float]]:
        """Moving joints go to self._moving; returns (joint, value) of those logged once, statically."""
        joints = {j.name: j for j in tree.joints()}
        unknown = [j for j in self.joint_names if j not in joints]
        if unknown:
            raise ValueError(f"joints {unknown} are not in the URDF (it has {sorted(joints)})")
        index = {n: i for i, n in enumerate(self.joint_names)}

        def follow(name: str, depth: int = 0) -> tuple[int | None, float, float]:
            """(controlled source index or None, multiplier, offset-or-value) for a joint's value."""
            if name in index:
                return index[name], 1.0, 0.0
            j = joints.get(name)
            mimic = j.mimic if j is not None else None
            if mimic is not None and depth < len(joints):
                src, m, o = follow(mimic.joint, depth + 1)
                return src, mimic.multiplier * m, mimic.multiplier * o + mimic.offset
            if name not in self.locked_joints and j is not None and j.joint_type != "fixed":
                log.warning("URDF joint %s is neither controlled nor locked: drawn at 0", name)
            return None, 0.0, self.locked_joints.get(name, 0.0)

        static: list[tuple[rr.urdf.UrdfJoint, float]] = []
        for j in joints.values():
            if j.joint_type in ("fixed", "floating", "planar"):
                static.append((j, 0.0))
                continue
            src, m, o = follow(j.name)
            if src is None:
                static.append((j, o))
            else:
                self._moving.append(_MovingJoint(j, src, m, o))
        return static

    def _log_static(self, robot: RobotDescription, static_joints: list[tuple[rr.urdf.UrdfJoint, float]],
                    run_info: Mapping[str, Any]) -> None:
        rec = self._rec
        if self._robot_chunks:
            rr.send_chunks(self._robot_chunks, recording=rec)
            self._robot_chunks = []
        for ent, mesh in self._viewer_meshes:  # where the importer had the file: its frame and pose are kept
            rec.log(ent, mesh, static=True)
        self._viewer_meshes = []
        for j, value in static_joints:
            rec.log(transform_entity(j.name), j.compute_transform(value, clamp=False), static=True)
        # one entity per quantity, one named series per joint (a joint has the same colour in each)
        colors = [_PALETTE[k % len(_PALETTE)] for k in range(len(self.joint_names))]
        for quantity, width in zip(JOINT_QUANTITIES, (1.5, 1.5, 1.0, 2.0), strict=True):
            rec.log(joint_series_entity(quantity), rr.SeriesLines(
                names=[f"{j} {quantity}" for j in self.joint_names], colors=colors,
                widths=[width] * len(self.joint_names)), static=True)
        for ent, cols in self._activity_groups:
            rec.log(ent, rr.SeriesLines(names=[self.constraint_names[i] for i in cols], interpolation_mode="StepAfter"),
                    static=True)
        for key, ent in SAFETY_SERIES.items():
            rec.log(ent, rr.SeriesLines(names=[key]), static=True)
        rec.log(TIMING_ENTITY, rr.SeriesLines(names=[f"{s} [us]" for s in (*self.stages, "total")]), static=True)
        info = {
            "tether_version": _tether_version(),
            "rerun_version": rr.__version__,
            "robot": self.robot_name,
            "urdf": str(robot.urdf_path),
            "urdf_robot_name": self.urdf_robot_name,
            "robot_entity": entity_path(ROBOT_ROOT, self.urdf_robot_name) if self.urdf_robot_name else None,
            "rate_hz": self.rate_hz,
            "joint_names": self.joint_names,
            "locked_joints": self.locked_joints,
            "constraint_names": self.constraint_names,
            "stages": list(self.stages),
            "capacity": self.capacity,
            "transform_every_ticks": self._decimation,
            "moving_joints": [m.name for m in self._moving],
            "mesh_count": self.mesh_count,
            "mesh_assets": self.mesh_assets,
            "mesh_triangle_budget": self.mesh_triangles,
            "mesh_triangles_source": self.mesh_triangles_source,
            "mesh_triangles_drawn": self.mesh_triangles_drawn,
            "missing_meshes": self.missing_meshes,
            "recording_id": self.recording_id,
            "created_unix_s": time.time(),
            **{str(k): v for k, v in run_info.items()},
        }
        text = json.dumps(info, indent=1, default=str)
        md = (f"# tether run: {self.robot_name} @ {self.rate_hz:g} Hz\n\n"
              + "".join(f"- **{k}**: {v}\n" for k, v in run_info.items())
              + f"- **joints**: {', '.join(self.joint_names)}\n- **constraints**: {len(self.constraint_names)}\n"
              + f"- **tether** {info['tether_version']}, rerun {rr.__version__}\n\n```json\n{text}\n```\n")
        rec.log(RUN_INFO_ENTITY, rr.TextDocument(md, media_type="text/markdown"), rr.AnyValues(json=text), static=True)
        self._log_registry()

    def _log_registry(self) -> None:
        body = json.dumps({"pair_names": self.pair_names,
                           "stop_states": {str(k): v for k, v in sorted(self.stop_state_names.items())}})
        self._rec.log(REGISTRY_ENTITY, rr.AnyValues(json=body), static=True)
        self._registry_dirty = False

    def _blueprint(self) -> rrb.Blueprint:
        """The layout while the run goes on (a live viewer, a file cut off before close): every
        constraint kind's activity, the camera on the robot's home posture. :meth:`close` sends the
        final one."""
        from .layouts import robot_camera, run_blueprint

        camera = None
        home = getattr(self._robot, "home", None)
        if home is not None:
            with contextlib.suppress(Exception):  # a robot description without a Pinocchio model
                camera = robot_camera(self._robot, np.asarray(home, dtype=np.float64)[None, :])
        lim = self._limits()
        return run_blueprint(self._layout_info(), kind=self.kind, acted=None, camera=camera,
                             tau_max=None if lim is None else lim.tau_max,
                             q_bounds=None if lim is None else (lim.q_min, lim.q_max), limits=lim is not None)

    def _layout_info(self) -> dict[str, Any]:
        root = entity_path(ROBOT_ROOT, self.urdf_robot_name) if self.urdf_robot_name else None
        return {"joint_names": self.joint_names, "constraint_names": self.constraint_names, "robot": self.robot_name,
                "robot_entity": root, **self._run_info}

    # ------------------------------------------------------------------ per tick
    def append(
        self,
        tick: int,
        sim_time_s: float,
        q: Sequence[float] | np.ndarray,
        dq: Sequence[float] | np.ndarray,
        tau_cmd: Sequence[float] | np.ndarray,
        tau_safe: Sequence[float] | np.ndarray,
        active_mask: Sequence[bool] | np.ndarray | None,
        intervention_norm: float,
        nearest_pair: int | str | None,
        nearest_distance_m: float | None,
        stage_us: Mapping[str, float] | Sequence[float],
        stop_state: int | str = 0,
    ) -> None:
        """Buffer one tick. ``nearest_pair``: index into the collision constraints, their name
        (``a~b`` or ``collision:a~b``) or None; ``stage_us``: by stage name, optionally with
        ``total`` (default: the sum of the stages), or a tuple of every stage's time in
        :attr:`stages` order (optionally followed by the total); ``stop_state``: an int code or a name."""
        if self._closed:
            self._dropped += 1
            if self._dropped == 1:
                log.warning("Recorder.append after close: tick %s dropped", tick)
            return
        b = self._active
        i = b.n
        try:
            pair = self._pair_codes.get(nearest_pair)
            state = self._stop_codes.get(stop_state)
        except TypeError:  # unhashable (e.g. a list): resolved the slow way below
            pair = state = None
        if pair is None:
            pair = self._new_pair_code(nearest_pair)
        if state is None:
            state = self._new_stop_code(stop_state)
        dist = math.nan if nearest_distance_m is None else nearest_distance_m
        mask = self._no_mask if active_mask is None else active_mask
        # one writer, compiled for the types the control loop gives (float64 vectors, a bool mask, a
        # tuple of stage times); other types (lists, other dtypes, strided views, stage times by
        # name) are refused by it with a TypeError, and from then on given to it as those types
        written = None
        if self._loop_types:
            try:
                written = _write_tick(b.rows, b.active, i, tick, sim_time_s, q, dq, tau_cmd, tau_safe, mask,
                                      intervention_norm, dist, pair, state, stage_us)
            except TypeError:  # a refusal costs far more than the conversion: convert from now on
                self._loop_types = False
        if written is None:
            q, dq, tau_cmd, tau_safe, mask, stage_us = self._as_loop_types(q, dq, tau_cmd, tau_safe, mask, stage_us)
            if len(stage_us) not in self._stage_lengths:  # a tuple type it was never compiled for
                raise ValueError(self._misfit(q, dq, tau_cmd, tau_safe, mask, stage_us)) from None
            written = _write_tick(b.rows, b.active, i, tick, sim_time_s, q, dq, tau_cmd, tau_safe, mask,
                                  float(intervention_norm), float(dist), pair, state, stage_us)
        if not written:
            raise ValueError(self._misfit(q, dq, tau_cmd, tau_safe, mask, stage_us))
        b.n = i + 1
        self._rows_total += 1
        if b.n == self.capacity:
            self._batch_full()

    def _warm_append(self) -> None:
        """Compile (or load from numba's cache) the row writer for the loop's types now, not in its
        first tick; then lock it to the types compiled so far (other types: TypeError, see append)."""
        nj, nc, ns = len(self.joint_names), len(self.constraint_names), len(self.stages)
        b = _Buffers(1, nj, nc, ns)
        v = np.zeros(nj)
        _write_tick.disable_compile(False)  # numba's dispatcher: compile on, off again below
        try:
            for n in self._stage_lengths:
                _write_tick(b.rows, b.active, 0, 0, 0.0, v, v, v, v, np.zeros(nc, dtype=bool), 0.0, 0.0, 0, 0,
                            (0.0,) * n)
        finally:
            _write_tick.disable_compile()

    def _as_loop_types(self, q: Any, dq: Any, tau_cmd: Any, tau_safe: Any, mask: Any,
                       stage_us: Mapping[str, float] | Sequence[float]) -> tuple[Any, ...]:
        """The arguments of an append as the types the row writer is compiled for."""
        def vector(x: Any) -> np.ndarray:
            return np.ascontiguousarray(x, dtype=np.float64).reshape(-1)

        if isinstance(stage_us, Mapping):
            row = [math.nan] * (len(self.stages) + 1)
            for key, value in stage_us.items():
                j = self._stage_index.get(key)
                if j is not None:
                    row[j] = float(value)
            times = tuple(row)
        else:
            times = tuple(float(v) for v in stage_us)
        return (vector(q), vector(dq), vector(tau_cmd), vector(tau_safe),
                np.ascontiguousarray(mask, dtype=bool).reshape(-1), times)

    def _misfit(self, q: Any, dq: Any, tau_cmd: Any, tau_safe: Any, mask: Any, stage_us: Sequence[float]) -> str:
        """What of an append does not fit this recorder (its row was not written)."""
        nj = len(self.joint_names)
        for name, x in (("q", q), ("dq", dq), ("tau_cmd", tau_cmd), ("tau_safe", tau_safe)):
            if len(x) != nj:
                return f"{name} has {len(x)} values; the recording has {nj} joints"
        if len(mask) != len(self.constraint_names):
            return f"the active mask has {len(mask)} values; the recording has {len(self.constraint_names)} constraints"
        return (f"stage_us has {len(stage_us)} values; expected one per stage {self.stages}"
                " (and optionally the total)")

    # First sightings of a pair or stop state (rare, so their cost does not matter).
    def _new_pair_code(self, value: Any) -> int:
        if isinstance(value, (int, np.integer)):
            code = int(value)  # already an index into pair_names
        else:
            label = "~".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
            label = label.split(":", 1)[1] if label.startswith("collision:") else label
            if label not in self.pair_names:
                self.pair_names.append(label)
                self._registry_dirty = True
            code = self.pair_names.index(label)
        with contextlib.suppress(TypeError):
            self._pair_codes[value] = code
        return code

    def _new_stop_code(self, value: Any) -> int:
        name = getattr(value, "name", None) if not isinstance(value, str) else value
        raw = getattr(value, "value", value)
        if isinstance(raw, (int, np.integer)):
            code = int(raw)  # an int code or an IntEnum: keep its number, remember its name if it has one
        else:
            name = str(name if name is not None else value)
            known = [c for c, n in self.stop_state_names.items() if n == name]
            default = DEFAULT_STOP_STATES.index(name) if name in DEFAULT_STOP_STATES else -1
            if known:
                code = known[0]
            elif default >= 0 and default not in self.stop_state_names:
                code = default  # "running" is 0 in every recording that names it
            else:
                code = max([*self.stop_state_names, len(DEFAULT_STOP_STATES) - 1]) + 1
        if name is not None and self.stop_state_names.get(code) != name:
            self.stop_state_names[code] = str(name)
            self._registry_dirty = True
        with contextlib.suppress(TypeError):
            self._stop_codes[value] = code
        return code

    def event(self, tick: int, sim_time_s: float, level: str, text: str) -> None:
        """A text log entry on both timelines, sent now (stops, faults, overruns are rare)."""
        if self._closed:
            log.warning("Recorder.event after close dropped: %s", text)
            return
        self._rec.send_columns(EVENTS_ENTITY, indexes=_time_columns([int(tick)], [float(sim_time_s)]),
                               columns=rr.TextLog.columns(text=[str(text)], level=[str(level).upper()]))

    def violation_events(self, first: Mapping[str, str], counts: Mapping[str, int], rate_hz: float) -> None:
        """An ERROR event per kind of guarantee violation a monitor saw (``first``: kind -> where it
        was first seen, ``tick N: ...``), at that tick."""
        for kind, where in first.items():
            m = re.match(r"tick (\d+)", where)
            tick = int(m.group(1)) if m else max(self._rows_total - 1, 0)
            self.event(tick, tick / rate_hz, "ERROR",
                       f"{VIOLATION_PREFIX}: {kind} on {counts.get(kind, 0)} check(s), first at {where}")

    def stop_event(self, tick: int, sim_time_s: float, category: int, reason: str, level: str | None = None,
                   cause: str | None = None) -> None:
        """A stop, in the text form :mod:`tether.runtime.recording` parses back; ``level`` defaults
        to what the cause says of it (:func:`stop_event_level`)."""
        self._stops.append({"category": int(category), "cause": cause, "reason": str(reason), "tick": int(tick),
                            "time_s": float(sim_time_s)})
        self.event(tick, sim_time_s, level or stop_event_level(category, cause),
                   format_stop_event(category, reason, cause))

    # ------------------------------------------------------------------ sending
    def _batch_full(self) -> None:
        full = self._active
        if not self.deferred_send:
            self._run_jobs(self._batch_jobs(full))
            self._reset(full)
            return
        # Even building the sends waits for service(), in two jobs (each longer than a period's slack:
        # the series, then the constraints' activity and the transforms); they read `full`, left
        # untouched until its last send, which returns it to the pool.
        self._jobs.append(lambda: self._jobs.extend(self._series_jobs(full)))
        self._jobs.append(lambda: self._jobs.extend([*self._other_jobs(full), lambda: self._free.append(full)]))
        if self._free:
            other = self._free.popleft()
        elif len(self._buffers) < self.max_batches:
            other = _Buffers(*self._shape)  # sends lag behind (a slow one, a busy machine): one more batch
            self._buffers.append(other)
        else:
            self.inline_drains += 1
            self._drain()
            other = self._free.popleft()
        self._reset(other)
        self._active = other

    def _reset(self, b: _Buffers) -> None:
        b.n = 0
        b.row0 = self._rows_total

    def service(self, budget_s: float = 200e-6) -> int:
        """Send pending column batches for up to ``budget_s`` (call it in the loop's slack time).

        Returns how many sends are still pending (a batch first counts as one, its preparation).
        A send is started only while >= 50 us remain (less than a send takes),
        and it may overrun the budget by its own length.
        """
        deadline = time.perf_counter() + budget_s
        jobs = self._jobs
        while jobs and time.perf_counter() + 50e-6 < deadline:
            jobs.popleft()()
        return len(jobs)

    @property
    def pending_sends(self) -> int:
        return len(self._jobs)

    def _drain(self) -> None:
        jobs = self._jobs
        while jobs:
            jobs.popleft()()  # pop first: a job is never sent twice, even if a later one raises

    def _run_jobs(self, jobs: list[Callable[[], None]]) -> None:
        for job in jobs:
            job()

    def _batch_jobs(self, b: _Buffers) -> list[Callable[[], None]]:
        """One closure per entity; each copies its slice when run (the buffer is not reused before)."""
        return [*self._series_jobs(b), *self._other_jobs(b)]

    def _series_jobs(self, b: _Buffers) -> list[Callable[[], None]]:
        """The per-tick series: joints, safety, timing."""
        n = b.n
        if n == 0:
            return []
        indexes = _time_columns(b.tick[:n].copy(), b.sim[:n].copy())
        rec, unit = self._rec, self._unit_offsets

        def scalars(ent: str, get: Callable[[], np.ndarray]) -> Callable[[], None]:
            """``get()``: (n,) one value per row or (n, k) k values per row (k named series)."""
            def send() -> None:
                values = np.array(get(), dtype=np.float64)  # a copy: the buffer gets reused
                rec.send_columns(ent, indexes=indexes, columns=[_scalar_rows(values, unit)])
            return send

        # one send per entity: its cost is per entity, hardly per value (the 7 joints' q in one entity
        # cost a fraction of 7 entities of one joint each)
        joint_arrays = (b.q, b.dq, b.tau_cmd, b.tau_safe)  # JOINT_QUANTITIES
        jobs = [scalars(ent, lambda arr=arr: arr[:n])
                for arr, ent in zip(joint_arrays, self._joint_entities, strict=True)]
        for k, ent in enumerate(SAFETY_SERIES.values()):
            jobs.append(scalars(ent, lambda k=k: b.safety[:n, k]))
        ns = len(self.stages)

        def timing() -> np.ndarray:
            t = b.stage[:n].copy()  # stages..., total
            missing = np.isnan(t[:, ns])
            if missing.any():  # no explicit total: sum the stages that were given
                given = ~np.isnan(t[:, :ns])
                sums = np.where(given, t[:, :ns], 0.0).sum(axis=1)
                t[missing, ns] = np.where(given.any(axis=1), sums, np.nan)[missing]
            return t

        jobs.append(scalars(TIMING_ENTITY, timing))
        return jobs

    def _other_jobs(self, b: _Buffers) -> list[Callable[[], None]]:
        """The constraints' activity, the joint transforms, the registry if it changed."""
        n = b.n
        if n == 0:
            return []
        jobs = self._activity_jobs(b)
        if self._decimation and self._moving:
            rows = np.flatnonzero((b.row0 + np.arange(n)) % self._decimation == 0)
            if len(rows):
                t_idx = _time_columns(b.tick[rows], b.sim[rows])
                for m in self._moving:
                    jobs.append(self._transform_job(m, b, rows, t_idx))
        if self._registry_dirty:
            jobs.append(self._log_registry)
        return jobs

    def _activity_jobs(self, b: _Buffers) -> list[Callable[[], None]]:
        """Constraint activity is sent as its changes only (plus the first tick), one entity per kind
        (position, velocity, torque, torque_rate, collision): a Panda has ~80 constraints, most never
        active, and a send_columns call costs about the same whatever its width. A row goes out where any
        constraint of the kind changed; with step interpolation the plot is identical, and
        recording.py expands it back to one value per tick.

        Which rows changed is found here (vectorised); each kind's rows are gathered in its own job
        (the slack-time sends are short pieces: a stall of a period lets the plant run on with the
        last torque)."""
        n = b.n
        a = b.active[:n]
        changed = np.zeros_like(a)
        changed[1:] = a[1:] != a[:-1]
        changed[0] = (self._last_active < 0) | (a[0] != (self._last_active > 0))
        self._last_active[:] = a[-1]  # n >= 1 here

        def send(ent: str, cols: np.ndarray) -> None:
            rows = np.flatnonzero(changed[:, cols].any(axis=1))
            values = a[np.ix_(rows, cols)].astype(np.float64)
            self._rec.send_columns(ent, indexes=_time_columns(b.tick[rows], b.sim[rows]),
                                   columns=[_scalar_rows(values, self._unit_offsets)])
        any_changed = changed.any(axis=0)
        # the bookkeeping for the closing summary in pieces of NOTE_ROWS rows (a full batch in one
        # piece is a stall longer than a period's slack)
        notes = [functools.partial(self._note_rows, b, lo, min(n, lo + NOTE_ROWS)) for lo in range(0, n, NOTE_ROWS)]
        return [*notes, functools.partial(self._note_batch, b, n),
                *(functools.partial(send, ent, cols) for ent, cols in self._activity_groups if any_changed[cols].any())]

    def _note_rows(self, b: _Buffers, lo: int, hi: int) -> None:
        """Rows ``lo:hi`` of a batch into the run's activity counts, and an event for each constraint
        active for the first time in the run (at the tick it became active)."""
        first = self._first_row
        self._constraint_ticks += _activity_stats(b.active, lo, hi, self._active_ticks, first)
        ever = first >= 0
        new = np.flatnonzero(ever & ~self._ever_active)
        self._ever_active |= ever
        for j in new:
            row = int(first[j])
            tick = int(b.tick[row])
            self._first_active_tick[j] = tick
            self.event(tick, float(b.sim[row]), "INFO", f"{FIRST_ACTIVE_PREFIX}: {self.constraint_names[j]}")

    def _note_batch(self, b: _Buffers, n: int) -> None:
        """A batch's interventions, closest approach, a few postures and its tick span, for the
        closing summary and layout."""
        norm, dist, pair = b.safety[:n, 0], b.safety[:n, 1], b.safety[:n, 2]
        self._intervention_ticks += int(np.count_nonzero(norm > 0))
        finite = np.isfinite(dist)
        if finite.any():
            k = int(np.flatnonzero(finite)[np.argmin(dist[finite])])
            if self._min_distance is None or dist[k] < self._min_distance[0]:
                self._min_distance = (float(dist[k]), int(b.tick[k]), int(pair[k]))
        self._postures.append(b.q[: n: max(1, n // 16)].copy())
        if not self._tick_span:
            self._tick_span = [float(b.tick[0]), float(b.sim[0]), 0.0, 0.0]
        self._tick_span[2:] = [float(b.tick[n - 1]), float(b.sim[n - 1])]

    def _transform_job(self, m: _MovingJoint, b: _Buffers, rows: np.ndarray,
                       idx: list[rr.TimeColumn]) -> Callable[[], None]:
        def send() -> None:
            values = m.multiplier * b.q[rows, m.source] + m.offset
            trans, quat = m.poses(values)
            n = len(rows)
            offsets = self._unit_offsets[: n + 1]
            t_arr = pa.FixedSizeListArray.from_arrays(pa.array(trans.astype(np.float32).ravel()), 3)
            q_arr = pa.FixedSizeListArray.from_arrays(pa.array(quat.astype(np.float32).ravel()), 4)
            parent, child = m.frames(n)
            cols = [rr.ComponentColumn(d, _ArrowBatch(a, d), offsets=offsets) for d, a in (
                (_T_TRANSLATION, t_arr), (_T_QUATERNION, q_arr), (_T_PARENT, parent), (_T_CHILD, child))]
            self._rec.send_columns(transform_entity(m.name), indexes=idx, columns=cols)
        return send

    # ------------------------------------------------------------------ lifecycle
    def flush(self, timeout_s: float = 5.0) -> None:
        """Send everything buffered so far (also the partial batch) and wait for it to be written."""
        if self._closed:
            return
        self._drain()
        b = self._active
        if b.n:
            self._run_jobs(self._batch_jobs(b))
            self._reset(b)
        if self._registry_dirty:
            self._log_registry()
        self._rec.flush(timeout_sec=timeout_s)

    def close(self, timeout_s: float = 5.0) -> None:
        """Flush and finalise the recording (footer written, file complete). Safe to call twice."""
        if self._closed:
            return
        try:
            self.flush(timeout_s)
            if self.path is not None and self._static_bytes is not None and self._rows_total:
                # the ticks' share: what the file grew by past its static part (the closing layout,
                # summary and footer are once per file, like the meshes)
                with contextlib.suppress(OSError):
                    self.log_bytes_per_tick = (self.path.stat().st_size - self._static_bytes) / self._rows_total
            try:
                self._log_closing()
            except Exception as exc:  # noqa: BLE001 - the layout is a convenience: the data is what must be written
                log.warning("Recorder: closing layout and summary not written (%s)", exc)
            self._rec.flush(timeout_sec=timeout_s)
        finally:
            self._closed = True
            self._rec.disconnect()  # closes the file sink: writes the footer

    # ------------------------------------------------------------------ closing layout and summary
    @property
    def constraints_that_acted(self) -> list[str]:
        """The constraints active on at least one tick sent so far, in ``constraint_names`` order."""
        return [c for c, e in zip(self.constraint_names, self._ever_active, strict=True) if e]

    def _limits(self) -> Any:
        lim = getattr(self._robot, "limits", None)
        nj = len(self.joint_names)
        if lim is None or any(len(getattr(lim, k, ())) != nj for k in ("q_min", "q_max", "tau_max")):
            return None
        return lim

    def _log_closing(self) -> None:
        """The limit lines (a row at the run's first and last tick), the summary document and the
        layout built from what the run did."""
        from .layouts import (
            DISTANCE_LIMITS_ENTITY,
            Q_LIMITS_ENTITY,
            SUMMARY_ENTITY,
            TAU_LIMITS_ENTITY,
            robot_camera,
            run_blueprint,
        )

        rec, lim = self._rec, self._limits()
        span = self._tick_span
        influence = self._run_info.get("collision_influence_distance_m")
        d_min = self._run_info.get("collision_min_distance_m")
        if span:
            idx = _time_columns([int(span[0]), int(span[2])], [span[1], span[3]])
            lines: list[tuple[str, list[str], np.ndarray, list[float]]] = []
            if lim is not None:
                q_lines = np.concatenate([lim.q_min, lim.q_max])
                tau_lines = np.concatenate([-np.asarray(lim.tau_max), lim.tau_max])
                lines.append((Q_LIMITS_ENTITY, [f"{j} q_min" for j in self.joint_names]
                              + [f"{j} q_max" for j in self.joint_names], q_lines, [1.0]))
                lines.append((TAU_LIMITS_ENTITY, [f"{j} -tau_max" for j in self.joint_names]
                              + [f"{j} +tau_max" for j in self.joint_names], tau_lines, [1.0]))
            if influence is not None and d_min is not None:
                lines.append((DISTANCE_LIMITS_ENTITY, ["influence distance", "minimum distance"],
                              np.array([influence, d_min], dtype=np.float64), [1.0]))
            for ent, names, values, width in lines:
                colors = [(200, 60, 60)] * len(names)
                rec.log(ent, rr.SeriesLines(names=names, colors=colors, widths=width * len(names)), static=True)
                rows = np.tile(np.asarray(values, dtype=np.float64), (2, 1))
                rec.send_columns(ent, indexes=idx, columns=[_scalar_rows(rows, self._unit_offsets)])
        rec.log(SUMMARY_ENTITY, rr.TextDocument(self.summary_markdown(), media_type="text/markdown"), static=True)
        if self.urdf_robot_name is None:
            return
        camera = None
        if self._postures:
            with contextlib.suppress(Exception):  # a robot description without a Pinocchio model
                camera = robot_camera(self._robot, np.concatenate(self._postures))
        self.camera = camera
        self.blueprint = run_blueprint(self._layout_info(), kind=self.kind, acted=self.constraints_that_acted,
                                       camera=camera, tau_max=None if lim is None else lim.tau_max,
                                       q_bounds=None if lim is None else (lim.q_min, lim.q_max), limits=bool(span))
        rr.send_blueprint(self.blueprint, make_active=True, make_default=True, recording=rec)

    def summary_markdown(self) -> str:
        """The run as the recorder saw it: ticks, interventions, the constraints that acted, stops,
        the closest collision approach."""
        n = self._rows_total
        title = f"# {self.robot_name} {self.kind}: {self._run_info.get('policy', '')} @ {self.rate_hz:g} Hz"
        out = [title.replace(":  @", " @"), ""]
        if self._tick_span:
            t0, t1 = self._tick_span[1], self._tick_span[3]
            out.append(f"- **ticks**: {n} ({int(self._tick_span[0])}-{int(self._tick_span[2])}), "
                       f"{t1 - t0 + 1 / self.rate_hz:.3f} s of run time")
        else:
            out.append(f"- **ticks**: {n}")
        share = f" ({100 * self._intervention_ticks / n:.1f} %)" if n else ""
        out.append(f"- **interventions**: {self._constraint_ticks} of {n} ticks with a constraint active; "
                   f"{self._intervention_ticks} with a changed command (stops included){share}")
        acted = np.flatnonzero(self._ever_active)
        out.append(f"- **constraints that acted**: {len(acted)} of {len(self.constraint_names)}")
        if not self._stops:
            out.append("- **stops**: none")
        for st in self._stops:
            out.append(f"- **stop** at tick {st['tick']} ({st['time_s']:.3f} s): category {st['category']}"
                       f"{', cause ' + st['cause'] if st['cause'] else ''}: {st['reason']}")
        if self._min_distance is not None:
            dist, tick, code = self._min_distance
            pair = self.pair_names[code] if 0 <= code < len(self.pair_names) else "?"
            out.append(f"- **closest collision approach**: {dist * 1e3:.1f} mm ({pair}) at tick {tick}")
        if len(acted):
            out += ["", "| constraint | active ticks | first active at tick |", "|---|---:|---:|"]
            for j in sorted(acted, key=lambda j: -self._active_ticks[j]):
                out.append(f"| {self.constraint_names[j]} | {self._active_ticks[j]} | {self._first_active_tick[j]} |")
        return "\n".join(out) + "\n"

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def ticks(self) -> int:
        """Ticks appended so far (sent or not)."""
        return self._rows_total

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
