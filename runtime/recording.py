"""Read a tether recording back from the .rrd itself, summarise it, verify it, open it in a viewer.

rerun 0.41 has no ``rerun.dataframe``; ``rerun.chunk.RrdReader`` gives the file's chunks as Arrow
record batches (index columns ``tick`` int64 and ``sim_time`` duration[ns], one list column per
component). Everything :func:`summarize` reports comes from those chunks: the series the recorder sent,
its text log, and the run info it logged statically.
"""

from __future__ import annotations

import json
import subprocess
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from rerun.chunk import RrdReader

from .recorder import (
    EVENTS_ENTITY,
    OVERRUN_PREFIX,
    REGISTRY_ENTITY,
    RUN_INFO_ENTITY,
    SAFETY_SERIES,
    STOP_EVENT_RE,
    TIMING_ENTITY,
    UNLOGGED_EVENTS_RE,
    constraint_activity_entity,
    constraint_kind,
    joint_series_entity,
    rerun_env,
    rerun_executable,
    transform_entity,
)

_SCALARS = "Scalars:scalars"
_ROW_ID = "rerun.controls.RowId"


@dataclass
class Series:
    """One entity's rows, sorted by tick. ``values`` is (n,) for one scalar per row, else (n, k)."""

    tick: np.ndarray
    time_s: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.tick)


def _empty_series() -> Series:
    return Series(np.zeros(0, np.int64), np.zeros(0), np.zeros(0))


@dataclass
class Event:
    tick: int
    time_s: float
    level: str
    text: str


@dataclass
class Stop:
    category: int
    reason: str
    tick: int
    time_s: float
    cause: str | None = None  # None in recordings written before causes were logged


@dataclass
class RecordingData:
    """Everything tether logged, by entity path (see tether.runtime.recorder for the layout)."""

    path: Path
    recording_id: str
    application_id: str
    info: dict[str, Any]
    registry: dict[str, Any]
    series: dict[str, Series]
    events: list[Event]
    transform_rows: dict[str, int]  # temporal Transform3D rows per /transforms/<joint> entity
    static_transforms: set[str]  # /transforms/<joint> entities logged statically
    assets: dict[str, int]  # mesh entity (Asset3D of a file, or the recorder's Mesh3D) -> bytes of mesh data
    entities: set[str] = field(default_factory=set)
    has_footer: bool = True

    # ---------------------------------------------------------------- convenience
    @property
    def joint_names(self) -> list[str]:
        return list(self.info.get("joint_names", []))

    @property
    def constraint_names(self) -> list[str]:
        return list(self.info.get("constraint_names", []))

    @property
    def stages(self) -> list[str]:
        return list(self.info.get("stages", []))

    def _get(self, entity: str) -> Series:
        s = self.series.get(entity)
        return _empty_series() if s is None else s

    def _column(self, entity: str, names: list[str], name: str) -> Series:
        """Column ``names.index(name)`` of an entity with one scalar per name in each row."""
        s = self._get(entity)
        if name not in names or not len(s):
            return _empty_series()
        k = names.index(name)
        values = s.values.reshape(len(s), -1)
        if values.shape[1] != len(names):
            raise ValueError(f"{entity} has {values.shape[1]} values per row, not one per name in {names}")
        return Series(s.tick, s.time_s, values[:, k].copy())

    def joint(self, joint: str, quantity: str) -> Series:
        """``quantity``: q, dq, tau_cmd or tau_safe (empty for a joint or quantity not recorded)."""
        return self._column(joint_series_entity(quantity), self.joint_names, joint)

    @property
    def ticks(self) -> Series:
        """The run's tick axis (values = tick): the rows of the first joint's q, else of total timing."""
        ref = self.joint(self.joint_names[0], "q") if self.joint_names else None
        if ref is None or not len(ref):
            ref = self.timing("total")
        return Series(ref.tick, ref.time_s, ref.tick.astype(np.float64))

    def constraint(self, name: str) -> Series:
        """1.0 on ticks where the constraint was active, else 0.0: one row per tick.

        The recorder sends activity as changes only; this holds each value until the next change.
        """
        kind = constraint_kind(name)
        changes = self._column(constraint_activity_entity(kind), [c for c in self.constraint_names
                                                                  if constraint_kind(c) == kind], name)
        axis = self.ticks
        k = np.searchsorted(changes.tick, axis.tick, side="right") - 1
        values = np.where(k >= 0, changes.values[np.maximum(k, 0)] if len(changes) else 0.0, 0.0)
        return Series(axis.tick, axis.time_s, values.astype(np.float64))

    def timing(self, stage: str) -> Series:
        """Microseconds per tick for a stage, or ``total``."""
        return self._column(TIMING_ENTITY, [*self.stages, "total"], stage)

    def safety(self, key: str) -> Series:
        """``intervention_norm``, ``nearest_distance`` (m), ``nearest_pair`` (index) or ``stop_state``."""
        return self._get(SAFETY_SERIES[key])

    def transform_rows_for(self, joint: str) -> int:
        return self.transform_rows.get(transform_entity(joint), 0)

    @property
    def pair_names(self) -> list[str]:
        return list(self.registry.get("pair_names", []))

    @property
    def stop_state_names(self) -> dict[int, str]:
        return {int(k): v for k, v in self.registry.get("stop_states", {}).items()}

    @property
    def stops(self) -> list[Stop]:
        out = []
        for e in self.events:
            m = STOP_EVENT_RE.match(e.text)
            if m:
                out.append(Stop(int(m.group(1)), m.group(3), e.tick, e.time_s, m.group(2)))
        return out


