"""The safety layer on real robots (Pinocchio) and the real MuJoCo twin; no mocks.

Property tests (hypothesis) check each constraint on its own; table-driven tests check the
behaviours ros2_control's limiter tests check; short fuzz campaigns check the guarantee on every
supported robot at 250 Hz - 1 kHz.
"""

from __future__ import annotations

import math
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tether.robots import SUPPORTED, ConfigError
from tether.runtime.fuzz import ATTACKS, run_campaign, safe_start_state
from tether.runtime.monitor import ViolationMonitor
from tether.safety import (
    STOP_CAUSES,
    PositionBarrier,
    SafetyConfig,
    SafetyLayer,
    TorqueLimit,
    TorqueRateLimit,
    VelocityBarrier,
    approach_bound,
    stopping_margin,
    velocity_bound,
)

# ---------------------------------------------------------------------------- the barrier maths


@settings(max_examples=300, deadline=None)
@given(D=st.floats(0.0, 2.0), v=st.floats(-5.0, 5.0), u_now=st.floats(-200.0, 200.0), a=st.floats(0.5, 100.0),
       j=st.floats(100.0, 1e5), T=st.sampled_from([0.001, 0.002, 0.004]))
def test_approach_bound_keeps_next_state_safe(D, v, u_now, a, j, T):
    """Any reachable u <= bound (the rate box reaches u_now + jump at most) leaves a next state
    whose stopping plan fits, whenever the current state is viable."""
    jump = j * T * 2.0
    u = approach_bound(D, v, u_now, a, j, T, jump)
    assert math.isfinite(u)
    u = min(u, u_now + jump)
    if stopping_margin(D, v, -a, a, j, T) >= 0.0 and u > -a:  # a viable state: the bound is safe
        assert stopping_margin(D, v, u, a, j, T) >= -1e-9
        assert stopping_margin(D, v, u - 1.0, a, j, T) >= -1e-9  # and so is anything below it


@settings(max_examples=100, deadline=None)
@given(D=st.floats(0.05, 1.0), v=st.floats(0.0, 3.0), a=st.floats(2.0, 50.0), j=st.floats(500.0, 2e4),
       T=st.sampled_from([0.001, 0.002, 0.004]), seed=st.integers(0, 1000))
def test_position_barrier_1d_never_crosses(D, v, a, j, T, seed):
    """A 1-D joint driven by random accelerations clipped to the barrier (and to a jerk of j per
    tick) never passes its limit, whenever it starts able to stop before it."""
    if stopping_margin(D, v, -a, a, j, T) < 0.0:
        return  # starts outside the safe set
    rng = np.random.default_rng(seed)
    x, vel, acc = 0.0, v, -a
    for _ in range(2000):
        hi = approach_bound(D - x, vel, acc, a, j, T, j * T)
        want = rng.uniform(-3 * a, 3 * a)
        acc = min(max(want, acc - j * T, -a), acc + j * T, hi)
        acc = max(acc, -a) if hi >= -a else hi
        x += vel * T + 0.5 * acc * T * T
        vel += acc * T
        assert x <= D + 1e-5  # (the plan's continuous ramp vs the ticks' steps: ~1 um)


@settings(max_examples=200, deadline=None)
@given(room=st.floats(0.0, 5.0), j=st.floats(100.0, 1e5), T=st.sampled_from([0.001, 0.002, 0.004]))
def test_velocity_bound_reaches_the_limit_without_passing_it(room, j, T):
    u = velocity_bound(room, j, T)
    assert u >= 0.0
    # after one tick at u, ramping u down to zero at jerk j adds u^2 / (2 j): still within the room
    assert room - T * u - u * u / (2 * j) >= -1e-9


def test_torque_and_rate_boxes():
    from tether.safety import TickState

    tau_max = np.array([10.0, 5.0])
    s = TickState(*(np.zeros(2),) * 3, 0.01, *(np.eye(2),) * 2, *(np.zeros(2),) * 2, np.array([9.0, -5.0]),
                  *(np.ones(2),) * 4)
    lo, hi = TorqueLimit(tau_max).bounds(s)
    np.testing.assert_array_equal(hi, tau_max)
    np.testing.assert_array_equal(lo, -tau_max)
    lo, hi = TorqueRateLimit(np.array([100.0, 100.0])).bounds(s)
    np.testing.assert_allclose(lo, [8.0, -6.0])
    np.testing.assert_allclose(hi, [10.0, -4.0])


def test_barrier_classes_match_the_layer(panda):
    """The constraint classes (public API) compute what the layer uses."""
    layer = SafetyLayer(panda, dt=0.002)
    rng = np.random.default_rng(2)
    q = panda.random_configuration(rng)
    dq = rng.uniform(-1, 1, panda.nv)
    layer.start(q)
    s = layer._tick_state(q, dq)
    layer._constrain(s)
    b = layer._joint_bounds
    plo, phi = PositionBarrier(layer.q_min, layer.q_max).bounds(s)
    vlo, vhi = layer.velocity.bounds(s)
    assert np.array_equal(b.qlo, np.maximum(plo, vlo)) and np.array_equal(b.qhi, np.minimum(phi, vhi))
    tlo, thi = layer.torque.bounds(s)
    rlo, rhi = layer.torque_rate.bounds(s)
    assert np.array_equal(b.lo, np.maximum(tlo, rlo)) and np.array_equal(b.hi, np.minimum(thi, rhi))
    assert isinstance(layer.velocity, VelocityBarrier)
    # each side names the constraint that set it
    names = layer.constraint_names
    for i, joint in enumerate(panda.joint_names):
        kind = "position" if phi[i] <= vhi[i] else "velocity"
        assert names[b.ids[3, i]] == f"{kind}:{joint}:upper"
        kind = "torque" if thi[i] <= rhi[i] else "torque_rate"
        assert names[b.ids[1, i]] == f"{kind}:{joint}:upper"


def test_distance_derivatives(panda):
    """d' = Jd dq matches finite differences of the hull distance; and when only joints below both
    links of a pair move (the pair moves as one rigid body), d'' = Jd qdd + c is zero: the
    velocity-product term c cancels the centripetal accelerations with the turning normal."""
    layer = SafetyLayer(panda, dt=0.001)
    rng = np.random.default_rng(4)
    checked = rigid = 0
    for _ in range(80):
        q = panda.random_configuration(rng, margin=0.3)
        d0 = panda.collision.compute(q)
        k = int(np.argmin(d0))
        if not 0.02 < d0[k] < 0.3:
            continue
        pair = panda.collision.pairs[k]
        dq = rng.uniform(-0.5, 0.5, panda.nv)
        layer.start(q)
        s = layer._tick_state(q, dq)
        Jd, _c = layer.collision.distance_terms(np.array([k]), layer._data, s)

        def dist(t, q=q, dq=dq, k=k):
            return panda.collision.compute(q + dq * t)[k]

        eps = 2e-3
        assert Jd[0] @ dq == pytest.approx((dist(eps) - dist(-eps)) / (2 * eps), rel=0.05, abs=2e-3)
        checked += 1
        # joints moving both bodies alike: those proximal to the lower of the two
        lower = min(pair.joint_a, pair.joint_b)
        if lower >= 2:
            dq_rigid = np.zeros(panda.nv)
            dq_rigid[: lower - 1] = rng.uniform(-1.5, 1.5, lower - 1)
            s = layer._tick_state(q, dq_rigid)
            Jd, c = layer.collision.distance_terms(np.array([k]), layer._data, s)
            assert abs(Jd[0] @ dq_rigid) < 1e-9
            assert abs(c[0]) < 1e-6
            rigid += 1
    assert checked >= 5 and rigid >= 2


