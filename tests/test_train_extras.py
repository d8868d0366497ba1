"""`tether train --tensorboard DIR` (scalars read back with tensorboard's reader), and train / eval on a
robot given as a robot TOML."""

from __future__ import annotations

import csv
import json

import numpy as np

from tether.policies.tensorboard import read_scalars
from tether.robots.catalog import erd_paths
from tether.tools.cli import main

SMALL = ["--task", "reach", "--algo", "td3", "--seed", "1", "--episode-s", "0.5", "--hidden", "16,16",
         "--batch-size", "32", "--learning-starts", "100", "--eval-every", "100", "--eval-episodes", "2",
         "--threads", "1", "--json"]


def test_tensorboard_scalars_match_the_csv_curves(tmp_path, capsys):
    out, tb = tmp_path / "run", tmp_path / "tb"
    assert main(["train", "--robot", "panda", *SMALL, "--steps", "200", "--out", str(out), "--tensorboard",
                 str(tb)]) == 0
    capsys.readouterr()
    scalars = read_scalars(tb)
    assert {"train/return", "eval/success_rate", "eval/mean_return"} <= set(scalars)
    with (out / "eval.csv").open() as f:
        evals = list(csv.DictReader(f))
    assert [s for s, _ in scalars["eval/mean_return"]] == [int(e["step"]) for e in evals] == [100, 200]
    assert np.allclose([v for _, v in scalars["eval/mean_return"]], [float(e["mean_return"]) for e in evals],
                       rtol=1e-6)
    with (out / "progress.csv").open() as f:
        episodes = list(csv.DictReader(f))
    assert np.allclose([v for _, v in scalars["train/return"]], [float(e["return"]) for e in episodes], rtol=1e-6)
    assert main(["train", "--robot", "panda", *SMALL, "--steps", "100", "--out", str(tmp_path / "b"),
                 "--tensorboard", str(out / "eval.csv")]) == 2


def test_train_and_eval_on_a_robot_toml(tmp_path, capsys):
    capsys.readouterr()
    assert main(["robots", "init", str(erd_paths("ur5")[0]), "--name", "my_ur5"]) == 0
    toml = tmp_path / "my_ur5.toml"
    toml.write_text(capsys.readouterr().out)
    out = tmp_path / "ur5-reach"
    assert main(["train", "--robot", str(toml), *SMALL, "--steps", "100", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["eval", "--policy", str(out), "--robot", str(toml), "--episodes", "2", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["robot"] == "my_ur5" and d["episodes"] == 2
    assert main(["eval", "--policy", str(out), "--episodes", "2"]) == 2  # by name: tether knows no 'my_ur5'
    assert "pass --robot with its URDF or robot TOML" in capsys.readouterr().err
