"""`tether train` / `tether eval` end to end, the shipped pretrained policy, and deploying artifacts.

Real twin, real safety layer, real artifacts; nothing is mocked. The tiny training runs only check
the plumbing (a few hundred steps); the pretrained policy's quality is checked by `tether eval`.
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

import tether.policies
from tether.policies.artifact import ArtifactError, load_artifact
from tether.policies.builtin import make_policy
from tether.runtime.policy import Observation
from tether.tools.cli import main

PRETRAINED = Path(tether.policies.__file__).parent / "pretrained" / "panda-reach"
EVAL_KEYS = {"success_rate", "mean_return", "interventions_per_episode"}
#: a tiny run: 0.5 s episodes at 100 Hz, learning after 100 steps
TINY = ["--robot", "panda", "--task", "reach", "--algo", "td3", "--seed", "3", "--shielded", "--episode-s", "0.5",
        "--hidden", "16,16", "--batch-size", "32", "--learning-starts", "100", "--eval-every", "100",
        "--eval-episodes", "2", "--threads", "1", "--json"]


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def tether(*argv: str) -> int:
    return main(list(argv))


def _one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"tether {command}: error: "), err
    return err


@pytest.mark.parametrize(("argv", "message"), [
    (["--robot", "nobot"], "unknown robot 'nobot'"),
    (["--task", "push"], "--task 'push' is not known"),
    (["--algo", "ppo"], "--algo 'ppo' is not known"),
    (["--steps", "0"], "--steps must be > 0"),
    (["--steps", "-5"], "--steps must be > 0"),
    (["--steps", "many"], "--steps 'many' is not a number"),
    (["--action-mode", "velocity"], "--action-mode 'velocity' is not known"),
    (["--rate", "300"], "does not divide"),
    (["--stop-success", "1.5"], "--stop-success must be in (0, 1]"),
    (["--hidden", "64,x"], "--hidden '64,x'"),
    (["--randomize", "wild"], "--randomize: unknown randomization preset 'wild'"),
    (["--resume"], "holds no run to resume"),
    (["--device", "tpu"], "--device 'tpu' is not known"),
    (["--intervention-penalty", "0.1"], "--intervention-penalty needs --shielded"),
    (["--seed", "1e20"], "--seed must be at most 9223372036854775807"),  # torch.manual_seed overflowed
    (["--threads", "1e9"], "--threads must be <= 1024"),  # libgomp aborted
    *([(["--device", "cuda"], "torch sees no CUDA device")] if not _cuda() else []),
])
def test_train_refuses_bad_input_with_exit_2_before_anything_is_written(argv, message, tmp_path, capsys) -> None:
    out = tmp_path / "run"
    args = {"--robot": "panda", "--steps": "100", "--out": str(out)}
    flags = []
    it = iter(argv)
    for k in it:
        if k == "--resume":
            flags.append(k)
        else:
            args[k] = next(it)
    assert tether("train", *[x for kv in args.items() for x in kv], *flags) == 2
    assert message in _one_line_error(capsys, "train")
    assert not out.exists()


def test_train_refuses_a_non_empty_out_dir(tmp_path, capsys) -> None:
    (tmp_path / "keep.txt").write_text("mine")
    assert tether("train", "--robot", "panda", "--steps", "10", "--out", str(tmp_path)) == 2
    assert "exists and is not empty" in _one_line_error(capsys, "train")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def test_a_run_stopped_before_its_first_checkpoint_is_named_as_such(tmp_path, capsys) -> None:
    """Killed before the first checkpoint, --out holds run.json and CSVs but nothing to resume: both
    a fresh run and --resume say so, instead of each pointing at the other."""
    (tmp_path / "run.json").write_text("{}")
    (tmp_path / "progress.csv").write_text("step\n")
    assert tether("train", "--robot", "panda", "--steps", "10", "--out", str(tmp_path)) == 2
    assert "stopped before its first checkpoint, which cannot be resumed" in _one_line_error(capsys, "train")
    assert tether("train", "--robot", "panda", "--steps", "10", "--out", str(tmp_path), "--resume") == 2
    assert "its run stopped before its first checkpoint" in _one_line_error(capsys, "train")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["progress.csv", "run.json"]


def _weights(d: Path) -> dict[str, np.ndarray]:
    import safetensors.numpy

    return safetensors.numpy.load_file(str(d / "policy.safetensors"))


def check_training_recording(rrd: Path, summary: dict, evals: list[dict], capsys) -> None:
    """The training recording's layout (curves on the step timeline) and what `tether inspect` says of it."""
    from tether.runtime.layouts import read_blueprint

    views = {v.name: v for v in read_blueprint(rrd)}
    assert views["return (episodes, evaluation mean)"].entities == ["/train/return", "/eval/mean_return"]
    assert views["success rate (evaluation)"].entities == ["/eval/success_rate", "/train/success"]
    assert views["losses"].entities == ["/train/loss/**"] and views["steps/s"].entities == ["/train/steps_per_s"]
    assert {v.origin for v in views.values() if v.kind == "TextDocument"} == {"/meta/summary", "/meta/run_info"}
    assert tether("inspect", str(rrd), "--json") == 0
    s = json.loads(capsys.readouterr().out)
    best = max(evals, key=lambda e: (float(e["success_rate"]), float(e["mean_return"])))
    assert s["kind"] == "training" and s["complete"] and s["steps"] == summary["steps"] == 300
    assert s["best_eval"]["step"] == int(best["step"]) and s["last_eval"]["step"] == 300
    assert s["last_eval"]["mean_return"] == pytest.approx(float(evals[-1]["mean_return"]))
    assert s["wall_s"] == pytest.approx(summary["wall_s"], rel=0.05)
    assert tether("inspect", str(rrd)) == 0
    out = capsys.readouterr().out
    assert "training run, 300 steps" in out and "best evaluation: step" in out and "wall time" in out