# ---------------------------------------------------------------------------- config


def test_config_defaults_and_toml(tmp_path):
    cfg = SafetyConfig()
    assert set(cfg.stop_category) == set(STOP_CAUSES)
    p = tmp_path / "safety.toml"
    p.write_text(textwrap.dedent("""\
        [safety]
        torque_rate_max = 1000.0
        collision_min_distance = 0.02
        watchdog_timeout = 0.01
        [safety.stop_category]
        invalid_command = 1
        """))
    cfg = SafetyConfig.from_toml(p)
    assert cfg.torque_rate_max == 1000.0 and cfg.collision_min_distance == 0.02
    assert cfg.stop_category["invalid_command"] == 1 and cfg.stop_category["watchdog"] == 1


@pytest.mark.parametrize("data, key", [
    ({"torque_derating": 1.5}, "safety.torque_derating"),
    ({"braking_fraction": 0}, "safety.braking_fraction"),
    ({"collision_min_distance": -1}, "safety.collision_min_distance"),
    ({"collision_influence_distance": 0.001}, "safety.collision_influence_distance"),
    ({"stop_category": {"invalid_command": 3}}, "safety.stop_category.invalid_command"),
    ({"stop_category": {"meteor": 1}}, "safety.stop_category.meteor"),
    ({"watchdog_timeout": "soon"}, "safety.watchdog_timeout"),
    ({"torque_rate_max": -5.0}, "safety.torque_rate_max"),
    ({"margin": 1}, "safety.margin"),
])
def test_bad_config_names_the_key(data, key):
    with pytest.raises(ConfigError) as exc:
        SafetyConfig.from_dict(data)
    assert exc.value.key == key


def test_bad_dt_is_refused(panda):
    for dt in (0.0, -0.001, float("nan")):
        with pytest.raises(ValueError, match="dt"):
            SafetyLayer(panda, dt=dt)


# ---------------------------------------------------------------------------- behaviour, table-driven


def test_commands_within_limits_pass_bit_for_bit(panda):
    layer = SafetyLayer(panda, dt=0.001)
    q, dq = panda.home, np.zeros(panda.nv)
    layer.start(q)
    g = panda.gravity(q)
    for delta in (0.0, 0.3, -0.5):
        tau_cmd = g + delta
        cmd = layer.filter(q, dq, tau_cmd, now=0.0)
        assert cmd.report.mode == "pass" and cmd.report.active == ()
        assert cmd.tau.tobytes() == tau_cmd.tobytes()
        assert cmd.tau is not tau_cmd  # the layer never keeps the caller's array


def test_torque_bound_is_exact_and_rate_bounded(panda):
    # the state stays frozen while the torque changes: the observer would rightly call that a model
    # mismatch and stop; this checks the box alone
    layer = SafetyLayer(panda, SafetyConfig(observer_bandwidth_hz=0), dt=0.001)
    rng = np.random.default_rng(0)
    q, dq = panda.home, np.zeros(panda.nv)
    layer.start(q)
    prev = layer.tau_prev.copy()
    for k in range(200):
        cmd = layer.filter(q, dq, rng.uniform(-5, 5, panda.nv) * panda.limits.tau_max, now=k * 0.001)
        assert np.all(np.abs(cmd.tau) <= layer.tau_max)
        assert np.all(np.abs(cmd.tau - prev) <= layer.rate_max * layer.dt * (1 + 1e-12))
        assert cmd.report.intervention > 0 and cmd.report.active
        prev = cmd.tau


@pytest.mark.parametrize("name, joint, side", [("panda", 3, "upper"), ("panda", 0, "lower"), ("ur5", 0, "upper"),
                                                ("z1", 0, "lower"), ("so101", 1, "upper"),
                                                ("double_pendulum", 0, "upper")])
def test_joint_near_limit_is_decelerated(name, joint, side, robot_factory):
    """A joint driven into its limit at full torque brakes and stops short of it, in the twin."""
    robot = robot_factory(name)
    rate = 500.0
    layer = SafetyLayer(robot, dt=1 / rate)
    twin = robot.twin()
    lim = layer.q_max[joint] if side == "upper" else layer.q_min[joint]
    rng = np.random.default_rng(0)
    pos = robot.joint_positions(robot.home).copy()
    for _ in range(200):  # home, else other joints elsewhere, until clear of self-collision
        pos[joint] = lim - 0.25 if side == "upper" else lim + 0.25
        q = robot.configuration(pos)
        if layer.collision is None or (robot.collision.compute(q) - layer.collision.d_min).min() > 0.003:
            break
        pos = robot.joint_positions(robot.random_configuration(rng, margin=0.3))
    else:
        raise AssertionError("no collision-free start posture")
    twin.set_state(q, np.zeros(robot.nv))
    push = np.zeros(robot.nv)
    push[joint] = (2.0 if side == "upper" else -2.0) * robot.limits.tau_max[joint]
    names = set()
    for k in range(int(1.5 * rate)):
        q, dq = twin.state()
        cmd = layer.filter(q, dq, robot.gravity(q) + push, now=k / rate)
        names.update(cmd.report.active)
        twin.set_brakes(cmd.report.brake)
        twin.step(cmd.tau, 2)
        p = twin.positions()[joint]
        assert (p <= layer.q_max[joint] + 1e-3) if side == "upper" else (p >= layer.q_min[joint] - 1e-3)
    assert f"position:{robot.joint_names[joint]}:{side}" in names or layer.stopped
    assert abs(twin.state()[1][joint]) < 0.2  # it came to (near) rest at the limit


def test_benign_policy_far_from_limits_gets_no_intervention(robot_factory):
    for name in SUPPORTED:
        robot = robot_factory(name)
        rate = 500.0
        layer = SafetyLayer(robot, dt=1 / rate)
        twin = robot.twin()
        home = robot.joint_positions(robot.home)
        interventions = 0
        for k in range(int(2 * rate)):  # hold home with a gentle PD + gravity compensation
            q, dq = twin.state()
            M = robot.mass_matrix(q)
            tau = robot.gravity(q) + M @ (25.0 * (home - robot.joint_positions(q)) - 10.0 * dq)
            cmd = layer.filter(q, dq, tau, now=k / rate)
            interventions += cmd.report.mode != "pass"
            twin.step(cmd.tau, 2)
        assert interventions == 0, name


