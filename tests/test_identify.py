"""`tether identify` on twins whose parameters the test hides: real Pinocchio regressors, the real MuJoCo
twin, real HIL actuators on python-can's `virtual` bus (quantised), real Rerun recordings read back.

The hidden twin is drawn from a seeded generator inside the ranges the issue states (friction,
damping, armature, a payload up to Panda's rated 3 kg with an offset centre of mass, latency 0-2
ticks); the recordings are `--policy excite` runs through the safety layer, written by `tether
deploy` / `tether hil` with `--twin-config`, and identify reads only their q, dq and torque sent.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from tether.runtime.recorder import RUN_INFO_ENTITY, joint_series_entity
from tether.runtime.twin_config import TwinConfig
from tether.tools.cli import main

PANDA_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
PRETRAINED = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "panda-reach"


def tether(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def hidden_twin(seed: int, rate_hz: float = 500.0) -> TwinConfig:
    rng = np.random.default_rng(seed)
    joints = {j: {"armature": float(rng.uniform(0.03, 0.15)), "damping": float(rng.uniform(0.1, 0.5)),
                  "friction": float(rng.uniform(0.1, 0.8))} for j in PANDA_JOINTS}
    return TwinConfig(robot="panda", rate_hz=rate_hz, latency_ticks=int(rng.integers(0, 3)),
                      payload_kg=float(rng.uniform(0.5, 3.0)),
                      payload_com_m=tuple(float(c) for c in rng.uniform(-0.03, 0.03, 3)), joints=joints)


def record(tmp: Path, command: str, twin: Path, seed: int, duration: float, name: str) -> Path:
    path = tmp / f"{name}.rrd"
    extra: tuple[str, ...] = ()
    if command == "hil":
        # the hidden twin is outside the layer's declared envelope, which is the point of identifying it:
        # the observer's model_mismatch stop would end the run before there is anything to fit
        safety = tmp / "no-observer.toml"
        safety.write_text("[safety]\nobserver_bandwidth_hz = 0\n")
        extra = ("--lockstep", "--safety-config", str(safety))
    code, _, err = tether(command, "--robot", "panda", "--policy", "excite", "--seed", str(seed), "--rate", "500",
                          "--duration", str(duration), "--twin-config", str(twin), "--log", str(path), "--json",
                          *extra)
    assert code == 0, err
    return path


def check_recovered(fit: dict, hidden: TwinConfig, rel: float = 0.10) -> None:
    par = fit["parameters"]
    assert par["latency_ticks"]["value"] == hidden.latency_ticks
    assert abs(par["payload_kg"]["value"] / hidden.payload_kg - 1) <= 0.05
    assert np.allclose(par["payload_com"]["value"], hidden.payload_com_m, atol=0.01)
    for key, hid in (("armature", "armature"), ("damping", "damping"), ("friction_coulomb", "friction")):
        got = np.array([par[key][j]["value"] for j in PANDA_JOINTS])
        want = np.array([hidden.joints[j][hid] for j in PANDA_JOINTS])
        assert np.all(np.abs(got / want - 1) <= rel), (key, got, want)
        assert all(par[key][j]["std"] >= 0 for j in PANDA_JOINTS)
    assert par["payload_kg"]["std"] >= 0 and fit["residual_rms_nm"] >= 0


@pytest.mark.parametrize(("command", "seed", "durations"), [("deploy", 3, (6.0, 3.0)), ("hil", 4, (14.0, 3.0))])
def test_identify_recovers_a_hidden_twin_and_replays_a_held_out_run(tmp_path: Path, command: str, seed: int,
                                                                    durations: tuple[float, float]) -> None:
    hidden = hidden_twin(seed)
    twin = tmp_path / "hidden.toml"
    twin.write_text(hidden.to_toml())
    fit_run = record(tmp_path, command, twin, 0, durations[0], "fit")
    holdout = record(tmp_path, command, twin, 1, durations[1], "holdout")  # other Fourier coefficients
    out = tmp_path / "twin.toml"
    code, stdout, err = tether("identify", str(fit_run), "--out", str(out), "--holdout", str(holdout), "--json")
    assert code == 0, err
    fit = json.loads(stdout)
    check_recovered(fit, hidden)
    replay = fit["replay"]
    assert replay["identified_rms_rad"] <= 0.25 * replay["nominal_rms_rad"], replay
    # the file is a twin config every command takes: a deploy on it runs
    identified = TwinConfig.load(out)
    assert identified.latency_ticks == hidden.latency_ticks and identified.robot == "panda"
    code, _, err = tether("deploy", "--robot", "panda", "--policy", "hold", "--duration", "0.2", "--twin-config",
                          str(out), "--no-log", "--json")
    assert code == 0, err
    if command == "deploy":  # and the policy evaluation on it
        code, stdout, err = tether("eval", "--policy", str(PRETRAINED), "--episodes", "1", "--twin-config", str(out),
                                   "--json")
        assert code == 0, err
        assert json.loads(stdout)["episodes"] == 1


def _torqueless_recording(path: Path, robot: str = "panda") -> None:
    """A recording with q and dq per tick but no torque, written with Rerun itself."""
    rec = rr.RecordingStream("tether", recording_id="no-torques")
    rec.save(str(path))
    rec.log(RUN_INFO_ENTITY, rr.AnyValues(json=json.dumps({"robot": robot, "rate_hz": 500.0,
                                                            "joint_names": PANDA_JOINTS})), static=True)
    ticks = np.arange(500, dtype=np.int64)
    for quantity in ("q", "dq"):
        values = np.zeros((len(ticks), 7))
        rec.send_columns(joint_series_entity(quantity), indexes=[rr.TimeColumn("tick", sequence=ticks)],
                         columns=rr.Scalars.columns(scalars=values))
    rec.flush()
    rec.disconnect()


def test_identify_refuses_bad_recordings_in_one_line(tmp_path: Path) -> None:
    no_tau = tmp_path / "no_tau.rrd"
    _torqueless_recording(no_tau)
    pendulum = tmp_path / "pendulum.rrd"
    code, _, err = tether("deploy", "--robot", "double_pendulum", "--policy", "hold", "--duration", "0.5",
                          "--log", str(pendulum), "--json")
    assert code == 0, err
    out = tmp_path / "twin.toml"
    cases = [
        ([str(no_tau)], "has no torques sent"),
        ([str(pendulum), "--robot", "panda"], "is a recording of robot 'double_pendulum', not 'panda'"),
        ([str(tmp_path / "missing.rrd")], "no such recording"),
        ([str(no_tau), "--max-latency", "-1"], "--max-latency must be >= 0"),
    ]
    for argv, phrase in cases:
        code, stdout, err = tether("identify", *argv, "--out", str(out))
        assert code == 2, (argv, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and phrase in lines[0], (argv, err)
        assert "Traceback" not in err and not out.exists()
    # a twin config of another robot, or with an unknown key, is refused by the commands that take it
    bad = tmp_path / "bad.toml"
    bad.write_text('[twin]\nrobot = "panda"\nrate_hz = 500.0\nspeed = 3\n')
    for cfg, phrase in ((bad, "unknown key 'speed'"),):
        code, _, err = tether("deploy", "--robot", "panda", "--policy", "hold", "--duration", "0.2",
                              "--twin-config", str(cfg), "--no-log")
        assert code == 2 and phrase in err and len(err.strip().splitlines()) == 1, err
    other = tmp_path / "other.toml"
    other.write_text(hidden_twin(0).to_toml())
    code, _, err = tether("deploy", "--robot", "double_pendulum", "--policy", "hold", "--duration", "0.2",
                          "--twin-config", str(other), "--no-log")
    assert code == 2 and "is for robot 'panda', not 'double_pendulum'" in err, err


def test_excite_stays_inside_the_envelope_behind_the_layer(tmp_path: Path) -> None:
    """The identification sweep on a twin that is not the model, at the rates the runtime runs."""
    twin = tmp_path / "hidden.toml"
    twin.write_text(hidden_twin(7).to_toml())
    for rate in ("250", "1000"):
        code, stdout, err = tether("deploy", "--robot", "panda", "--policy", "excite", "--rate", rate, "--duration",
                                   "3", "--twin-config", str(twin), "--no-log", "--json", "--seed", "5")
        assert code == 0, err
        run = json.loads(stdout)
        # no violation; the only stop allowed is the layer's own model_mismatch (the twin is not the model)
        assert not any(run["violations"].values()), run
        assert all(st["reason"].startswith("model_mismatch") for st in run["stops"]), run["stops"]
