"""`tether eval --matrix` and `--randomize SPEC`: real twins per cell, the real HIL actuators on python-can's
`virtual` bus for the CAN cell, a real PNG (matplotlib) and a real Rerun recording read back."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from rerun.chunk import RrdReader

from tether.policies.artifact import load_artifact
from tether.policies.tasks import DomainRandomization, TaskError
from tether.runtime.mujoco_backend import MujocoTwin, Perturbations
from tether.tools.cli import main

PRETRAINED = Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "panda-reach"
DR_SPEC = "mass_scale=0.8:1.2,payload_kg=0:3,latency_ticks=0:2,armature_scale=0.8:1.2,torque_offset_nm=-0.2:0.2"


def tether(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


def _static_json(path: Path, entity: str) -> dict:
    reader = RrdReader(path)
    store = reader.recordings()[0]
    for chunk in reader.store(store=store).stream():
        if chunk.entity_path == entity and chunk.is_static:
            rb = chunk.to_record_batch()
            if "json" in rb.schema.names:
                return json.loads(rb.column("json").to_pylist()[0][0])
    raise AssertionError(f"{entity} not in {path}")


def test_default_matrix_of_the_shipped_policy(tmp_path: Path) -> None:
    png, rrd = tmp_path / "m.png", tmp_path / "m.rrd"
    code, out, err = tether("eval", "--policy", str(PRETRAINED), "--shielded", "--matrix", "--episodes", "1",
                            "--png", str(png), "--rrd", str(rrd), "--json")
    assert code == 0, err
    m = json.loads(out)
    cells = {c["name"]: c for c in m["cells"]}
    assert list(cells)[0] == "nominal" and cells["nominal"]["perturbation"] == {}
    assert cells["mass x0.8"]["perturbation"] == {"mass_scale": 0.8}
    assert cells["payload 3 kg"]["perturbation"] == {"payload_kg": 3.0}  # Panda's rated payload
    assert cells["payload 1.5 kg"]["perturbation"] == {"payload_kg": 1.5}
    assert cells["latency 2 ticks"]["perturbation"] == {"latency_ticks": 2}
    assert cells["friction x2"]["perturbation"] == {"friction_scale": 2.0, "damping_scale": 2.0}
    assert cells["q noise 1 mrad"]["perturbation"] == {"q_noise_std": 0.001}
    assert cells["can (HIL lock-step)"]["perturbation"] == {"backend": "can"}
    assert len(cells) == 11
    for c in m["cells"]:
        assert 0.0 <= c["success_rate"] <= 1.0 and c["episodes"] == 1 and c["mean_final_distance_m"] >= 0
        assert c["interventions_per_episode"] >= 0 and c["stops_per_episode"] >= 0
    # the shipped policy was trained on the nominal twin: every other cell is outside it
    assert cells["nominal"]["outside_training"] == [] and cells["mass x1.2"]["outside_training"] == ["mass_scale"]
    assert "can" in cells["can (HIL lock-step)"]["outside_training"]
    # the CAN cell is the same episode through quantised frames: close to, not equal to, the twin's
    d_twin, d_can = cells["nominal"]["mean_final_distance_m"], cells["can (HIL lock-step)"]["mean_final_distance_m"]
    assert d_can != d_twin and abs(d_can - d_twin) < 0.01
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size[0] > 200 and im.size[1] > 200
    back = _static_json(rrd, "/matrix/cells")
    assert [c["name"] for c in back["cells"]] == [c["name"] for c in m["cells"]]
    assert back["cells"][3]["success_rate"] == m["cells"][3]["success_rate"]


@pytest.mark.parametrize(("argv", "phrase"), [
    (["--matrix", "speed=2"], "--matrix: unknown key 'speed'"),
    (["--matrix", "mass_scale=nan"], "--matrix mass_scale must be finite"),
    (["--matrix", "mass_scale=-1"], "mass_scale must be >= 0"),
    (["--randomize", "mass_scale=1.2:0.8"], "min 1.2 > max 0.8"),
    (["--randomize", "wild"], "unknown randomization preset 'wild'"),
    (["--randomize", "wind=0:1"], "unknown randomization key 'wind'"),
    (["--randomize", "payload_kg=0:inf"], "payload_kg must be a range"),
    (["--png", "x.png"], "--png / --rrd need --matrix"),
    (["--ray"], "--ray spreads the cells of --matrix: it needs --matrix"),
    (["--matrix", "nominal", "--workers", "2"], "--address and --workers go with --ray"),
    (["--matrix", "nominal", "--ray", "--workers", "0"], "--workers must be >= 1"),
    (["--matrix", "nominal", "--ray", "--address", "nohost"], "--address 'nohost': expected auto, HOST:PORT"),
])
def test_bad_matrix_and_randomize_specs_are_refused_in_one_line(tmp_path: Path, argv: list[str],
                                                                phrase: str) -> None:
    png = tmp_path / "m.png"
    extra = ["--png", str(png)] if argv[0] == "--matrix" else []
    code, out, err = tether("eval", "--policy", str(PRETRAINED), *argv, *extra, "--episodes", "1")
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and phrase in err and "Traceback" not in err, err
    assert not png.exists() and out == ""


def test_randomize_spec_and_toml_and_the_new_keys_change_the_twin(tmp_path: Path) -> None:
    spec = DomainRandomization.parse(DR_SPEC + ",init_spread_rad=0:0.1,period_jitter=0:0.2,payload_com_m=-0.02:0.02")
    assert spec.payload_kg == (0.0, 3.0) and spec.torque_offset_nm == (-0.2, 0.2) and spec.latency_ticks == (0, 2)
    toml = tmp_path / "dr.toml"
    toml.write_text("[randomize]\nmass_scale = [0.8, 1.2]\npayload_kg = [0, 3]\nlatency_ticks = [0, 2]\n"
                    "armature_scale = [0.8, 1.2]\ntorque_offset_nm = [-0.2, 0.2]\n")
    assert DomainRandomization.parse(str(toml)) == DomainRandomization.parse(DR_SPEC)
    with pytest.raises(TaskError, match="unknown randomization key 'mass'"):
        DomainRandomization.parse("mass=1:2")
    draws = [spec.sample(np.random.default_rng(s)) for s in range(20)]
    assert len({d.payload_com_m for d in draws}) == 20 and all(-0.2 <= d.torque_offset_nm <= 0.2 for d in draws)
    # each new key changes what the twin does with the same torque
    from tether.robots import load

    robot = load("panda")
    tau = robot.gravity(robot.home) + 2.0  # accelerates every joint: inertia, offsets and time all show

    def final(p: Perturbations) -> np.ndarray:
        twin = MujocoTwin(robot, control_dt=0.01, perturbations=p, seed=1)
        twin.start()
        for _ in range(20):
            twin.write(tau)
        return twin.read().q.copy()

    base = final(Perturbations())
    for p in (Perturbations(armature_scale=2.0), Perturbations(torque_offset_nm=0.5),
              Perturbations(payload_kg=1.0, payload_com_m=(0.0, 0.05, 0.0)), Perturbations(period_jitter=0.5)):
        assert not np.allclose(final(p), base, atol=1e-6), p
    assert not np.allclose(final(Perturbations(payload_kg=1.0, payload_com_m=(0.0, 0.05, 0.0))),
                           final(Perturbations(payload_kg=1.0)), atol=1e-6)


def test_a_nominal_and_a_randomised_pair_side_by_side(tmp_path: Path) -> None:
    """The pair in test size: same seed and steps, one nominal and one with a SPEC; the manifest records
    the SPEC's ranges exactly, and the matrix marks the cells each was not trained on."""
    common = ["--robot", "panda", "--steps", "150", "--learning-starts", "50", "--hidden", "16,16", "--eval-every",
              "0", "--shielded", "--seed", "3", "--threads", "1", "--json"]
    for name, spec in (("nominal", "off"), ("dr", DR_SPEC)):
        code, _, err = tether("train", *common, "--randomize", spec, "--out", str(tmp_path / name))
        assert code == 0, err
    manifest = load_artifact(tmp_path / "dr").manifest["extra"]["task"]["randomization"]
    assert manifest == DomainRandomization.parse(DR_SPEC).to_dict()
    assert load_artifact(tmp_path / "nominal").manifest["extra"]["task"]["randomization"] is None
    matrices = {}
    for name in ("nominal", "dr"):
        code, out, err = tether("eval", "--policy", str(tmp_path / name), "--shielded", "--episodes", "1",
                                "--matrix", "nominal;mass_scale=0.8;payload_kg=3;latency_ticks=2;can", "--json")
        assert code == 0, err
        matrices[name] = {c["name"]: c for c in json.loads(out)["cells"]}
    assert matrices["nominal"]["mass_scale=0.8"]["outside_training"] == ["mass_scale"]
    assert matrices["dr"]["mass_scale=0.8"]["outside_training"] == []
    assert matrices["dr"]["payload_kg=3"]["outside_training"] == []
    assert matrices["dr"]["latency_ticks=2"]["outside_training"] == []
    assert matrices["dr"]["can (HIL lock-step)"]["outside_training"] == ["can"]
    # and plain eval says when it evaluates outside the training ranges
    code, out, err = tether("eval", "--policy", str(tmp_path / "dr"), "--episodes", "1", "--randomize",
                            "mass_scale=0.5:1.0", "--json")
    assert code == 0, err
    assert json.loads(out)["outside_training"] == ["mass_scale 0.5:1 (trained 0.8:1.2)"]