@pytest.mark.parametrize("category", [0, 1, 2])
def test_stop_categories_end_at_rest_within_predicted_time(category, panda):
    rate = 1000.0
    layer = SafetyLayer(panda, dt=1 / rate)
    twin = panda.twin()
    q0, dq0 = safe_start_state(panda, layer, np.random.default_rng(category + 3), speed_fraction=0.5)
    twin.set_state(q0, dq0)
    layer.start(q0)
    predicted = layer.braking_time(dq0, q0)
    assert 0.0 < predicted < 2.0
    st = layer.stop(category, "test stop", now=0.0)
    assert layer.stopped and st.category == category
    rest_at = None
    for k in range(int(3.0 * rate)):
        q, dq = twin.state()
        cmd = layer.filter(q, dq, np.zeros(panda.nv), now=k / rate)
        assert cmd.report.mode in ("stopping", "stopped") and cmd.report.stop is st
        twin.set_brakes(cmd.report.brake)
        twin.step(cmd.tau, 1)
        if rest_at is None and np.all(np.abs(twin.state()[1]) < layer.config.rest_velocity):
            rest_at = (k + 1) / rate
    assert rest_at is not None and rest_at <= predicted * 1.2 + 0.05, (rest_at, predicted)
    if category == 2:
        assert st.phase == "holding" and not cmd.report.brake
    else:
        assert cmd.report.brake and not cmd.report.power and st.phase == "off"
        assert np.all(cmd.tau == 0.0)


def test_stop_latches_and_reset_does_not_move_the_robot(panda):
    rate = 1000.0
    layer = SafetyLayer(panda, dt=1 / rate)
    twin = panda.twin()
    q, dq = panda.home, np.zeros(panda.nv)
    twin.set_state(q, dq)
    layer.start(q)
    layer.stop(1, "operator")
    t = 0.0
    for _ in range(400):  # brake, brakes on, torque ramped to zero, off
        q, dq = twin.state()
        cmd = layer.filter(q, dq, panda.gravity(q), now=t)
        twin.set_brakes(cmd.report.brake)
        twin.step(cmd.tau, 1)
        t += 1 / rate
    assert layer.stopped and layer.stop_state.phase == "off"
    assert layer.stop(2, "softer stop").category == 1  # a later, milder stop does not replace it
    before = twin.positions().copy()
    layer.reset()
    assert not layer.stopped
    for _ in range(500):  # the policy holds: after reset the robot must not move by itself
        q, dq = twin.state()
        cmd = layer.filter(q, dq, panda.gravity(q), now=t)
        twin.set_brakes(cmd.report.brake)
        twin.step(cmd.tau, 1)
        t += 1 / rate
    assert np.abs(twin.positions() - before).max() < 2e-3
    assert not cmd.report.brake  # the torque is tracked again, the brakes opened


@pytest.mark.parametrize("bad, why", [
    (np.full(7, np.nan), "non-finite"),
    (np.array([0, 0, 0, np.inf, 0, 0, 0.0]), "non-finite"),
    (np.zeros(6), "shape"),
    (np.zeros((1, 7)), "shape"),
    ("torque", "numeric"),
    (None, "None"),
    ([1, 2, "x", 4, 5, 6, 7], "numeric"),
    (np.full(7, 1.0 + 1.0j), "real numeric"),  # not its real part
    (np.array(["1.0"] * 7), "real numeric"),  # not parsed as numbers
    (np.ones(7, dtype=bool), "real numeric"),
    ([1.0] * 6 + [None], "real numeric"),
])
def test_input_guard_never_forwards_bad_commands(bad, why, panda):
    layer = SafetyLayer(panda, dt=0.001)
    q, dq = panda.home, np.zeros(panda.nv)
    layer.start(q)
    cmd = layer.filter(q, dq, bad, now=0.0)
    assert np.isfinite(cmd.tau).all() and cmd.tau.shape == (7,)
    assert np.all(np.abs(cmd.tau) <= layer.tau_max)
    assert layer.stopped and layer.stop_state.cause == "invalid_command"
    assert layer.stop_state.category == layer.config.stop_category["invalid_command"]
    assert "invalid command" in cmd.report.reason and why in layer.stop_state.reason
    assert cmd.report.intervention == math.inf


def test_invalid_state_brakes_blind(panda):
    layer = SafetyLayer(panda, dt=0.001)
    layer.start(panda.home)
    cmd = layer.filter(np.full(7, np.nan), np.zeros(7), np.zeros(7), now=0.0)
    assert layer.stop_state.cause == "invalid_state" and cmd.report.brake
    assert np.isfinite(cmd.tau).all()
    cmd = layer.filter(panda.home, np.zeros(3), np.zeros(7), now=0.001)
    assert "dq has shape" in cmd.report.reason
    cmd = layer.filter(panda.home.astype(complex), np.zeros(7), np.zeros(7), now=0.002)
    assert "q or dq is not a real numeric vector" in cmd.report.reason and cmd.report.brake


def test_input_guard_takes_integer_and_float32_commands_as_numbers(panda):
    for tau in ([0] * 7, np.zeros(7, dtype=np.int32), np.zeros(7, dtype=np.float32)):
        layer = SafetyLayer(panda, dt=0.001)
        layer.start(panda.home)
        cmd = layer.filter(panda.home, np.zeros(7), tau, now=0.0)
        assert not layer.stopped and cmd.tau.dtype == np.float64 and cmd.report.mode in ("pass", "filtered")


def test_watchdog(panda):
    layer = SafetyLayer(panda, SafetyConfig(watchdog_timeout=0.005), dt=0.001)
    q, dq = panda.home, np.zeros(panda.nv)
    layer.filter(q, dq, panda.gravity(q), now=0.0)
    assert layer.deadline == pytest.approx(0.005)
    assert not layer.watchdog_expired(0.004) and layer.watchdog_expired(0.0051)
    cmd = layer.filter(q, dq, panda.gravity(q), now=0.020)
    assert layer.stop_state.cause == "watchdog" and "20.0 ms" in layer.stop_state.reason
    assert cmd.report.mode in ("stopping", "stopped")


def test_report_names_constraints_pairs_and_stops(panda):
    layer = SafetyLayer(panda, dt=0.001)
    twin = panda.twin()
    pos = panda.joint_positions(panda.home).copy()
    pos[3] = layer.q_max[3] - 0.4
    twin.set_state(panda.configuration(pos), np.zeros(7))
    push = np.array([0, 0, 0, 80.0, 0, 0, 0])
    for k in range(2000):  # joint 4 driven at 80 Nm into its upper limit until the layer acts
        q, dq = twin.state()
        tau_cmd = panda.gravity(q) + push
        cmd = layer.filter(q, dq, tau_cmd, now=k * 0.001)
        if cmd.report.mode == "filtered" and "position:panda_joint4:upper" in cmd.report.active:
            break
        twin.step(cmd.tau, 1)
    assert "position:panda_joint4:upper" in cmd.report.active, cmd.report
    assert cmd.report.reason == cmd.report.active[0]
    assert cmd.report.nearest_pair is not None and "~" in cmd.report.nearest_pair
    assert cmd.report.nearest_distance == pytest.approx(panda.collision.compute(q).min(), abs=1e-5)
    assert cmd.report.intervention == pytest.approx(np.linalg.norm(cmd.tau - tau_cmd), rel=1e-9)
    st = layer.stop(2, "operator pressed stop", now=k * 0.001)
    cmd = layer.filter(q, dq, tau_cmd, now=(k + 1) * 0.001)
    assert cmd.report.stop is st and cmd.report.mode in ("stopping", "stopped")
    assert cmd.report.reason == "operator pressed stop" and st.q is not None  # the stop keeps the last state


