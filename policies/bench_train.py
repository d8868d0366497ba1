"""Training benchmarks against Stable-Baselines3 (a benchmark, not a test).

* :func:`throughput_vs_sb3`: env steps per second with one gradient update per env step (256x256
  networks, batch 256), tether's TD3 / SAC against SB3's TD3 / SAC with the same hyperparameters on the
  same env, in this process, interleaved in 100-step slices so that background load on a shared
  machine hits both alike. Only the steps after the random warm-up are timed.
* :func:`learning_vs_sb3`: final deterministic evaluation return of both after the same number of
  env steps (HalfCheetah-v5 needs gymnasium's MuJoCo extra: ``mujoco`` and ``imageio``).

``python -m tether.policies.bench_train [--steps N] [--warmup N] [--threads N] [--halfcheetah STEPS]``
prints the JSON. The ``tether bench train`` command of ``tools/`` is expected to call these functions.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from .agents import SAC, TD3, SACConfig, TD3Config, gemm
from .agents.base import OffPolicyAgent
from .evaluation import evaluate_policy
from .trainer import TrainConfig, Trainer

__all__ = ["learning_vs_sb3", "throughput_vs_sb3"]

#: the shared hyperparameters (CleanRL / SB3 MuJoCo settings)
COMMON: dict[str, Any] = {"hidden": 256, "batch_size": 256, "buffer_size": 1_000_000, "lr": 3e-4, "tau": 0.005,
                          "gamma": 0.99}  # fmt: skip


def _make_env(env_id: str) -> gym.Env:
    try:
        return gym.make(env_id)
    except ModuleNotFoundError as e:  # gymnasium's MuJoCo envs import imageio for rendering
        raise RuntimeError(
            f"{env_id} needs gymnasium's MuJoCo extra ({e.name} is missing): pip install 'gymnasium[mujoco]'"
        ) from e


def _tether_agent(algo: str, env: gym.Env, learning_starts: int, seed: int, device: str) -> OffPolicyAgent:
    h = (COMMON["hidden"], COMMON["hidden"])
    base = dict(
        hidden_sizes=h,
        gamma=COMMON["gamma"],
        tau=COMMON["tau"],
        actor_lr=COMMON["lr"],
        critic_lr=COMMON["lr"],
        batch_size=COMMON["batch_size"],
        buffer_size=COMMON["buffer_size"],
        learning_starts=learning_starts,
    )
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    if algo == "td3":
        cfg = TD3Config(**base, policy_delay=2, target_noise=0.2, target_noise_clip=0.5, exploration_noise=0.1)
        return TD3(obs_dim, act_dim, low, high, cfg, device=device, seed=seed)
    # SB3's SAC schedule: every step, one lr for all, alpha from 1.0 toward -dim(A)
    cfg = SACConfig(**base, alpha_lr=COMMON["lr"], policy_delay=1, target_update_interval=1, init_alpha=1.0)
    return SAC(obs_dim, act_dim, low, high, cfg, device=device, seed=seed)


def _sb3_model(algo: str, env: gym.Env, learning_starts: int, seed: int, device: str) -> Any:
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3 import TD3 as SB3TD3
    from stable_baselines3.common.noise import NormalActionNoise

    kw = dict(
        learning_rate=COMMON["lr"],
        buffer_size=COMMON["buffer_size"],
        learning_starts=learning_starts,
        batch_size=COMMON["batch_size"],
        tau=COMMON["tau"],
        gamma=COMMON["gamma"],
        train_freq=1,
        gradient_steps=1,
        policy_kwargs=dict(net_arch=[COMMON["hidden"], COMMON["hidden"]]),
        seed=seed,
        device=device,
        verbose=0,
    )
    if algo == "td3":
        n = env.action_space.shape[0]
        # SB3 acts in [-1, 1]: sigma 0.1 there is 0.1 of the half-range, as tether's exploration_noise
        noise = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
        return SB3TD3(
            "MlpPolicy", env, action_noise=noise, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5, **kw
        )
    return SB3SAC("MlpPolicy", env, ent_coef="auto", target_entropy="auto", **kw)


def _interleaved(
    algo: str, env_id: str, steps: int, warmup: int, seed: int, device: str, chunk: int
) -> dict[str, dict[str, float]]:
    """Advance a tether trainer and an SB3 model alternately by ``chunk`` env steps, timing each.

    Interleaving exposes both to the same background load (this machine is shared): a burst of
    someone else's work slows a 100-step chunk of each, not one whole run. Returns wall and process
    CPU seconds per implementation for the ``steps`` timed steps (after ``warmup`` random ones).
    """
    env = _make_env(env_id)
    agent = _tether_agent(algo, env, warmup, seed, device)
    trainer = Trainer(env, agent, TrainConfig(seed=seed, log_every=0, metrics_every=0))
    trainer.run(warmup)  # random actions, no updates yet
    model = _sb3_model(algo, _make_env(env_id), warmup, seed, device)
    model.learn(total_timesteps=warmup)

    def run_tether(n: int) -> None:
        trainer.run(trainer.step + n)

    def run_sb3(n: int) -> None:
        model.learn(total_timesteps=n, reset_num_timesteps=False)

    acc: dict[str, Any] = {"tether": {"wall_s": 0.0, "cpu_s": 0.0}, "sb3": {"wall_s": 0.0, "cpu_s": 0.0}}
    chunk_ratios = []
    done = 0
    k = 0
    while done < steps:
        n = min(chunk, steps - done)
        order = (("tether", run_tether), ("sb3", run_sb3))
        wall = {}
        for name, fn in order if k % 2 == 0 else order[::-1]:  # alternate who goes first
            w0, c0 = time.perf_counter(), time.process_time()
            fn(n)
            if device == "cuda":
                torch.cuda.synchronize()
            wall[name] = time.perf_counter() - w0
            acc[name]["wall_s"] += wall[name]
            acc[name]["cpu_s"] += time.process_time() - c0
        chunk_ratios.append(wall["sb3"] / wall["tether"])
        done += n
        k += 1
    assert trainer.step == warmup + steps and model.num_timesteps == warmup + steps
    acc["chunk_ratio_median"] = statistics.median(chunk_ratios)
    return acc


def throughput_vs_sb3(
    env_id: str = "Pendulum-v1",
    steps: int = 3000,
    warmup: int = 1000,
    seed: int = 0,
    threads: int | None = 2,
    device: str = "cpu",
    algos: Sequence[str] = ("td3", "sac"),
    chunk: int = 100,
) -> dict[str, Any]:
    """Env steps/s with one update per env step after ``warmup`` random steps, tether vs SB3.

    Both run in this process, interleaved in ``chunk``-step slices (see :func:`_interleaved`).
    ``threads`` sets ``torch.set_num_threads`` for both. Returns::

        {"throughput_ratio_vs_sb3": {algo: tether steps/s / SB3 steps/s (wall clock)},
         "cpu_ratio_vs_sb3": {algo: the same on process CPU time},
         "chunk_ratio_median": {algo: median over the adjacent chunk pairs of SB3 time / tether time},
         "tether": {algo: steps/s}, "sb3": {algo: steps/s}, "env_id", "steps", "warmup", "threads", ...}

    On a shared machine: with one thread the CPU-time ratio is insensitive to other processes; with
    more, OpenMP threads stall when another process takes a core (slowdowns of 10x and more for a few
    seconds), and the chunk median is the robust figure; on a quiet machine the three agree.
    """
    if threads:
        torch.set_num_threads(threads)
    out: dict[str, Any] = {
        "env_id": env_id,
        "steps": steps,
        "warmup": warmup,
        "threads": torch.get_num_threads(),
        "device": device,
        "gemm": gemm.backend(),  # tether's float32 CPU GEMM (SB3 runs torch's own: MKL)
        "gemm_choice": gemm.choice(),  # what was measured on this machine and why it was chosen
        "tether": {},
        "sb3": {},
        "throughput_ratio_vs_sb3": {},
        "cpu_ratio_vs_sb3": {},
        "chunk_ratio_median": {},
    }
    for algo in algos:
        acc = _interleaved(algo, env_id, steps, warmup, seed, device, chunk)
        out["tether"][algo] = steps / acc["tether"]["wall_s"]
        out["sb3"][algo] = steps / acc["sb3"]["wall_s"]
        out["throughput_ratio_vs_sb3"][algo] = acc["sb3"]["wall_s"] / acc["tether"]["wall_s"]
        out["cpu_ratio_vs_sb3"][algo] = acc["sb3"]["cpu_s"] / acc["tether"]["cpu_s"]
        out["chunk_ratio_median"][algo] = acc["chunk_ratio_median"]
    return out


def _deterministic(agent: Any) -> Any:
    """A tether agent's deterministic action, as evaluate_policy takes it."""
    return lambda obs: agent.act(obs, deterministic=True)


