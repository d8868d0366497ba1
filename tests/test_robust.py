"""The declared robustness envelope: sample-and-hold and latency in the barriers, readings a little
outside the limits, braking that never speeds a joint up, and the disturbance the barriers plan
with. Every claim is checked on a real MuJoCo twin by the independent violation monitor."""

from __future__ import annotations

import numpy as np
import pytest

from tether.robots import ConfigError, load
from tether.runtime.fuzz import run_campaign
from tether.runtime.monitor import ViolationMonitor
from tether.runtime.mujoco_backend import MujocoTwin, Perturbations
from tether.runtime.policy import Observation, Policy
from tether.runtime.tick import Bookkeeping, ControlTick
from tether.safety import SafetyConfig, SafetyLayer


class _Slam(Policy):
    """Gravity compensation on every joint, and 2 tau_max on ``joints`` toward ``sign``."""

    name = "slam"

    def __init__(self, robot, layer, joints: list[int], sign: np.ndarray) -> None:  # noqa: ANN001
        self.robot, self.joints, self.sign, self.tau_max = robot, joints, sign, layer.tau_max

    def act(self, obs: Observation) -> np.ndarray:
        tau = self.robot.gravity(obs.q)
        tau[self.joints] = 2.0 * self.sign[self.joints] * self.tau_max[self.joints]
        return tau


def _run(robot, config: SafetyConfig, rate_hz: float, starts, joints: list[int], ticks: int,  # noqa: ANN001
         perturbations: Perturbations | None = None) -> dict[str, int]:
    """Each start (q, dq, sign): a fresh layer and twin, the slam for ``ticks``; the monitor's counts."""
    dt = 1.0 / rate_hz
    counts: dict[str, int] = {}
    for q0, dq0, sign in starts:
        twin = MujocoTwin(robot, control_dt=dt, perturbations=perturbations, q0=q0, dq0=dq0)
        twin.start()
        layer = SafetyLayer(robot, config, dt=dt)
        monitor = ViolationMonitor.for_layer(layer)
        tick = ControlTick(twin, _Slam(robot, layer, joints, sign), layer)
        book = Bookkeeping([], monitor=monitor, twin=twin.twin)
        book.watch(tick)
        for k in range(ticks):
            tick.run(k, k * dt)
            book.check(tick, k)
        for kind, n in monitor.as_dict().items():
            counts[kind] = counts.get(kind, 0) + n
    return counts


def test_sample_and_hold_keeps_the_xarm7_wrist_slam_inside_its_limits_at_250_hz():
    """xarm7 at 250 Hz under the fuzz's limit slams (every joint at 2 tau_max toward a limit): its
    wrist (joint7: 1e-4 kg m^2 against 2 Nm s/rad of damping, a time constant far shorter than the
    4 ms period) goes past its limit when the barriers assume the torque acts only at the instant it
    is computed; holding it for the period and the declared latency keeps every joint inside."""
    robot = load("xarm7")
    held = run_campaign(robot, "limits", ticks=600, rate_hz=250.0, seed=0, config=SafetyConfig())
    assert held.total_violations == 0 and "infeasible" not in held.stops_by_cause, held.violations
    # the momentum observer sees a held torque's effect as a disturbance and covers it too: without
    # it, sample-and-hold alone makes the difference
    continuous = run_campaign(robot, "limits", ticks=600, rate_hz=250.0, seed=0,
                              config=SafetyConfig(sample_and_hold=False, observer_bandwidth_hz=0))
    assert continuous.violations["position"] > 0, continuous.violations
    assert "joint7" in continuous.first_violations["position"]


def test_quantised_positions_past_a_limit_tighten_smoothly_and_braking_never_speeds_a_joint_up():
    """A Panda whose position readings are rounded to a 16-bit MIT reply's step (0.38 mrad):
    readings a fraction of a step past a limit while the arm is slammed into it must not make an
    impossible row (a stop that chases it by speeding the other joints up). No violation."""
    robot = load("panda")
    layer = SafetyLayer(robot, dt=0.002)
    rng = np.random.default_rng(4)
    starts = []
    for _ in range(4):
        pos = rng.uniform(layer.q_min + 0.2, layer.q_max - 0.2)
        sign = rng.choice([-1.0, 1.0], robot.nv)
        starts.append((robot.configuration(pos), 0.3 * layer.v_max * sign, sign))
    counts = _run(robot, SafetyConfig(), 500.0, starts, list(range(robot.nv)), 400,
                  Perturbations(q_quantum=25.0 / 65535))
    assert sum(counts.values()) == 0, counts