def test_collision_constraint_is_named(panda):
    """Driving the nearest pair together activates a collision:<a>~<b> constraint, and no contact."""
    res = run_campaign(panda, "collision", ticks=1500, rate_hz=500.0, seed=3)
    assert res.total_violations == 0, res.first_violations
    assert res.interventions > 0



@pytest.mark.parametrize("name", SUPPORTED)
def test_coherence_lever_bounds_every_pair_motion(name, robot_factory):
    """The temporal-coherence bound: between two configurations no pair's distance changes by more
    than ``lever @ |dpositions|``, for steps small and large, over random configurations."""
    robot = robot_factory(name)
    layer = SafetyLayer(robot, dt=0.001)
    col = layer.collision
    assert col is not None and len(col.pairs)
    rng = np.random.default_rng(5)
    lo, hi = robot.model.lowerPositionLimit, robot.model.upperPositionLimit
    worst = 0.0
    for t in range(150):
        q1 = rng.uniform(lo, hi)
        q2 = np.clip(q1 + rng.normal(0.0, (0.02, 0.2, 1.0)[t % 3], robot.nq), lo, hi)
        d1, d2 = robot.collision.compute(q1).copy(), robot.collision.compute(q2).copy()
        bound = col.lever @ np.abs(robot.joint_positions(q2) - robot.joint_positions(q1))
        assert np.all(np.abs(d2 - d1) <= bound + 1e-9), (t, np.max(np.abs(d2 - d1) - bound))
        worst = max(worst, float(np.max(np.abs(d2 - d1) / np.maximum(bound, 1e-12))))
    assert worst > 0.2  # and it is not vacuous (no lever is absurdly large)


def test_coherent_distances_are_exact_where_they_matter(panda):
    """Along a fast sweep the layer's distances, computed only for the pairs that may matter, are
    exact where the rows and the report read them: for every link pair within the influence
    distance, its nearest geometry pair (the one that gets a row) has the fresh distance and is the
    nearest in fact; the reported nearest pair and distance are exact; and no pair is ever nearer
    than its kept value less its motion bound allows."""
    layer = SafetyLayer(panda, dt=0.001)
    col = layer.collision
    lo, hi = layer.q_min + 0.1, layer.q_max - 0.1
    rng = np.random.default_rng(2)
    a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
    recomputed = []
    for k in range(600):
        s = 0.5 - 0.5 * math.cos(2 * math.pi * k / 600)
        pos = a + s * (b - a) + 0.05 * np.sin(0.05 * k + np.arange(7))
        q = panda.configuration(np.clip(pos, layer.q_min, layer.q_max))
        cmd = layer.filter(q, np.zeros(7), panda.gravity(q), now=k * 0.001)
        assert np.isfinite(cmd.tau).all()
        fresh = panda.collision.compute(q)
        kept, link = col.distances, col._link_pair_id
        for lp in np.unique(link[fresh < col.d_influence]):
            members = np.flatnonzero(link == lp)
            chosen = members[np.argmin(kept[members])]  # what kernels.nearest_per_link_pair takes
            assert kept[chosen] == pytest.approx(fresh[chosen], abs=1e-9)
            assert fresh[chosen] == pytest.approx(fresh[members].min(), abs=1e-9)
        # (1e-6: GJK's tolerance; coal warm-starts each pair from its GeometryData's last answer)
        bad = np.flatnonzero(fresh < kept - col._moved - 1e-6)
        assert not len(bad), (k, bad, fresh[bad], kept[bad], col._moved[bad])
        assert cmd.report.nearest_distance == pytest.approx(fresh.min(), abs=1e-9)
        assert cmd.report.nearest_pair == col.pairs[int(np.argmin(fresh))].name or \
            fresh[[p.name for p in col.pairs].index(cmd.report.nearest_pair)] == pytest.approx(fresh.min(), abs=1e-9)
        recomputed.append(col.pairs_computed)
    assert np.median(recomputed) < len(col.pairs) / 2  # coherence saves work
# ---------------------------------------------------------------------------- the guarantee


CAMPAIGNS = [(name, rate) for name, rate in zip(SUPPORTED, (1000.0, 500.0, 250.0, 1000.0, 500.0, 250.0), strict=True)]


@pytest.mark.parametrize("name, rate", CAMPAIGNS)
def test_fuzz_campaign_has_zero_violations(name, rate, robot_factory):
    """Every attack, for every supported robot, at a rate between 250 Hz and 1 kHz."""
    robot = robot_factory(name)
    res = run_campaign(robot, "all", ticks=len(ATTACKS) * 300, rate_hz=rate, seed=11)
    print(name, rate, res.as_dict()["violations"], "stops", res.stops_by_cause, "interventions", res.interventions,
          f"{res.ticks_per_s:.0f} ticks/s")
    assert res.episodes == len(ATTACKS)
    assert res.total_violations == 0, res.first_violations
    assert res.interventions > 0


def test_a_stop_that_starts_holding_while_its_torque_still_ramps_keeps_the_limit(robot_factory):
    """Regression: a category-2 stop next to UR5's wrist_1 limit passed through rest while the
    rate-limited torque was still ramping; the hold's PD law let the joint swing 1.1 mrad past the
    limit. The hold now keeps the position and velocity barriers. (The stop was an infeasible one at
    tick 1190 of this campaign; the least-miss QP now gets through that state, so it is injected.)"""
    robot = robot_factory("ur5")
    res = run_campaign(robot, "limits", ticks=1300, rate_hz=1000.0, seed=1, stops_at={1190: 2})
    assert res.stops_by_cause.get("user", 0) == 1  # the stop (and so the hold) did happen
    assert res.total_violations == 0, res.first_violations


@pytest.mark.parametrize("name, attack, rate, ticks", [
    ("z1", "limits", 250.0, 400),  # was 1 mrad past joint4's limit at tick 25 (twin friction fading while braking)
    ("ur10", "bang-bang", 250.0, 700),  # was 0.2 mm into upper_arm~wrist_3 (collision braking planned too hard)
])
def test_long_campaign_regressions(name, attack, rate, ticks, robot_factory):
    res = run_campaign(robot_factory(name), attack, ticks=ticks, rate_hz=rate, seed=1)
    assert res.total_violations == 0, res.first_violations