def _sb3_deterministic(model: Any) -> Any:
    """An SB3 model's deterministic action, as evaluate_policy takes it."""
    return lambda obs: model.predict(obs, deterministic=True)[0]


def learning_vs_sb3(
    env_id: str = "HalfCheetah-v5",
    steps: int = 100_000,
    seeds: Sequence[int] = (0,),
    algos: Sequence[str] = ("td3", "sac"),
    learning_starts: int = 10_000,
    eval_episodes: int = 10,
    threads: int | None = 2,
    device: str = "cpu",
) -> dict[str, Any]:
    """Deterministic eval return after ``steps`` env steps, tether vs SB3, same hyperparameters.

    Returns ``{algo: {"tether": median return, "sb3": median return, "tether_returns": [...],
    "sb3_returns": [...], "tether_minutes": [...], "sb3_minutes": [...]}, "steps", "seeds", ...}``.
    Both are evaluated on the same episodes (reset seeds ``10**6 + k``).
    """
    if threads:
        torch.set_num_threads(threads)
    out: dict[str, Any] = {"env_id": env_id, "steps": steps, "seeds": list(seeds), "learning_starts": learning_starts,
                           "gemm": gemm.backend()}
    for algo in algos:
        res: dict[str, list[float]] = {"tether_returns": [], "sb3_returns": [], "tether_minutes": [], "sb3_minutes": []}
        for seed in seeds:
            env, eval_env = _make_env(env_id), _make_env(env_id)
            agent = _tether_agent(algo, env, learning_starts, seed, device)
            t0 = time.perf_counter()
            Trainer(env, agent, TrainConfig(seed=seed, log_every=0)).run(steps)
            res["tether_minutes"].append((time.perf_counter() - t0) / 60)
            res["tether_returns"].append(evaluate_policy(eval_env, _deterministic(agent), eval_episodes)["mean_return"])

            env, eval_env = _make_env(env_id), _make_env(env_id)
            model = _sb3_model(algo, env, learning_starts, seed, device)
            t0 = time.perf_counter()
            model.learn(total_timesteps=steps)
            res["sb3_minutes"].append((time.perf_counter() - t0) / 60)
            sb3_eval = evaluate_policy(eval_env, _sb3_deterministic(model), eval_episodes)
            res["sb3_returns"].append(sb3_eval["mean_return"])
        out[algo] = {
            "tether": statistics.median(res["tether_returns"]),
            "sb3": statistics.median(res["sb3_returns"]),
            **res,
        }
    return out


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--halfcheetah", type=int, default=0, help="also run learning_vs_sb3 for this many steps")
    a = p.parse_args(argv)
    result: dict[str, Any] = {
        "throughput": throughput_vs_sb3(a.env, a.steps, a.warmup, threads=a.threads, device=a.device)
    }
    result["throughput_ratio_vs_sb3"] = result["throughput"]["throughput_ratio_vs_sb3"]
    if a.halfcheetah:
        result["halfcheetah"] = learning_vs_sb3(steps=a.halfcheetah, threads=a.threads, device=a.device)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