def test_a_stop_never_speeds_a_moving_joint_up():
    """A category-2 stop latched while every joint moves, one reading a little past its limit: the
    braking slows every moving joint or holds its speed. In the twin, no joint faster than 10 % of
    its v_max speeds up by more than 0.5 % of it in a tick; in the model, no such joint's
    acceleration points away from rest by more than 1 % of its braking (until it first comes to
    rest): no joint is accelerated to meet another joint's row."""
    robot = load("panda")
    layer = SafetyLayer(robot, dt=0.002)
    pos = robot.joint_positions(robot.home).copy()
    pos[6] = layer.q_max[6] + 1e-4  # joint 7 read past its limit by a quarter of a quantisation step
    q = robot.configuration(pos)
    rng = np.random.default_rng(0)
    dq = rng.uniform(0.2, 0.5, robot.nv) * layer.v_max * rng.choice([-1.0, 1.0], robot.nv)
    dq[6] = 0.05
    layer.start(q, now=0.0)
    layer.stop(2, "test", now=0.0)
    twin = MujocoTwin(robot, control_dt=layer.dt, q0=q, dq0=dq)
    twin.start()
    speed = np.abs(dq)
    for k in range(150):
        st = twin.read()
        # until it first comes to rest (the torque-rate bound may then carry a joint through zero)
        fast = (speed > 0.1 * layer.v_max) & (np.sign(st.dq) == np.sign(dq))
        assert np.all(np.abs(st.dq)[fast] <= speed[fast] + 0.005 * layer.v_max[fast]), (k, st.dq, speed)
        speed = np.abs(st.dq)
        out = layer.filter(st.q, st.dq, robot.gravity(st.q), now=k * layer.dt)
        s = layer._tick_state_buf
        qdd = s.Minv @ out.tau + s.qdd_free
        moving = (np.abs(st.dq) > 0.1 * layer.v_max) & (np.sign(st.dq) == np.sign(dq))
        if out.report.mode == "stopping":
            away = qdd * np.sign(st.dq)
            assert np.all(away[moving] <= 0.01 * s.a_brake[moving] / s.frac), (k, qdd, st.dq)
        twin.write(out.tau, brake=out.report.brake)
    assert layer.stop_state.phase == "holding"


def test_the_envelope_is_declared_in_the_config_and_refused_when_wrong(tmp_path):
    """The envelope's keys load from TOML with their defaults (mass +-25 %, the rated payload, one
    tick of latency, the noise and quantisation of an MIT reply, friction +-100 %); a bad value
    names its key."""
    cfg = SafetyConfig()
    assert (cfg.model_mass_error, cfg.payload_max_kg, cfg.latency_ticks, cfg.sample_and_hold) == (0.25, None, 1, True)
    path = tmp_path / "s.toml"
    path.write_text("[safety]\nmodel_mass_error = 0.1\npayload_max_kg = 1.5\nlatency_ticks = 2\nq_quantum = 1e-4\n")
    loaded = SafetyConfig.from_toml(path)
    assert (loaded.model_mass_error, loaded.payload_max_kg, loaded.latency_ticks, loaded.q_quantum) == (0.1, 1.5, 2,
                                                                                                        1e-4)
    for line, key in (("latency_ticks = -1", "latency_ticks"), ("model_mass_error = 1.5", "model_mass_error"),
                      ("payload_max_kg = -2", "payload_max_kg"), ("sample_and_hold = 1", "sample_and_hold")):
        path.write_text(f"[safety]\n{line}\n")
        with pytest.raises(ConfigError, match=key):
            SafetyConfig.from_toml(path)
    # the rated payload is the default: the layer plans with the robot config's payload_kg
    assert SafetyLayer(load("panda"), dt=0.002).payload_max_kg == 3.0
    assert SafetyLayer(load("so101"), dt=0.002).payload_max_kg == 0.0  # unknown: 0 (a user sets it)


def test_the_disturbance_interface_tightens_the_barriers_and_refuses_bad_values():
    """set_disturbance(d_hat, d_bound): a bound on the torque the model does not explain tightens
    every acceleration bound by sum_j |M^-1_ij| d_bound_j; d_hat shifts the predicted motion; bad
    shapes, non-finite values and negative bounds are refused and change nothing."""
    robot = load("panda")
    layer = SafetyLayer(robot, SafetyConfig(observer_bandwidth_hz=0), dt=0.002)  # no observer writing them
    q, dq = robot.home, np.zeros(robot.nv)
    layer.filter(q, dq, robot.gravity(q), now=0.0)
    unknown0 = layer._tick_state_buf.qdd_unknown.copy()
    free0 = layer._tick_state_buf.qdd_free.copy()
    bound = np.full(robot.nv, 2.0)
    hat = np.zeros(robot.nv)
    hat[1] = 5.0
    layer.set_disturbance(hat, bound)
    layer.filter(q, dq, robot.gravity(q), now=0.002)
    s = layer._tick_state_buf
    np.testing.assert_allclose(s.qdd_unknown - unknown0, np.abs(s.Minv) @ bound, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s.qdd_free - free0, s.Minv @ hat, rtol=1e-6, atol=1e-6)
    for bad in ((np.zeros(3), bound), (hat, -bound), (np.full(robot.nv, np.nan), bound)):
        with pytest.raises(ValueError, match="disturbance"):
            layer.set_disturbance(*bad)
    np.testing.assert_array_equal(layer.disturbance_bound, bound)
    assert layer.envelope_bound.shape == (robot.nv,) and (layer.envelope_bound > 0).all()


