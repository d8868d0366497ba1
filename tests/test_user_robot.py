"""Bring your own robot: --robot takes a URDF path or a robot TOML on every command; `tether robots init`
writes the TOML; meshes MuJoCo cannot read are converted; example-robot-data arms load or are refused in
one line; `tether robots --all --check` prints the table."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest

from tether.robots import MissingLimitError, RobotWarning, load
from tether.robots.catalog import erd_paths
from tether.robots.check import BOUNDS, check_robot
from tether.tools.cli import main


def tether_json(capsys, *argv: str) -> tuple[int, dict]:
    capsys.readouterr()
    code = main([*argv, "--json"])
    out = capsys.readouterr().out.strip()
    return code, json.loads(out) if out else {}


def fill_missing(toml_text: str, v_max: float = 1.0, tau_max: float = 10.0) -> str:
    """What a user does with `robots init`'s output: write the values marked MISSING."""
    text = re.sub(r"^# v_max = 0\.0 .*$", f"v_max = {v_max}", toml_text, flags=re.M)
    text = re.sub(r"^# tau_max = 0\.0 .*$", f"tau_max = {tau_max}", text, flags=re.M)
    return re.sub(r"^# payload_kg = 0\.0 .*$", "payload_kg = 2.0", text, flags=re.M)


