"""A fuzz campaign as a Rerun recording (``tether fuzz --log``): the same entities as a deploy run,
in the fuzz layout, with an event at each episode's start naming its attack and one per stop.

:func:`fuzz_recorder` returns the Recorder and the ``on_tick`` callback that
:func:`tether.runtime.fuzz.run_campaign` calls after every ``filter``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tether.robots import Robot

from .recorder import Recorder
from .tick import _MODE_TO_STOP_STATE

#: the one stage a campaign times: the layer's filter call
FUZZ_STAGES: tuple[str, ...] = ("safety",)
EPISODE_PREFIX = "episode"


def fuzz_recorder(robot: Robot, path: str | Path, *, rate_hz: float, attack: str, seed: int,
                  constraint_names: tuple[str, ...] | list[str],
                  collision_distances: dict[str, float] | None = None) -> tuple[Recorder, Callable[..., None]]:
    """The Recorder of a campaign and its per-tick callback (see :func:`tether.runtime.fuzz.run_campaign`);
    ``constraint_names``: the campaign's safety layer's."""
    names = list(constraint_names)
    index = {c: i for i, c in enumerate(names)}
    run_info = {"kind": "fuzz", "policy": f"fuzz:{attack}", "attack": attack, "seed": seed, "backend": "mujoco",
                **(collision_distances or {})}
    rec = Recorder(robot, rate_hz=rate_hz, constraint_names=names, path=path, run_info=run_info, stages=FUZZ_STAGES)
    nv = robot.nv
    nan_v = np.full(nv, math.nan)
    state: dict[str, Any] = {"episode": 0, "stop": None}

    def on_tick(tick: int, now: float, q: np.ndarray, dq: np.ndarray, cmd: object, out: Any, attack_kind: str,
                episode: int, filter_ns: int) -> None:
        rep = out.report
        if episode != state["episode"]:  # each episode starts a fresh layer from a new random state
            state["episode"], state["stop"] = episode, None
            rec.event(tick, now, "INFO", f"{EPISODE_PREFIX} {episode}: attack {attack_kind}")
        if rep.stop is not None and rep.stop is not state["stop"]:
            st = rep.stop
            rec.stop_event(tick, now, st.category, st.reason, cause=st.cause)
        state["stop"] = rep.stop
        tau_cmd = cmd if isinstance(cmd, np.ndarray) and cmd.shape == (nv,) and cmd.dtype.kind == "f" else nan_v
        mask = None
        if rep.active:
            mask = np.zeros(len(names), dtype=bool)
            for a in rep.active:
                i = index.get(a)
                if i is not None:
                    mask[i] = True
        dist = rep.nearest_distance if math.isfinite(rep.nearest_distance) else None
        rec.append(tick, now, robot.joint_positions(q), dq, np.asarray(tau_cmd, dtype=np.float64), out.tau, mask,
                   rep.intervention, rep.nearest_pair, dist, (filter_ns * 1e-3,),
                   _MODE_TO_STOP_STATE.get(rep.mode, rep.mode))

    return rec, on_tick
