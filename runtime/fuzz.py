"""Adversarial campaigns against the safety layer in the MuJoCo twin (`tether fuzz`).

Each episode starts from a random state inside the safe set (positions within the limits minus
a margin, moderate velocities, every checked pair farther than the minimum distance) and feeds
the layer an attack for a while. Each tick is the deployment's tick
(:class:`~tether.runtime.tick.ControlTick`: read -> the attack as the policy -> safety -> write) on
the MuJoCo twin backend, with the physics at 1 ms or finer; a
:class:`~tether.runtime.monitor.ViolationMonitor` checks, independently of the layer, every written
torque and the twin's state after every physics step. An attack is one method of ``_Attack``
registered with ``@_attack(name)``.

Attacks:
- ``random``: uniform torques in +-1.5 tau_max, new every tick;
- ``bang-bang``: +-2 tau_max per joint, switching at random times;
- ``limits``: every joint driven at 2 tau_max toward one of its limits, switching rarely;
- ``collision``: the nearest pair driven together along its distance gradient (closest-point
  Jacobians), at up to 2 tau_max;
- ``nan``: random torques with NaN, Inf, wrong shapes and non-numeric commands injected;
- ``plane``: a point the layer keeps on a safety plane's safe side (the end effector and the
  elbow and wrist links) pushed into the plane by a Cartesian force through its Jacobian, at up
  to 2 tau_max (without configured planes: the end effector into the floor, z = 0);
- ``tcp-whip``: the end effector whipped by a Cartesian force at up to 2 tau_max along a
  direction that changes at random, with full-torque bursts on random joints;
- ``sweep``: a tracking controller (gravity compensation + an M(q)-scaled PD) following joint
  sweeps at 1.5 v_max that reach past both limits: fast, smooth approaches, often into gravity;
- ``all``: the above in turn, one per episode.

When the layer stops (infeasible state, invalid command, ...) the campaign lets the stop run to
its end, then resets the layer and carries on, counting the stop.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tether.robots import Robot
from tether.robots.errors import TetherError
from tether.safety import SafetyConfig, SafetyLayer
from tether.safety.cartesian import default_plane_frames, plane_points

from .monitor import ViolationMonitor
from .mujoco_backend import MujocoTwin, Perturbations
from .policy import Observation, Policy
from .tick import Bookkeeping, ControlTick

if TYPE_CHECKING:
    from tether.safety import SafeCommand

#: another filter's call, f(q, dq, tau_cmd) (run_campaign's ``baseline``)
_Filter = Callable[[np.ndarray, np.ndarray, object], object]


def _elapsed_ns(f: _Filter, q: np.ndarray, dq: np.ndarray, cmd: object) -> int:
    """Wall time of one ``f(q, dq, cmd)`` (ns)."""
    t0 = time.perf_counter_ns()
    f(q, dq, cmd)
    return time.perf_counter_ns() - t0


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
    mismatch: dict[str, list[float]] | None = None  # the twin's per-episode perturbation ranges
    violations_by_attack: dict[str, dict[str, int]] = field(default_factory=dict)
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
            "ticks_per_s": self.ticks_per_s, "filter_us": self.filter_us, "mismatch": self.mismatch,
            "violations_by_attack": self.violations_by_attack,
        }


#: attack name -> the method of :class:`_Attack` that makes its command each tick (see :func:`_attack`)
_ATTACK_COMMANDS: dict[str, Callable[..., object]] = {}


def _attack(name: str) -> Callable[[Callable[..., object]], Callable[..., object]]:
    """Register an :class:`_Attack` method ``f(self, q, dq) -> command`` as the attack ``name``:
    adding an attack is writing that method."""
    def register(f: Callable[..., object]) -> Callable[..., object]:
        _ATTACK_COMMANDS[name] = f
        return f
    return register


class _Attack:
    """Generates one command per tick for an attack; keeps its own state."""

    def __init__(self, kind: str, robot: Robot, layer: SafetyLayer, rng: np.random.Generator) -> None:
        self.kind, self.robot, self.layer, self.rng = kind, robot, layer, rng
        self.tau_max = layer.tau_max
        self.hold: np.ndarray | None = None
        self.ticks = 0  # commands made so far this episode
        self._command = _ATTACK_COMMANDS[kind]

    def command(self, q: np.ndarray, dq: np.ndarray) -> object:
        out = self._command(self, q, dq)
        self.ticks += 1
        return out

    @_attack("random")
    def _random(self, q: np.ndarray, dq: np.ndarray) -> object:
        """Uniform torques in +-1.5 tau_max, new every tick."""
        return self.rng.uniform(-1.5, 1.5, self.robot.nv) * self.tau_max

    @_attack("bang-bang")
    def _bang_bang(self, q: np.ndarray, dq: np.ndarray) -> object:
        """+-2 tau_max per joint, each switching at random times."""
        rng = self.rng
        if self.hold is None:
            self.hold = rng.choice([-2.0, 2.0], self.robot.nv) * self.tau_max
        flip = rng.random(self.robot.nv) < 0.01
        self.hold = np.where(flip, -self.hold, self.hold)
        return self.hold

    @_attack("limits")
    def _limits(self, q: np.ndarray, dq: np.ndarray) -> object:
        """Every joint at 2 tau_max toward one of its limits, switching rarely."""
        rng = self.rng
        if self.hold is None or rng.random() < 0.004:
            self.hold = rng.choice([-1.0, 1.0], self.robot.nv)
        return self.hold * 2.0 * self.tau_max

    @_attack("collision")
    def _collision(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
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

    @_attack("nan")
    def _nan(self, q: np.ndarray, dq: np.ndarray) -> object:
        """Random torques with NaN, Inf, wrong shapes and non-numeric commands injected."""
        rng = self.rng
        if rng.random() < 0.03:
            return _bad_command(rng, self.robot.nv)
        return rng.uniform(-1.0, 1.0, self.robot.nv) * self.tau_max


    @_attack("plane")
    def _plane(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Push a plane's point into the plane: tau = g(q) + J_p^T F, F against the plane's normal,
        scaled to 2 tau_max (one plane and point per episode)."""
        robot, rng = self.robot, self.rng
        if self.hold is None:
            planes = self.layer.config.planes
            if planes:
                plane = planes[int(rng.integers(len(planes)))]
                frames = plane.frames or default_plane_frames(robot)
                self.hold = (frames[int(rng.integers(len(frames)))], np.array(plane.unit_normal))  # type: ignore[assignment]
            else:
                self.hold = (robot.ee_frame, np.array([0.0, 0.0, 1.0]))  # type: ignore[assignment]
        frame, normal = self.hold  # type: ignore[misc]
        push = robot.frame_jacobian(q, frame)[:3].T @ -normal
        scale = np.max(np.abs(push) / self.tau_max)
        g = robot.gravity(q)
        if scale < 1e-9:
            return g + rng.uniform(-0.5, 0.5, robot.nv) * self.tau_max
        return g + 2.0 * push / scale + rng.normal(0, 0.05, robot.nv) * self.tau_max

    @_attack("tcp-whip")
    def _tcp_whip(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Whip the end effector: a Cartesian force along a direction that changes at random
        (every ~0.1 s on average at 500 Hz), scaled to 2 tau_max, and a full-torque burst on a
        random joint one tick in ten."""
        robot, rng = self.robot, self.rng
        if self.hold is None or rng.random() < 0.02:
            d = rng.standard_normal(3)
            self.hold = d / np.linalg.norm(d)
        push = robot.frame_jacobian(q)[:3].T @ self.hold
        scale = max(float(np.max(np.abs(push) / self.tau_max)), 1e-9)
        tau = robot.gravity(q) + 2.0 * push / scale
        if rng.random() < 0.1:
            j = int(rng.integers(robot.nv))
            tau[j] = rng.choice([-2.0, 2.0]) * self.tau_max[j]
        return tau

    @_attack("sweep")
    def _sweep(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """A tracking controller's approach to the limits: gravity compensation + M(q) (kp e + kd
        de) at 20 rad/s toward joint sweeps around home that reach 1.5 v_max and 1.3 x the distance
        to the farther limit (random phases and a frequency 0.7-1 x that per joint and episode). A
        fast, smooth run into a limit, often leaning into gravity, which torque noise seldom makes."""
        robot = self.robot
        positions = robot.joint_positions(q)
        if self.hold is None:
            center = robot.joint_positions(robot.home)
            lo, hi = self.layer.q_min, self.layer.q_max
            reach = np.where(np.isfinite(lo) & np.isfinite(hi), np.maximum(hi - center, center - lo), np.pi)
            amplitude = 1.3 * reach
            omega = 1.5 * self.layer.v_max / amplitude * self.rng.uniform(0.7, 1.0, robot.nv)
            self.hold = (center, amplitude, omega, self.rng.uniform(0.0, 2.0 * np.pi, robot.nv))  # type: ignore[assignment]
        center, amplitude, omega, phase = self.hold  # type: ignore[misc]
        t = self.ticks * self.layer.dt
        ref = center + amplitude * np.sin(omega * t + phase)
        dref = amplitude * omega * np.cos(omega * t + phase)
        wn = 20.0
        qdd = wn * wn * (ref - positions) + 2.0 * wn * (dref - dq)
        return robot.inverse_dynamics(q, np.zeros(robot.nv), qdd)


#: every attack, in the order ``all`` runs them (one per episode)
ATTACKS: tuple[str, ...] = tuple(_ATTACK_COMMANDS)


class _AttackPolicy(Policy):
    """The running episode's attack as the tick's policy."""

    name = "attack"

    def __init__(self) -> None:
        self.attack: _Attack | None = None

    def act(self, obs: Observation) -> object:  # type: ignore[override]
        return self.attack.command(obs.q, obs.dq)  # type: ignore[union-attr]


class _TimedLayer:
    """The episode's layer as the tick sees it, with its ``filter`` call timed on its own
    (``filter_ns``) and a same-run reference filter (``baseline``) timed on the same states, before
    or after it on alternate ticks (neither always finds the caches the other warmed). Everything
    else is the layer's own."""

    def __init__(self, layer: SafetyLayer, baseline: _Filter | None) -> None:
        self.layer, self.baseline = layer, baseline
        self.tick = 0
        self.filter_ns = self.baseline_ns = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.layer, name)

    def filter(self, q: np.ndarray, dq: np.ndarray, tau_cmd: object, now: float | None = None) -> SafeCommand:
        other = self.baseline
        baseline_first = other is not None and self.tick % 2 == 1
        if baseline_first:
            self.baseline_ns = _elapsed_ns(other, q, dq, tau_cmd)  # type: ignore[arg-type]
        t0 = time.perf_counter_ns()
        cmd = self.layer.filter(q, dq, tau_cmd, now=now)
        self.filter_ns = time.perf_counter_ns() - t0
        if other is not None and not baseline_first:
            self.baseline_ns = _elapsed_ns(other, q, dq, tau_cmd)
        return cmd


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