def test_a_urdf_path_goes_through_deploy_and_fuzz(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    urdf = str(erd_paths("ur5")[0])
    code, d = tether_json(capsys, "fuzz", "--robot", urdf, "--ticks", "400", "--attack", "limits")
    assert code == 0 and d["robot"] == "ur5_robot" and d["ticks"] == 400 and sum(d["violations"].values()) == 0
    code, d = tether_json(capsys, "deploy", "--robot", urdf, "--policy", "pd:home", "--duration", "0.2",
                          "--no-log")
    assert code == 0 and d["ticks"] == 100 and sum(d["violations"].values()) == 0
    assert main(["deploy", "--robot", str(tmp_path / "nope.urdf"), "--policy", "hold"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.urdf: no such file" in err[0]


def test_robots_init_writes_a_toml_that_names_what_is_missing(capsys, tmp_path):
    urdf = erd_paths("bravo7_no_ee")[0]  # continuous joints without effort or velocity limits
    capsys.readouterr()
    assert main(["robots", "init", str(urdf)]) == 0
    text = capsys.readouterr().out
    assert "MISSING: the URDF gives no effort limit" in text and "[limits.joint.joint1]" in text
    assert 'controlled = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"]' in text
    raw = tmp_path / "bravo7.toml"
    raw.write_text(text)
    with pytest.raises(MissingLimitError, match=r"joint1.*\[limits\.joint\.joint1\]"):
        load(str(raw))
    assert main(["robots", "show", str(raw)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "joint 'joint1' has no" in err[0]
    arm = tmp_path / "arm.toml"
    arm.write_text(fill_missing(text))
    robot = load(str(arm))
    assert robot.name == "bravo7_no_ee" and robot.nv == 6 and robot.config.payload_kg == 2.0
    assert robot.limits.tau_max[0] == 10.0 and robot.limits.v_max[0] == 1.0 and robot.limits.tau_max[1] == 9.0
    assert main(["robots", "init", str(tmp_path / "arm.xml")]) == 2


def test_a_robot_toml_goes_through_deploy_and_fuzz(capsys, tmp_path):
    capsys.readouterr()
    assert main(["robots", "init", str(erd_paths("ur5")[0]), "--name", "my_ur5"]) == 0
    arm = tmp_path / "arm.toml"
    arm.write_text(fill_missing(capsys.readouterr().out))
    code, d = tether_json(capsys, "deploy", "--robot", str(arm), "--policy", "pd:home", "--duration", "0.2",
                          "--no-log")
    assert code == 0 and d["ticks"] == 100 and sum(d["violations"].values()) == 0
    code, d = tether_json(capsys, "fuzz", "--robot", str(arm), "--ticks", "400", "--attack", "bang-bang")
    assert code == 0 and d["robot"] == "my_ur5" and d["ticks"] == 400
    assert main(["deploy", "--robot", str(arm), "--policy", "hold", "--payload", "3", "--no-log"]) == 2
    assert "exceeds my_ur5's rated payload 2 kg" in capsys.readouterr().err


def test_a_toml_controlled_list_locks_every_other_joint(tmp_path):
    urdf, srdf, pkg, _ = erd_paths("panda")
    cfg = tmp_path / "panda4.toml"
    cfg.write_text(f'[robot]\nname = "panda4"\nurdf = "{urdf}"\nsrdf = "{srdf}"\nhome = "default"\n'
                   '[joints]\ncontrolled = ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4"]\n')
    robot = load(str(cfg))
    assert robot.joint_names == ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4"]
    assert {"panda_joint5", "panda_joint7", "panda_finger_joint1"} <= set(robot.locked_joints)
    bad = tmp_path / "bad.toml"
    bad.write_text(f'[robot]\nname = "x"\nurdf = "{urdf}"\n[joints]\ncontrolled = ["elbow"]\n')
    assert main(["robots", "show", str(bad)]) == 2


def test_kinova_twin_is_built_from_converted_dae_meshes_and_checks(tmp_path, monkeypatch):
    import trimesh

    from tether.robots.meshes import mujoco_readable

    monkeypatch.setenv("TETHER_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.warns(RobotWarning, match="posture 'arm_up' puts joint 'j2s6s200_joint_3' at -1.571 outside"):
        robot = load("kinova")  # its SRDF's posture is outside its URDF's limits: home moves inside them
    pos = robot.joint_positions(robot.home)
    assert robot.home_name == "arm_up_within_limits"
    assert np.all((pos >= robot.limits.q_min) & (pos <= robot.limits.q_max))
    dae = [g for g in robot.geometry_model.geometryObjects if g.meshPath.lower().endswith(".dae")]
    assert dae, "kinova's collision meshes are COLLADA"
    for g in dae[:3]:  # the converted mesh is Pinocchio's mesh: same bounding box, same units
        g.geometry.computeLocalAABB()
        converted = trimesh.load(str(mujoco_readable(g.meshPath)))
        assert converted.bounds == pytest.approx(
            np.array([g.geometry.aabb_local.min_, g.geometry.aabb_local.max_]) / g.meshScale, abs=1e-6)
    assert len(list((tmp_path / "cache" / "meshes").glob("*.stl"))) >= 3
    rep = check_robot(robot, states=20, postures=40)
    assert rep.ok, rep.failures
    assert rep.max_mass_matrix_error <= BOUNDS["max_mass_matrix_error"] and rep.max_nonlinear_error <= 1e-9


def test_talos_arm_loads_ignoring_srdf_states_of_the_whole_robot():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        robot = load("talos_arm")
    assert robot.nv == 7 and robot.name == "talos_arm"
    msgs = [str(w.message) for w in caught if issubclass(w.category, RobotWarning)]
    assert any("group_state 'half_sitting'" in m and "ignored" in m for m in msgs)
    robot.twin()
    # an SRDF posture naming a fixed joint (was an IndexError), and COLLADA meshes for the twin
    with pytest.warns(RobotWarning, match="'home' names 1 joint.*flying_arm_2__j_link2_ee.*ignored"):
        borinot = load("borinot")
    assert borinot.nv == 2 and borinot.twin().model.nmesh > 0


def test_robots_all_check_prints_the_table_on_a_subset(capsys):
    code, d = tether_json(capsys, "robots", "--check", "--only", "double_pendulum,talos_arm,bravo7_no_ee,cassie",
                          "--fuzz-ticks", "300")
    rows = {r["name"]: r for r in d["robots"]}
    assert rows["double_pendulum"]["works"] and rows["double_pendulum"]["fuzz_ticks"] == 300
    assert rows["talos_arm"]["loads"] and rows["talos_arm"]["twin_check"]
    assert not rows["bravo7_no_ee"]["loads"] and "no effort limit" in rows["bravo7_no_ee"]["why_not"]
    assert not rows["cassie"]["loads"] and "SDF only" in rows["cassie"]["why_not"]
    assert all("\n" not in (r["why_not"] or "") for r in rows.values())
    assert code == (1 if d["failed"] else 0)
    capsys.readouterr()
    main(["robots", "--check", "--only", "cassie", "--markdown"])
    table = capsys.readouterr().out
    assert table.startswith("| robot | DOF | loads | twin check |") and "| cassie |  | no |" in table


def test_a_dae_trimesh_reads_no_triangles_from_is_read_as_pinocchio_reads_it(tmp_path, monkeypatch):
    import coal
    import trimesh

    from tether.robots.meshes import mujoco_readable

    monkeypatch.setenv("TETHER_CACHE_DIR", str(tmp_path / "cache"))
    foot = erd_paths("anymal")[0].parent.parent / "meshes" / "foot" / "anymal_foot.dae"
    assert len(trimesh.load(str(foot), process=False).geometry) == 0  # pycollada instantiates none of its nodes
    converted = trimesh.load(str(mujoco_readable(foot)))
    bvh = coal.MeshLoader().load(str(foot), np.ones(3))
    assert len(converted.faces) == bvh.num_tris
    vertices = np.asarray(bvh.vertices())
    assert converted.bounds == pytest.approx(np.array([vertices.min(0), vertices.max(0)]), abs=1e-6)
    # anymal's twin is still refused, for its base inertia, in one line
    code = main(["robots", "check", "anymal", "--states", "2", "--postures", "2"])
    assert code == 2