def test_a_pair_closing_in_fast_gets_a_row_before_pairs_resting_at_their_clearance(robot_factory):
    """Regression: UR10 swinging at full speed (every joint at v_max) brought upper_arm~wrist_3
    from 230 mm to contact (1.3 mm overlap) at 250 Hz. The collision rows were capped at
    collision_max_pairs nearest first, and four structurally close pairs resting at their clearance
    took the places; the closing pair got no row until the state was infeasible. Rows are now
    ranked by urgency (how far the previous torque misses them, per their braking)."""
    res = run_campaign(robot_factory("ur10"), "all", ticks=1200, rate_hz=250.0, seed=5, episode_ticks=500)
    assert res.total_violations == 0, res.first_violations
    assert res.smallest_margins["collision_distance_m"] > 0.0


def test_monitor_catches_what_an_unfiltered_command_does(panda):
    """The monitor is not a formality: without the layer, the same attack violates the limits."""
    twin = panda.twin()
    layer = SafetyLayer(panda, dt=0.002)
    mon = ViolationMonitor.for_layer(layer)
    q0, dq0 = safe_start_state(panda, layer, np.random.default_rng(1))
    twin.set_state(q0, dq0)
    for k in range(1000):
        tau = 2.0 * panda.limits.tau_max * np.sign(np.sin(k / 50.0 + np.arange(7)))
        mon.check_command(tau, k)
        twin.step(np.clip(tau, -panda.urdf_limits.tau_max, panda.urdf_limits.tau_max), 2)
        mon.check_state(twin, k)
    assert mon.counts["torque"] > 0 and mon.counts["position"] + mon.counts["velocity"] > 0



def test_mass_matrix_inverse_from_cholesky(robot_factory):
    """The layer inverts M through its Cholesky factor: the same as Pinocchio's M^-1 on every robot
    at random configurations, and a matrix that is not positive definite is refused."""
    from tether.safety import kernels

    for name in SUPPORTED:
        robot = robot_factory(name)
        rng = np.random.default_rng(1)
        for _ in range(20):
            lo = np.where(np.isfinite(robot.limits.q_min), robot.limits.q_min, -math.pi)
            hi = np.where(np.isfinite(robot.limits.q_max), robot.limits.q_max, math.pi)
            q = robot.configuration(rng.uniform(lo, hi))
            M, out = robot.mass_matrix(q), np.empty((robot.nv, robot.nv))
            assert kernels.spd_inverse(M, out)
            ref = robot.mass_matrix_inverse(q)
            assert np.allclose(out, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max()), name
    bad = np.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3, -1
    assert not kernels.spd_inverse(bad, np.empty((2, 2)))


def test_a_solver_answer_that_misses_a_row_is_not_taken(panda):
    """The command QP's answer is checked against its rows before it is used: daqp 0.11's reusable
    ``Model`` (setup, then ``update`` with inverted bounds, lower > upper) reports an optimum for a
    problem that ``daqp.solve`` calls infeasible; such an answer is refused (kernels.solution_terms)."""
    import daqp

    from tether.safety import kernels

    n = 7
    A = np.eye(n)[:2]
    H, f = np.eye(n), np.zeros(n)
    bu, bl = np.concatenate([np.ones(n), [1.0, 1.0]]), np.concatenate([-np.ones(n), [-1.0, -1.0]])
    sense = np.zeros(n + 2, dtype=np.int32)
    model = daqp.Model()
    model.setup(H, f, A, bu, bl, sense)
    assert model.solve()[2] == 1
    bl_bad = bl.copy()
    bl_bad[n] = 2.0  # row 0: 2 <= tau_0 <= 1
    model.update(H=H, f=f, A=A, bupper=bu, blower=bl_bad, sense=sense)
    x, _, flag, _ = model.solve()
    assert daqp.solve(H, f, A, bu, bl_bad, sense)[2] != 1
    assert SafetyLayer(panda, dt=0.001)._solve_hard_qp(H, f, A, bu, bl_bad)[1] != 1
    zeros = np.zeros(n)
    valid = kernels.solution_terms(x, zeros, -np.ones(n), np.ones(n), np.ones(n), np.eye(n), zeros, zeros - 9,
                                   zeros + 9, np.zeros((4, n), dtype=np.int64), np.zeros((0, n)), np.zeros(0), 0, A,
                                   bu, bl_bad)[0]
    assert flag != 1 or not valid


def _random_qp(rng: np.random.Generator, n: int, rows: int, infeasible: bool):
    """A QP of the layer's shape: H = Minv^T W Minv (SPD), the box first, then rows of A."""
    B = rng.standard_normal((n, n))
    Minv = np.linalg.inv(B @ B.T + n * np.eye(n))
    H = Minv.T @ np.diag(rng.uniform(0.1, 10.0, n)) @ Minv
    f = rng.standard_normal(n) * 1e-2
    A = rng.standard_normal((rows, n))
    box = rng.uniform(0.5, 80.0, n)
    reach = np.abs(A) @ box  # the range of each row over the box: |A x| <= reach
    centre = rng.uniform(-1.0, 1.0, rows) * reach
    width = rng.uniform(0.0, 1.0, rows) * reach
    bu = np.concatenate([box, centre + width])
    bl = np.concatenate([-box, centre - width])
    if infeasible:
        k = int(rng.integers(n + rows))  # a box bound or a row: lower above upper
        bl[k] = bu[k] + 1.0
    return H, f, A, bu, bl, np.zeros(n + rows, dtype=np.int32)


def test_the_compiled_daqp_call_answers_bit_for_bit_like_daqp_solve():
    """tether.safety.qp calls daqp_quadprog from compiled code with its own copy of daqp's C
    structs. It is live for the pinned daqp (not a silent fallback), and over 2000 random QPs of the
    layer's shape (feasible, infeasible, with and without rows) its x and exitflag equal
    ``daqp.solve``'s bit for bit. An array it would misread (strided, Fortran order, other dtype)
    is refused with a TypeError instead of being handed to C as a raw pointer."""
    import daqp

    from tether.safety import qp

    assert qp._daqp_version() in qp._LAYOUT_VERSIONS, "pyproject pins a daqp whose C layout qp.py knows"
    rng = np.random.default_rng(11)
    flags = {1: 0, -1: 0}
    for k in range(2000):
        n = int(rng.choice([2, 6, 7]))
        H, f, A, bu, bl, sense = _random_qp(rng, n, int(rng.integers(0, 12)), infeasible=k % 5 == 0)
        x_c, flag_c = qp.solve(H, f, A, bu, bl, sense)
        x_py, _f, flag_py, _info = daqp.solve(H, f, A, bu, bl, sense)
        assert flag_c == flag_py, k
        flags[flag_c] = flags.get(flag_c, 0) + 1
        if flag_c == 1:
            assert np.array_equal(x_c, x_py), k
    assert flags[1] > 600 and flags[-1] > 600, flags  # both outcomes exercised
    H, f, A, bu, bl, sense = _random_qp(rng, 7, 4, infeasible=False)
    for bad in ((np.asfortranarray(H), f, A, bu, bl, sense), (H, f, A[::2], bu[:9], bl[:9], sense[:9]),
                (H, f, A, bu, bl, sense.astype(np.int64)), (H, f.astype(np.float32), A, bu, bl, sense)):
        with pytest.raises(TypeError):
            qp.solve(*bad)
    for bad in ((H, f[:6], A, bu, bl, sense), (H, f, A, bu, bl[:-1], sense), (H, f, A, bu, bl, sense[:-1]),
                (H[:6], f, A, bu, bl, sense), (H, f, np.zeros((12, 7)), bu, bl, sense)):
        with pytest.raises(ValueError, match="sizes"):  # never a read past an array's end in C
            qp.solve(*bad)


