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


def evaluate_policy(env: TetherEnv, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int = 0,
                    ) -> dict[str, Any]:
    """Run ``episodes`` deterministic episodes; returns the ``tether eval`` numbers (see the module doc).

    Keys: ``success_rate``, ``mean_return``, ``std_return``, ``interventions_per_episode``,
    ``stops_per_episode``, ``failures``, ``mean_length``, ``mean_final_distance_m``, ``episodes``,
    ``shielded``, ``wall_s``.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    returns, lengths, successes, interventions, stops, dists = [], [], [], [], [], []
    failures = 0
    counted = env.config.shielded or env.monitor_safety
    t0 = time.perf_counter()
    for k in range(episodes):
        obs, info = env.reset(seed=seed + k)
        total, n, done = 0.0, 0, False
        while not done:
            obs, r, term, trunc, info = env.step(act(obs))
            total += float(r)
            n += 1
            done = term or trunc
        st = env.episode_stats
        returns.append(total)
        lengths.append(n)
        successes.append(bool(info["is_success"]))
        dists.append(float(info["distance"]))
        interventions.append(st["interventions"] if env.config.shielded else st["would_intervene"])
        stops.append(st["stops"])
        failures += st["failure"] is not None
    return {
        "success_rate": float(np.mean(successes)),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "interventions_per_episode": float(np.mean(interventions)) if counted else None,
        "stops_per_episode": float(np.mean(stops)) if counted else None,
        "failures": int(failures),
        "mean_length": float(np.mean(lengths)),
        "mean_final_distance_m": float(np.mean(dists)),
        "episodes": int(episodes),
        "shielded": bool(env.config.shielded),
        "wall_s": time.perf_counter() - t0,
    }
