"""Training benchmarks: (a) update throughput of tether's TD3 / SAC against Stable-Baselines3's,
(b) HalfCheetah-v5 learning against SB3 at equal steps, (c) Panda reach: env steps and wall-clock
minutes until a 95 % evaluation success rate. All in one run on this machine; medians over ``--seeds``.

(b) at its default 100k steps takes hours on 2 cores: it is run by hand (``--parts halfcheetah``), not
in CI; ``--quick`` runs a tiny version of every part as a smoke test (numbers meaningless).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from typing import Any

#: the Panda reach run measured by (c): the configuration of the shipped pretrained policy (shielded)
PANDA_REACH = {"algo": "sac", "action_mode": "joint_delta", "hidden": (64, 64), "learning_starts": 2000,
               "gamma": 0.95, "eval_every": 5000, "eval_episodes": 30, "max_steps": 150_000}
PARTS = ("throughput", "halfcheetah", "panda_reach")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="tiny version of every part (a smoke test)")
    p.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {', '.join(PARTS)}")
    p.add_argument("--seeds", type=int, default=1, help="seeds for (b) and (c); medians are reported (default 1)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--throughput-steps", type=int, default=3000, help="timed steps per algorithm for (a)")
    p.add_argument("--halfcheetah-steps", type=int, default=100_000, help="env steps for (b) (default 100000)")
    p.add_argument("--panda-max-steps", type=int, default=PANDA_REACH["max_steps"],
                   help="give up (c) after this many env steps")


def _parts(value: str) -> list[str]:
    from tether.tools.cli import CommandError

    parts = [x.strip() for x in value.split(",") if x.strip()]
    bad = [x for x in parts if x not in PARTS]
    if bad or not parts:
        raise CommandError(f"--parts {value!r}: choose from {', '.join(PARTS)}")
    return parts


def panda_reach_to_95(seed: int, max_steps: int, threads: int, device: str, quick: bool = False) -> dict[str, Any]:
    """Train the shipped configuration (shielded SAC, joint_delta, 64x64) until an evaluation (30 episodes)
    reaches 95 % success; steps and wall-clock minutes (evaluations included) at that point."""
    from tether.policies.tasks import TaskConfig
    from tether.policies.training import RunConfig, train_run

    c = PANDA_REACH
    agent = {"hidden_sizes": list(c["hidden"]), "gamma": c["gamma"],
             "learning_starts": 200 if quick else c["learning_starts"]}
    cfg = RunConfig(robot="panda", task=TaskConfig(task="reach", action_mode=c["action_mode"], shielded=True),
                    algo=c["algo"], steps=max_steps, seed=seed, device=device, agent=agent,
                    eval_every=250 if quick else c["eval_every"], eval_episodes=2 if quick else c["eval_episodes"],
                    stop_success=0.95, threads=threads)
    with tempfile.TemporaryDirectory(prefix="tether-bench-reach-") as d:
        t0 = time.perf_counter()
        s = train_run(cfg, d)
        wall = time.perf_counter() - t0
    ev = s["last_eval"] or {}
    reached = ev.get("success_rate") is not None and ev["success_rate"] >= 0.95
    return {"seed": seed, "reached": reached, "steps": s["steps"] if reached else None,
            "minutes": (ev["wall_s"] / 60 if reached else None), "final_success": ev.get("success_rate"),
            "wall_minutes": wall / 60}


def run(args: argparse.Namespace) -> dict[str, Any]:
    from tether.policies.bench_train import learning_vs_sb3, throughput_vs_sb3

    parts = _parts(args.parts)
    seeds = list(range(max(1, args.seeds)))
    out: dict[str, Any] = {"quick": bool(args.quick), "threads": args.threads, "device": args.device}
    t_all = time.perf_counter()
    if "throughput" in parts:
        steps, warmup = (200, 300) if args.quick else (args.throughput_steps, 1000)
        tp = throughput_vs_sb3("Pendulum-v1", steps=steps, warmup=warmup, threads=args.threads, device=args.device)
        out["throughput_ratio_vs_sb3"] = tp["throughput_ratio_vs_sb3"]
        out["throughput"] = tp
    if "halfcheetah" in parts:
        steps = 1500 if args.quick else args.halfcheetah_steps
        lv = learning_vs_sb3("HalfCheetah-v5", steps=steps, seeds=seeds, learning_starts=1000 if args.quick else 10_000,
                             eval_episodes=1 if args.quick else 10, threads=args.threads, device=args.device)
        out["halfcheetah"] = {a: {"tether": lv[a]["tether"], "sb3": lv[a]["sb3"], "steps": steps,
                                  "tether_returns": lv[a]["tether_returns"], "sb3_returns": lv[a]["sb3_returns"],
                                  "tether_minutes": lv[a]["tether_minutes"], "sb3_minutes": lv[a]["sb3_minutes"]}
                              for a in ("td3", "sac")}
        out["halfcheetah"]["seeds"] = len(seeds)
    if "panda_reach" in parts:
        max_steps = 600 if args.quick else args.panda_max_steps
        runs = [panda_reach_to_95(s, max_steps, args.threads, args.device, args.quick) for s in seeds]
        ok = [r for r in runs if r["reached"]]
        out["panda_reach"] = {
            "steps_to_95": statistics.median([r["steps"] for r in ok]) if len(ok) == len(runs) else None,
            "minutes_to_95": statistics.median([r["minutes"] for r in ok]) if len(ok) == len(runs) else None,
            "seeds": len(runs), "reached": len(ok), "runs": runs, "config": {**PANDA_REACH, "shielded": True},
        }
    out["wall_minutes"] = (time.perf_counter() - t_all) / 60
    return out


def _gemm_why(tp: dict[str, Any]) -> str:
    c = tp.get("gemm_choice", {})
    m = c.get("measured_us")
    figures = ", ".join(f"{k[:-3]} {v:.0f} us" for k, v in m.items()) if m else ""
    return f"{c.get('source', '?')}" + (f": {figures} per 256-wide layer pass" if figures else "")


def print_human(r: dict[str, Any]) -> None:
    if "throughput_ratio_vs_sb3" in r:
        tp = r["throughput_ratio_vs_sb3"]
        print("throughput vs SB3 (env steps/s with one update per step, same hyperparameters): "
              + ", ".join(f"{a.upper()} {v:.2f}x" for a, v in tp.items())
              + f"  (goal >= 1.5x; tether's GEMM: {r['throughput']['gemm']}, {_gemm_why(r['throughput'])})")
    if "halfcheetah" in r:
        hc = r["halfcheetah"]
        for a in ("td3", "sac"):
            print(f"HalfCheetah-v5 {a.upper()} at {hc[a]['steps']} steps: tether {hc[a]['tether']:.0f}, "
                  f"SB3 {hc[a]['sb3']:.0f} (median of {hc['seeds']} seed(s))")
    if "panda_reach" in r:
        pr = r["panda_reach"]
        if pr["steps_to_95"] is None:
            print(f"Panda reach: 95 % success not reached by every seed ({pr['reached']}/{pr['seeds']})")
        else:
            print(f"Panda reach to 95 % success: {pr['steps_to_95']:.0f} steps, {pr['minutes_to_95']:.1f} min "
                  f"(median of {pr['seeds']} seed(s); goal <= 20 min)")
    print(f"total {r['wall_minutes']:.1f} min" + ("  (--quick: numbers are meaningless)" if r["quick"] else ""))
