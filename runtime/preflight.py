"""The pre-flight check of a real-time run: can this machine hold the rate?

Before anything moves, the run's configuration (robot, policy, safety layer, rate, monitor) runs for
about a second in simulated time on the MuJoCo twin, as fast as the machine goes; every tick's
control part (read -> policy -> safety -> write, what the robot feels) is timed on the wall clock.
The rate is refused when the control part's p99 exceeds ``share`` of the period (default 50 %: the
other half is the bookkeeping, the wait's wake-up and what the machine takes). A refusal names the
highest rate the same measurement holds (the ``--rate`` to use) and the stage that costs most.

:func:`preflight` runs it for a twin configuration; :func:`assess` judges any simulated-time run's
:class:`~tether.runtime.loop.RunSummary` (a caller with its own plant builds and runs that loop).
Both return a :class:`Preflight`; ``Preflight.check()`` raises :class:`PreflightRefused` (a
TetherError: one line, exit 2 at the command line) when the rate is refused.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from tether.robots.errors import TetherError

from .loop import RATE_MAX_HZ, RATE_MIN_HZ
from .tick import CONTROL_STAGES

if TYPE_CHECKING:
    from tether.robots import Robot

    from .loop import RunSummary
    from .policy import Policy

#: the share of the period the control part's p99 may take
DEFAULT_SHARE = 0.5
#: simulated seconds the pre-flight runs
DEFAULT_SECONDS = 1.0
#: without a physics step to divide the period, a suggested rate is a multiple of this (Hz)
RATE_STEP_HZ = 10.0


class PreflightRefused(TetherError):
    """The machine cannot hold the rate: the message names the rate it holds and the costliest stage."""

    def __init__(self, result: Preflight) -> None:
        super().__init__(result.message())
        self.result = result


@dataclass(frozen=True)
class Preflight:
    """What the pre-flight measured at ``rate_hz`` and whether the rate is held.

    ``control_p99_us``: the control part's p99 (us); ``stage_p99_us``: each control stage's;
    ``costliest_stage``: the control stage with the highest mean time; ``max_rate_hz``: the highest
    candidate rate whose estimated control p99 fits ``share`` of its period (None: not even
    ``RATE_MIN_HZ``).
    """

    rate_hz: float
    share: float
    ticks: int
    control_p99_us: float
    control_p50_us: float
    stage_p99_us: dict[str, float]
    costliest_stage: str
    max_rate_hz: float | None
    wall_s: float
    lowest_rate_p99_us: float | None = None  # no rate held: the control part's p99 at the lowest rate tried

    @property
    def period_us(self) -> float:
        return 1e6 / self.rate_hz

    @property
    def ok(self) -> bool:
        return self.control_p99_us <= self.share * self.period_us

    def message(self) -> str:
        head = (f"pre-flight: at {self.rate_hz:g} Hz the control part takes p99 {self.control_p99_us:.0f} us, "
                f"{self.control_p99_us / self.period_us * 100:.0f} % of the {self.period_us:.0f} us period "
                f"(limit {self.share * 100:g} %)")
        if self.ok:
            return head
        stage = self.costliest_stage
        cost = f"; most of it in the {stage} stage (p99 {self.stage_p99_us[stage]:.0f} us)"
        if self.max_rate_hz is None:
            at = "" if self.lowest_rate_p99_us is None else f" (p99 {self.lowest_rate_p99_us:.0f} us there)"
            return f"{head}{cost}; this machine holds no rate down to {RATE_MIN_HZ:g} Hz{at}"
        return f"{head}{cost}; this machine holds --rate {self.max_rate_hz:g}"

    def check(self) -> Preflight:
        """Itself when the rate is held, else PreflightRefused."""
        if not self.ok:
            raise PreflightRefused(self)
        return self

    def as_dict(self) -> dict[str, Any]:
        return {"rate_hz": self.rate_hz, "ok": self.ok, "share": self.share, "ticks": self.ticks,
                "period_us": self.period_us, "control_p50_us": self.control_p50_us,
                "control_p99_us": self.control_p99_us, "stage_p99_us": self.stage_p99_us,
                "costliest_stage": self.costliest_stage, "max_rate_hz": self.max_rate_hz, "wall_s": self.wall_s,
                "lowest_rate_p99_us": self.lowest_rate_p99_us}


def candidate_rates(physics_dt: float | None) -> list[float]:
    """Rates a suggestion may name, highest first: those a physics step divides (the twin's
    ``1 / (n physics_dt)``), else multiples of RATE_STEP_HZ, within RATE_MIN_HZ..RATE_MAX_HZ."""
    if physics_dt is None:
        n = int(RATE_MAX_HZ // RATE_STEP_HZ)
        return [k * RATE_STEP_HZ for k in range(n, 0, -1) if k * RATE_STEP_HZ >= RATE_MIN_HZ]
    out, n = [], max(1, math.ceil(1.0 / (RATE_MAX_HZ * physics_dt) - 1e-9))
    while (r := 1.0 / (n * physics_dt)) >= RATE_MIN_HZ - 1e-9:
        shown = float(f"{r:.6g}")  # what a --rate suggestion prints: its period must still be n steps
        if shown <= RATE_MAX_HZ and abs(1.0 / (shown * physics_dt) - n) <= 1e-9 * n:
            out.append(shown)
        n += 1
    return out


def assess(summary: RunSummary, rate_hz: float, *, share: float = DEFAULT_SHARE,
           candidates: Sequence[float] | None = None, write_scales_with_period: bool = False) -> Preflight:
    """Judge a simulated-time run at ``rate_hz`` (its ``tick_stage_ns``): the control part's p99
    against ``share`` of the period, and the highest of ``candidates`` (default: multiples of
    RATE_STEP_HZ) it would hold. ``write_scales_with_period``: the write stage steps physics for one
    period (the twin), so at another rate it costs in proportion to that rate's period."""
    if not 0 < share <= 1:
        raise ValueError(f"pre-flight share must be in (0, 1], got {share!r}")
    idx = [summary.stages.index(s) for s in CONTROL_STAGES]
    ns = np.asarray(summary.tick_stage_ns)[:, idx].astype(float)
    if not len(ns):
        raise ValueError("pre-flight: the run has no ticks")
    control = ns.sum(axis=1)
    stage_p99 = {s: float(np.percentile(ns[:, i], 99)) * 1e-3 for i, s in enumerate(CONTROL_STAGES)}
    costliest = CONTROL_STAGES[int(np.argmax(ns.mean(axis=0)))]
    w = CONTROL_STAGES.index("write")
    fixed = ns[:, [i for i in range(len(CONTROL_STAGES)) if i != w]].sum(axis=1)
    best, lowest_p99_us = None, math.nan
    for r in sorted(candidates if candidates is not None else candidate_rates(None), reverse=True):
        scale = rate_hz / r if write_scales_with_period else 1.0
        lowest_p99_us = float(np.percentile(fixed + ns[:, w] * scale, 99)) * 1e-3
        if lowest_p99_us <= share * 1e6 / r:
            best = float(r)
            break
    return Preflight(rate_hz=float(rate_hz), share=float(share), ticks=len(ns),
                     control_p99_us=float(np.percentile(control, 99)) * 1e-3,
                     control_p50_us=float(np.percentile(control, 50)) * 1e-3, stage_p99_us=stage_p99,
                     costliest_stage=costliest, max_rate_hz=best, wall_s=summary.wall_s,
                     lowest_rate_p99_us=lowest_p99_us if best is None else None)


