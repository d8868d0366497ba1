"""Recorder / recording: real .rrd files written, verified by the rerun CLI and read back (no mocks)."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import rerun as rr

from tether.runtime.recorder import (
    FIRST_ACTIVE_PREFIX,
    LIVE_BATCH_TICKS,
    Recorder,
    _MovingJoint,
    check_loopback_url,
    rerun_env,
    rerun_executable,
)
from tether.runtime.recording import read_recording, summarize, verify_rrd

example_robot_data = pytest.importorskip("example_robot_data.utils")

ROBOTS_DIR = Path(example_robot_data.getModelPath("panda_description/urdf/panda.urdf")).resolve()
SHARE = ROBOTS_DIR.parent.parent  # package://example-robot-data/... resolves against this
URDFS = {
    "panda": "panda_description/urdf/panda.urdf",
    "ur5": "ur_description/urdf/ur5_robot.urdf",
    "z1": "z1_description/urdf/z1.urdf",
    "so101": "so_arm_description/urdf/so101.urdf",
    "double_pendulum": "double_pendulum_description/urdf/double_pendulum.urdf",
}
PANDA_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
STAGES = ("read", "policy", "safety", "write", "record")


def urdf_robot(name: str) -> SimpleNamespace:
    """A duck-typed robot description: controlled = movable joints that are not mimic followers."""
    path = ROBOTS_DIR / URDFS[name]
    joints = ET.parse(path).getroot().findall("joint")
    movable = [j.get("name") for j in joints if j.get("type") in ("revolute", "continuous", "prismatic")]
    mimic = {j.get("name") for j in joints if j.find("mimic") is not None}
    controlled = [j for j in movable if j not in mimic]
    locked: dict[str, float] = {}
    if name == "panda":
        controlled = PANDA_JOINTS
        locked = {"panda_finger_joint1": 0.03, "panda_finger_joint2": 0.03}
    return SimpleNamespace(urdf_path=path, package_dirs=[SHARE], joint_names=controlled, locked_joints=locked,
                           name=name)


CONSTRAINTS = (
    [f"position:{j}:{side}" for j in PANDA_JOINTS for side in ("lower", "upper")]
    + [f"velocity:{j}" for j in PANDA_JOINTS]
    + [f"torque:{j}" for j in PANDA_JOINTS]
    + [f"torque_rate:{j}" for j in PANDA_JOINTS]
    + ["collision:panda_link5~panda_hand", "collision:panda_link1~panda_link7", "collision:panda_link3~panda_link7"]
)


def synthetic_run(n: int, rate_hz: float = 1000.0, seed: int = 0) -> dict[str, np.ndarray]:
    """Per-tick arrays for n ticks: sinusoidal joints, a few activations, timing noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    phase = np.arange(7)[None, :] * 0.7
    q = 0.8 * np.sin(2 * np.pi * 0.5 * t[:, None] + phase)
    dq = 0.8 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t[:, None] + phase)
    tau_cmd = 10 * np.sin(2 * np.pi * 1.3 * t[:, None] + phase) + rng.normal(0, 0.1, (n, 7))
    tau_safe = np.clip(tau_cmd, -8.0, 8.0)
    active = np.zeros((n, len(CONSTRAINTS)), dtype=bool)
    active[:, CONSTRAINTS.index("torque:panda_joint2")] = np.abs(tau_cmd[:, 1]) > 8.0
    active[300:420, CONSTRAINTS.index("position:panda_joint4:upper")] = True
    active[1800:1850, CONSTRAINTS.index("collision:panda_link5~panda_hand")] = True
    dist = 0.08 + 0.05 * np.sin(2 * np.pi * 0.7 * t)
    pair = np.where(np.arange(n) % 2 == 0, 0, 1)
    if n > 1820:
        dist[1820], pair[1820] = 0.0123, 0  # the run's closest approach
    stages = rng.gamma(4.0, 10.0, (n, len(STAGES)))
    return dict(t=t, q=q, dq=dq, tau_cmd=tau_cmd, tau_safe=tau_safe, active=active, dist=dist, pair=pair,
                stages=stages, norm=np.linalg.norm(tau_cmd - tau_safe, axis=1))


