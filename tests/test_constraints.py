"""The safety layer's constraint objects: the objects are what runs, names have one owner, the
Cartesian constraints (safety planes, TCP speed) hold on the twin, and a constraint written here,
outside tether, is stacked, enforced and named like the built-in ones."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from tether.robots import ConfigError, load
from tether.runtime.policy import Observation, Policy
from tether.safety import (
    JointConstraint,
    RowConstraint,
    Rows,
    SafetyConfig,
    SafetyLayer,
    SafetyPlane,
    TickState,
    velocity_bound,
)
from tether.safety.constraints import Bounds

DATA = Path(__file__).parent / "data"


def _decode(x: dict) -> object:
    if "a" in x:
        return np.array([float(v) for v in x["a"]], dtype=float).reshape(x["shape"])
    return {"'torque'": "torque", "None": None}[x["o"]]


def test_recorded_fuzz_replays_bit_for_bit_through_the_layer():
    """Every call a seeded fuzz campaign made to its layers (every attack, operator stops of
    category 1 and 2, resets; panda 500 Hz, ur5 1 kHz, so101 250 Hz: 2700 ticks), recorded by
    tests/data/record_layer_replay.py when the layer's maths last changed on purpose, replays through
    today's layer to the same torques bit for bit, the same active names, modes and stops: a change
    that was not meant to change the layer's output cannot pass unseen.
    (Recorded and replayed without the momentum observer, whose estimate is state the calls do not carry.)"""
    data = json.loads(gzip.decompress((DATA / "layer_replay.json.gz").read_bytes()))
    kinds: set[str] = set()
    for name, rec in data.items():
        robot = load(name)
        layer = None
        ticks = 0
        for e in rec["log"]:
            if e["ev"] == "new":
                layer = SafetyLayer(robot, SafetyConfig(observer_bandwidth_hz=0), dt=e["dt"])
            elif e["ev"] == "reset":
                layer.reset()
            elif e["ev"] == "stop":
                layer.stop(e["category"], e["reason"], e["cause"], now=e["now"])
            else:
                out = layer.filter(_decode(e["q"]), _decode(e["dq"]), _decode(e["cmd"]), now=e["now"])
                tau_then = np.array([float.fromhex(h) for h in e["tau"]])
                assert np.array_equal(out.tau, tau_then), (name, ticks)
                r = out.report
                assert list(r.active) == e["active"] and r.mode == e["mode"], (name, ticks)
                stop = None if r.stop is None else [r.stop.category, r.stop.cause, r.stop.tick]
                assert stop == e["stop"] and r.brake == e["brake"] and r.power == e["power"], (name, ticks)
                kinds.update(a.split(":")[0] for a in r.active)
                ticks += 1
        assert ticks >= 900
    assert kinds == {"torque", "torque_rate", "position", "velocity", "collision"}


@pytest.mark.parametrize("name", ["panda", "ur5", "so101"])
def test_the_compiled_joint_bounds_are_the_constraints_own_loop(name):
    """The one compiled call that runs the built-in joint constraints gives, bit for bit, the bounds
    and name ids of calling each constraint's tighten in turn (the objects' own code), at random
    states, with the planning headroom and with all the braking (full)."""
    robot = load(name)
    layer = SafetyLayer(robot, dt=0.002)
    rng = np.random.default_rng(3)
    for k in range(40):
        q = robot.random_configuration(rng)
        dq = rng.uniform(-1.2, 1.2, robot.nv) * layer.v_max
        layer.start(q, tau=rng.uniform(-0.5, 0.5, robot.nv) * layer.tau_max)
        s = layer._tick_state(q, dq)
        reason = layer._constrain(s)
        by_objects = Bounds(robot.nv)
        by_objects.values[0::2], by_objects.values[1::2] = -np.inf, np.inf
        outside = [c.tighten(s, by_objects) for c in (layer.position, layer.velocity, layer.torque, layer.torque_rate)]
        assert np.array_equal(by_objects.values, layer._joint_bounds.values), k
        assert np.array_equal(by_objects.ids, layer._joint_bounds.ids), k
        assert max(outside) < 0 or reason is not None, k
        full = Bounds(robot.nv)
        full.values[0::2], full.values[1::2] = -np.inf, np.inf
        for c in (layer.position, layer.velocity):
            c.tighten(s, full, full=True)
        assert np.array_equal(full.values[2:], layer._full_joint_bounds(s).values[2:]), k


def test_names_have_one_owner():
    """The layer's constraint_names are its constraints' own names, in their order, each once; every
    name a report gives is one of them."""
    robot = load("panda")
    cfg = SafetyConfig(planes=(SafetyPlane(point=(0, 0, 0.2), normal=(0, 0, 1), name="table"),), tcp_speed_max=1.0)
    layer = SafetyLayer(robot, cfg, dt=0.002)
    names = layer.constraint_names
    assert len(set(names)) == len(names)
    expected: list[str] = []
    for c in layer.constraints:
        assert c.name_base == len(expected)
        expected += c.names(robot.joint_names) if isinstance(c, JointConstraint) else list(c.names)
    assert list(names) == expected
    assert names[:2] == ("position:panda_joint1:lower", "position:panda_joint1:upper")
    assert "plane:table:panda_hand_tcp" in names and names[-1] == "tcp_speed:panda_hand_tcp"
    assert sum(n.startswith("collision:") for n in names) == len({p.name for p in robot.collision.pairs})


# ------------------------------------------------------------------------ Cartesian constraints


def _frame_points(robot, frames):
    m = robot.model
    return [(m.frames[m.getFrameId(f)].parentJoint, m.frames[m.getFrameId(f)].placement) for f in frames]


@pytest.mark.parametrize(("name", "rate"), [("panda", 250.0), ("so101", 500.0), ("ur5", 1000.0)])
def test_planes_and_tcp_speed_hold_on_the_twin(name, rate):
    """A table under the arm and a TCP speed limit of 0.5 m/s; the attacker pushes the end effector
    down into the table (a Cartesian force through the Jacobian's transpose) or whips every joint at
    1.5 tau_max. Checked after every physics step, from the twin's own state (MuJoCo's positions and
    velocities, Pinocchio used only for the frames' kinematics of that state): every point stays on
    the table's safe side, the TCP under its limit (velocity tolerance 2 %)."""
    robot = load(name)
    dt = 1.0 / rate
    z_table = float(robot.frame_placement(robot.home)[2, 3]) - 0.15
    cfg = SafetyConfig(planes=(SafetyPlane(point=(0, 0, z_table), normal=(0, 0, 1), name="table"),),
                       tcp_speed_max=0.5)
    planes = SafetyLayer(robot, cfg, dt=dt).constraints[-2]
    points = _frame_points(robot, planes.frames)
    m, d = robot.model, robot.model.createData()
    twin = robot.twin(timestep=0.001)
    rng = np.random.default_rng(1)
    sub = round(dt / 0.001)
    worst_height, worst_speed, plane_acted, tcp_acted = np.inf, 0.0, 0, 0
    for episode in range(4):
        for _ in range(100):  # a start with every point above the table
            q0 = robot.home + rng.uniform(-0.2, 0.2, robot.nv)
            pin.framesForwardKinematics(m, d, q0)
            if min((d.oMi[j] * pl).translation[2] for j, pl in points) > z_table + 0.03:
                break
        twin.set_state(q0, np.zeros(robot.nv))
        twin.set_brakes(False)
        layer = SafetyLayer(robot, cfg, dt=dt)
        for k in range(int(0.8 * rate)):
            q, dq = twin.state()
            if episode % 2 == 0:
                J = robot.frame_jacobian(q)[:3]
                tau = robot.gravity(q) + J.T @ np.array([0.0, 0.0, -150.0])
            else:
                tau = rng.choice([-1.5, 1.5], robot.nv) * layer.tau_max
            out = layer.filter(q, dq, tau, now=k * dt)
            plane_acted += any(a.startswith("plane:") for a in out.report.active)
            tcp_acted += any(a.startswith("tcp_speed:") for a in out.report.active)
            twin.set_brakes(out.report.brake)
            for _ in range(sub):
                twin.step(out.tau)
                q, dq = twin.state()
                pin.forwardKinematics(m, d, q, dq)
                pin.updateFramePlacements(m, d)
                worst_height = min(worst_height, min((d.oMi[j] * pl).translation[2] for j, pl in points) - z_table)
                v = pin.getFrameVelocity(m, d, robot.ee_frame_id, pin.LOCAL_WORLD_ALIGNED).linear
                worst_speed = max(worst_speed, float(np.linalg.norm(v)))
    assert worst_height >= -1e-3, worst_height
    assert worst_speed <= 0.5 * 1.02, worst_speed
    assert plane_acted > 0 and tcp_acted > 0


def test_safety_planes_and_tcp_speed_from_toml(tmp_path):
    """``[[safety.planes]]`` tables and ``tcp_speed_max`` load from TOML; bad values are refused by
    key in one line."""
    path = tmp_path / "safety.toml"
    path.write_text('[safety]\ntcp_speed_max = 0.8\n[[safety.planes]]\nname = "table"\npoint = [0, 0, 0.1]\n'
                    'normal = [0, 0, 2]\nmargin = 0.03\n[[safety.planes]]\npoint = [0.6, 0, 0]\n'
                    'normal = [-1, 0, 0]\nframes = ["panda_hand_tcp"]\n')
    cfg = SafetyConfig.from_toml(path)
    assert cfg.tcp_speed_max == 0.8
    assert [p.name for p in cfg.planes] == ["table", "plane1"]
    assert cfg.planes[0].unit_normal == (0.0, 0.0, 1.0) and cfg.planes[0].margin == 0.03
    layer = SafetyLayer(load("panda"), cfg, dt=0.002)
    assert "plane:plane1:panda_hand_tcp" in layer.constraint_names
    assert not any(n.startswith("plane:plane1:panda_link") for n in layer.constraint_names)
    bad = [
        ('[[safety.planes]]\npoint = [0, 0]\nnormal = [0, 0, 1]\n', "safety.planes.plane0.point"),
        ('[[safety.planes]]\npoint = [0, 0, 0]\nnormal = [0, 0, 0]\n', "safety.planes.plane0.normal"),
        ('[[safety.planes]]\npoint = [0, 0, 0]\n', "safety.planes[0].normal"),
        ('[[safety.planes]]\npoint = [0, 0, 0]\nnormal = [0, 0, 1]\ncolour = 1\n', "safety.planes[0].colour"),
        ('[[safety.planes]]\npoint = [0, 0, 0]\nnormal = [0, 0, 1]\nmargin = -1\n', "safety.planes.plane0.margin"),
        ('[safety]\ntcp_speed_max = -1\n', "safety.tcp_speed_max"),
        ('[safety]\nplanes = 3\n', "safety.planes"),
    ]
    for text, key in bad:
        path.write_text(text)
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            SafetyConfig.from_toml(path)
    with pytest.raises(ConfigError, match="no frame 'wrist'"):
        SafetyLayer(load("panda"), SafetyConfig(planes=(SafetyPlane((0, 0, 0), (0, 0, 1), frames=("wrist",)),)))


# ------------------------------------------------------------------------ a constraint from outside tether


class ShoulderSpeedRow(RowConstraint):
    """A toy constraint written outside tether: joint 1's acceleration keeps its speed under
    ``limit`` (rad/s) one tick ahead, as one row G tau <= h."""

    kind = "toy_shoulder"

    def __init__(self, nv: int, limit: float) -> None:
        self.limit = limit
        self.names = ("toy_shoulder:speed",)
        self.row_name_ids = np.zeros(1, dtype=np.int64)
        self.speed = 0.0
        self._e = np.zeros(nv)
        self._e[0] = 1.0

    def rows(self, s: TickState, data: object) -> Rows:
        self.speed = float(s.dq[0])
        direction = 1.0 if s.dq[0] >= 0 else -1.0
        # qdd_0 = Minv[0] tau + qdd_free[0]; its largest value that can still ramp to zero before the
        # limit, at the jerk the layer plans with (tether's public velocity_bound)
        G = (direction * s.Minv[0])[None, :]
        bound = velocity_bound(self.limit - abs(s.dq[0]), s.jerk[0], s.dt)
        bound_full = velocity_bound(self.limit - abs(s.dq[0]), s.jerk[0] / s.frac, s.dt)
        h = np.array([bound - direction * s.qdd_free[0]])
        h_full = np.array([bound_full - direction * s.qdd_free[0]])
        return Rows(G, h, np.zeros(1, dtype=np.int64), np.full(1, s.a_brake[0]), h_full, np.zeros(1), np.zeros(1))

    def outside_reason(self, s: TickState) -> str | None:
        return None


def test_a_constraint_written_outside_tether_is_enforced_and_named():
    """A RowConstraint subclass defined in this test file, handed to the layer, is stacked into the
    QP (the shoulder driven at full torque keeps under its toy limit on the twin), named in the
    reports and listed in constraint_names; no tether module knows of it."""
    robot = load("panda")
    dt = 0.002
    toy = ShoulderSpeedRow(robot.nv, limit=0.4)
    layer = SafetyLayer(robot, SafetyConfig(self_collision=False), dt=dt, extra_constraints=[toy])
    assert layer.constraint_names[-1] == "toy_shoulder:speed"
    twin = robot.twin(timestep=0.001)
    twin.set_state(robot.home, np.zeros(robot.nv))
    named, fastest = 0, 0.0
    for k in range(400):
        q, dq = twin.state()
        tau = robot.gravity(q)
        tau[0] = layer.tau_max[0] * (1.0 if (k // 200) % 2 == 0 else -1.0)
        out = layer.filter(q, dq, tau, now=k * dt)
        named += "toy_shoulder:speed" in out.report.active
        for _ in range(2):
            twin.step(out.tau)
            fastest = max(fastest, abs(twin.state()[1][0]))
    assert named > 50
    assert fastest <= 0.4 * 1.02, fastest
    with pytest.raises(TypeError, match="not a JointConstraint or a RowConstraint"):
        SafetyLayer(robot, dt=dt, extra_constraints=[object()])


class PushShoulder(Policy):
    """Gravity compensation, with the shoulder driven at full torque, one way then the other."""

    name = "push-shoulder"

    def __init__(self, robot, tau_max: np.ndarray) -> None:
        self.robot, self.tau_max = robot, tau_max

    def act(self, obs: Observation) -> np.ndarray:
        tau = self.robot.gravity(obs.q)
        tau[0] = self.tau_max[0] * (1.0 if (obs.tick // 200) % 2 == 0 else -1.0)
        return tau


def test_a_constraint_written_outside_tether_runs_through_the_loop_and_is_counted_by_inspect(tmp_path, capsys):
    """The same toy constraint through the deployment path: the control loop on the twin, the
    recorder (its columns are the layer's constraint_names) and `tether inspect`, which counts the
    ticks it was active, with no tether module changed for it."""
    from tether.runtime.loop import ControlLoop, make_recorder_stages
    from tether.runtime.monitor import ViolationMonitor
    from tether.runtime.mujoco_backend import MujocoTwin
    from tether.runtime.recorder import Recorder
    from tether.tools.cli import main

    robot = load("panda")
    rate = 500.0
    layer = SafetyLayer(robot, SafetyConfig(), dt=1.0 / rate, extra_constraints=[ShoulderSpeedRow(robot.nv, 0.4)])
    path = tmp_path / "toy.rrd"
    monitor = ViolationMonitor.for_layer(layer)
    rec = Recorder(robot, rate_hz=rate, constraint_names=layer.constraint_names, path=path, deferred_send=True,
                   stages=make_recorder_stages(True), run_info={"policy": "push-shoulder"}, log_robot=False)
    loop = ControlLoop(MujocoTwin(robot), PushShoulder(robot, layer.tau_max), layer, rate, recorder=rec,
                       monitor=monitor, handle_signals=False)
    summary = loop.run(duration_s=1.0)
    rec.close()
    assert summary.interventions.get("toy_shoulder:speed", 0) > 50
    assert sum(summary.violations.values()) == 0
    assert main(["inspect", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["interventions"]["toy_shoulder:speed"] == summary.interventions["toy_shoulder:speed"]
    # a recorder built without the layer's names is refused before anything moves
    bad = Recorder(robot, rate_hz=rate, constraint_names=layer.constraint_names[:-1], path=tmp_path / "bad.rrd",
                   deferred_send=True, stages=make_recorder_stages(True), log_robot=False)
    with pytest.raises(Exception, match="no column for the layer's constraint 'toy_shoulder:speed'"):
        ControlLoop(MujocoTwin(robot), PushShoulder(robot, layer.tau_max), layer, rate, recorder=bad,
                    monitor=monitor)
    bad.close()


def test_a_plane_and_tcp_speed_in_a_toml_file_are_enforced_in_deploy(tmp_path, capsys):
    """`tether deploy --safety-config` with a table plane under the sine sweeps and a TCP speed
    limit: the run's own monitor (MuJoCo's state) counts no plane or TCP violation, the layer's
    plane and TCP rows acted (counted per name in the JSON and in the recording), and every
    recorded posture keeps the points above the table (Pinocchio on the recorded q, independently of
    the layer)."""
    from tether.runtime.recording import read_recording
    from tether.tools.cli import main

    robot = load("panda")
    z_table = float(robot.frame_placement(robot.home)[2, 3]) - 0.12
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[safety]\ntcp_speed_max = 0.6\n[[safety.planes]]\nname = "table"\npoint = [0, 0, {z_table}]\n'
                   'normal = [0, 0, 1]\nmargin = 0.02\n')
    log = tmp_path / "run.rrd"
    code = main(["deploy", "--robot", "panda", "--policy", "sine", "--rate", "500", "--duration", "3",
                 "--safety-config", str(cfg), "--log", str(log), "--json"])
    run = json.loads(capsys.readouterr().out)
    assert code == 0, run
    assert run["violations"]["plane"] == 0 and run["violations"]["tcp_speed"] == 0
    assert sum(run["violations"].values()) == 0
    acted = {k.split(":")[0] for k, v in run["interventions"].items() if v and k != "total"}
    assert {"plane", "tcp_speed"} <= acted, run["interventions"]
    data = read_recording(log)
    assert any(c.startswith("plane:table:") for c in data.constraint_names)
    frames = [n.split(":")[2] for n in data.constraint_names if n.startswith("plane:table:")]
    m, d = robot.model, robot.model.createData()
    qs = np.stack([data.joint(j, "q").values for j in robot.joint_names], axis=1)
    lowest = np.inf
    for q in qs[np.isfinite(qs).all(axis=1)]:
        pin.framesForwardKinematics(m, d, q)
        lowest = min(lowest, min(d.oMf[m.getFrameId(f)].translation[2] for f in frames))
    assert lowest >= z_table - 1e-3, lowest


@pytest.mark.parametrize("name", ["panda", "ur5", "ur10", "z1", "so101", "double_pendulum"])
def test_fuzz_every_attack_with_planes_and_tcp_speed_at_every_rate(name):
    """`tether fuzz --attack all` (every attack, the plane push and the TCP whip among them) with a
    table, a wall and a TCP speed limit configured, at 250, 500 and 1000 Hz: the independent
    monitor (MuJoCo's own state) counts no violation of any kind, the plane and TCP margins
    included."""
    from tether.runtime.fuzz import run_campaign
    from tether.tools.bench_safety import cartesian_config

    robot = load(name)
    config = cartesian_config(robot)
    for rate in (250.0, 500.0, 1000.0):
        res = run_campaign(robot, "all", ticks=3500, rate_hz=rate, seed=11, config=config)
        assert res.total_violations == 0, (rate, res.violations, res.first_violations)
        assert res.smallest_margins["plane_distance_m"] > -1e-3
        assert res.smallest_margins["tcp_speed_fraction"] > -0.02
        assert res.episodes >= 7