def test_a_reperturbed_twin_is_the_freshly_built_one() -> None:
    """Episodes re-perturb one compiled twin (no recompile per draw): the same steps as a new twin's."""
    from tether.robots import load

    robot = load("panda")
    draws = [Perturbations(mass_scale=1.2, payload_kg=2.0, payload_com_m=(0.01, 0.0, 0.02), armature_scale=0.8,
                           damping_scale=2.0, extra_friction_nm=0.3),
             Perturbations(), Perturbations(mass_scale=0.8, friction_scale=0.5, extra_friction_nm=0.1)]
    reused = MujocoTwin(robot, control_dt=0.01, perturbations=draws[-1])
    tau = robot.gravity(robot.home) + 1.0
    for p in draws:
        fresh = MujocoTwin(robot, control_dt=0.01, perturbations=p)
        reused.set_perturbations(p)
        runs = []
        for twin in (fresh, reused):
            twin.start()
            for _ in range(30):
                twin.write(tau)
            runs.append(twin.read().q.copy())
            twin.stop()
        assert np.array_equal(runs[0], runs[1]), p


def test_train_on_an_identified_twin_records_it(tmp_path: Path) -> None:
    from tether.runtime.twin_config import TwinConfig

    twin = TwinConfig(robot="panda", rate_hz=500.0, latency_ticks=5, payload_kg=1.0, payload_com_m=(0.0, 0.0, 0.03),
                      joints={"panda_joint2": {"damping": 0.4, "friction": 0.3, "armature": 0.12}})
    path = tmp_path / "twin.toml"
    path.write_text(twin.to_toml())
    code, _, err = tether("train", "--robot", "panda", "--steps", "120", "--learning-starts", "50", "--hidden", "16,16",
                          "--eval-every", "0", "--threads", "1", "--twin-config", str(path), "--out",
                          str(tmp_path / "run"), "--json")
    assert code == 0, err
    recorded = load_artifact(tmp_path / "run").manifest["extra"]["task"]["twin"]
    assert TwinConfig.from_dict(recorded) == twin
    # its episodes run on that twin: the payload and the latency (5 ticks of 500 Hz = 1 tick of 100 Hz)
    from tether.policies.deploy import task_config_of
    from tether.policies.tasks import TetherEnv

    env = TetherEnv("panda", config=task_config_of(load_artifact(tmp_path / "run")))
    env.reset(seed=0)
    assert env.perturbations.payload_kg == 1.0 and env.perturbations.latency_ticks == 1
    assert env.backend.model.dof_damping[env.backend.twin.dof_adr[1]] == pytest.approx(0.4)
    env.close()
