"""Deterministic evaluation on a task env, with the safety layer's view: what ``tether eval`` reports.

``evaluate_policy(env, act, episodes, seed)`` resets episode ``k`` with ``seed + k`` and runs ``act``
(observation -> action in [-1, 1]^n, no exploration) until the episode ends. Interventions per episode
are the ticks at which the safety layer changed the command: applied ones when the env is shielded,
would-be ones when it runs the layer as a monitor (``TetherEnv(monitor_safety=True)``), else None.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .tasks import TetherEnv

__all__ = ["evaluate_policy"]


def evaluate_policy(env: Any, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int = 0,
                    max_steps: int = 1_000_000) -> dict[str, Any]:
    """Run ``episodes`` deterministic episodes (reset seeds ``seed + k``, at most ``max_steps`` steps
    each); returns the ``tether eval`` numbers (see the module doc) on a task env, the generic ones
    on any gymnasium env.

    Keys: ``success_rate`` (from ``info["is_success"]`` at the last step; None where the env never
    reports it), ``mean_return``, ``std_return``, ``returns``, ``lengths``, ``mean_length``,
    ``episodes``, ``wall_s``; on a :class:`TetherEnv` also ``interventions_per_episode``,
    ``stops_per_episode``, ``failures``, ``mean_final_distance_m`` and ``shielded``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    task = env.unwrapped if isinstance(getattr(env, "unwrapped", None), TetherEnv) else None
    returns, lengths, successes, interventions, stops, dists = [], [], [], [], [], []
    failures = 0
    t0 = time.perf_counter()
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        total, n, done = 0.0, 0, False
        while not done and n < max_steps:
            obs, r, term, trunc, info = env.step(act(obs))
            total += float(r)
            n += 1
            done = term or trunc
        returns.append(total)
        lengths.append(n)
        successes.append(info.get("is_success"))
        if task is not None:
            st = task.episode_stats
            dists.append(float(info["distance"]))
            interventions.append(st["interventions"] if task.config.shielded else st["would_intervene"])
            stops.append(st["stops"])
            failures += st["failure"] is not None
    reported = [bool(s) for s in successes if s is not None]
    out: dict[str, Any] = {
        "success_rate": float(np.mean(reported)) if reported else None,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "returns": returns,
        "lengths": lengths,
        "mean_length": float(np.mean(lengths)),
        "episodes": int(episodes),
    }
    if task is not None:
        counted = task.config.shielded or task.monitor_safety
        out.update({
            "interventions_per_episode": float(np.mean(interventions)) if counted else None,
            "stops_per_episode": float(np.mean(stops)) if counted else None,
            "failures": int(failures),
            "mean_final_distance_m": float(np.mean(dists)),
            "shielded": bool(task.config.shielded),
        })
    out["wall_s"] = time.perf_counter() - t0
    return out
