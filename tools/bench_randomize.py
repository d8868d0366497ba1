"""`tether bench randomize`: training steps/s with domain randomisation against nominal training, in one run.

Two SAC trainers (the shipped panda-reach settings: 64x64, shielded, joint_delta, 100 Hz, one update
per env step) on the same task, one on the nominal twin and one drawing a twin per episode from
``--randomize`` (default: every key the training SPEC of panda-reach-dr uses), advanced alternately in
slices of whole episodes after the same random warm-up, so that background load hits both alike.
``ratio`` = randomised steps/s / nominal steps/s (wall clock); ``chunk_ratio_median`` the median of
the adjacent slices' ratios (the robust figure on a shared machine).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

DEFAULT_SPEC = ("mass_scale=0.8:1.2,payload_kg=0:3,friction_scale=0.5:2,extra_friction_nm=0:0.3,damping_scale=0.5:2,"
                "q_noise_std=0:0.001,dq_noise_std=0:0.02,tau_noise_std=0:0.1,latency_ticks=0:2,"
                "armature_scale=0.8:1.2,torque_offset_nm=-0.1:0.1,period_jitter=0:0.1,init_spread_rad=0:0.05")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="panda", help="robot (default panda)")
    p.add_argument("--steps", default="2000", help="timed env steps per trainer (default 2000)")
    p.add_argument("--warmup", default="400", help="random steps first (default 400)")
    p.add_argument("--randomize", default=DEFAULT_SPEC, metavar="SPEC", help="the randomisation (default: all keys)")
    p.add_argument("--threads", default="1", help="torch threads (default 1)")


def run(args: argparse.Namespace) -> dict[str, Any]:
    import torch

    from tether.policies.agents import SAC, SACConfig
    from tether.policies.tasks import TaskConfig, TetherEnv
    from tether.policies.trainer import TrainConfig, Trainer
    from tether.tools.deploy_cmd import number
    from tether.tools.train_cmd import randomization_arg

    steps = number(args.steps, "--steps", integer=True, positive=True)
    warmup = number(args.warmup, "--warmup", integer=True, positive=True)
    threads = number(args.threads, "--threads", integer=True, positive=True, maximum=64)
    randomization = randomization_arg(args.randomize)
    torch.set_num_threads(threads)
    base = TaskConfig(task="reach", action_mode="joint_delta", shielded=True)
    trainers = {}
    for name, rnd in (("nominal", None), ("randomized", randomization)):
        env = TetherEnv(args.robot, config=base.replace(randomization=rnd))
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        cfg = SACConfig(hidden_sizes=(64, 64), gamma=0.95, learning_starts=warmup, batch_size=256)
        agent = SAC(obs_dim, act_dim, env.action_space.low, env.action_space.high, cfg, seed=0)
        trainer = Trainer(env, agent, TrainConfig(seed=0, log_every=0, metrics_every=0))
        trainer.run(warmup)
        trainers[name] = trainer
    chunk = base.episode_steps
    acc = {k: 0.0 for k in trainers}
    ratios = []
    done, k = 0, 0
    while done < steps:
        n = min(chunk, steps - done)
        wall = {}
        order = list(trainers.items())
        for name, tr in order if k % 2 == 0 else order[::-1]:
            t0 = time.perf_counter()
            tr.run(tr.step + n)
            wall[name] = time.perf_counter() - t0
            acc[name] += wall[name]
        ratios.append(wall["nominal"] / wall["randomized"])
        done += n
        k += 1
    sps = {k: steps / v for k, v in acc.items()}
    return {"robot": args.robot, "steps": steps, "warmup": warmup, "threads": threads, "randomize": args.randomize,
            "steps_per_s": sps, "ratio": sps["randomized"] / sps["nominal"],
            "chunk_ratio_median": statistics.median(ratios), "cost_fraction": 1.0 - sps["randomized"] / sps["nominal"]}


def print_human(result: dict[str, Any]) -> None:
    sps = result["steps_per_s"]
    print(f"training steps/s on {result['robot']}: nominal {sps['nominal']:.0f}, randomised {sps['randomized']:.0f} "
          f"(ratio {result['ratio']:.3f}, slice median {result['chunk_ratio_median']:.3f}; load "
          f"{result['machine']['load_avg_1m']:.1f})")