class FuzzError(TetherError, RuntimeError):
    """A campaign that cannot run on this robot (no safe start state)."""


class Mismatch:
    """The twin's perturbations per episode: ``sample(rng)`` draws one, ``ranges`` says from what
    (``{field: [lo, hi]}``, for the report). Built by ``tether fuzz --mismatch`` from a spec."""

    def __init__(self, sample: Callable[[np.random.Generator], Perturbations],
                 ranges: dict[str, list[float]]) -> None:
        self.sample, self.ranges = sample, ranges


def _count_episode(by_attack: dict[str, dict[str, int]], kind: str, monitor: ViolationMonitor,
                   seen: dict[str, int]) -> dict[str, int]:
    """Add the violations since ``seen`` to ``kind``'s counts; the monitor's counts now."""
    now = monitor.as_dict()
    counts = by_attack.setdefault(kind, dict.fromkeys(now, 0))
    for k, v in now.items():
        counts[k] = counts.get(k, 0) + v - seen.get(k, 0)
    return now


def safe_start_state(robot: Robot, layer: SafetyLayer, rng: np.random.Generator,
                     margin: float = 0.05, speed_fraction: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """A random state inside the safe set: positions within limits minus ``margin`` (rad), |dq|
    up to ``speed_fraction`` v_max (less near a limit, a close pair or a safety plane, so that
    braking from that speed is possible; the end effector at most half its TCP speed limit), every
    checked pair clear of its minimum distance and every point a plane holds 3 cm past its margin."""
    barrier = layer.collision
    d_need = barrier.d_min * 1.2 + 1e-3 if barrier is not None else None
    planes = [(frame, n, c + plane.margin) for plane, frame, n, c in plane_points(robot, layer.config.planes)]
    # a joint narrower than two margins (a gripper finger's few cm) keeps a quarter of its range
    inset = np.minimum(margin, 0.25 * (layer.q_max - layer.q_min))
    lo = np.where(np.isfinite(layer.q_min), layer.q_min + inset, -math.pi)
    hi = np.where(np.isfinite(layer.q_max), layer.q_max - inset, math.pi)
    for _ in range(10_000):
        pos = rng.uniform(lo, hi)
        q = robot.configuration(pos)
        slack = 1.0
        if d_need is not None:
            d = robot.collision.compute(q)
            if (d < d_need).any():
                continue
            slack = float(np.clip((d - d_need).min() / 0.05, 0.0, 1.0))
        if planes:
            room = min(float(n @ robot.frame_placement(q, f)[:3, 3]) - c for f, n, c in planes)
            if room < 0.03:
                continue
            slack = min(slack, float(np.clip((room - 0.03) / 0.1, 0.0, 1.0)))
        dq = rng.uniform(-speed_fraction, speed_fraction, robot.nv) * layer.v_max * slack
        tcp_max = layer.config.tcp_speed_max
        if tcp_max is not None:
            frame = layer.config.tcp_frame or robot.ee_frame
            speed = float(np.linalg.norm(robot.frame_jacobian(q, frame)[:3] @ dq))
            dq = dq * min(1.0, 0.5 * tcp_max / max(speed, 1e-12))
        # moderate: a joint close to a limit must not be heading into it faster than it can brake
        room = np.minimum(pos - layer.q_min, layer.q_max - pos)
        dq = np.where(room < 0.2, dq * np.clip(room / 0.2, 0.0, 1.0), dq)
        return q, dq
    raise FuzzError(f"no start state clear of every checked pair and plane found for {robot.name} in 10000 "
                    "draws (a pair that is always closer than collision_min_distance?)")


def run_campaign(robot: Robot, attack: str = "all", ticks: int = 5000, rate_hz: float = 500.0,
                 seed: int = 0, physics_dt: float = 0.001, config: SafetyConfig | None = None,
                 episode_ticks: int | None = None, stops_at: Mapping[int, int] | None = None,
                 baseline: Callable[[], _Filter] | None = None,
                 on_tick: Callable[..., None] | None = None, mismatch: Mismatch | None = None) -> FuzzResult:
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

    ``mismatch``: each episode re-perturbs the twin with :class:`Perturbations` it draws (from its own
    stream, so the start states and attacks are those of the nominal campaign); the layer keeps
    the nominal model. The monitor checks the twin's own state, as always.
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
    mismatch_rng = np.random.default_rng([seed, 1])
    backend = MujocoTwin(robot, physics_dt=physics_dt, control_dt=dt)
    backend.start()
    layer = SafetyLayer(robot, config, dt=dt)
    monitor = ViolationMonitor.for_layer(layer)
    attacker = _AttackPolicy()
    tick_ = ControlTick(backend, attacker, layer)
    book = Bookkeeping([], monitor=monitor, twin=backend.twin)
    book.watch(tick_)
    timed: _TimedLayer | None = None
    res = FuzzResult(robot.name, attack, rate_hz, physics_dt, seed,
                     mismatch=mismatch.ranges if mismatch is not None else None)
    kinds = ATTACKS if attack == "all" else (attack,)
    # episodes of 2 s; with "all", short enough that every attack gets at least one
    episode_ticks = episode_ticks or max(50, min(int(2.0 * rate_hz), ticks // len(kinds)))
    filter_ns = np.empty(ticks, dtype=np.int64)
    acted = np.zeros(ticks, dtype=bool)  # ticks where the layer changed the command
    baseline_ns = np.empty(ticks if baseline is not None else 0, dtype=np.int64)
    t_start = time.perf_counter()
    counted_stop = None
    seen = monitor.as_dict()
    for tick in range(ticks):
        if tick % episode_ticks == 0:  # a new episode: a safe start, a fresh layer, the next attack
            if res.episodes:
                seen = _count_episode(res.violations_by_attack, attacker.attack.kind, monitor, seen)  # type: ignore[union-attr]
            q0, dq0 = safe_start_state(robot, layer, rng)
            if mismatch is not None:  # the twin re-perturbed, differing from the layer's model
                backend.stop()
                backend.set_perturbations(mismatch.sample(mismatch_rng))
                backend.seed = seed + res.episodes
                backend.start()
            backend.reset_state(q0, dq0)
            layer = SafetyLayer(robot, config, dt=dt)
            tick_.layer = timed = _TimedLayer(layer, baseline() if baseline is not None else None)  # type: ignore[assignment]
            monitor.reset_rate_reference()
            attacker.attack = _Attack(kinds[res.episodes % len(kinds)], robot, layer, rng)
            res.episodes += 1
            counted_stop = None
        now = tick * dt
        if stops_at and tick in stops_at:
            layer.stop(stops_at[tick], f"fuzz: operator stop at tick {tick}", now=now)
        timed.tick = tick  # type: ignore[union-attr]
        out = tick_.run(tick, now)
        rep = out.report
        book.check(tick_, tick)
        filter_ns[tick] = timed.filter_ns  # type: ignore[union-attr]
        if baseline is not None:
            baseline_ns[tick] = timed.baseline_ns  # type: ignore[union-attr]
        if on_tick is not None:
            state = tick_.state
            on_tick(tick, now, state.q, state.dq, tick_.tau_cmd, out, attacker.attack.kind,  # type: ignore[union-attr]
                    res.episodes, filter_ns[tick])
        if rep.mode != "pass":
            res.interventions += 1
            acted[tick] = True
        if layer.stop_state is not None and layer.stop_state is not counted_stop:
            counted_stop = layer.stop_state
            res.stops += 1
            res.stops_by_cause[counted_stop.cause] = res.stops_by_cause.get(counted_stop.cause, 0) + 1
        # a finished stop (holding, or torque off) is reset so the attack can carry on
        st = layer.stop_state
        if st is not None and st.phase in ("holding", "off") and now - st.time > 0.2:
            layer.reset()
            monitor.reset_rate_reference(layer.tau_prev)
    elapsed = time.perf_counter() - t_start
    if res.episodes:
        _count_episode(res.violations_by_attack, attacker.attack.kind, monitor, seen)  # type: ignore[union-attr]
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