# ------------------------------------------------------------------------ reading


def _list_values(col: pa.Array) -> tuple[np.ndarray, np.ndarray]:
    """(row mask of non-null rows, values (n,) or (n, k)) of a list<primitive> component column."""
    valid = np.asarray(col.is_valid().to_numpy(zero_copy_only=False), dtype=bool)
    lengths = pc.list_value_length(col).fill_null(0).to_numpy(zero_copy_only=False)
    flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
    lengths = lengths[valid]
    if len(lengths) and np.all(lengths == lengths[0]):
        k = int(lengths[0])
        return valid, flat.reshape(-1) if k == 1 else flat.reshape(-1, k)
    # Ragged rows (not written by tether): keep the first value of each row, NaN for empty ones.
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    first = np.where(lengths > 0, flat[np.minimum(starts, max(len(flat) - 1, 0))] if len(flat) else np.nan, np.nan)
    return valid, first


def _strings(col: pa.Array) -> list[str | None]:
    return [v[0] if v else None for v in col.to_pylist()]


def _latest_json(rows: list[tuple[bytes, str]]) -> dict[str, Any]:
    """The JSON of the newest static row (RowIds are time-ordered TUIDs)."""
    if not rows:
        return {}
    try:
        return json.loads(max(rows)[1])
    except (ValueError, TypeError):
        return {}


