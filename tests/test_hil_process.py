"""`tether hil` with the simulated actuators in a process of their own (`tether can-sim --parent`), over
python-can's real `udp_multicast` on this host: real processes, real sockets, the real twin in the child.

Only what does not depend on timing is asserted: it starts, moves, stops, the child is gone, the
replies came from the other process; a killed child or a Ctrl-C ends the run with its cause, nothing
hangs; a bus that cannot be opened is one line and exit 2.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tether.runtime.recording import read_recording

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="udp_multicast on Linux loopback")

CLI = [sys.executable, "-m", "tether.tools.cli"]
#: every stop category 2: a real-time run on a loaded machine may miss replies; the arm is held, not dropped
CAT2 = "[safety.stop_category]\n" + "".join(f"{c} = 2\n" for c in (
    "invalid_command", "invalid_state", "watchdog", "infeasible", "outside_safe_set", "fault", "user"))


def gone(pid: int) -> bool:
    """No such process, or a zombie (the container's init may not reap a reparented child)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    return stat.rsplit(")", 1)[1].split()[0] == "Z"


def children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with_children = task / "children"
        if with_children.exists():
            out += [int(x) for x in with_children.read_text().split()]
    return out


def hil_argv(tmp_path: Path, *extra: str, duration: str = "2") -> list[str]:
    """100 Hz: a period long enough that a loaded machine rarely overruns it (nothing here is timed)."""
    cfg = tmp_path / "safety.toml"
    cfg.write_text(CAT2)
    return [*CLI, "hil", "--robot", "double_pendulum", "--rate", "100", "--duration", duration,
            "--stale-ticks", "1000", "--policy-budget", "0.01", "--stop-timeout", "1", "--safety-config", str(cfg),
            "--no-preflight", "--overrun-stop", "off", *extra]  # the process's lifecycle is tested, not the timing


def start_hil(argv: list[str]) -> tuple[subprocess.Popen[str], int]:
    """The controller as a process of its own session (as a terminal runs it), once it runs: (it, its child)."""
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    assert p.stderr is not None
    seen = []
    for line in p.stderr:  # the child is ready and the loop runs once this line is out
        seen.append(line)
        if "running (Ctrl-C" in line:
            break
    else:
        raise AssertionError("".join(seen) + p.stdout.read())  # type: ignore[union-attr]
    kids = children(p.pid)
    assert len(kids) == 1, kids
    return p, kids[0]


def test_two_process_hil_starts_moves_and_stops_with_replies_from_the_child(tmp_path) -> None:
    from tether.robots import load

    dp = load("double_pendulum")
    lo, hi = np.asarray(dp.limits.q_min), np.asarray(dp.limits.q_max)
    target = np.clip(dp.joint_positions(dp.home) + 0.05, lo + 0.1, hi - 0.1)
    rrd = tmp_path / "hil.rrd"
    # a gentle PD (5 rad/s): on a loaded machine the replies come a tick or more late, and the default
    # 20 rad/s loop then rings until the layer stops it (safe, but not the lifecycle this test is about)
    policy = "pd:" + ",".join(f"{x:.3f}" for x in target) + "@5"
    out = subprocess.run(hil_argv(tmp_path, "--policy", policy, "--json",
                                  "--log", str(rrd)), capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    run = json.loads(out.stdout)
    c, sim = run["can"], run["can"]["simulator"]
    proc = sim["process"]
    assert proc["pid"] != os.getpid() and proc["returncode"] == 0 and proc["ended_during_run"] is None
    assert gone(proc["pid"])
    assert sim["pid"] == proc["pid"] and sim["errors"] == [] and sim["physics_steps"] > 0
    # the replies the controller decoded are ones the other process sent (never more), and there were many
    replies = {j: m["replies"] for j, m in sim["motors"].items()}
    assert set(replies) == set(c["frames_received"]) == {"joint1", "joint2"}
    assert all(0 < c["frames_received"][j] <= replies[j] for j in replies)
    assert all(v == 0 for v in c["unknown_frames"].values())  # no frame of our own comes back (a port per direction)
    assert c["shutdown"]["confirmed"] == 2  # both motors answered the exit motor mode at the end
    assert {b["interface"] for b in sim["buses"].values()} == {"udp_multicast"}
    # the run ends at its end, or earlier in one of the layer's own stops (a wall-clock run's timing is
    # the machine's: a late reply can leave a state no torque brakes as planned); never a violation
    assert not any(run["violations"].values())
    assert run["stops"][-1]["reason"] == "end of run" or run["stops"][-1]["cause"] == "infeasible", run["stops"]
    # it moved: the recorded positions (read back from the .rrd) head for the target
    rec = read_recording(rrd)
    assert rec.info["simulated_motors"] == "process"
    q = np.stack([rec.joint(j, "q").values for j in ("joint1", "joint2")], axis=1)
    assert np.abs(q[-1] - q[0]).max() > 0.02, (q[0], q[-1])
    assert np.abs(q[-1] - target).max() < np.abs(q[0] - target).max()


def test_the_twin_is_monitored_in_the_child(tmp_path) -> None:
    """A motor that dies lets its link fall past its limit: the child's monitor sees every physics step
    of its twin and the controller reports (and exits 1 on) what it saw."""
    out = subprocess.run(hil_argv(tmp_path, "--policy", "hold", "--faults", "dead=joint1@0.05", "--json",
                                  duration="4"), capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stderr[-3000:]
    run = json.loads(out.stdout)
    seen = run["can"]["simulator"]["first_violation"]
    assert seen and all(run["violations"][k] > 0 for k in seen), (seen, run["violations"])
    assert run["can"]["simulator"]["process"]["returncode"] == 1  # the child's own verdict: violations


def test_a_killed_child_stops_the_controller_with_its_cause(tmp_path) -> None:
    p, child = start_hil(hil_argv(tmp_path, "--policy", "hold", duration="60"))
    os.kill(child, signal.SIGKILL)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 1, err[-3000:]
    assert f"process (pid {child}) ended during the run: killed by SIGKILL" in err
    assert "fault" in out and "ended during the run: killed by SIGKILL" in out  # the stop's cause
    assert gone(child)


def test_ctrl_c_stops_the_controller_then_the_child(tmp_path) -> None:
    """SIGINT to the controller's process group, as a terminal's Ctrl-C: the child, in a session of its
    own, keeps answering through the controlled stop, then stops when the controller closes its stdin."""
    p, child = start_hil(hil_argv(tmp_path, "--policy", "hold", duration="60"))
    time.sleep(0.3)
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-3000:]
    assert "interrupted by SIGINT: controlled stop" in out
    # the child still answered after the controlled stop, then ended by itself
    assert f"simulated actuators: process {child}, " in out
    assert "exited with code 0; shutdown confirmed by 2 of 2 motors" in out
    assert gone(child)


def test_the_child_stops_when_the_controller_dies(tmp_path) -> None:
    p, child = start_hil(hil_argv(tmp_path, "--policy", "hold", duration="60"))
    p.kill()
    p.communicate(timeout=30)
    deadline = time.monotonic() + 60
    while not gone(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert gone(child)


@pytest.mark.parametrize(("argv", "message"), [
    (["--interface", "virtual"], "--interface virtual works within one process only: add --in-process"),
    (["--channel", "a"], "--channel needs --interface"),
    (["--interface", "nosuchbus", "--channel", "x"], "--interface 'nosuchbus' is not a python-can interface"),
    (["--interface", "socketcan", "--channel", "tether-no-such-vcan"],
     "the simulated actuators (tether can-sim) did not start (exited with code 2): cannot open bus 'can0' "
     "(socketcan channel 'tether-no-such-vcan')"),
    (["--interface", "udp_multicast", "--channel", "not-a-group"],
     "cannot open bus 'can0' (udp_multicast channel 'not-a-group') for the simulated motors: 'not-a-group' is not a "
     "multicast group address"),
])
def test_a_bus_that_cannot_work_is_one_line_and_exit_2(argv, message, tmp_path) -> None:
    out = subprocess.run([*CLI, "hil", "--robot", "double_pendulum", "--policy", "hold", "--duration", "1",
                          "--no-preflight", "--log", str(tmp_path / "x.rrd"), *argv], capture_output=True, text=True,
                         timeout=300)
    err = out.stderr.strip()
    assert out.returncode == 2 and out.stdout == "", err
    assert len(err.splitlines()) == 1 and err.startswith("tether hil: error: ") and message in err, err
    assert not list(tmp_path.iterdir())


def test_can_sim_parent_handshake_and_stdin_close(tmp_path) -> None:
    """The child's protocol on its own: a ready line once the buses are open, its statistics when its
    standard input closes, exit 0."""
    from tether.runtime.can import MotorMap
    from tether.tools.hil_cmd import loopback_buses

    mm = loopback_buses(MotorMap.shipped("double_pendulum"))
    p = subprocess.Popen([*CLI, "can-sim", "--robot", "double_pendulum", "--interface", "udp_multicast", "--channel",
                          mm.buses["can0"].channel, "--parent"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    ready = json.loads(p.stdout.readline())  # type: ignore[union-attr]
    assert ready == {"ready": True, "pid": p.pid, "buses": {"can0": {"interface": "udp_multicast",
                                                                      "channel": mm.buses["can0"].channel}}}
    out, _ = p.communicate("", timeout=60)  # closes stdin
    final = json.loads(out.strip().splitlines()[-1])
    assert p.returncode == 0 and final["pid"] == p.pid and final["errors"] == []