@pytest.mark.parametrize("name", ["panda", "ur5", "ur10", "z1", "so101", "xarm7"])
def test_every_attack_on_the_nominal_twin_at_250_500_and_1000_hz_without_a_violation(name):
    """`tether fuzz --attack all` on the nominal twin, CI-sized (700 ticks per rate; the README has
    the full campaign): zero violations at 250, 500 and 1000 Hz (position within 1 mrad, velocity
    within 2 %), and no infeasible stop."""
    robot = load(name)
    for rate in (250.0, 500.0, 1000.0):
        res = run_campaign(robot, "all", ticks=700, rate_hz=rate, seed=0)
        assert res.total_violations == 0, (rate, res.violations, res.first_violations)
        assert "infeasible" not in res.stops_by_cause, (rate, res.stops_by_cause)


@pytest.mark.parametrize("name", ["panda", "ur5", "ur10", "z1", "so101"])
def test_every_attack_on_twins_inside_the_default_envelope_without_a_violation(name):
    """`tether fuzz --attack all --mismatch default` (each episode's twin drawn from the declared
    envelope: masses x0.75-1.25, the rated payload, one tick of latency, friction and damping
    x0.5-2, noise and quantisation), CI-sized: zero violations at 250, 500 and 1000 Hz. (xarm7,
    whose wrist joint's damping sets its speed within a physics step, does not hold it yet.)"""
    from tether.tools.fuzz_cmd import _mismatch

    robot = load(name)
    for rate in (250.0, 500.0, 1000.0):
        res = run_campaign(robot, "all", ticks=700, rate_hz=rate, seed=0, mismatch=_mismatch("default", robot))
        assert res.total_violations == 0, (rate, res.violations, res.first_violations)


def test_a_twin_lighter_than_its_model_does_not_overshoot_v_max():
    """ur10 at 250 Hz, seed 1, episode 3: links x0.79, a 4.9 kg payload, one tick of latency; the
    `limits` attack from rest drove wrist_2 to 3.73 rad/s (v_max 3.2) in four ticks, because a torque
    moves a lighter arm up to 1 / (1 - 0.21) x faster than the model plans, which no additive bound
    covers. The barriers now hold for that gain (kernels.toward_limit): no violation."""
    from tether.tools.fuzz_cmd import _mismatch

    robot = load("ur10")
    res = run_campaign(robot, "all", ticks=2000, rate_hz=250.0, seed=1, mismatch=_mismatch("default", robot))
    assert res.total_violations == 0, (res.violations, res.first_violations)
    assert res.interventions > 0


def test_a_joint_past_its_braking_curve_may_ask_all_its_own_torque_box_gives():
    """Panda at 1 kHz under the `sine` policy (a PD sweeping every joint past its limits): joint 2
    leans into gravity while it brakes toward q_max, so the braking every joint gets at once, planned
    where the stop starts, shrinks on the way (gravity takes the torque) and the arm ends past its
    braking curve. Capped at that shrinking braking, the row let the arm through the limit by 1.2
    mrad (117 ticks, then an outside-the-safe-set stop). The row now asks the deceleration that stops
    the joint at its limit, up to what the joint's own torque box gives (sum_k |M^-1_ik| tau_max_k
    from the free acceleration): no violation and no stop."""
    from tether.policies.builtin import make_policy

    robot = load("panda")
    rate = 1000.0
    twin = MujocoTwin(robot, control_dt=1.0 / rate)
    twin.start()
    layer = SafetyLayer(robot, dt=1.0 / rate)
    monitor = ViolationMonitor.for_layer(layer)
    tick = ControlTick(twin, make_policy("sine", robot, rate), layer)
    book = Bookkeeping([], monitor=monitor, twin=twin.twin)
    book.watch(tick)
    for k in range(2500):
        tick.run(k, k / rate)
        book.check(tick, k)
    assert monitor.total == 0, monitor.as_dict()
    assert layer.stop_state is None, layer.stop_state


def test_the_position_row_past_the_curve_asks_up_to_the_joints_own_box():
    """The kernel alone: a joint 0.05 rad from q_max at 1 rad/s (10 rad/s^2 stops it there) whose
    planned braking is 1 rad/s^2 (2 with every joint's share): the row asks the ~10 rad/s^2 that
    stops it, which its own box reaches (30 from a free acceleration of 20 toward the limit), not the
    2 every joint gets; a box that reaches 5 gets 5."""
    from tether.safety import kernels

    def bound(box: float) -> float:
        qlo, qhi = np.full(1, -np.inf), np.full(1, np.inf)
        ids = np.full(1, -1, dtype=np.int64)
        one = np.ones(1)
        kernels.tighten_position(np.array([0.95]), one, np.zeros(1), np.array([-1.0]), one, one, 100 * one, 1.0,
                                 10 * one, 0.001, np.zeros(1), np.array([20.0]), one, np.array([box]), qlo, qhi,
                                 ids, ids.copy(), 0, 1e-3, 0.0, 0.0, 0.5, True)
        return float(qhi[0])

    assert bound(-np.inf) == pytest.approx(-2.0)
    assert bound(30.0) == pytest.approx(-1.0 / (2 * 0.049), rel=0.05)
    assert bound(25.0) == pytest.approx(-5.0)