def read_recording(path: str | Path) -> RecordingData:
    """Read a tether .rrd: series per entity (one row per tick), events, run info, robot assets."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            reader = RrdReader(path)
            stores = reader.recordings()
        except RuntimeError as exc:  # e.g. the last frame cut off mid-write (a kill during a write)
            raise ValueError(f"{path}: not a readable .rrd ({exc})") from None
    legacy = any("no footer" in str(w.message) for w in caught)
    if not stores:
        raise ValueError(f"{path}: no recording in this file")
    store_entry = stores[0]
    # A file without footer (process killed before close) is still readable front to back.
    has_footer = not legacy
    chunks = reader.store(store=store_entry).stream() if has_footer else reader.stream(store=store_entry)

    parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    ev_parts: list[tuple[np.ndarray, np.ndarray, list[str | None], list[str | None]]] = []
    info_rows: list[tuple[bytes, str]] = []
    reg_rows: list[tuple[bytes, str]] = []
    transform_rows: dict[str, int] = {}
    static_transforms: set[str] = set()
    assets: dict[str, int] = {}
    entities: set[str] = set()

    for chunk in chunks:
        ent = chunk.entity_path
        entities.add(ent)
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if chunk.is_static:
            if ent in (RUN_INFO_ENTITY, REGISTRY_ENTITY) and "json" in names:
                ids = rb.column(_ROW_ID).to_pylist()
                rows = info_rows if ent == RUN_INFO_ENTITY else reg_rows
                rows.extend((i, v) for i, v in zip(ids, _strings(rb.column("json")), strict=True) if v is not None)
            if "Asset3D:blob" in names:
                blob = rb.column("Asset3D:blob")
                sizes = pc.list_value_length(blob.flatten()).fill_null(0).to_numpy(zero_copy_only=False)
                assets[ent] = assets.get(ent, 0) + int(sizes.sum())
            elif "Mesh3D:vertex_positions" in names:  # a mesh the recorder decimated for viewing
                mesh = [rb.column(n).flatten() for n in names if n.startswith("Mesh3D:")]
                assets[ent] = assets.get(ent, 0) + sum(int(c.nbytes) for c in mesh)
            if ent.startswith("/transforms/") and "Transform3D:child_frame" in names:
                static_transforms.add(ent)
            continue
        if "tick" not in names:
            continue
        tick = rb.column("tick").to_numpy(zero_copy_only=False).astype(np.int64)
        if "sim_time" in names:
            t = rb.column("sim_time").cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
        else:
            t = np.full(len(tick), np.nan)
        if _SCALARS in names:
            valid, values = _list_values(rb.column(_SCALARS))
            parts.setdefault(ent, []).append((tick[valid], t[valid], values))
        elif ent == EVENTS_ENTITY and "TextLog:text" in names:
            levels = _strings(rb.column("TextLog:level")) if "TextLog:level" in names else [None] * len(tick)
            ev_parts.append((tick, t, _strings(rb.column("TextLog:text")), levels))
        elif "Transform3D:translation" in names or "Transform3D:quaternion" in names:
            transform_rows[ent] = transform_rows.get(ent, 0) + len(tick)

    series: dict[str, Series] = {}
    for ent, ps in parts.items():
        tick = np.concatenate([p[0] for p in ps])
        t = np.concatenate([p[1] for p in ps])
        values = np.concatenate([p[2] for p in ps])
        order = np.argsort(tick, kind="stable")  # chunks come in file order, not necessarily tick order
        series[ent] = Series(tick[order], t[order], values[order])

    events: list[Event] = []
    for tick, t, texts, levels in ev_parts:
        for k in range(len(tick)):
            if texts[k] is not None:
                events.append(Event(int(tick[k]), float(t[k]), levels[k] or "", texts[k]))
    events.sort(key=lambda e: e.tick)

    return RecordingData(
        path=path, recording_id=store_entry.recording_id, application_id=store_entry.application_id,
        info=_latest_json(info_rows), registry=_latest_json(reg_rows), series=series, events=events,
        transform_rows=transform_rows, static_transforms=static_transforms, assets=assets,
        entities=entities, has_footer=has_footer,
    )


# ------------------------------------------------------------------------ summary


def _overrun_count(events: Sequence[Event]) -> int:
    """Overruns the loop logged: one event each, plus the count in its line for those past its
    per-kind limit."""
    n = 0
    for e in events:
        if e.text.startswith(OVERRUN_PREFIX):
            n += 1
        elif (m := UNLOGGED_EVENTS_RE.match(e.text)) is not None and m.group(2) == OVERRUN_PREFIX:
            n += int(m.group(1))
    return n


def _percentiles(x: np.ndarray) -> dict[str, float] | None:
    x = x[np.isfinite(x)]
    if not len(x):
        return None
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max())}


def summarize(path_or_data: str | Path | RecordingData) -> dict[str, Any]:
    """The run summary, from the recording alone (same keys as ``tether deploy --json`` where shared)."""
    data = path_or_data if isinstance(path_or_data, RecordingData) else read_recording(path_or_data)
    info = data.info
    ref = data.ticks
    n = len(ref)
    duration = rate = None
    if n >= 2 and np.isfinite(ref.time_s).all():
        span = float(ref.time_s[-1] - ref.time_s[0])
        if span > 0:
            rate = (n - 1) / span
            duration = span + span / (n - 1)  # n ticks cover n periods
    elif n == 1 and info.get("rate_hz"):
        duration = 1.0 / float(info["rate_hz"])

    interventions: dict[str, int] = {}
    any_active = np.zeros(n, dtype=bool)
    for c in data.constraint_names:
        active = data.constraint(c).values > 0.5
        interventions[c] = int(np.count_nonzero(active))
        if len(active) == n:
            any_active |= active
    dist = data.safety("nearest_distance")
    min_dist = pair = min_tick = None
    finite = np.isfinite(dist.values) if len(dist) else np.zeros(0, bool)
    if finite.any():
        k = int(np.flatnonzero(finite)[np.argmin(dist.values[finite])])
        min_dist, min_tick = float(dist.values[k]), int(dist.tick[k])
        pairs = data.safety("nearest_pair")
        if len(pairs) == len(dist) and np.array_equal(pairs.tick, dist.tick):
            code = int(pairs.values[k]) if np.isfinite(pairs.values[k]) else -1
            names = data.pair_names
            pair = names[code] if 0 <= code < len(names) else (None if code < 0 else str(code))

    stage_us = {}
    for s in data.stages:
        p = _percentiles(data.timing(s).values)
        if p is not None:
            stage_us[s] = p
    levels: dict[str, int] = {}
    for e in data.events:
        levels[e.level] = levels.get(e.level, 0) + 1
    return {
        "path": str(data.path),
        "recording_id": data.recording_id,
        "robot": info.get("robot"),
        "policy": info.get("policy"),
        "rate_hz_nominal": info.get("rate_hz"),
        "ticks": n,
        "first_tick": int(ref.tick[0]) if n else None,
        "last_tick": int(ref.tick[-1]) if n else None,
        "duration_s": duration,
        "rate_hz": rate,
        "interventions": interventions,
        # ticks where tau_safe differs from tau_cmd (a stop's braking too), and ticks where a constraint
        # was active (what `tether deploy` counts as interventions)
        "intervention_ticks": int(np.count_nonzero(data.safety("intervention_norm").values > 0)),
        "constraint_ticks": int(np.count_nonzero(any_active)),
        "stops": [{"category": s.category, "cause": s.cause, "reason": s.reason, "tick": s.tick, "time_s": s.time_s}
                  for s in data.stops],
        "overruns": _overrun_count(data.events),
        "events": {"count": len(data.events), "by_level": levels},
        "min_collision_distance_m": min_dist,
        "min_collision_pair": pair,
        "min_collision_tick": min_tick,
        "stage_us": stage_us,
        "tick_us": _percentiles(data.timing("total").values),
        "complete": data.has_footer,
    }


# ------------------------------------------------------------------------ rerun CLI


class VerifyResult(NamedTuple):
    ok: bool
    message: str


def verify_rrd(path: str | Path, timeout_s: float = 120.0) -> VerifyResult:
    """``rerun rrd verify PATH`` (footers checked) with tether's analytics-off environment."""
    path = Path(path)
    if not path.is_file():
        return VerifyResult(False, f"{path}: no such file")
    try:
        proc = subprocess.run([*rerun_executable(), "rrd", "verify", str(path)], env=rerun_env(),
                              capture_output=True, text=True, timeout=timeout_s, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return VerifyResult(False, f"rerun rrd verify could not run: {exc}")
    message = "\n".join(x for x in (proc.stdout.strip(), proc.stderr.strip()) if x)
    return VerifyResult(proc.returncode == 0, message)


def open_viewer(path: str | Path | None, *, web: bool = False, port: int = 9876,
                web_port: int = 9090) -> subprocess.Popen:
    """Open a recording in the native viewer, or start the web viewer's server (``web``) on 127.0.0.1 only.

    For ``web`` the page is at ``http://127.0.0.1:{web_port}``; the returned process serves it until
    terminated. Pass ``path=None`` with ``web`` and let the page load the file from a
    :class:`RecordingFileServer`: rerun 0.41's server spins a core for as long as it holds a file it
    loaded itself (its receive loop polls with ``yield_now``, rerun PR #10944), and idles without one.
    """
    cmd = [*rerun_executable(), *([str(path)] if path is not None else []), "--bind", "127.0.0.1",
           "--port", str(port)]
    if web:
        cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
    return subprocess.Popen(cmd, env=rerun_env(), stdin=subprocess.DEVNULL, start_new_session=not web)


class RecordingFileServer:
    """One .rrd served over HTTP on 127.0.0.1 (a free port), for the web viewer's ``?url=`` to load.

    Only that file, at ``/<its name>``; with ``Access-Control-Allow-Origin`` for the viewer's page
    (served from another port). :meth:`close` stops it.
    """

    def __init__(self, path: str | Path, host: str = "127.0.0.1") -> None:
        import http.server
        import threading
        import urllib.parse

        self.path = Path(path).resolve()
        file_path, name = self.path, urllib.parse.quote(self.path.name)

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - the stdlib's name
                if self.path.split("?", 1)[0] != f"/{name}":
                    self.send_error(404)
                    return
                size = file_path.stat().st_size
                self.send_response(200)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(size))
                self.send_header("Access-Control-Allow-Origin", "*")
                self.end_headers()
                with file_path.open("rb") as f:
                    while chunk := f.read(1 << 20):
                        self.wfile.write(chunk)

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the stdlib's signature
                pass

        self._server = http.server.ThreadingHTTPServer((host, 0), Handler)
        self.url = f"http://{host}:{self._server.server_address[1]}/{name}"
        self._thread = threading.Thread(target=self._server.serve_forever, name="tether-rrd-http", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
