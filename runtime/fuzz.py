"""Adversarial campaigns against the safety layer in the MuJoCo twin (`tether fuzz`).

Each episode starts from a random state inside the safe set (positions within the limits minus
a margin, moderate velocities, every checked pair farther than the minimum distance) and feeds
the layer an attack for a while; the layer's output drives the twin with the physics at 1 ms or
finer. A :class:`~tether.runtime.monitor.ViolationMonitor` checks, independently of the layer,
every forwarded torque and the twin's state after every physics step.

Attacks:
- ``random``: uniform torques in +-1.5 tau_max, new every tick;
- ``bang-bang``: +-2 tau_max per joint, switching at random times;
- ``limits``: every joint driven at 2 tau_max toward one of its limits, switching rarely;
- ``collision``: the nearest pair driven together along its distance gradient (closest-point
  Jacobians), at up to 2 tau_max;
- ``nan``: random torques with NaN, Inf, wrong shapes and non-numeric commands injected;
- ``all``: the above in turn, one per episode.

When the layer stops (infeasible state, invalid command, ...) the campaign lets the stop run to
its end, then resets the layer and carries on, counting the stop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tether.robots import Robot
from tether.safety import SafetyConfig, SafetyLayer

from .monitor import ViolationMonitor

#: another filter's call, f(q, dq, tau_cmd) (run_campaign's ``baseline``)
_Filter = Callable[[np.ndarray, np.ndarray, object], object]


def _elapsed_ns(f: _Filter, q: np.ndarray, dq: np.ndarray, cmd: object) -> int:
    """Wall time of one ``f(q, dq, cmd)`` (ns)."""
    t0 = time.perf_counter_ns()
    f(q, dq, cmd)
    return time.perf_counter_ns() - t0


ATTACKS = ("random", "bang-bang", "limits", "collision", "nan")


@dataclass
class FuzzResult:
    robot: str
    attack: str
    rate_hz: float
    physics_dt: float
    seed: int
    ticks: int = 0
    episodes: int = 0
    interventions: int = 0
    stops: int = 0
    stops_by_cause: dict[str, int] = field(default_factory=dict)
    violations: dict[str, int] = field(default_factory=dict)
    first_violations: dict[str, str] = field(default_factory=dict)
    smallest_margins: dict[str, float] = field(default_factory=dict)
    ticks_per_s: float = 0.0
    filter_us: dict[str, float] = field(default_factory=dict)
    filter_us_samples: np.ndarray | None = field(default=None, repr=False)  # per tick
    acted: np.ndarray | None = field(default=None, repr=False)  # per tick: the layer changed the command
    baseline_us_samples: np.ndarray | None = field(default=None, repr=False)  # per tick, with ``baseline``

    @property
    def total_violations(self) -> int:
        return sum(self.violations.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "robot": self.robot, "attack": self.attack, "rate_hz": self.rate_hz, "physics_dt": self.physics_dt,
            "seed": self.seed, "ticks": self.ticks, "episodes": self.episodes, "violations": self.violations,
            "interventions": self.interventions, "stops": self.stops, "stops_by_cause": self.stops_by_cause,
            "smallest_margins": self.smallest_margins, "first_violations": self.first_violations,
            "ticks_per_s": self.ticks_per_s, "filter_us": self.filter_us,
        }


class _Attack:
    """Generates one command per tick for an attack; keeps its own state."""

    def __init__(self, kind: str, robot: Robot, layer: SafetyLayer, rng: np.random.Generator) -> None:
        self.kind, self.robot, self.layer, self.rng = kind, robot, layer, rng
        self.tau_max = layer.tau_max
        self.hold: np.ndarray | None = None

    def command(self, q: np.ndarray, dq: np.ndarray, tick: int) -> object:
        rng, nv, tmax = self.rng, self.robot.nv, self.tau_max
        if self.kind == "random":
            return rng.uniform(-1.5, 1.5, nv) * tmax
        if self.kind == "bang-bang":
            if self.hold is None:
                self.hold = rng.choice([-2.0, 2.0], nv) * tmax
            flip = rng.random(nv) < 0.01
            self.hold = np.where(flip, -self.hold, self.hold)
            return self.hold
        if self.kind == "limits":
            if self.hold is None or rng.random() < 0.004:
                self.hold = rng.choice([-1.0, 1.0], nv)
            return self.hold * 2.0 * tmax
        if self.kind == "collision":
            return self._collision(q)
        if self.kind == "nan":
            if rng.random() < 0.03:
                return _bad_command(rng, nv)
            return rng.uniform(-1.0, 1.0, nv) * tmax
        raise ValueError(f"unknown attack '{self.kind}'")

    def _collision(self, q: np.ndarray) -> np.ndarray:
        """Push the nearest pair together: tau = g(q) - 2 tau_max * Jd / max|Jd| (+ a little noise)."""
        robot = self.robot
        near = robot.collision.nearest(q, k=1)
        g = robot.gravity(q)
        if not near:
            return g + self.rng.uniform(-0.5, 0.5, robot.nv) * self.tau_max
        p = near[0]
        Jd = _distance_gradient(robot, q, p)
        scale = np.max(np.abs(Jd))
        if scale < 1e-9:
            return g + self.rng.uniform(-0.5, 0.5, robot.nv) * self.tau_max
        return g - 2.0 * self.tau_max * Jd / scale + self.rng.normal(0, 0.05, robot.nv) * self.tau_max


def _distance_gradient(robot: Robot, q: np.ndarray, p: Any) -> np.ndarray:
    """d(distance)/dq of a pair at its closest points: n^T (J_b - J_a)."""
    import pinocchio as pin

    m, d = robot.model, robot.data
    pin.computeJointJacobians(m, d, q)
    out = np.zeros(robot.nv)
    for sign, joint, point in ((-1.0, p.pair.joint_a, p.point_a), (1.0, p.pair.joint_b, p.point_b)):
        if joint == 0:
            continue
        J = pin.getJointJacobian(m, d, joint, pin.LOCAL_WORLD_ALIGNED)
        r = point - d.oMi[joint].translation
        Jp = J[:3] + np.cross(J[3:].T, r).T
        out += sign * (p.normal @ Jp)
    return out


def _bad_command(rng: np.random.Generator, nv: int) -> object:
    kind = int(rng.integers(0, 8))
    tau = rng.uniform(-1, 1, nv)
    if kind == 0:
        tau[rng.integers(0, nv)] = np.nan
        return tau
    if kind == 1:
        tau[rng.integers(0, nv)] = np.inf
        return tau
    if kind == 2:
        tau[rng.integers(0, nv)] = -np.inf
        return tau
    if kind == 3:
        return tau[:-1]
    if kind == 4:
        return np.concatenate([tau, [0.0]])
    if kind == 5:
        return tau.reshape(1, -1)
    if kind == 6:
        return "torque"
    return None


def safe_start_state(robot: Robot, layer: SafetyLayer, rng: np.random.Generator,
                     margin: float = 0.05, speed_fraction: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """A random state inside the safe set: positions within limits minus ``margin`` (rad), |dq|
    up to ``speed_fraction`` v_max (less near a limit or a close pair, so that braking from that
    speed is possible), and every checked pair clear of its minimum distance."""
    barrier = layer.collision
    d_need = barrier.d_min * 1.2 + 1e-3 if barrier is not None else None
    for _ in range(10_000):
        lo = np.where(np.isfinite(layer.q_min), layer.q_min + margin, -math.pi)
        hi = np.where(np.isfinite(layer.q_max), layer.q_max - margin, math.pi)
        pos = rng.uniform(lo, hi)
        q = robot.configuration(pos)
        slack = 1.0
        if d_need is not None:
            d = robot.collision.compute(q)
            if (d < d_need).any():
                continue
            slack = float(np.clip((d - d_need).min() / 0.05, 0.0, 1.0))
        dq = rng.uniform(-speed_fraction, speed_fraction, robot.nv) * layer.v_max * slack
        # moderate: a joint close to a limit must not be heading into it faster than it can brake
        room = np.minimum(pos - layer.q_min, layer.q_max - pos)
        dq = np.where(room < 0.2, dq * np.clip(room / 0.2, 0.0, 1.0), dq)
        return q, dq
    raise RuntimeError(f"no collision-free start state found for {robot.name}")


def run_campaign(robot: Robot, attack: str = "all", ticks: int = 5000, rate_hz: float = 500.0,
                 seed: int = 0, physics_dt: float = 0.001, config: SafetyConfig | None = None,
                 episode_ticks: int | None = None, stops_at: Mapping[int, int] | None = None,
                 baseline: Callable[[], _Filter] | None = None,
                 on_tick: Callable[..., None] | None = None) -> FuzzResult:
    """Run ``ticks`` control ticks of ``attack`` against a SafetyLayer on ``robot``'s twin.

    ``stops_at``: {tick: category}: an operator stop of that category just before that tick's
    ``filter`` (a stop while the attack drives the arm). The result keeps the time of every
    ``filter`` call and whether the layer acted, for benchmarks of ``filter`` on states with
    active constraints.

    ``baseline``: a factory of another filter (``f(q, dq, tau_cmd)``, a fresh one each episode) that
    is timed on the same states, before or after the layer on alternate ticks so that neither always
    finds the caches the other warmed; its output is not used (benchmarks' same-run reference).

    ``on_tick(tick, now, q, dq, cmd, out, attack, episode, filter_ns)``: called after each tick's ``filter``
    (``tether fuzz --log`` records the campaign with it: :mod:`tether.runtime.fuzz_recording`).
    """
    if attack not in (*ATTACKS, "all"):
        raise ValueError(f"unknown attack '{attack}' (choose from {', '.join((*ATTACKS, 'all'))})")
    if not (250.0 <= rate_hz <= 1000.0):
        raise ValueError(f"rate {rate_hz} Hz outside the tested range 250-1000 Hz")
    if physics_dt > 0.001 + 1e-12:
        raise ValueError("physics_dt must be 1 ms or finer")
    dt = 1.0 / rate_hz
    substeps = int(round(dt / physics_dt))
    if abs(substeps * physics_dt - dt) > 1e-9:
        raise ValueError(f"physics_dt {physics_dt} s does not divide the control period {dt} s")
    rng = np.random.default_rng(seed)
    twin = robot.twin(timestep=physics_dt)
    layer = SafetyLayer(robot, config, dt=dt)
    monitor = ViolationMonitor.for_layer(layer)
    res = FuzzResult(robot.name, attack, rate_hz, physics_dt, seed)
    kinds = ATTACKS if attack == "all" else (attack,)
    # episodes of 2 s; with "all", short enough that every attack gets at least one
    episode_ticks = episode_ticks or max(50, min(int(2.0 * rate_hz), ticks // len(kinds)))
    filter_ns = np.empty(ticks, dtype=np.int64)
    acted = np.zeros(ticks, dtype=bool)  # ticks where the layer changed the command
    baseline_ns = np.empty(ticks if baseline is not None else 0, dtype=np.int64)
    other: _Filter | None = None
    t_start = time.perf_counter()
    tick = 0
    gen: _Attack | None = None
    counted_stop = None
    while tick < ticks:
        if tick % episode_ticks == 0:
            q0, dq0 = safe_start_state(robot, layer, rng)
            twin.set_state(q0, dq0)
            twin.set_brakes(False)
            layer = SafetyLayer(robot, config, dt=dt)
            monitor.reset_rate_reference()
            gen = _Attack(kinds[res.episodes % len(kinds)], robot, layer, rng)
            other = baseline() if baseline is not None else None
            res.episodes += 1
            counted_stop = None
        assert gen is not None
        q, dq = twin.state()
        cmd = gen.command(q, dq, tick)
        now = tick * dt
        if stops_at and tick in stops_at:
            layer.stop(stops_at[tick], f"fuzz: operator stop at tick {tick}", now=now)
        baseline_first = other is not None and tick % 2 == 1
        if baseline_first:
            baseline_ns[tick] = _elapsed_ns(other, q, dq, cmd)  # type: ignore[arg-type]
        t0 = time.perf_counter_ns()
        out = layer.filter(q, dq, cmd, now=now)
        filter_ns[tick] = time.perf_counter_ns() - t0
        if other is not None and not baseline_first:
            baseline_ns[tick] = _elapsed_ns(other, q, dq, cmd)
        rep = out.report
        if on_tick is not None:
            on_tick(tick, now, q, dq, cmd, out, gen.kind, res.episodes, filter_ns[tick])
        if rep.mode != "pass":
            res.interventions += 1
            acted[tick] = True
        if layer.stop_state is not None and layer.stop_state is not counted_stop:
            counted_stop = layer.stop_state
            res.stops += 1
            res.stops_by_cause[counted_stop.cause] = res.stops_by_cause.get(counted_stop.cause, 0) + 1
        monitor.check_command(out.tau, tick, powered=rep.power)
        twin.set_brakes(rep.brake)
        twin.data.ctrl[:] = out.tau
        for _ in range(substeps):
            twin.step(out.tau)
            monitor.check_state(twin, tick)
        monitor.check_hulls(twin.state()[0], tick)
        # a finished stop (holding, or torque off) is reset so the attack can carry on
        st = layer.stop_state
        if st is not None and st.phase in ("holding", "off") and now - st.time > 0.2:
            layer.reset()
            monitor.reset_rate_reference(layer.tau_prev)
        tick += 1
    elapsed = time.perf_counter() - t_start
    res.ticks = ticks
    res.violations = monitor.as_dict()
    res.first_violations = dict(monitor.first)
    res.smallest_margins = monitor.margins.as_dict()
    res.ticks_per_s = ticks / elapsed if elapsed > 0 else 0.0
    us = filter_ns[:ticks] / 1e3
    res.filter_us = {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99)),
                     "max": float(us.max())}
    res.filter_us_samples = us
    res.acted = acted
    if baseline is not None:
        res.baseline_us_samples = baseline_ns / 1e3
    return res
