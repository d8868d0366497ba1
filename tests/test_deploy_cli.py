"""`tether deploy` and `tether inspect` end to end: real twin, real recordings, a real Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from tether.runtime.recording import read_recording, summarize, verify_rrd
from tether.tools.cli import main

VIOLATION_KEYS = {"position", "velocity", "torque", "torque_rate", "self_collision", "non_finite", "plane", "tcp_speed"}
DEPLOY_KEYS = {"ticks", "rate_hz", "overruns", "tick_us", "stage_us", "interventions", "stops", "violations", "log",
               "control_us", "bookkeeping_us", "preflight",
               "log_bytes_per_tick"}


def tether(*argv: str) -> int:
    return main(list(argv))


@pytest.mark.parametrize(("argv", "message"), [
    (["--policy", "dance"], "unknown policy 'dance'"),
    (["--rate", "0"], "--rate: rate 0 Hz is outside 100-1000 Hz"),
    (["--rate", "5000"], "outside 100-1000 Hz"),
    (["--rate", "fast"], "--rate 'fast' is not a number"),
    (["--duration", "-1"], "--duration must be > 0"),
    (["--duration", "0"], "--duration must be > 0"),
    (["--log", "/proc/tether-nope/run.rrd"], "cannot write in /proc"),
    (["--log", "run.txt"], "must end in .rrd"),
    (["--robot", "nobot"], "unknown robot 'nobot'"),
    (["--physics-dt", "0.0003"], "does not divide the control period"),
    (["--backend", "can"], "--backend can needs --motors MAP.toml"),
    (["--backend", "can", "--motors", "panda", "--twin-payload", "1"],
     "--twin-payload: perturbations change the MuJoCo twin"),
    (["--payload", "4"], "--payload 4 kg exceeds panda's rated payload 3 kg"),
    (["--payload", "-1"], "--payload must be >= 0"),
    (["--payload", "1", "--payload-com", "0,nan,0"], "--payload-com must be finite"),
    (["--payload", "1", "--payload-com", "0,0"], "--payload-com '0,0': expected X,Y,Z"),
    (["--motors", "panda"], "--motors needs --backend can"),
    (["--backend", "can", "--motors", "panda", "--channel", "a"], "the motor map has 2 buses (can0, can1)"),
    (["--backend", "can", "--motors", "panda", "--can-log", "x.txt"], "must end in .blf or .asc"),
    (["--backend", "serial"], "--backend 'serial' is not available; choose: mujoco, can"),
    (["--latency", "1.5"], "--latency must be an integer"),
    (["--mass-scale", "-2"], "--mass-scale must be >= 0"),
    (["--safety-config", "missing.toml"], "no such file"),
    (["--cpu-latency-us", "-5"], "--cpu-latency-us must be >= 0"),
    (["--cpu-latency-us", "fast"], "--cpu-latency-us 'fast' is not a number"),
    (["--cpu-latency-us", "3000000000"], "--cpu-latency-us must be <= 2147483647"),
    (["--stop-timeout", "0"], "--stop-timeout must be > 0"),
    (["--duration", "1e12"], "is longer than the loop's 50000000 ticks"),
    (["--stop-timeout", "1e12"], "is longer than the loop's 50000000 ticks"),
    (["--physics-dt", "1e-300"], "at most 1000"),
    (["--latency", "100000000"], "--latency must be <= 10000"),
    (["--seed", "18446744073709551615"], "--seed must be at most 9223372036854775807"),
    (["--policy", "pd:0,0,0,0,nan,0,0"], "joint positions must be finite, not for panda_joint5"),
])
def test_bad_arguments_exit_2_with_one_line_before_anything_moves(argv, message, tmp_path, monkeypatch,
                                                                  capsys) -> None:
    monkeypatch.chdir(tmp_path)  # the default log would go to ./runs
    args = {"--robot": "panda", "--policy": "hold", "--duration": "1"}
    for k, v in zip(argv[::2], argv[1::2], strict=True):
        args[k] = v
    code = tether("deploy", *[x for kv in args.items() for x in kv])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith("tether deploy: error: ") and message in err, err
    assert not list(tmp_path.rglob("*.rrd")) and not (tmp_path / "runs").exists()  # nothing was recorded


def test_deploy_json_then_inspect_reads_the_same_run_back(tmp_path, capsys) -> None:
    log = tmp_path / "sub" / "sine.rrd"
    code = tether("deploy", "--robot", "panda", "--policy", "sine", "--rate", "250", "--duration", "1.5",
                  "--log", str(log), "--json", "--payload", "0.2", "--tau-noise", "0.05")
    out = capsys.readouterr().out.strip().splitlines()
    assert code == 0 and len(out) == 1
    run = json.loads(out[0])
    assert set(run) == DEPLOY_KEYS
    assert run["ticks"] == 375 and run["rate_hz"] == pytest.approx(250.0) and run["log"] == str(log)
    assert set(run["tick_us"]) == {"p50", "p99", "max"}
    assert {"read", "policy", "safety", "write", "record"} <= set(run["stage_us"])
    # the twin carries an unmodelled payload and actuator noise, within what the layer's margins absorb
    assert run["interventions"]["total"] > 0 and set(run["violations"]) == VIOLATION_KEYS
    assert not any(run["violations"].values())
    assert verify_rrd(log).ok

    assert tether("inspect", str(log), "--json") == 0
    back = json.loads(capsys.readouterr().out)
    assert back["ticks"] == run["ticks"] and back["robot"] == "panda" and back["policy"] == "sine"
    assert {k: v for k, v in back["interventions"].items() if v} == {
        k: v for k, v in run["interventions"].items() if k != "total"}
    assert [(s["category"], s["reason"], s["tick"]) for s in back["stops"]] == [
        (s["category"], s["reason"], s["tick"]) for s in run["stops"]]
    assert read_recording(log).info["perturbations"] == {"payload_kg": 0.2, "tau_noise_std": 0.05}

    assert tether("inspect", str(log)) == 0
    text = capsys.readouterr().out
    assert "375 ticks" in text and "achieved 250.0 Hz" in text and "interventions:" in text
    assert f"tether inspect {log} --open" in text


def test_deploy_human_output_says_how_to_open_the_recording(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    assert tether("deploy", "--robot", "double_pendulum", "--policy", "hold", "--duration", "0.5") == 0
    out = capsys.readouterr()
    logs = list((tmp_path / "runs").glob("double_pendulum-hold-*.rrd"))
    assert len(logs) == 1
    assert "interventions: 0 of 250 ticks" in out.out and "stops: none" in out.out
    assert f"tether inspect {Path('runs') / logs[0].name} --web" in out.out
    assert "running" in out.err  # progress goes to stderr


def test_inspect_rejects_missing_and_corrupt_files(tmp_path, capsys) -> None:
    assert tether("inspect", str(tmp_path / "nope.rrd")) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording at all")
    assert tether("inspect", str(bad)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a readable" in err


@pytest.mark.parametrize("clock", ["simulated", "realtime"])
def test_ctrl_c_stops_the_robot_and_leaves_a_complete_recording(tmp_path, clock) -> None:
    log = tmp_path / "interrupted.rrd"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # simulated: sweeps at full speed, so the stop brakes a fast arm; real time: the signal path and
    # the recording's completeness on the wall clock (hold: late ticks on a loaded machine stay benign)
    # (a loaded machine's pre-flight refusal or sustained overruns would end it first: tests/test_preflight.py)
    policy, realtime = (("hold", ["--realtime", "--no-preflight", "--overrun-stop", "off"]) if clock == "realtime"
                        else ("sine", []))
    proc = subprocess.Popen([sys.executable, "-m", "tether.tools.cli", "deploy", "--robot", "panda", "--policy",
                             policy, "--rate", "250", "--duration", "60", *realtime, "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        for line in proc.stderr:  # the first progress line: the loop has run for 1 s
            if line.lstrip().startswith("t =") or time.monotonic() > deadline:
                break
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted by SIGINT" in out
    ok, message = verify_rrd(log)
    assert ok, message  # footer written: complete
    s = summarize(log)
    assert s["complete"] and (50 if realtime else 200) < s["ticks"] < 60 * 250
    assert any(st["reason"] == "interrupted by SIGINT" for st in s["stops"])
    data = read_recording(log)
    last_state = data.stop_state_names[int(data.safety("stop_state").values[-1])]
    if clock == "simulated" or "reached rest" in out:
        # the stop reached rest before the file was closed (in real time on a machine loaded past its
        # deadlines the plant runs on between late ticks, and the loop may honestly report a timeout)
        assert "reached rest" in out and last_state == "stopped", out
    else:
        assert "did NOT reach rest" in out and last_state == "stopping", out
    assert len(data.joint("panda_joint1", "q")) == s["ticks"]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_inspect_web_serves_on_loopback_only(tmp_path, capsys) -> None:
    log = tmp_path / "hold.rrd"
    assert tether("deploy", "--robot", "double_pendulum", "--policy", "hold", "--duration", "0.2", "--log",
                  str(log), "--json") == 0
    capsys.readouterr()
    grpc, web = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "tether.tools.cli", "inspect", str(log), "--web",
                             "--port", str(grpc), "--web-port", str(web)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline, up = time.monotonic() + 30, False
        while time.monotonic() < deadline and not up:
            with socket.socket() as sock:
                up = sock.connect_ex(("127.0.0.1", web)) == 0
            time.sleep(0.2)
        assert up, "web viewer did not start"
        listening = subprocess.run(["ss", "-ltnH"], capture_output=True, text=True, check=False).stdout
        ours = [ln.split()[3] for ln in listening.splitlines() if ln.split()[3].endswith((f":{web}", f":{grpc}"))]
        assert ours and all(addr.startswith("127.0.0.1:") for addr in ours), ours
        # the page loads the file over HTTP from tether itself (the viewer's server then holds no
        # file: with one it spins a core), on loopback, with CORS for the page's origin
        line = ""
        while f"open http://127.0.0.1:{web}/?url=" not in line:
            line = proc.stderr.readline()
            assert line, "no 'open ...' line"
        file_url = urllib.parse.unquote(line.split("?url=", 1)[1].split()[0])
        assert file_url.startswith("http://127.0.0.1:") and file_url.endswith("/hold.rrd")
        with urllib.request.urlopen(file_url, timeout=10) as resp:
            assert resp.headers["Access-Control-Allow-Origin"] == "*" and resp.read() == log.read_bytes()
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(file_url.rsplit("/", 1)[0] + "/etc/passwd", timeout=10)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)


def test_fuzz_with_operator_stops(capsys) -> None:
    """`tether fuzz --stop-every N`: operator stops (categories 1 and 2 in turn) while the attack
    drives the arm, each reset once it ended; the guarantee holds through them (exit 0)."""
    rc = tether("fuzz", "--robot", "double_pendulum", "--attack", "limits", "--ticks", "900", "--rate", "250",
                "--seed", "7", "--stop-every", "173", "--json")
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0, d["first_violations"]
    assert d["stops_by_cause"].get("user", 0) == 5
    assert sum(d["violations"].values()) == 0
    assert tether("fuzz", "--robot", "panda", "--ticks", "10", "--stop-every", "-1") == 2
    assert "--stop-every must be >= 0" in capsys.readouterr().err


def test_realtime_deploy_says_whether_it_holds_the_cpu_latency_request(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    base = ["deploy", "--robot", "double_pendulum", "--policy", "hold", "--rate", "250", "--duration", "0.2",
            "--realtime", "--no-log", "--no-preflight", "--overrun-stop", "off"]  # not what is tested here
    assert tether(*base) == 0
    out = capsys.readouterr().out
    assert "CPU wake-up latency request: held: CPU wake-up latency <= 0 us" in out or \
        "CPU wake-up latency request: not held: cannot open /dev/cpu_dma_latency" in out, out
    assert tether(*base, "--cpu-latency-us", "off") == 0
    assert "CPU wake-up latency request" not in capsys.readouterr().out


def test_integer_flags_are_read_exactly() -> None:
    from tether.tools.deploy_cmd import number

    assert number("9007199254740993", "--seed", integer=True, nonneg=True) == 9007199254740993  # 2**53 + 1
    assert number("1e3", "--seed", integer=True) == 1000 and number(" 7 ", "--seed", integer=True) == 7


def test_fuzz_starts_an_arm_with_gripper_fingers_and_refuses_a_robot_without_a_safe_start(capsys) -> None:
    """panda_collision's fingers move 4 cm: its start states keep a quarter of that range from
    each end; bolt (legged) has a pair that is always too close: one line, exit 2."""
    rc = tether("fuzz", "--robot", "panda_collision", "--ticks", "300", "--json")
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and d["episodes"] >= 1, d["first_violations"]
    assert tether("fuzz", "--robot", "bolt", "--ticks", "10") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("tether fuzz: error: no start state clear of every checked pair") and \
        "Traceback" not in "\n".join(err)
