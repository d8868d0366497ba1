"""Robots: real example-robot-data descriptions through Pinocchio and the MuJoCo twin."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from tether.robots import (
    SUPPORTED,
    ConfigError,
    MissingLimitError,
    RobotConfig,
    RobotDescriptionError,
    RobotWarning,
    UnknownRobotError,
    load,
)
from tether.robots.catalog import erd_paths
from tether.robots.check import BOUNDS, check_robot


@pytest.mark.parametrize("name", SUPPORTED)
def test_consistency_with_twin(name, robot_factory):
    """100 random states: M, g, h and EE pose agree to 1e-9; gravity holds home; collisions agree."""
    robot = robot_factory(name)
    rep = check_robot(robot, states=100, postures=200, seed=1)
    print(f"{name}: agreement {rep.collision_agreement:.3f} ({rep.collision_postures_in_collision} in collision), "
          f"M err {rep.max_mass_matrix_error:.2g}, query p50 {rep.collision_query_us['p50']:.0f} us")
    assert rep.max_mass_matrix_error <= 1e-9
    assert rep.max_gravity_error <= 1e-9
    assert rep.max_nonlinear_error <= 1e-9
    assert rep.max_ee_pose_error <= 1e-9
    assert rep.gravity_hold_drift_rad < 1e-3
    assert rep.collision_agreement >= BOUNDS["collision_agreement"]
    assert not rep.home_in_self_collision
    assert rep.ok, rep.failures


@pytest.mark.parametrize("name", SUPPORTED)
def test_robot_fields(name, robot_factory):
    r = robot_factory(name)
    assert len(r.joint_names) == r.nv == len(r.joints)
    for arr in (r.limits.q_min, r.limits.q_max, r.limits.v_max, r.limits.tau_max):
        assert arr.shape == (r.nv,)
        assert not arr.flags.writeable
    assert (r.limits.v_max > 0).all() and (r.limits.tau_max > 0).all()
    assert (r.limits.q_min < r.limits.q_max).all()
    assert r.home.shape == (r.nq,)
    pos = r.joint_positions(r.home)
    assert (pos >= r.limits.q_min).all() and (pos <= r.limits.q_max).all()
    assert "neutral" in r.reference_configurations
    twin = r.twin()
    assert twin.model.nu == r.nv and twin.model.nv == r.nv
    for i, n in enumerate(r.joint_names):  # actuators in joint order with ctrlrange = +-tau_max
        assert twin.model.actuator(i).name == f"motor_{n}"
        assert twin.model.actuator_ctrlrange[i, 1] == pytest.approx(r.urdf_limits.tau_max[i])


def test_panda_limits_from_urdf(panda):
    assert panda.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    np.testing.assert_allclose(panda.limits.tau_max, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_allclose(panda.limits.v_max, [2.175] * 4 + [2.61] * 3)
    assert panda.limits.q_min[3] == pytest.approx(-3.0718) and panda.limits.q_max[3] == pytest.approx(-0.0698)
    assert set(panda.locked_joints) == {"panda_finger_joint1", "panda_finger_joint2"}
    assert len(panda.collision.pairs) == 44
    assert panda.ee_frame == "panda_hand_tcp"


def test_so101_is_fixed_base(robot_factory):
    r = robot_factory("so101")
    loader = erd_paths("so101")
    assert loader[1] is None  # no SRDF
    assert r.nq == r.nv == 5  # the loader's free-flyer (nq 13, nv 12) is not used
    assert all(j.kind == "revolute" for j in r.joints)


def test_ur10_without_srdf_checks_all_non_adjacent_pairs(robot_factory):
    r = robot_factory("ur10")
    assert r.srdf_path is None
    model = r.model
    # every pair of geometries on non-adjacent moving bodies is present
    gm = r.collision.geometry_model
    expected = 0
    for i in range(len(gm.geometryObjects)):
        for k in range(i + 1, len(gm.geometryObjects)):
            ja, jb = int(gm.geometryObjects[i].parentJoint), int(gm.geometryObjects[k].parentJoint)
            if ja != jb and model.parents[ja] != jb and model.parents[jb] != ja:
                expected += 1
    assert len(r.collision.pairs) == expected - len(r.collision.auto_disabled) > 0
    for p in r.collision.pairs:
        assert model.parents[p.joint_a] != p.joint_b and model.parents[p.joint_b] != p.joint_a


def test_double_pendulum_limits_come_from_tether_config(robot_factory):
    r = robot_factory("double_pendulum")
    np.testing.assert_allclose(r.limits.tau_max, [3.0, 3.0])
    np.testing.assert_allclose(r.limits.q_max, [2.5, 2.5])
    urdf, _srdf, pkg, _ = erd_paths("double_pendulum")
    with pytest.raises(MissingLimitError, match="joint1.*effort"):
        load(urdf=urdf, package_dirs=pkg)  # the raw URDF has none


CONTINUOUS_CONFIG = {
    "robot": {"name": "dp_continuous", "loader": "double_pendulum_continuous"},
    "limits": {"joint": {"joint1": {"v_max": 8.0, "tau_max": 3.0}, "joint2": {"v_max": 8.0, "tau_max": 3.0}}},
    "dynamics": {"armature": 0.005},
}


def test_continuous_joints_keep_q_and_dq_apart():
    r = load(config=CONTINUOUS_CONFIG)
    assert (r.nq, r.nv) == (4, 2)
    assert all(j.kind == "continuous" for j in r.joints)
    assert np.isinf(r.limits.q_min).all() and np.isinf(r.limits.q_max).all()
    rng = np.random.default_rng(0)
    for _ in range(20):
        pos = rng.uniform(-math.pi, math.pi, 2)
        q = r.configuration(pos)
        assert q.shape == (4,)
        np.testing.assert_allclose(r.joint_positions(q), pos, atol=1e-12)
    rep = check_robot(r, states=50, postures=50)
    assert rep.ok, rep.failures
    twin = r.twin()
    assert twin.model.nq == 2  # MuJoCo hinge: an angle, not (cos, sin)
    q, dq = r.random_configuration(rng), np.array([0.3, -0.2])
    twin.set_state(q, dq)
    q2, dq2 = twin.state()
    np.testing.assert_allclose(q2, q, atol=1e-12)
    np.testing.assert_allclose(dq2, dq)
    with pytest.raises(ValueError, match=r"shape \(2,\).*expected \(4,\)"):
        r.check_state(np.zeros(2))


def test_dynamics_api(panda):
    rng = np.random.default_rng(3)
    q = panda.random_configuration(rng)
    dq = rng.uniform(-1, 1, panda.nv)
    tau = rng.uniform(-5, 5, panda.nv)
    M = panda.mass_matrix(q)
    np.testing.assert_allclose(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0
    np.testing.assert_allclose(panda.mass_matrix_inverse(q) @ M, np.eye(panda.nv), atol=1e-9)
    ddq = panda.forward_dynamics(q, dq, tau)
    np.testing.assert_allclose(panda.inverse_dynamics(q, dq, ddq), tau, atol=1e-9)
    np.testing.assert_allclose(M @ ddq + panda.nonlinear_effects(q, dq), tau, atol=1e-9)
    np.testing.assert_allclose(panda.nonlinear_effects(q, np.zeros(panda.nv)), panda.gravity(q), atol=1e-12)
    # Jacobian against finite differences of the EE position
    J = panda.frame_jacobian(q)
    eps = 1e-7
    fd = np.stack([(panda.ee_position(q + eps * e) - panda.ee_position(q - eps * e)) / (2 * eps)
                   for e in np.eye(panda.nv)], axis=1)
    np.testing.assert_allclose(J[:3], fd, atol=1e-6)
    T = panda.frame_placement(q, "panda_link4")
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])


def test_nearest_pairs_report_names_distance_points(panda):
    rng = np.random.default_rng(5)
    for _ in range(30):
        q = panda.random_configuration(rng)
        near = panda.collision.nearest(q, k=3)
        assert len(near) == 3
        assert near[0].distance <= near[1].distance <= near[2].distance
        d = panda.collision.compute(q)
        assert near[0].distance == pytest.approx(d.min(), abs=1e-5)  # GJK tolerance 1e-6
        for p in near:
            assert "~" in p.name and p.pair.link_a in p.name
            if p.distance > 1e-3:  # closest points of separated hulls are `distance` apart (+ hull radius)
                assert np.linalg.norm(p.point_b - p.point_a) == pytest.approx(p.distance, abs=2e-3)
    assert not panda.collision.in_collision(panda.home)


def test_twin_excludes_unchecked_pairs_and_holds_locked_joints(panda):
    twin = panda.twin()
    m = twin.model
    assert m.njnt == panda.nv  # finger joints removed
    assert m.neq == 0  # the finger mimic equality went with them
    excluded = {frozenset((m.body(m.exclude_signature[i] >> 16).name, m.body(m.exclude_signature[i] & 0xFFFF).name))
                for i in range(m.nexclude)}
    assert not excluded & panda.collision.link_pairs
    # fingers are welded 2 cm open in the twin, like in Pinocchio's reduced model
    twin.set_state(panda.home, np.zeros(panda.nv))
    left = twin.data.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "panda_leftfinger")]
    pin.forwardKinematics(panda.model, panda.data, panda.home)
    pin.updateFramePlacements(panda.model, panda.data)
    np.testing.assert_allclose(left, panda.data.oMf[panda.model.getFrameId("panda_leftfinger")].translation, atol=1e-12)


def test_twin_parameters(panda):
    twin = panda.twin(timestep=0.0005, damping=2.0, armature=0.3, frictionloss=0.1, hard_stops=True)
    m = twin.model
    assert m.opt.timestep == 0.0005
    np.testing.assert_allclose(m.dof_damping, 2.0)
    np.testing.assert_allclose(m.dof_armature, 0.3)
    np.testing.assert_allclose(m.dof_frictionloss, 0.1)
    assert m.jnt_limited.all()
    assert not panda.twin().model.jnt_limited.any()  # no simulated end stops by default
    with pytest.raises(ValueError, match="timestep"):
        panda.twin(timestep=0)
    with pytest.raises(ValueError, match="integrator"):
        panda.twin(integrator="verlet")


def test_twin_dry_friction_opposes_motion_while_a_joint_brakes(robot_factory):
    """MuJoCo's friction loss is a soft velocity constraint; with its default 20 ms time constant a
    joint braked hard sees its 'friction' fade and even push it on (Z1's wrist overshot its limits
    that way). The twin makes it Coulomb friction: -f sign(dq) for as long as the joint moves."""
    z1 = robot_factory("z1")
    twin = z1.twin()
    j = z1.joint_names.index("joint4")
    dof = twin.dof_adr[j]
    f = float(z1.friction[j])
    assert f > 0
    dq = np.zeros(z1.nv)
    dq[j] = 2.0
    twin.set_state(z1.home, dq)
    tau = z1.gravity(z1.home)
    tau[j] -= 4.0  # Nm: braking at ~100 rad/s^2, far harder than a 20 ms time constant asks for
    moving = 0
    while True:
        twin.step(tau)
        if twin.state()[1][j] < 0.05:
            break
        moving += 1
        assert twin.data.qfrc_constraint[dof] == pytest.approx(-f, rel=0.02), moving
    assert moving >= 5


def test_include_gripper_joints():
    r = load(config={"robot": {"name": "panda_with_fingers", "loader": "panda", "ee_frame": "panda_hand_tcp"},
                     "joints": {"include": ["panda_finger_joint1", "panda_finger_joint2"]}})
    assert r.nv == 9 and "panda_finger_joint2" in r.joint_names
    rep = check_robot(r, states=30, postures=30)
    assert rep.max_mass_matrix_error < 1e-9 and rep.max_nonlinear_error < 1e-9


def test_config_overrides_derating_and_margin():
    r = load(config={"robot": {"name": "p", "loader": "panda"}, "joints": {"lock": {"panda_finger_joint1": 0.0}},
                     "limits": {"torque_derating": 0.5, "velocity_derating": 0.8, "position_margin": 0.1,
                                "joint": {"panda_joint1": {"tau_max": 50.0}}}})
    assert r.limits.tau_max[0] == pytest.approx(25.0) and r.limits.tau_max[1] == pytest.approx(43.5)
    assert r.limits.v_max[0] == pytest.approx(2.175 * 0.8)
    assert r.limits.q_max[0] == pytest.approx(2.8973 - 0.1)
    assert r.urdf_limits.tau_max[0] == pytest.approx(50.0)


@pytest.mark.parametrize("data, key", [
    ({"robot": {"name": "p", "loader": "panda"}, "limits": {"torque_derating": "high"}}, "limits.torque_derating"),
    ({"robot": {"name": "p", "loader": "panda"}, "limits": {"torque_derating": 1.5}}, "limits.torque_derating"),
    ({"robot": {"name": "p", "loader": "panda"}, "limits": {"velocity_derating": 0}}, "limits.velocity_derating"),
    ({"robot": {"name": "p", "loader": "panda"}, "limits": {"joint": {"panda_joint1": {"tau_max": -1}}}},
     "limits.joint.panda_joint1.tau_max"),
    ({"robot": {"name": "p", "loader": "panda"}, "limits": {"joint": {"nope": {"tau_max": 1}}}}, "limits.joint.nope"),
    ({"robot": {"name": "p", "loader": "panda"}, "limits": {"torq_derating": 1}}, "limits.torq_derating"),
    ({"robot": {"name": "p", "loader": "panda", "home": "nowhere"}}, "robot.home"),
    ({"robot": {"name": "p", "loader": "panda"}, "limits": {"position_margin": 0.9}}, "limits.position_margin"),
    ({"robot": {"name": "p", "loader": "panda"}, "joints": {"lock": {"panda_joint1": "x"}}},
     "joints.lock.panda_joint1"),
    ({"robot": {"loader": "panda"}}, "robot.name"),
    ({"robot": {"name": "p", "loader": "panda"}, "reference_configurations": {"r": [0.0, 1.0]}},
     "reference_configurations.r"),
])
def test_bad_config_names_the_key(data, key):
    with pytest.raises(ConfigError) as exc:
        load(config=data)
    assert exc.value.key == key
    assert key in str(exc.value)


def test_unknown_robot_lists_available():
    with pytest.raises(UnknownRobotError) as exc:
        load("pandaa")
    assert "panda" in exc.value.available and "pandaa" in str(exc.value) and "ur5" in str(exc.value)


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(RobotDescriptionError, match="missing.urdf: URDF file not found"):
        load(urdf=tmp_path / "missing.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot>")
    with pytest.raises(RobotDescriptionError, match="bad.urdf: malformed URDF XML"):
        load(urdf=bad)
    noeff = tmp_path / "noeffort.urdf"
    noeff.write_text(textwrap.dedent("""\
        <robot name="arm"><link name="base"/><link name="l1">
          <inertial><mass value="1"/>
            <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
          <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
            <limit lower="-1" upper="1" velocity="2"/></joint></robot>"""))
    with pytest.raises(MissingLimitError, match="j1.*effort"):
        load(urdf=noeff)
    r = load(urdf=noeff, config={"robot": {"name": "arm"}, "limits": {"joint": {"j1": {"tau_max": 4.0}}}})
    assert r.limits.tau_max[0] == 4.0 and r.collision.pairs == []
    mesh = tmp_path / "mesh.urdf"
    mesh.write_text(noeff.read_text().replace('<link name="base"/>',
                    '<link name="base"><collision><geometry><mesh filename="package://nopkg/m.stl"/></geometry>'
                    '</collision></link>'))
    with pytest.raises(RobotDescriptionError, match="mesh.urdf: collision mesh 'package://nopkg/m.stl'"):
        load(urdf=mesh)
    urdf, srdf, pkg, _ = erd_paths("panda")
    bad_srdf = tmp_path / "bad.srdf"
    bad_srdf.write_text("<robot name='panda'><disable_collisions link1='panda_link1' link2='nolink'/></robot>")
    with pytest.warns(RobotWarning, match="bad.srdf: disable_collisions names 1 link.*nolink.*ignored"):
        load(urdf=urdf, srdf=bad_srdf, package_dirs=pkg)
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[robot\nname='x'")
    with pytest.raises(ConfigError, match="bad.toml.*not valid TOML"):
        RobotConfig.from_toml(bad_toml)


def test_user_files_with_toml_config(tmp_path):
    urdf, srdf, pkg, _ = erd_paths("panda")
    cfg = tmp_path / "my_arm.toml"
    cfg.write_text(textwrap.dedent(f"""\
        [robot]
        name = "my_arm"
        urdf = "{urdf}"
        srdf = "{srdf}"
        package_dirs = ["{pkg[0]}"]
        ee_frame = "panda_hand"
        [joints]
        lock = {{ panda_finger_joint1 = 0.0, panda_finger_joint2 = 0.0 }}
        [reference_configurations]
        ready = [0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8]
        """))
    r = load(config=cfg)
    assert r.name == "my_arm" and r.nv == 7 and r.ee_frame == "panda_hand"
    assert "ready" in r.reference_configurations and len(r.collision.pairs) == 44


def test_cli_robots(tmp_path):
    import json

    def tether(*args):
        return subprocess.run([sys.executable, "-m", "tether.tools.cli", *args], capture_output=True, text=True)

    out = tether("robots", "show", "panda", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert set(d) >= {"name", "joint_names", "limits", "collision_pairs", "reference_configurations"}
    assert d["collision_pairs"] == 44 and len(d["limits"]["tau_max"]) == 7
    out = tether("robots", "check", "double_pendulum", "--json", "--states", "20", "--postures", "20")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    for k in ("max_mass_matrix_error", "max_gravity_error", "max_nonlinear_error", "max_ee_pose_error",
              "collision_agreement", "collision_query_us"):
        assert k in d
    out = tether("robots", "show", "nosuchbot")
    assert out.returncode == 2
    assert "unknown robot 'nosuchbot'" in out.stderr and "panda" in out.stderr and "Traceback" not in out.stderr
    out = tether("robots", "--json")
    assert [r["name"] for r in json.loads(out.stdout)["robots"]] == list(SUPPORTED)


def test_wheel_installs_tether_namespace_only(tmp_path):
    """`pip install .` puts robots/ etc. under tether/, never a top-level `safety` or `tools`."""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(tmp_path), str(root)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    import zipfile

    (wheel,) = tmp_path.glob("tether-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"tether"}
    for must in ("tether/robots/__init__.py", "tether/robots/configs/panda.toml", "tether/safety/__init__.py",
                 "tether/tools/cli.py", "tether/runtime/__init__.py", "tether/policies/__init__.py"):
        assert must in names
    target = tmp_path / "site"
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target),
                          str(wheel)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import importlib.machinery as m; "
            "import tether.robots as r; print(r.__file__); print(r.load('double_pendulum').nv)")
    out = subprocess.run([sys.executable, "-I", "-c", code, str(target)], capture_output=True, text=True,
                         cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    file_line, nv = out.stdout.split()
    assert file_line.startswith(str(target)) and nv == "2"
