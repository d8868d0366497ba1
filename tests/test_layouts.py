"""Each kind of recording read back: its layout's views and what they hold, its events, its size per tick."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from tether.runtime.layouts import (
    DISTANCE_LIMITS_ENTITY,
    Q_LIMITS_ENTITY,
    SUMMARY_ENTITY,
    TAU_LIMITS_ENTITY,
    ViewInfo,
    read_blueprint,
)
from tether.runtime.recorder import (
    FIRST_ACTIVE_PREFIX,
    STOP_EVENT_RE,
    constraint_kind,
    format_stop_event,
    stop_event_level,
)
from tether.runtime.recording import read_recording, summarize
from tether.tools.cli import main


def tether_json(*argv: str) -> tuple[int, dict]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main([*argv, "--json"])
    return code, json.loads(out.getvalue())


@pytest.fixture(scope="module")
def deploy_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("layouts") / "sine.rrd"
    code, run = tether_json("deploy", "--robot", "panda", "--policy", "sine", "--rate", "500", "--duration", "1.5",
                            "--log", str(path))
    assert code == 0
    return path, run


def by_name(views: list[ViewInfo]) -> dict[str, ViewInfo]:
    return {v.name: v for v in views}


def frame_origins(robot, q_rows: np.ndarray) -> np.ndarray:
    data = robot.model.createData()
    pts = []
    for q in q_rows:
        pin.framesForwardKinematics(robot.model, data, robot.configuration(q))
        pts.extend(np.array(f.translation) for f in data.oMf)
    return np.array(pts)


def test_deploy_layout_frames_the_arm_and_plots_each_joint_against_its_limits(deploy_run, panda) -> None:
    path, _ = deploy_run
    views = read_blueprint(path)
    named = by_name(views)
    (view3d,) = [v for v in views if v.kind == "3D"]
    assert view3d.origin == "/robot/panda" and view3d.name == "panda (deploy)"
    # the camera looks at the middle of where the arm went and from outside it
    data = read_recording(path)
    pts = frame_origins(panda, data.series["/joints/q"].values)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    target, eye = np.array(view3d.eye_target), np.array(view3d.eye_position)
    assert np.all(lo <= target) and np.all(target <= hi)
    assert np.any(eye < lo) or np.any(eye > hi)
    lim = panda.limits
    for k, joint in enumerate(panda.joint_names):
        q_view = named[f"{joint} q [rad]"]
        assert q_view.entities == ["/joints/q", Q_LIMITS_ENTITY]
        assert q_view.visible_series["/joints/q"] == [i == k for i in range(7)]
        assert q_view.visible_series[Q_LIMITS_ENTITY] == [i == k for i in range(7)] * 2
        assert q_view.y_range[0] < lim.q_min[k] < lim.q_max[k] < q_view.y_range[1]
        tau_view = named[f"{joint} tau_safe [Nm]"]
        assert tau_view.entities == ["/joints/tau_safe", TAU_LIMITS_ENTITY]
        assert tau_view.visible_series[TAU_LIMITS_ENTITY] == [i == k for i in range(7)] * 2
    # the limit lines are data in the file: q_min then q_max per joint, -tau_max then +tau_max
    assert np.allclose(data.series[Q_LIMITS_ENTITY].values[0], np.concatenate([lim.q_min, lim.q_max]))
    assert np.allclose(data.series[TAU_LIMITS_ENTITY].values[-1], np.concatenate([-lim.tau_max, lim.tau_max]))
    # tau_cmd on its own plot, its axis clipped to a readable range (a command can be far past tau_max)
    (cmd,) = [v for v in views if v.entities == ["/joints/tau_cmd"]]
    assert cmd.y_range == pytest.approx((-1.5 * lim.tau_max.max(), 1.5 * lim.tau_max.max()))
    dist = named["nearest collision distance [m]"]
    assert dist.entities == ["/safety/nearest_distance", DISTANCE_LIMITS_ENTITY]
    influence, d_min = data.series[DISTANCE_LIMITS_ENTITY].values[0]
    assert dist.y_range == pytest.approx((0.0, 1.5 * influence)) and 0 < d_min < influence
    docs = {v.origin for v in views if v.kind == "TextDocument"}
    assert docs == {SUMMARY_ENTITY, "/meta/run_info"}
    assert [v.origin for v in views if v.kind == "TextLog"] == ["/events"]


def test_the_activity_plots_show_exactly_the_constraints_that_acted(deploy_run) -> None:
    path, _ = deploy_run
    data = read_recording(path)
    acted = {c for c in data.constraint_names if data.constraint(c).values.any()}
    assert len(acted) > 5 and len(acted) < len(data.constraint_names)  # the sweeps hit some, not all
    shown = set()
    views = [v for v in read_blueprint(path) if v.kind == "TimeSeries"
             and any(e.startswith("/safety/active/") for e in v.entities)]
    for v in views:
        (ent,) = v.entities
        kind = ent.rsplit("/", 1)[1]
        names = [c for c in data.constraint_names if constraint_kind(c) == kind]
        mask = v.visible_series[ent]
        assert len(mask) == len(names) and any(mask)
        shown |= {c for c, m in zip(names, mask, strict=True) if m}
    assert shown == acted
    # one kind's plot per kind that acted, derived from the names (the prefix before the first ':')
    assert {v.entities[0].rsplit("/", 1)[1] for v in views} == {constraint_kind(c) for c in acted}


def test_each_constraint_has_an_event_at_its_first_active_tick(deploy_run) -> None:
    path, _ = deploy_run
    data = read_recording(path)
    firsts = {e.text.split(": ", 1)[1]: (e.tick, e.level) for e in data.events
              if e.text.startswith(FIRST_ACTIVE_PREFIX)}
    expected = {}
    for c in data.constraint_names:
        s = data.constraint(c)
        if s.values.any():
            expected[c] = (int(s.tick[np.argmax(s.values > 0.5)]), "INFO")
    assert firsts == expected
    text = _summary_text(path)  # the summary document names them too
    assert "constraints that acted" in text and all(c in text for c in expected)


def _summary_text(path: Path) -> str:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    for chunk in reader.store(store=reader.recordings()[0]).stream():
        if chunk.entity_path == SUMMARY_ENTITY:
            return chunk.to_record_batch().column("TextDocument:text").to_pylist()[-1][0]
    raise AssertionError("no summary document")


def test_deploy_reports_log_bytes_per_tick_within_a_kilobyte(deploy_run) -> None:
    path, run = deploy_run
    assert 100 < run["log_bytes_per_tick"] <= 1024
    # the ticks' share of the file: what it has past its static part (meshes, layouts) is about that
    assert run["log_bytes_per_tick"] * run["ticks"] < path.stat().st_size


def test_stop_events_carry_cause_and_a_level_that_says_whether_it_is_a_problem() -> None:
    assert stop_event_level(2, "user") == "INFO"  # the end of the run, an interrupt
    assert stop_event_level(2, "infeasible") == "WARN"
    assert stop_event_level(1, "watchdog") == "WARN" and stop_event_level(0, "watchdog") == "ERROR"
    assert stop_event_level(2, "fault") == "ERROR"
    m = STOP_EVENT_RE.match(format_stop_event(2, "end of run", "user"))
    assert m is not None and m.groups() == ("2", "user", "end of run")
    old = STOP_EVENT_RE.match("stop category=0: watchdog: late")  # recordings from before causes
    assert old is not None and old.groups() == ("0", None, "watchdog: late")


def test_hil_recording_layout_and_its_end_of_run_stop(tmp_path) -> None:
    path = tmp_path / "hil.rrd"
    code, run = tether_json("hil", "--robot", "panda", "--policy", "sine", "--rate", "500", "--duration", "0.5",
                            "--lockstep", "--log", str(path))
    assert code == 0
    assert 100 < run["log_bytes_per_tick"] <= 1024
    views = read_blueprint(path)
    assert [v.name for v in views if v.kind == "3D"] == ["panda (hil)"]
    data = read_recording(path)
    (end,) = [s for s in data.stops if s.reason == "end of run"]
    assert end.cause == "user"
    (event,) = [e for e in data.events if STOP_EVENT_RE.match(e.text)]
    assert event.level == "INFO"
    # the command's count and the recording's agree; a changed command counts the stop's braking too
    s = summarize(data)
    assert s["constraint_ticks"] == run["interventions"]["total"] <= s["intervention_ticks"]


def test_robots_list_is_what_robots_prints() -> None:
    code, listed = tether_json("robots", "list")
    assert code == 0 and listed == tether_json("robots")[1]
    assert "panda" in {r["name"] for r in listed["robots"]}


def test_inspect_json_into_a_closed_pipe_exits_cleanly(deploy_run) -> None:
    path, _ = deploy_run
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before anything is written (`| head` that has exited)
    exe = Path(sys.executable).parent / "tether"
    try:
        proc = subprocess.run([str(exe), "inspect", str(path), "--json"], stdout=write_end, stderr=subprocess.PIPE,
                              text=True, timeout=120, check=False)
    finally:
        os.close(write_end)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_fuzz_log_records_the_campaign_in_the_fuzz_layout(tmp_path) -> None:
    path = tmp_path / "fuzz.rrd"
    code, res = tether_json("fuzz", "--robot", "panda", "--attack", "all", "--ticks", "1000", "--log", str(path))
    assert code == 0 and res["log"] == str(path) and 100 < res["log_bytes_per_tick"] <= 1024
    data = read_recording(path)
    assert len(data.ticks) == 1000 and data.info["kind"] == "fuzz"
    episodes = [e.text for e in data.events if e.text.startswith("episode ")]
    from tether.runtime.fuzz import ATTACKS

    assert len(episodes) >= len(ATTACKS)  # every attack in turn, one per episode
    assert episodes == [f"episode {k + 1}: attack {ATTACKS[k % len(ATTACKS)]}" for k in range(len(episodes))]
    assert len(data.stops) == res["stops"] and all(s.cause for s in data.stops)
    assert sorted(s.cause for s in data.stops) == sorted(c for c, n in res["stops_by_cause"].items()
                                                         for _ in range(n))
    views = read_blueprint(path)
    assert [v.name for v in views if v.kind == "3D"] == ["panda (fuzz)"]
    assert any(v.entities == ["/safety/nearest_distance", DISTANCE_LIMITS_ENTITY] for v in views)


def test_a_violation_the_monitor_saw_is_an_error_event_at_its_tick(panda, tmp_path) -> None:
    from tether.runtime.monitor import ViolationMonitor
    from tether.runtime.recorder import VIOLATION_PREFIX, Recorder
    from tether.safety import SafetyLayer

    layer = SafetyLayer(panda, dt=0.002)
    mon = ViolationMonitor.for_layer(layer)
    zero = np.zeros(7)
    for tick in range(10):
        mon.check_command(zero, tick)
    over = zero.copy()
    over[3] = 2 * panda.limits.tau_max[3]
    mon.check_command(over, 10)  # past tau_max: a guarantee violated
    assert mon.counts["torque"] == 1
    path = tmp_path / "v.rrd"
    rec = Recorder(panda, rate_hz=500, constraint_names=layer.constraint_names, path=path, log_robot=False)
    for tick in range(12):
        rec.append(tick, tick * 0.002, zero, zero, zero, zero, None, 0.0, None, None, (1.0,) * 5)
    rec.violation_events(mon.first, mon.counts, 500.0)
    rec.close()
    events = {e.text.split(" on ", 1)[0]: e for e in read_recording(path).events
              if e.text.startswith(VIOLATION_PREFIX)}
    assert set(events) == {f"{VIOLATION_PREFIX}: {k}" for k, n in mon.counts.items() if n}  # torque, its rate too
    torque = events[f"{VIOLATION_PREFIX}: torque"]
    assert torque.level == "ERROR" and torque.tick == 10 and mon.first["torque"] in torque.text