@pytest.mark.timeout(300)
def test_train_end_to_end_and_resume_continues_exactly(tmp_path, capsys) -> None:
    straight = tmp_path / "straight"
    assert tether("train", *TINY, "--steps", "300", "--out", str(straight)) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 300 and summary["last_eval"]["step"] == 300
    names = {p.name for p in straight.iterdir()}
    assert {"manifest.json", "policy.safetensors", "checkpoint", "progress.csv", "eval.csv", "training.rrd",
            "run.json"} <= names
    with (straight / "progress.csv").open() as f:
        episodes = list(csv.DictReader(f))
    with (straight / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    assert [int(e["step"]) for e in evals] == [100, 200, 300]
    assert len(episodes) >= 5 and {"return", "success", "interventions", "wall_s"} <= set(episodes[0])
    from tether.policies.training import read_curves  # the curves are in the recording too

    curves = read_curves(straight / "training.rrd")
    assert {"/train/return", "/eval/success_rate", "/eval/mean_return"} <= set(curves)
    assert curves["/eval/mean_return"][0].tolist() == [100, 200, 300]
    assert np.allclose(curves["/train/return"][1], [float(e["return"]) for e in episodes])
    assert np.allclose(curves["/train/success"][1], [e["success"] == "True" for e in episodes])
    art = load_artifact(straight, expect_robot="panda", expect_rate_hz=100.0)
    assert art.algorithm == "td3" and art.manifest["extra"]["task"]["shielded"] is True
    check_training_recording(straight / "training.rrd", summary, evals, capsys)

    # interrupt at an episode boundary, resume to the same total: the very same weights
    boundary = max(int(e["step"]) for e in episodes if int(e["step"]) <= 200)
    part = tmp_path / "part"
    assert tether("train", *TINY, "--steps", str(boundary), "--out", str(part)) == 0
    capsys.readouterr()
    assert tether("train", *TINY, "--steps", "300", "--out", str(part), "--resume") == 0
    resumed = json.loads(capsys.readouterr().out)
    assert resumed["resumed_from_step"] == boundary and resumed["steps"] == 300
    a, b = _weights(straight), _weights(part)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    with (part / "progress.csv").open() as f:
        assert [r["return"] for r in csv.DictReader(f)] == [e["return"] for e in episodes]

    # a resume with other settings is refused, naming the setting
    assert tether("train", *TINY, "--steps", "400", "--out", str(part), "--resume", "--algo", "sac") == 2
    assert "algo was 'td3' in the saved run, now 'sac'" in _one_line_error(capsys, "train")


def test_keep_best_ships_the_best_evaluation(tmp_path, capsys) -> None:
    out = tmp_path / "best"
    assert tether("train", *TINY, "--steps", "200", "--out", str(out), "--keep-best", "--algo", "sac") == 0
    summary = json.loads(capsys.readouterr().out)
    with (out / "eval.csv").open() as f:
        evals = [(float(r["success_rate"]), float(r["mean_return"]), int(r["step"])) for r in csv.DictReader(f)]
    assert summary["artifact_step"] == max(evals)[2]
    assert (out / "policy.safetensors").read_bytes() == (out / "best" / "policy.safetensors").read_bytes()
    train_meta = load_artifact(out).manifest["extra"]["train"]
    assert train_meta["steps"] == max(evals)[2]
    from tether.policies.agents import gemm

    assert train_meta["gemm"] == gemm.backend() and train_meta["torch_threads"] >= 1  # for a bit-for-bit rerun


def test_train_and_eval_track_with_ddpg_and_randomisation(tmp_path, capsys) -> None:
    out = tmp_path / "track"
    argv = [a if a != "td3" else "ddpg" for a in TINY]
    argv[argv.index("reach")] = "track"
    argv[argv.index("--episode-s") + 1] = "1.0"  # longer than track's 0.75 s acquisition, or success cannot count
    assert tether("train", *argv, "--steps", "150", "--randomize", "light", "--action-mode", "gravity_residual",
                  "--out", str(out)) == 0
    capsys.readouterr()
    art = load_artifact(out)
    assert art.algorithm == "ddpg" and art.action_mode == "gravity_residual"
    assert [s.name for s in art.obs_layout][-2:] == ["target_velocity", "prev_action"]
    assert art.manifest["extra"]["task"]["randomization"]["mass_scale"] == [0.95, 1.05]
    assert tether("eval", "--policy", str(out), "--episodes", "2", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["task"] == "track" and set(result) >= EVAL_KEYS


@pytest.mark.timeout(120)
def test_eval_of_the_shipped_pretrained_policy(capsys) -> None:
    t0 = time.perf_counter()
    assert tether("eval", "--policy", str(PRETRAINED), "--episodes", "50", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    wall = time.perf_counter() - t0
    assert set(result) >= EVAL_KEYS
    assert result["success_rate"] >= 0.9, result
    assert result["episodes"] == 50 and result["robot"] == "panda" and result["task"] == "reach"
    assert result["interventions_per_episode"] is not None  # would-be interventions: the layer only watched
    print(f"tether eval, 50 episodes: {wall:.1f} s wall")  # the test's own cost (pytest -s shows it)
    art = load_artifact(PRETRAINED)
    assert art.algorithm in ("sac", "td3") and art.manifest["extra"]["task"]["shielded"] is True
    assert sum(p.stat().st_size for p in PRETRAINED.iterdir()) < 400_000


def test_eval_shielded_reports_applied_interventions(capsys) -> None:
    assert tether("eval", "--policy", str(PRETRAINED), "--episodes", "5", "--shielded", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["shielded"] is True and result["success_rate"] >= 0.6
    assert result["stops_per_episode"] == 0 and result["failures"] == 0


def _tampered(tmp_path: Path) -> Path:
    d = tmp_path / "tampered"
    shutil.copytree(PRETRAINED, d)
    w = d / "policy.safetensors"
    data = bytearray(w.read_bytes())
    data[-5] ^= 0x01  # one bit of one weight
    w.write_bytes(bytes(data))
    return d


@pytest.mark.parametrize(("argv", "message"), [
    (["deploy", "--robot", "ur5", "--policy", str(PRETRAINED)],
     "trained for robot 'panda', refusing to run it on 'ur5'"),
    (["deploy", "--robot", "panda", "--policy", str(PRETRAINED), "--rate", "250"],
     "trained at 100 Hz, the control loop runs at 250 Hz"),
    (["deploy", "--robot", "panda", "--policy", "TAMPERED"], "hash_mismatch"),
    (["eval", "--policy", "TAMPERED"], "weights modified or swapped"),
    (["eval", "--policy", str(PRETRAINED), "--robot", "z1"], "refusing to run it on 'z1'"),
    (["eval", "--policy", str(PRETRAINED), "--rate", "500"], "trained at 100 Hz"),
])
def test_artifact_refusals_exit_2_before_anything_moves(argv, message, tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    argv = [str(_tampered(tmp_path)) if a == "TAMPERED" else a for a in argv]
    extra = ["--duration", "1", "--log", str(tmp_path / "run.rrd")] if argv[0] == "deploy" else []
    assert tether(*argv, *extra) == 2
    assert message in _one_line_error(capsys, argv[0])
    assert not list(tmp_path.rglob("*.rrd"))  # no recording: the loop never started


def test_a_corrupted_manifest_is_refused(tmp_path, capsys) -> None:
    d = tmp_path / "broken"
    shutil.copytree(PRETRAINED, d)
    (d / "manifest.json").write_text((d / "manifest.json").read_text()[:-40])
    assert tether("eval", "--policy", str(d)) == 2
    assert "not valid JSON" in _one_line_error(capsys, "eval")


def test_deploying_the_pretrained_policy_records_a_run_without_violations(tmp_path, capsys) -> None:
    from tether.runtime.recording import summarize, verify_rrd

    log = tmp_path / "run.rrd"
    assert tether("deploy", "--robot", "panda", "--policy", str(PRETRAINED), "--duration", "5", "--log", str(log),
                  "--json") == 0
    run = json.loads(capsys.readouterr().out)
    assert run["ticks"] == 500 and run["rate_hz"] == pytest.approx(100.0)  # the artifact's rate by default
    assert not any(run["violations"].values()) and run["stops"] == []
    assert verify_rrd(log).ok and summarize(log)["policy"] == str(PRETRAINED)


def test_deployed_policy_reaches_its_targets_in_the_control_loop(panda) -> None:
    from tether.tools.deploy_cmd import make_loop

    loop, _ = make_loop(panda, str(PRETRAINED), 100.0, seed=7)
    summary = loop.run(duration_s=6.01)  # three 2 s reach episodes, each to a new target
    assert not any(summary.violations.values()) and summary.stops == []
    history = loop.policy.history
    assert len(history) == 3 and all(h["distance_m"] < 0.03 for h in history), history


def test_the_runtime_policy_sees_what_the_env_saw(panda) -> None:
    from tether.policies.deploy import ArtifactPolicy
    from tether.policies.tasks import TetherEnv

    policy = make_policy(str(PRETRAINED), panda, 100.0, seed=0)
    assert isinstance(policy, ArtifactPolicy)
    env = TetherEnv(panda, config=policy.config)
    obs, _ = env.reset(seed=5)
    policy.reset()
    q, dq = env._state.q, env._state.dq  # the JointState the env's last read gave
    policy.set_episode(env.episode, 0.0)  # the same target: the same observation, action and torque
    tau = policy.act(Observation(q, dq, np.zeros(7), 0.0, 0, panda))
    a = policy.artifact.act(obs)
    assert np.array_equal(policy.last_action, a)
    assert np.allclose(tau, env.model.torque(a, q, dq))
    for _ in range(3):  # and on: the previous action is part of both observations
        obs, *_ = env.step(a)
        q, dq = env._state.q, env._state.dq
        tau = policy.act(Observation(q, dq, np.zeros(7), env._t, env._steps, panda))
        a = policy.artifact.act(obs)
        assert np.array_equal(policy.last_action, a)
    with pytest.raises(ArtifactError, match="rate_mismatch"):
        make_policy(str(PRETRAINED), panda, 500.0)


def test_the_wheel_ships_the_policies_package_and_the_pretrained_policy(tmp_path) -> None:
    import subprocess
    import sys
    import zipfile

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(tmp_path), str(root)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    (wheel,) = tmp_path.glob("tether-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for must in ("tether/policies/tasks.py", "tether/policies/agents/sac.py", "tether/policies/deploy.py",
                 "tether/tools/train_cmd.py", "tether/tools/bench_train.py",
                 "tether/policies/pretrained/panda-reach/manifest.json",
                 "tether/policies/pretrained/panda-reach/policy.safetensors"):
        assert must in names, must