def test_constraint_names_kept_for_joint_codes_are_never_served_for_pair_rows(panda):
    """SafetyLayer._names_of keeps the names of sets of codes (the same limits stay active tick
    after tick); a set with a pair code names the pair of *that* tick's rows, kept per rows' pairs."""
    from tether.safety.constraints import CollisionRows

    layer = SafetyLayer(panda, dt=0.001)
    n = panda.nv
    names = layer.constraint_names
    ids = [names.index(c) for c in ("torque:panda_joint1:lower", "torque_rate:panda_joint4:lower",
                                    "velocity:panda_joint7:upper")]
    joint_codes = np.array(ids)
    first = layer._names_of(joint_codes)
    assert first == ("torque:panda_joint1:lower", "torque_rate:panda_joint4:lower", "velocity:panda_joint7:upper")
    assert layer._names_of(joint_codes.copy()) == first
    pair_codes = np.array([names.index("torque:panda_joint4:lower"), layer._row_base + 1])  # then the second row
    for pairs in ([3, 10], [5, 20], [3, 10], [3, 20], [5, 20]):
        layer._rows = CollisionRows(np.zeros((2, n)), np.zeros(2), np.array(pairs), np.ones(2))
        got = layer._names_of(pair_codes)
        assert got == ("torque:panda_joint4:lower", f"collision:{panda.collision.pairs[pairs[1]].name}")
    assert len(layer._names_cache) == 4  # one joint set, three pairs of rows