def record(rec: Recorder, run: dict[str, np.ndarray], start: int = 0, stop: int | None = None,
           service_every: int = 0) -> list[float]:
    """Append ticks [start, stop) and return each append's wall cost (s)."""
    costs = []
    pair_names = [c.split(":", 1)[1] for c in CONSTRAINTS if c.startswith("collision:")]
    stop = len(run["t"]) if stop is None else stop
    for k in range(start, stop):
        values = run["stages"][k].tolist()  # by name, or (as the control loop gives them) a tuple in order
        stage = tuple(values) if k % 2 else dict(zip(STAGES, values, strict=True))
        pair = pair_names[run["pair"][k]] if k % 3 else int(run["pair"][k])  # names and indices both work
        t0 = time.perf_counter()
        rec.append(k, run["t"][k], run["q"][k], run["dq"][k], run["tau_cmd"][k], run["tau_safe"][k],
                   run["active"][k], run["norm"][k], pair, run["dist"][k], stage,
                   "running" if k < 1500 else "stopped")
        costs.append(time.perf_counter() - t0)
        if service_every and k % service_every == 0:
            rec.service(300e-6)
    return costs


@pytest.fixture(scope="module")
def panda_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray], dict[str, float]]:
    """2500 Panda ticks at 1 kHz (two full 1000-tick batches + a partial one), two stops and a fault."""
    path = tmp_path_factory.mktemp("rec") / "panda.rrd"
    run = synthetic_run(2500)
    rec = Recorder(urdf_robot("panda"), rate_hz=1000, constraint_names=CONSTRAINTS, path=path, capacity=1000,
                   run_info={"policy": "sine", "backend": "mujoco"})
    costs = record(rec, run, 0, 1200)
    rec.stop_event(1200, run["t"][1200], 2, "policy raised ValueError('boom')")
    rec.event(1300, run["t"][1300], "ERROR", "fault: motor 3 stale")
    costs += record(rec, run, 1200, 2000)
    rec.stop_event(2000, run["t"][2000], 0, "watchdog: 20 commands late")
    costs += record(rec, run, 2000)
    t0 = time.perf_counter()
    rec.close()
    close_s = time.perf_counter() - t0
    return path, run, {"append_us": float(np.median(costs) * 1e6), "append_mean_us": float(np.mean(costs) * 1e6),
                       "close_ms": close_s * 1e3}


# --------------------------------------------------------------------------- the main recording


def test_recording_verifies_and_reads_back_every_tick(panda_run) -> None:
    path, run, _ = panda_run
    ok, message = verify_rrd(path)
    assert ok, message
    data = read_recording(path)
    assert data.has_footer and data.application_id == "tether"
    assert data.joint_names == PANDA_JOINTS and data.constraint_names == CONSTRAINTS
    ticks = np.arange(2500)
    for k, j in enumerate(PANDA_JOINTS):
        for quantity in ("q", "dq", "tau_cmd", "tau_safe"):
            s = data.joint(j, quantity)
            assert len(s) == 2500, (j, quantity)  # exactly one row per tick, no duplicates
            np.testing.assert_array_equal(s.tick, ticks)
            np.testing.assert_array_equal(s.values, run[quantity][:, k])  # float64 all the way
            np.testing.assert_allclose(s.time_s, run["t"], atol=1e-9)  # sim_time is stored in ns
    for k, c in enumerate(CONSTRAINTS):
        np.testing.assert_array_equal(data.constraint(c).values, run["active"][:, k].astype(float))
    np.testing.assert_array_equal(data.safety("nearest_distance").values, run["dist"])
    np.testing.assert_array_equal(data.safety("nearest_pair").values, run["pair"].astype(float))
    np.testing.assert_array_equal(data.timing("policy").values, run["stages"][:, 1])
    np.testing.assert_allclose(data.timing("total").values, run["stages"].sum(axis=1))
    assert data.stop_state_names[0] == "running"


