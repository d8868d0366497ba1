"""Policies out and in: ONNX export checked in onnxruntime; SB3 zips imported from their tensors only."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import tether.policies  # noqa: F401  (registers the env ids)
from tether.policies.artifact import load_artifact
from tether.policies.interop import ONNX_TOLERANCE
from tether.tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
PRETRAINED = ROOT / "policies" / "pretrained" / "panda-reach"


def run_json(capsys, *argv: str) -> tuple[int, dict]:
    capsys.readouterr()
    code = main([*argv, "--json"])
    out = capsys.readouterr().out.strip()
    return code, json.loads(out) if out else {}


def test_onnx_export_round_trips_in_onnxruntime(tmp_path, capsys):
    import onnx
    import onnxruntime

    out = tmp_path / "panda-reach.onnx"
    code, rep = run_json(capsys, "export", str(PRETRAINED), "--onnx", str(out))
    assert code == 0 and out.is_file() and rep["max_abs_error"] <= ONNX_TOLERANCE
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert meta["tether.robot"] == "panda" and json.loads(meta["tether.joint_names"])[0] == "panda_joint1"
    # an independent round trip: observations the policy meets on the twin, batch of 8 and of 1
    art = load_artifact(PRETRAINED)
    env = gym.make("tether/Reach-v0", action_mode=art.action_mode)
    obs = np.stack([env.reset(seed=s)[0] for s in range(8)]).astype(np.float32)
    env.close()
    sess = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = sess.run(["action"], {"obs": obs})[0]
    assert got.shape == (8, 7)
    assert np.abs(got - art.act(obs)).max() <= 1e-5
    assert np.abs(sess.run(["action"], {"obs": obs[:1]})[0] - art.act(obs[:1])).max() <= 1e-5
    assert main(["export", str(PRETRAINED), "--onnx", str(out)]) == 2  # exists: not replaced silently
    assert main(["export", str(tmp_path / "none"), "--onnx", str(tmp_path / "x.onnx")]) == 2
    assert main(["export", str(PRETRAINED), "--onnx", str(tmp_path / "x.pt")]) == 2


class _Tripwire:
    """Unpickling this creates a file: proof that a loader unpickled it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def sb3_zip(tmp_path_factory) -> tuple[Path, object]:
    import torch
    from stable_baselines3 import SAC

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks
    try:
        env = gym.make("tether/Reach-v0", episode_s=0.2)
        model = SAC("MlpPolicy", env, learning_starts=20, batch_size=16, policy_kwargs={"net_arch": [32, 32]},
                    seed=0, device="cpu")
        model.learn(total_timesteps=60)
        path = tmp_path_factory.mktemp("sb3") / "reach_sac.zip"
        model.save(path)
        env.close()
    finally:
        torch.set_num_threads(threads)
    return path, model


def _with_entry(src: Path, dst: Path, name: str, payload: bytes) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.namelist():
            if item != name:
                zout.writestr(item, zin.read(item))
        zout.writestr(name, payload)
    return dst


def test_sb3_import_reads_tensors_only_and_deploys_behind_the_safety_layer(sb3_zip, tmp_path, capsys):
    src, model = sb3_zip
    marker = tmp_path / "unpickled"
    # the zip's pickled part replaced by a tripwire: an importer that unpickles 'data' creates the marker
    booby = _with_entry(src, tmp_path / "booby.zip", "data", pickle.dumps(_Tripwire(marker)))
    out = tmp_path / "imported"
    code, rep = run_json(capsys, "import-sb3", str(booby), "--task", "reach", "--out", str(out))
    assert code == 0 and rep["algorithm"] == "sac" and rep["hidden_sizes"] == [32, 32]
    assert not marker.exists(), "the importer unpickled the zip's data"
    art = load_artifact(out, expect_robot="panda")
    env = gym.make("tether/Reach-v0")
    obs = np.stack([env.reset(seed=s)[0] for s in range(6)]).astype(np.float32)
    env.close()
    sb3_action, _ = model.predict(obs, deterministic=True)
    assert np.abs(art.act(obs) - sb3_action).max() <= 1e-5
    code, d = run_json(capsys, "deploy", "--robot", "panda", "--policy", str(out), "--duration", "0.3", "--no-log")
    assert code == 0 and d["ticks"] == 30 and sum(d["violations"].values()) == 0


def test_sb3_import_refuses_a_pickle_in_the_tensor_file(sb3_zip, tmp_path, capsys):
    import torch

    src, _ = sb3_zip
    marker = tmp_path / "unpickled"
    evil = tmp_path / "evil.pth"
    torch.save({"actor.mu.weight": torch.zeros(7, 32), "payload": _Tripwire(marker)}, evil)
    bad = _with_entry(src, tmp_path / "evil.zip", "policy.pth", evil.read_bytes())
    capsys.readouterr()
    assert main(["import-sb3", str(bad), "--task", "reach", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a plain tensor state dict" in err[0]
    assert not marker.exists() and not (tmp_path / "x").exists()
    not_zip = tmp_path / "model.zip"
    not_zip.write_text("hello")
    assert main(["import-sb3", str(not_zip), "--task", "reach", "--out", str(tmp_path / "y")]) == 2
    assert "not a zip file" in capsys.readouterr().err
    assert main(["import-sb3", str(src), "--task", "track", "--robot", "ur5", "--out", str(tmp_path / "z")]) == 2
    assert "observations" in capsys.readouterr().err


def test_a_first_run_says_it_compiles_the_safety_kernels(tmp_path):
    """A fresh kernel cache (NUMBA_CACHE_DIR empty): one line before compiling, one with the time after."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba"), "RERUN_ANALYTICS": "0"}
    proc = subprocess.run([sys.executable, "-m", "tether.tools.cli", "fuzz", "--robot", "double_pendulum",
                           "--ticks", "5", "--json"], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    err = proc.stderr.splitlines()
    assert err[0].startswith("compiling safety kernels (first run only")
    assert any(line.startswith("compiled safety kernels in ") and line.endswith("(cached for the next runs)")
               for line in err)
    assert json.loads(proc.stdout)["ticks"] == 5
    again = subprocess.run([sys.executable, "-m", "tether.tools.cli", "fuzz", "--robot", "double_pendulum",
                            "--ticks", "5", "--json"], env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "compiling" not in again.stderr