def preflight(robot: Robot, policy: Policy, rate_hz: float, *, safety_config: Any = None, seed: int = 0,
              physics_dt: float = 0.001, monitor: bool = True, share: float = DEFAULT_SHARE,
              seconds: float = DEFAULT_SECONDS) -> Preflight:
    """Run ``policy`` on ``robot``'s twin behind its safety layer at ``rate_hz``
    for ``seconds`` of simulated time, nothing recorded, and :func:`assess` it. Nothing outside
    this process moves; call ``.check()`` on the result to refuse a rate the machine cannot hold."""
    from tether.safety import SafetyLayer

    from .loop import ControlLoop
    from .monitor import ViolationMonitor
    from .mujoco_backend import MujocoTwin

    period = 1.0 / rate_hz
    backend = MujocoTwin(robot, physics_dt=physics_dt, control_dt=period, seed=seed)
    layer = SafetyLayer(robot, safety_config, dt=period)
    mon = ViolationMonitor.for_layer(layer) if monitor else None
    # a policy's own budget is the real run's business: here every tick's time is measured
    loop = ControlLoop(backend, policy, layer, rate_hz, monitor=mon, policy_budget_s=1e9, handle_signals=False)
    summary = loop.run(duration_s=seconds)
    return assess(summary, rate_hz, share=share, candidates=candidate_rates(physics_dt),
                  write_scales_with_period=True)