def _static_series_names(path: Path) -> dict[str, list[str]]:
    """SeriesLines names per entity, as the viewer reads them from the file."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    out: dict[str, list[str]] = {}
    for chunk in reader.store(store=reader.recordings()[0]).stream():
        rb = chunk.to_record_batch()
        if chunk.is_static and "SeriesLines:names" in rb.schema.names:
            out[chunk.entity_path] = rb.column("SeriesLines:names").to_pylist()[-1]
    return out


def test_series_are_one_entity_per_quantity_with_a_named_series_per_joint(panda_run) -> None:
    # a send costs per entity, not per value: the joints share one entity per quantity, the
    # constraints one per kind, and the viewer still shows (and names) one series each
    path = panda_run[0]
    data = read_recording(path)
    names = _static_series_names(path)
    for quantity in ("q", "dq", "tau_cmd", "tau_safe"):
        assert names[f"/joints/{quantity}"] == [f"{j} {quantity}" for j in PANDA_JOINTS]
        assert data.series[f"/joints/{quantity}"].values.shape == (2500, len(PANDA_JOINTS))
    assert not any(e.startswith(f"/joints/{j}") for e in data.entities for j in PANDA_JOINTS)
    assert names["/timing"] == [f"{s} [us]" for s in (*STAGES, "total")]
    kinds = list(dict.fromkeys(c.split(":", 1)[0] for c in CONSTRAINTS))
    assert {e for e in data.entities if e.startswith("/safety/active/")} == {f"/safety/active/{k}" for k in kinds}
    for kind in kinds:
        assert names[f"/safety/active/{kind}"] == [c for c in CONSTRAINTS if c.startswith(f"{kind}:")]
    # changes only: a kind's rows are the first tick and the ticks where one of its constraints changed
    cols = [k for k, c in enumerate(CONSTRAINTS) if c.startswith("collision:")]
    a = panda_run[1]["active"][:, cols]
    expected_rows = 1 + int((a[1:] != a[:-1]).any(axis=1).sum())
    assert len(data.series["/safety/active/collision"]) == expected_rows < len(a)
    assert data.joint("no_such_joint", "q").tick.size == 0 and data.timing("no_such_stage").tick.size == 0


def test_events_text_and_stops(panda_run) -> None:
    data = read_recording(panda_run[0])
    logged = [e for e in data.events if not e.text.startswith(FIRST_ACTIVE_PREFIX)]
    # a stop's level follows from it: category 0 (torque off at once) is an error
    assert [(e.tick, e.level) for e in logged] == [(1200, "WARN"), (1300, "ERROR"), (2000, "ERROR")]
    assert logged[1].text == "fault: motor 3 stale"
    # and the recorder adds one INFO event per constraint, at the tick it first became active
    first = {e.text.split(": ", 1)[1]: (e.tick, e.level) for e in data.events if e.text.startswith(FIRST_ACTIVE_PREFIX)}
    active = panda_run[1]["active"]
    assert first == {c: (int(np.argmax(active[:, k])), "INFO") for k, c in enumerate(CONSTRAINTS)
                     if active[:, k].any()}
    assert [(s.category, s.reason, s.tick) for s in data.stops] == [
        (2, "policy raised ValueError('boom')", 1200), (0, "watchdog: 20 commands late", 2000)]
    assert math.isclose(data.stops[0].time_s, 1.2)


def test_summarize_numbers(panda_run) -> None:
    path, run, _ = panda_run
    s = summarize(path)
    assert s["ticks"] == 2500 and s["first_tick"] == 0 and s["last_tick"] == 2499
    assert s["duration_s"] == pytest.approx(2.5) and s["rate_hz"] == pytest.approx(1000.0)
    assert s["robot"] == "panda" and s["policy"] == "sine" and s["rate_hz_nominal"] == 1000.0
    expected = {c: int(run["active"][:, k].sum()) for k, c in enumerate(CONSTRAINTS)}
    assert s["interventions"] == expected
    assert s["interventions"]["position:panda_joint4:upper"] == 120
    assert s["stops"] == [
        {"category": 2, "cause": None, "reason": "policy raised ValueError('boom')", "tick": 1200,
         "time_s": pytest.approx(1.2)},
        {"category": 0, "cause": None, "reason": "watchdog: 20 commands late", "tick": 2000,
         "time_s": pytest.approx(2.0)},
    ]
    assert s["min_collision_distance_m"] == pytest.approx(0.0123)
    assert s["min_collision_tick"] == 1820 and s["min_collision_pair"] == "panda_link5~panda_hand"
    for k, stage in enumerate(STAGES):
        x = run["stages"][:, k]
        assert s["stage_us"][stage] == {"p50": pytest.approx(np.percentile(x, 50)),
                                        "p99": pytest.approx(np.percentile(x, 99)), "max": pytest.approx(x.max())}
    total = run["stages"].sum(axis=1)
    assert s["tick_us"]["p99"] == pytest.approx(np.percentile(total, 99))
    firsts = sum(1 for k in range(len(CONSTRAINTS)) if run["active"][:, k].any())
    assert s["events"]["by_level"] == {"WARN": 1, "ERROR": 2, "INFO": firsts} and s["complete"] is True
    json.dumps(s)  # the CLI prints it as JSON


def test_run_info_and_blueprint_are_in_the_file(panda_run) -> None:
    data = read_recording(panda_run[0])
    assert data.info["robot"] == "panda" and data.info["rate_hz"] == 1000.0 and data.info["backend"] == "mujoco"
    assert data.info["tether_version"] and data.info["rerun_version"] == rr.__version__
    assert data.info["stages"] == list(STAGES)
    from rerun.chunk import RrdReader

    # the layout while running, and the one built at close from what the run did (the viewer shows the last)
    assert len(RrdReader(panda_run[0]).blueprints()) == 2


def test_robot_geometry_and_joint_transforms(panda_run) -> None:
    data = read_recording(panda_run[0])
    # 11 visual (.dae) + 9 collision (.stl) meshes, all found and embedded.
    assert len(data.assets) == 20 and all(size > 1000 for size in data.assets.values())
    assert "/tf_static" not in data.entities  # our own transforms replace the importer's q = 0 ones
    for j in PANDA_JOINTS:  # 50 Hz of a 1 kHz run: every 20th tick
        assert data.transform_rows_for(j) == 125
    fixed_and_locked = {"panda_joint8", "panda_hand_joint", "panda_hand_tcp_joint", "panda_finger_joint1",
                        "panda_finger_joint2"}
    assert {e.rsplit("/", 1)[1] for e in data.static_transforms} == fixed_and_locked


def test_stage_times_as_a_tuple_must_have_one_per_stage(tmp_path: Path) -> None:
    rec = Recorder(urdf_robot("panda"), rate_hz=100, constraint_names=CONSTRAINTS, path=tmp_path / "s.rrd",
                   log_robot=False)
    z = np.zeros(7)
    with pytest.raises(ValueError, match="one per stage"):
        rec.append(0, 0.0, z, z, z, z, None, 0.0, None, None, (1.0, 2.0), 0)
    rec.append(0, 0.0, z, z, z, z, None, 0.0, None, None, (1.0,) * (len(STAGES) + 1), 0)  # with the total
    rec.close()
    assert read_recording(tmp_path / "s.rrd").ticks.tick.tolist() == [0]


def test_append_takes_any_numeric_vectors_and_refuses_wrong_lengths(tmp_path: Path) -> None:
    # the row writer is compiled for float64 vectors and a tuple of floats; everything else (lists,
    # other dtypes, a strided view, int stage times) is given to it as those, with the same row as the result
    path = tmp_path / "types.rrd"
    rec = Recorder(urdf_robot("panda"), rate_hz=100, constraint_names=CONSTRAINTS, path=path, capacity=100,
                   log_robot=False)
    q = np.linspace(-1.0, 1.0, 7)
    as_given = [q, q.tolist(), q.astype(np.float32), np.arange(7), q[::-1].copy()[::-1]]  # last: a strided view
    mask = np.zeros(len(CONSTRAINTS), dtype=bool)
    mask[2] = True
    for k, v in enumerate(as_given):
        rec.append(k, k * 0.01, v, q, q, q, mask if k % 2 else None, 0.5, None, None, (1.0,) * len(STAGES))
    n_good = len(as_given)
    with pytest.raises(ValueError):  # a 6-vector for a 7-joint robot: refused, the row not counted
        rec.append(n_good, n_good * 0.01, q[:6], q, q, q, None, 0.0, None, None, (1.0,) * len(STAGES))
    with pytest.raises(ValueError):
        rec.append(n_good, n_good * 0.01, q, q, q, q, mask[:-1], 0.0, None, None, (1.0,) * len(STAGES))
    rec.append(n_good, n_good * 0.01, q, q, q, q, None, 0.0, None, None, (1, 2, 3, 4, 5))  # ints
    rec.close()
    data = read_recording(path)
    assert len(data.ticks) == n_good + 1
    expected = [np.asarray(v, dtype=float) for v in as_given] + [q]
    for j, name in enumerate(PANDA_JOINTS):
        np.testing.assert_allclose(data.joint(name, "q").values, [e[j] for e in expected], rtol=1e-7)
    np.testing.assert_array_equal(data.constraint(CONSTRAINTS[2]).values, [0, 1, 0, 1, 0, 0])
    np.testing.assert_array_equal(data.timing("policy").values, [1.0] * n_good + [2.0])


def test_the_compiled_append_refuses_wrong_lengths_and_takes_other_types_as_the_loops(tmp_path: Path) -> None:
    """One row writer, locked to the types recorders were built for: a wrong length (a vector, the
    mask, the stage times of another recorder's stage count) is refused without counting the row;
    another type (a list, stage times by name) is written as the loop's types would be."""
    robot = urdf_robot("panda")
    q = np.linspace(-1.0, 1.0, 7)
    stages = (1.0,) * len(STAGES)
    # a recorder with one more stage: the compiled append now also takes its 6 and 7 stage times
    more = Recorder(robot, rate_hz=100, constraint_names=CONSTRAINTS, path=tmp_path / "more.rrd", capacity=100,
                    log_robot=False, stages=(*STAGES, "monitor"))
    with pytest.raises(ValueError, match="one per stage"):  # 5 stage times for 6 stages
        more.append(0, 0.0, q, q, q, q, None, 0.5, None, None, stages)
    more.close()
    path = tmp_path / "locked.rrd"
    rec = Recorder(robot, rate_hz=100, constraint_names=CONSTRAINTS, path=path, capacity=100, log_robot=False)
    rec.append(0, 0.0, q, q, q, q, None, 0.5, None, None, stages)
    for vec, tau, mask, su, message in ((q[:6], q, None, stages, "q has 6 values"),
                                        (q, q[:6], None, stages, "tau_safe has 6 values"),
                                        (q, q, np.zeros(len(CONSTRAINTS) - 1, dtype=bool), stages, "active mask"),
                                        (q, q, None, stages + (2.0, 3.0), "one per stage")):  # 7 for 5 stages
        with pytest.raises(ValueError, match=message):
            rec.append(1, 0.01, vec, q, q, tau, mask, 0.0, None, None, su)
    rec.append(1, 0.01, q, q, q, q, None, 0.5, None, None, stages + (4.0,))  # with the total
    rec.append(2, 0.02, (-q).tolist(), q, q, q, None, 0.5, None, None, stages)
    rec.append(3, 0.03, q, q, q, q, None, 0.5, None, None, dict(zip(STAGES, stages, strict=True)))
    rec.close()
    data = read_recording(path)
    assert len(data.ticks) == 4
    np.testing.assert_array_equal(data.joint(PANDA_JOINTS[0], "q").values, [q[0], q[0], -q[0], q[0]])
    np.testing.assert_array_equal(data.timing("total").values[:2], [float(len(STAGES)), 4.0])


def test_batch_length_defaults_to_seconds_of_ticks_for_a_file_and_one_second_live(tmp_path: Path) -> None:
    """A send costs about the same for 1000 rows or 4000: a file-only recording batches FILE_BATCH_S
    of ticks, at most FILE_BATCH_TICKS (never fewer than LIVE_BATCH_TICKS; a live viewer gets
    LIVE_BATCH_TICKS, see the connect test); an explicit capacity is kept. A run of no whole number
    of batches is complete."""
    from tether.runtime.recorder import FILE_BATCH_S, FILE_BATCH_TICKS

    robot = urdf_robot("panda")
    assert LIVE_BATCH_TICKS < round(FILE_BATCH_S * 250) < FILE_BATCH_TICKS < round(FILE_BATCH_S * 1000)
    for rate, expected in ((100.0, LIVE_BATCH_TICKS), (250.0, round(FILE_BATCH_S * 250)),
                           (500.0, min(FILE_BATCH_TICKS, round(FILE_BATCH_S * 500))), (1000.0, FILE_BATCH_TICKS)):
        rec = Recorder(robot, rate_hz=rate, constraint_names=CONSTRAINTS, path=tmp_path / f"b{rate:g}.rrd",
                       log_robot=False)
        assert rec.capacity == expected
        rec.close()
    assert Recorder(robot, rate_hz=500, constraint_names=CONSTRAINTS, path=tmp_path / "c.rrd", capacity=300,
                    log_robot=False).capacity == 300
    path = tmp_path / "long.rrd"
    run = synthetic_run(2 * min(FILE_BATCH_TICKS, round(FILE_BATCH_S * 500)) + 123)
    rec = Recorder(robot, rate_hz=500, constraint_names=CONSTRAINTS, path=path, deferred_send=True)
    record(rec, run, service_every=5)
    rec.close()
    np.testing.assert_array_equal(read_recording(path).joint("panda_joint2", "q").values, run["q"][:, 1])


def test_close_is_idempotent_and_closed_mid_batch_is_complete(tmp_path: Path) -> None:
    path = tmp_path / "mid.rrd"
    run = synthetic_run(1234)
    rec = Recorder(urdf_robot("panda"), rate_hz=1000, constraint_names=CONSTRAINTS, path=path, capacity=500)
    record(rec, run)
    rec.close()
    size = path.stat().st_size
    rec.close()  # second close: nothing happens
    rec.append(9999, 9.999, run["q"][0], run["dq"][0], run["tau_cmd"][0], run["tau_safe"][0], None, 0.0, None,
               None, {}, 0)  # after close: dropped, no exception (a SIGINT may race the loop)
    assert path.stat().st_size == size and rec.closed
    assert verify_rrd(path).ok
    data = read_recording(path)
    assert len(data.joint("panda_joint3", "tau_safe")) == 1234
    np.testing.assert_array_equal(data.joint("panda_joint3", "q").tick, np.arange(1234))


def test_deferred_sending_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    path = tmp_path / "deferred.rrd"
    run = synthetic_run(2300)
    rec = Recorder(urdf_robot("panda"), rate_hz=1000, constraint_names=CONSTRAINTS, path=path, capacity=400,
                   deferred_send=True)
    record(rec, run, 0, 1000, service_every=7)  # batches sent in the slack time
    assert rec.pending_sends >= 0
    record(rec, run, 1000)  # no service at all: spare buffers take the ticks, nothing is sent inline
    assert rec.inline_drains == 0 and rec.pending_sends > 0
    rec.flush()
    assert rec.pending_sends == 0
    rec.close()
    data = read_recording(path)
    s = data.joint("panda_joint7", "dq")
    np.testing.assert_array_equal(s.tick, np.arange(2300))
    np.testing.assert_array_equal(s.values, run["dq"][:, 6])
    assert data.transform_rows_for("panda_joint1") == 115


def test_deferred_sending_past_its_spare_buffers_sends_the_backlog_and_loses_nothing(tmp_path: Path) -> None:
    path = tmp_path / "backlog.rrd"
    run = synthetic_run(2300)
    rec = Recorder(urdf_robot("panda"), rate_hz=1000, constraint_names=CONSTRAINTS, path=path, capacity=400,
                   deferred_send=True, max_batches=2)
    record(rec, run, 0)  # never serviced: with two buffers only, each full batch sends the backlog
    assert rec.inline_drains == 2  # batches 2 and 4 found no spare buffer (each drain frees both)
    rec.close()
    s = read_recording(path).joint("panda_joint3", "tau_safe")
    np.testing.assert_array_equal(s.tick, np.arange(2300))
    np.testing.assert_array_equal(s.values, run["tau_safe"][:, 2])


def test_file_of_a_killed_process_is_readable(tmp_path: Path) -> None:
    """No close (SIGKILL): whatever was sent is still readable; the file just has no footer."""
    path = tmp_path / "killed.rrd"
    script = f"""
import os, numpy as np, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_recorder import urdf_robot, CONSTRAINTS
from tether.runtime.recorder import Recorder
rec = Recorder(urdf_robot("panda"), rate_hz=500, constraint_names=CONSTRAINTS, path={str(path)!r}, capacity=300)
z, m = np.zeros(7), np.zeros(len(CONSTRAINTS), bool)
for k in range(700):
    rec.append(k, k / 500, z, z, z, z, m, 0.0, None, None, {{}}, 0)
rec._rec.flush()
os._exit(0)
"""
    subprocess.run([*_python(), "-c", script], check=True, timeout=120)
    ok, _ = verify_rrd(path)
    assert not ok  # no footer...
    data = read_recording(path)  # ...but the two full batches are there
    assert not data.has_footer and len(data.joint("panda_joint1", "q")) == 600


def _python() -> list[str]:
    import sys

    return [sys.executable]


# --------------------------------------------------------------------------- URDFs


@pytest.mark.parametrize("name", list(URDFS))
def test_urdf_logs_with_all_meshes(tmp_path: Path, name: str) -> None:
    robot = urdf_robot(name)
    n_meshes = sum(1 for m in ET.parse(robot.urdf_path).getroot().iter("mesh") if m.get("filename"))
    path = tmp_path / f"{name}.rrd"
    nj = len(robot.joint_names)
    with Recorder(robot, rate_hz=100, path=path, transform_rate_hz=100) as rec:
        assert rec.missing_meshes == [] and rec.mesh_count == n_meshes and rec.mesh_assets == n_meshes
        for k in range(30):
            q = np.full(nj, 0.01 * k)
            rec.append(k, k / 100, q, q, q, q, None, 0.0, None, None, {"policy": 1.0}, 0)
    assert verify_rrd(path).ok
    data = read_recording(path)
    assert len(data.assets) == n_meshes and all(v > 0 for v in data.assets.values())
    for j in robot.joint_names:
        assert data.transform_rows_for(j) == 30
        assert len(data.joint(j, "q")) == 30


@pytest.mark.parametrize("name", ["panda", "ur5", "z1", "so101"])
def test_vectorised_joint_transforms_match_rerun(name: str) -> None:
    """Our numpy FK per joint equals rerun's own UrdfJoint.compute_transform (revolute and prismatic)."""
    tree = rr.urdf.UrdfTree.from_file_path(ROBOTS_DIR / URDFS[name])
    values = np.linspace(-1.2, 1.2, 7)
    checked = 0
    for joint in tree.joints():
        if joint.joint_type not in ("revolute", "continuous", "prismatic"):
            continue
        vals = values * (0.02 if joint.joint_type == "prismatic" else 1.0)
        trans, quat = _MovingJoint(joint, 0, 1.0, 0.0).poses(vals)
        for k, v in enumerate(vals):
            ref = joint.compute_transform(float(v), clamp=False)
            t_ref = np.asarray(ref.translation.as_arrow_array().to_pylist()[0])
            q_ref = np.asarray(ref.quaternion.as_arrow_array().to_pylist()[0])
            np.testing.assert_allclose(trans[k], t_ref, atol=2e-6)
            assert min(np.abs(quat[k] - q_ref).max(), np.abs(quat[k] + q_ref).max()) < 2e-6  # q ~ -q
        checked += 1
    assert checked >= 2


def test_mimic_joint_follows_its_leader(tmp_path: Path) -> None:
    """panda_finger_joint2 mimics joint1: controlling joint1 animates both."""
    robot = urdf_robot("panda")
    robot.joint_names = [*PANDA_JOINTS, "panda_finger_joint1"]
    robot.locked_joints = {}
    path = tmp_path / "mimic.rrd"
    with Recorder(robot, rate_hz=100, path=path, transform_rate_hz=100) as rec:
        for k in range(10):
            q = np.zeros(8)
            q[7] = 0.004 * k
            rec.append(k, k / 100, q, q, q, q, None, 0.0, None, None, {}, 0)
    data = read_recording(path)
    assert data.transform_rows_for("panda_finger_joint1") == 10
    assert data.transform_rows_for("panda_finger_joint2") == 10


# --------------------------------------------------------------------------- viewer, analytics, costs


def test_viewer_urls_must_be_loopback() -> None:
    assert check_loopback_url("rerun+http://127.0.0.1:9876/proxy")
    for bad in ("rerun+http://192.168.1.5:9876/proxy", "rerun+http://example.com:9876/proxy", "http://x"):
        with pytest.raises(ValueError):
            check_loopback_url(bad)
    with pytest.raises(ValueError):
        Recorder(urdf_robot("double_pendulum"), rate_hz=100, connect_url="rerun+http://10.0.0.1:9876/proxy")
    with pytest.raises(ValueError):
        Recorder(urdf_robot("double_pendulum"), rate_hz=100)  # no file and no viewer


def test_bad_arguments_fail_before_the_file_is_created(tmp_path: Path) -> None:
    robot = urdf_robot("double_pendulum")
    robot.joint_names = ["joint1", "no_such_joint"]
    path = tmp_path / "never.rrd"
    with pytest.raises(ValueError, match="no_such_joint"):
        Recorder(robot, rate_hz=100, path=path)
    assert not path.exists()
    with pytest.raises(ValueError):
        Recorder(urdf_robot("double_pendulum"), rate_hz=0, path=path)
    with pytest.raises(OSError, match="cannot write the recording"):
        Recorder(urdf_robot("double_pendulum"), rate_hz=100, path="/proc/tether-nope/x.rrd")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_streams_to_a_local_server_and_the_file_at_once(tmp_path: Path) -> None:
    port = _free_port()
    server = subprocess.Popen([*rerun_executable(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              env=rerun_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        path = tmp_path / "both.rrd"
        with Recorder(urdf_robot("double_pendulum"), rate_hz=100, path=path,
                      connect_url=f"rerun+http://127.0.0.1:{port}/proxy") as rec:
            assert rec.viewer_url is not None
            assert rec.capacity == LIVE_BATCH_TICKS  # a viewer shows each batch once sent: ~1 s ones
            for k in range(50):
                rec.append(k, k / 100, [0.1, 0.2], [0, 0], [0, 0], [0, 0], None, 0.0, None, None, {}, 0)
        assert verify_rrd(path).ok and len(read_recording(path).joint("joint1", "q")) == 50
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_rerun_cli_leaves_the_users_analytics_config_alone(tmp_path: Path, monkeypatch, panda_run) -> None:
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    for var in ("XDG_CONFIG_HOME", "XDG_CACHE_HOME", "XDG_DATA_HOME", "CI", "FORCE_RERUN_ANALYTICS"):
        monkeypatch.delenv(var, raising=False)
    ok, message = verify_rrd(panda_run[0])
    assert ok, message
    assert "usage data" not in message  # no first-run disclaimer
    assert not (home / ".config" / "rerun").exists()  # the user's config: neither created nor changed
    assert not (home / ".local" / "share" / "rerun").exists()
    cfg = Path(rerun_env()["XDG_CONFIG_HOME"]) / "rerun" / "analytics.json"
    assert json.loads(cfg.read_text())["analytics_enabled"] is False
    assert cfg.is_relative_to(home / ".cache" / "tether")


def test_append_and_flush_cost(panda_run, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Micro-measurement, printed and not asserted (shared 2-core machine)."""
    _, run, costs = panda_run
    rec = Recorder(urdf_robot("panda"), rate_hz=1000, constraint_names=CONSTRAINTS, path=tmp_path / "cost.rrd",
                   capacity=1000, deferred_send=True)
    calls = [0]
    send_columns = rec._rec.send_columns

    def counted(*args, **kwargs):  # counts the real calls, changes nothing
        calls[0] += 1
        return send_columns(*args, **kwargs)

    rec._rec.send_columns = counted
    record(rec, run, 0, 1000)  # first batch: every constraint also sends its initial value
    rec.flush()
    first_sends, calls[0] = calls[0], 0
    record(rec, run, 1000, 2000)  # steady state: only the constraints that changed are sent
    t0 = time.perf_counter()
    while rec.service(1.0):
        pass
    flush_ms = (time.perf_counter() - t0) * 1e3
    sends = calls[0]
    rec.close()
    with capsys.disabled():
        print(f"\n[recorder cost] append median {costs['append_us']:.1f} us (mean {costs['append_mean_us']:.1f} us "
              f"incl. inline batch sends); one 1000-tick Panda batch = {sends} send_columns calls "
              f"({first_sends} for the first), "
              f"{flush_ms:.1f} ms ({flush_ms / sends * 1e3:.0f} us per call, {flush_ms:.1f} us per tick); "
              f"close {costs['close_ms']:.1f} ms")