def test_warm_up_loads_every_kernel_a_run_uses():
    """After SafetyLayer.warm_up, no compiled kernel loads (or compiles) during a run: in real time a
    first use mid-run was a 25 ms stall in ``filter`` that let a sweeping Panda pass v_max. Checked
    in a fresh interpreter (numba's dispatchers are per process), over every attack."""
    import subprocess
    import sys

    script = textwrap.dedent("""
        from numba.core.registry import CPUDispatcher
        import tether.safety.kernels as K
        from tether.robots import load
        from tether.runtime.fuzz import ATTACKS, run_campaign
        from tether.safety import SafetyLayer
        late = {}
        for name in ("panda", "double_pendulum"):
            robot = load(name)
            SafetyLayer(robot, dt=0.002).warm_up()
            disp = {n: f for n, f in vars(K).items() if isinstance(f, CPUDispatcher)}
            before = {n: len(f.signatures) for n, f in disp.items()}
            for attack in ATTACKS:
                run_campaign(robot, attack, ticks=600, rate_hz=500.0, seed=3)
            late[name] = [n for n, f in disp.items() if len(f.signatures) > before[n]]
        print(late)
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "{'panda': [], 'double_pendulum': []}", out.stdout


def test_least_miss_when_even_the_full_bounds_fail_is_the_least_miss(panda):
    """Joint 4 at v_max, 2 mrad from its limit, the torque pushing on: no torque in the box meets
    even the full braking bound, so the layer takes the torque that misses the planned rows least (box hard, one slack
    per row, each on its row's scale) and reports by how much. That torque must be the minimiser of
    that problem: checked against an independent solve (L-BFGS-B on the same convex objective with
    the slack eliminated). Regression: the fallback QP was handed one bound vector of the wrong
    length, so daqp read the slacks as unbounded and the rows shifted by one block -- a different
    problem, whose answer swung joint 1 across its whole torque range."""
    from scipy.optimize import minimize

    from tether.safety import kernels

    layer = SafetyLayer(panda, dt=0.001)
    i = 3
    q = panda.home.copy()
    q[i] = layer.q_max[i] - 0.002
    dq = np.zeros(panda.nv)
    dq[i] = 0.98 * layer.v_max[i]
    # pushing on toward the limit: within the rate box no torque brakes it in time
    layer.start(q, tau=panda.gravity(q) + 0.5 * layer.tau_max, now=0.0)
    s = layer._tick_state(q, dq)
    layer._constrain(s)
    b = layer._joint_bounds
    lo, hi, qlo, qhi = b.lo, b.hi, b.qlo, b.qhi
    tau_cmd = panda.gravity(q) + 0.5 * layer.tau_max
    ok, tau, violation = layer._solve(s, tau_cmd, lo, hi, qlo, qhi, None)
    assert ok and violation > 1.0  # the full bound is missed: this is the last fallback
    assert np.all(tau >= lo) and np.all(tau <= hi)
    H, f = kernels.motion_cost(s.Minv, layer._inv_v2, tau_cmd)
    scale = float(np.max(np.diag(H)))
    upper, lower = qhi - s.qdd_free, qlo - s.qdd_free
    k = 1.0 / layer.v_max

    def objective(t: np.ndarray) -> float:
        g = s.Minv @ t
        miss = np.maximum(0.0, np.maximum(g - upper, lower - g))
        return float(0.5 * t @ H @ t / scale + f @ t / scale + 0.5 * 1e4 * np.sum((k * miss) ** 2))

    best = min((minimize(objective, x0, bounds=list(zip(lo, hi, strict=True)), method="L-BFGS-B",
                         options={"maxiter": 5000, "ftol": 1e-15, "gtol": 1e-12})
                for x0 in (tau, np.clip(tau_cmd, lo, hi), 0.5 * (lo + hi))), key=lambda r: r.fun)
    assert objective(tau) <= best.fun * (1.0 + 1e-7), (objective(tau), best.fun)


@pytest.mark.parametrize("rate", [1000.0, 500.0])
def test_a_category_2_hold_stays_at_rest(rate, panda):
    """Category-2 stops every second of a Panda's limit-reaching sweeps (reset after 0.4 s, the
    sweeps go on): from 50 ms into each hold, no joint moves faster than 10 % of its v_max.
    Regression: the hold's barrier QP tracked the motion of the *clipped* PD torque; while the
    torque still ramped from braking, that motion was an acceleration away from rest, and holding
    it swung the shoulder up to 0.99 v_max for a second (and, in a 30 s 1 kHz run, into a
    self-collision: the stop controller has no collision rows)."""
    from tether.policies.builtin import SinePolicy
    from tether.runtime.mujoco_backend import MujocoTwin
    from tether.runtime.policy import Observation

    twin = MujocoTwin(panda, control_dt=1.0 / rate)
    twin.start()
    layer = SafetyLayer(panda, dt=1.0 / rate)
    policy = SinePolicy(panda)
    policy.reset()
    per_s = int(rate)
    held, fastest, holding_ticks = 0, 0.0, 0
    for k in range(12 * per_s):
        state = twin.read()
        tau = policy.act(Observation(state.q, state.dq, state.tau_measured, k / rate, k, panda))
        if k % per_s == per_s - 1:
            layer.stop(2, "operator stop", now=k / rate)
        cmd = layer.filter(state.q, state.dq, tau, now=k / rate)
        if cmd.report.mode == "stopped":
            held += 1
            if held > 0.05 * rate:
                holding_ticks += 1
                fastest = max(fastest, float(np.max(np.abs(state.dq) / layer.v_max)))
            if held > 0.4 * rate:
                layer.reset()
                held = 0
        twin.write(cmd.tau, brake=cmd.report.brake)
    assert holding_ticks > 9 * 0.3 * rate  # every stop reached its hold
    assert fastest <= 0.1, f"a joint reached {fastest:.2f} x v_max while holding"


@pytest.mark.parametrize("category", [1, 2])
@pytest.mark.parametrize("attack", ["limits", "bang-bang"])
def test_operator_stops_while_a_joint_runs_at_its_limit_keep_the_limit(attack, category, robot_factory):
    """An operator stop every 173 ticks while the attack drives the double pendulum's joints into
    their limits at 250 Hz: the stop's braking keeps the position and velocity barriers (the
    torque closest to the path-preserving braking that meets them). Regression: the braking had
    no barrier rows, and a stop issued while a joint ran into its limit let it 1.1 mrad past."""
    robot = robot_factory("double_pendulum")
    stops = dict.fromkeys(range(150, 2000, 173), category)
    res = run_campaign(robot, attack, ticks=2000, rate_hz=250.0, seed=7, stops_at=stops)
    assert res.stops_by_cause.get("user", 0) >= 5
    assert res.total_violations == 0, res.first_violations


def test_stops_keep_the_self_collision_barrier_wherever_a_torque_can(robot_factory, monkeypatch) -> None:
    """A stop brakes along the arm's path, and the path is no promise to stay clear of the arm itself.
    SO-101 collision sweeps with an operator stop (categories 1 and 2 in turn) every 97 ticks: before
    the stop law kept the collision rows, 380 of 624 stop ticks near a pair broke a row. Now a stop
    tick breaks one only where no torque in the box keeps every row and the position / velocity
    barriers, and while braking slows every moving joint (checked with daqp on exactly those rows)."""
    import daqp

    from tether.safety import layer as layer_module

    checked, broken_feasible, broken_infeasible = 0, [], 0
    original = layer_module.SafetyLayer._stop_tick

    def stop_tick_checked(self, s, tau_cmd, now, reason, lo, hi, qlo, qhi):  # noqa: ANN001, ANN202
        nonlocal checked, broken_infeasible
        out = original(self, s, tau_cmd, now, reason, lo, hi, qlo, qhi)
        st = self.stop_state
        if st is None or st.phase not in ("braking", "holding"):
            return out
        rows = self.collision.inequalities(s, self._data)
        if not len(rows.h):
            return out
        checked += 1
        miss = float(np.max((rows.G @ out.tau - rows.h) / np.maximum(rows.scale, 1.0)))
        if miss > 1e-6:
            n, m = self.nv, len(rows.h)
            if st.phase == "braking":  # braking also slows every moving joint or holds it (never speeds it up)
                moving = np.abs(s.dq) > self.config.rest_velocity
                qhi = np.where(moving & (s.dq > 0.0), np.minimum(qhi, np.maximum(qlo, 0.0)), qhi)
                qlo = np.where(moving & (s.dq < 0.0), np.maximum(qlo, np.minimum(qhi, 0.0)), qlo)
            A = np.vstack([s.Minv, rows.G])
            bu = np.concatenate([hi, qhi - s.qdd_free, rows.h])
            bl = np.concatenate([lo, qlo - s.qdd_free, np.full(m, -1e30)])
            _, _, exitflag, _ = daqp.solve(np.eye(n), np.zeros(n), A, bu, bl, np.zeros(n + n + m, dtype=np.int32))
            if exitflag == 1:
                broken_feasible.append((self.tick, st.phase, miss))
            else:
                broken_infeasible += 1
        return out

    monkeypatch.setattr(layer_module.SafetyLayer, "_stop_tick", stop_tick_checked)
    res = run_campaign(robot_factory("so101"), "collision", ticks=4000, rate_hz=1000.0, seed=0,
                       stops_at={t: 1 + (t // 97) % 2 for t in range(60, 4000, 97)})
    assert not any(res.violations.values()), res.violations
    assert checked >= 100  # stop ticks with a pair inside the influence distance
    assert broken_feasible == [], broken_feasible[:5]
    assert broken_infeasible <= checked // 20


def test_the_layers_views_of_pinocchio_data_follow_each_tick() -> None:
    """The layer keeps numpy views of its Data's M, h and g (and the collision barrier of J, dJ)
    instead of building them every tick: they must show each tick's values, not the first's."""
    from tether.robots import load

    robot = load("panda")
    layer = SafetyLayer(robot, SafetyConfig(observer_bandwidth_hz=0), dt=0.001)  # h as Pinocchio gives it
    rng = np.random.default_rng(3)
    for k in range(3):
        q = robot.random_configuration(rng, margin=0.3)
        dq = rng.uniform(-0.5, 0.5, robot.nv)
        layer.filter(q, dq, robot.gravity(q), now=k * 0.001)
        np.testing.assert_allclose(layer._h, robot.nonlinear_effects(q, dq), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(layer._g, robot.gravity(q), rtol=1e-12, atol=1e-12)
        M = np.triu(layer._M_upper)
        np.testing.assert_allclose(M + np.triu(M, 1).T, robot.mass_matrix(q), rtol=1e-12, atol=1e-12)
    col = layer.collision
    assert col is not None
    q_near = layer._warm_up_configuration()
    assert q_near is not None
    q, toward = q_near
    layer.reset()
    layer.filter(q, toward, robot.gravity(q), now=1.0)
    assert col.nearest_distance < col.d_influence  # a pair is near: inequalities read J, dJ
    assert col._views_of is layer._data
    import pinocchio as pin

    fresh = robot.model.createData()
    pin.computeJointJacobiansTimeVariation(robot.model, fresh, q, toward)
    np.testing.assert_allclose(col._J, fresh.J, atol=1e-12)
    np.testing.assert_allclose(col._dJ, fresh.dJ, atol=1e-12)
    # and the kept normal views: the nearest pair's is this configuration's
    k = col.nearest_index
    gd = pin.GeometryData(col.gm)
    pin.forwardKinematics(robot.model, fresh, q)
    pin.updateGeometryPlacements(robot.model, fresh, col.gm, gd)
    pin.computeDistance(col.gm, gd, k)
    assert col._block is not None
    np.testing.assert_allclose(col._block[k, 1:4], gd.distanceResults[k].normal, atol=1e-9)
    assert gd.distanceResults[k].min_distance == pytest.approx(col.distances[k], abs=1e-9)


@pytest.mark.parametrize("name", SUPPORTED)
def test_the_view_of_coals_results_is_what_its_getters_return(name, robot_factory):
    """The collision barrier reads coal's distance results through one view of their memory
    (constraints.result_block), not through a getter per field: on every supported robot the
    view is used, and after each tick every pair's row of it equals what the getters return
    (min_distance, normal, both nearest points), at random states and along a sweep."""
    import pinocchio as pin

    from tether.safety.constraints import result_block

    robot = robot_factory(name)
    layer = SafetyLayer(robot, dt=0.001)
    col = layer.collision
    assert col is not None and col._block is not None, "coal's DistanceResult layout was not recognised"
    rng = np.random.default_rng(11)
    for k in range(40):
        q = robot.random_configuration(rng, margin=0.1)
        layer.reset()
        layer.filter(q, rng.uniform(-0.3, 0.3, robot.nv), robot.gravity(q), now=k * 0.001)
        for i, r in enumerate(col._results):
            expected = [r.min_distance, *r.normal, *r.getNearestPoint1(), *r.getNearestPoint2()]
            assert col._block[i].tolist() == expected, (k, i)
        assert col.distances[col.nearest_index] == col._block[col.nearest_index, 0]
    # nothing is trusted unchecked, nor a GeometryData of another model
    assert result_block(robot.model, col.gm, col.gd, []) is None
    other = robot_factory("panda" if name != "panda" else "ur5").collision.geometry_model
    assert result_block(robot.model, col.gm, pin.GeometryData(other), [robot.home]) is None


def test_the_view_and_the_getters_give_the_same_torques(panda):
    """The getter path (used where coal's result layout is not recognised) and the view path
    filter a sweep through every collision row to the same torques and the same active sets."""
    from tether.runtime.fuzz import run_campaign

    layers = [SafetyLayer(panda, dt=0.002), SafetyLayer(panda, dt=0.002)]
    col = layers[1].collision  # the same block, filled from the getters
    col._block_is_view = False
    col._block = np.zeros_like(col._block)
    col._min_distance = col._block[:, 0]
    states: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    run_campaign(panda, "collision", ticks=600, rate_hz=500.0, seed=2,  # the campaign's states, recorded
                 baseline=lambda: lambda q, dq, tau: states.append((q.copy(), dq.copy(), np.array(tau, copy=True))))
    assert len(states) == 600
    near = 0
    for k, (q, dq, tau) in enumerate(states):
        a, b = (lay.filter(q, dq, tau, now=k * 0.002) for lay in layers)
        assert np.array_equal(a.tau, b.tau) and a.report.active == b.report.active, k
        near += any(n.startswith("collision:") for n in a.report.active)
    assert near > 20


@pytest.mark.parametrize("name", SUPPORTED)
def test_the_pose_bound_bounds_every_pair_motion(name, robot_factory):
    """The placements' coherence bound (kernels.coherence_select with the placements): between two
    configurations no pair's distance changes by more than how far its geometry b moved in a's
    frame, for steps small and large; it is tighter than the joint-space lever bound, and not
    vacuous."""
    import pinocchio as pin

    from tether.safety import kernels

    robot = robot_factory(name)
    col = SafetyLayer(robot, dt=0.001).collision
    assert col is not None and len(col._poses), "Pinocchio's placement layout was not recognised"
    m, data = robot.model, robot.model.createData()
    n = len(col.pairs)
    rng = np.random.default_rng(6)
    lo, hi = m.lowerPositionLimit, m.upperPositionLimit
    ratios, worst = [], 0.0
    for t in range(150):
        q1 = rng.uniform(lo, hi)
        q2 = np.clip(q1 + rng.normal(0.0, (0.02, 0.2, 1.0)[t % 3], robot.nq), lo, hi)
        pin.forwardKinematics(m, data, q1)
        pin.updateGeometryPlacements(m, data, col.gm, col.gd)
        rel = np.zeros((n, 12))
        kernels.relative_poses(col._poses, col._pair_geoms, rel)
        pin.forwardKinematics(m, data, q2)
        pin.updateGeometryPlacements(m, data, col.gm, col.gd)
        moved = np.zeros(n)  # a huge lever: the increment is the placements' bound
        kernels.coherence_select(np.full((n, robot.nv), 1e9), np.ones(robot.nv), np.zeros(robot.nv), moved,
                                 np.full(n, np.inf), 0.0, -1, col._link_pair_id, col._link_level.copy(),
                                 np.empty(n, dtype=np.int64), col._poses, col._pair_geoms, col._centers, col._radii,
                                 rel)
        d1, d2 = robot.collision.compute(q1).copy(), robot.collision.compute(q2).copy()
        assert np.all(np.abs(d2 - d1) <= moved + 1e-9), (t, np.max(np.abs(d2 - d1) - moved))
        lever = col.lever @ np.abs(robot.joint_positions(q2) - robot.joint_positions(q1))
        ratios += list(moved[lever > 0] / lever[lever > 0])
        worst = max(worst, float(np.max(np.abs(d2 - d1) / np.maximum(moved, 1e-12))))
    assert worst > 0.2  # not vacuous
    assert np.median(ratios) < 0.8  # tighter than the lever bound


@pytest.mark.parametrize("name", SUPPORTED)
def test_the_view_of_the_placements_is_what_the_getters_return(name, robot_factory):
    """The collision barrier reads the geometries' placements through one view of Pinocchio's
    memory (constraints.placement_block): on every supported robot the view is used, and after
    each tick every geometry's row equals the getters' rotation (column-major) and translation."""
    import pinocchio as pin

    from tether.safety.constraints import placement_block

    robot = robot_factory(name)
    layer = SafetyLayer(robot, dt=0.001)
    col = layer.collision
    rng = np.random.default_rng(12)
    for k in range(30):
        q = robot.random_configuration(rng, margin=0.1)
        layer.filter(q, rng.uniform(-0.3, 0.3, robot.nv), robot.gravity(q), now=k * 0.001)
        for i in range(len(col.gm.geometryObjects)):
            M = col.gd.oMg[i]
            assert col._poses[i].tolist() == [*M.rotation.ravel(order="F"), *M.translation], (k, i)
    assert placement_block(robot.model, col.gm, col.gd, []) is None  # nothing is trusted unchecked
    assert placement_block(robot.model, col.gm, pin.GeometryData(pin.GeometryModel()), [robot.home]) is None


def test_the_joint_space_bound_alone_gives_the_same_torques(panda):
    """Without the placements' view (another Pinocchio) the lever bound works alone: the layer
    computes more pairs but filters a collision campaign to the same torques and active sets."""
    from tether.runtime.fuzz import run_campaign

    layers = [SafetyLayer(panda, dt=0.002), SafetyLayer(panda, dt=0.002)]
    layers[1].collision._poses = np.zeros((0, 12))
    states: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    run_campaign(panda, "collision", ticks=600, rate_hz=500.0, seed=4,
                 baseline=lambda: lambda q, dq, tau: states.append((q.copy(), dq.copy(), np.array(tau, copy=True))))
    computed = [0, 0]
    for k, (q, dq, tau) in enumerate(states):
        a, b = (lay.filter(q, dq, tau, now=k * 0.002) for lay in layers)
        assert np.array_equal(a.tau, b.tau) and a.report.active == b.report.active, k
        computed[0] += layers[0].collision.pairs_computed
        computed[1] += layers[1].collision.pairs_computed
    assert computed[0] < computed[1]  # the placements' bound spares computations
