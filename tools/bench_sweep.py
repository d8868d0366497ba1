"""An N-run ``tether sweep`` (one algorithm, N seeds, short double-pendulum runs) made three ways on this
machine: serially in this process, and on a local Ray instance with each of ``--workers`` (default 1 and 2).

Reports each way's wall time (medians over ``--repeat``; the Ray ones without starting the instance),
the speed-up of every worker count against 1 worker, and Ray's overhead per run: the driver's time from
submitting a run to having its result, minus the run's own wall time in its task (task start, a fresh
worker's imports, result transfer), and the 1-worker sweep's wall time less the serial one's, per run. It
also checks that every way made the same weights.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=8, help="runs in the sweep (seeds 0..N-1; default 8)")
    p.add_argument("--steps", type=int, default=1000, help="env steps per run (default 1000)")
    p.add_argument("--algo", default="td3", help="algorithm of every run (default td3)")
    p.add_argument("--workers", default="1,2", help="local Ray worker counts to time (default 1,2)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (and Ray CPUs) per run (default 1)")
    p.add_argument("--repeat", type=int, default=1, help="make the sweep this many times each way, the ways in "
                                                         "turn; medians are reported (default 1)")


SWEEP = """\
[sweep]
robot = "double_pendulum"
algo = "{algo}"
steps = {steps}
seed = {seeds}
threads = {threads}
hidden = "32,32"
batch_size = 64
learning_starts = 200
eval_every = {steps}
eval_episodes = 2
episode_s = 1.0
"""


def _weights(out: Path, names: list[str]) -> list[bytes]:
    return [(out / n / "policy.safetensors").read_bytes() for n in names]


def run(args: argparse.Namespace) -> dict[str, Any]:
    from tether.tools.cli import CommandError
    from tether.tools.cluster import ray_session
    from tether.tools.sweep import load_sweep, run_sweep

    try:
        workers = [int(w) for w in args.workers.split(",")]
    except ValueError:
        raise CommandError(f"--workers {args.workers!r}: expected comma-separated counts, e.g. 1,2") from None
    if min(args.runs, args.steps, args.threads, args.repeat) < 1 or not workers or min(workers) < 1:
        raise CommandError("--runs, --steps, --threads, --repeat and --workers must be >= 1")
    with tempfile.TemporaryDirectory(prefix="tether-bench-sweep-") as tmp:
        root = Path(tmp)
        path = root / "sweep.toml"
        path.write_text(SWEEP.format(algo=args.algo, steps=args.steps, seeds=list(range(args.runs)),
                                     threads=args.threads))
        specs = load_sweep(path)
        names = [s.name for s in specs]
        serial: list[dict[str, Any]] = []
        on_ray: dict[int, list[dict[str, Any]]] = {w: [] for w in workers}
        reference: list[bytes] | None = None
        identical = True
        for rep in range(args.repeat):  # the ways in turn, so that a change in the machine's load hits each
            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
            t0 = time.perf_counter()
            res = run_sweep(specs, root / f"serial-{rep}")
            serial.append({"wall_s": time.perf_counter() - t0, "load_avg_1m_before": load,
                           "run_wall_s_mean": statistics.fmean(r["wall_s"] for r in res.runs)})
            weights = _weights(root / f"serial-{rep}", names)
            reference = reference or weights
            identical &= weights == reference
            for w in workers:
                load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
                t0 = time.perf_counter()
                with ray_session(None, w * args.threads, what="tether bench sweep") as ray:
                    up_s = time.perf_counter() - t0
                    t1 = time.perf_counter()
                    res = run_sweep(specs, root / f"ray-{w}-{rep}", ray=ray, workers=w)
                    sweep_s = time.perf_counter() - t1
                overhead = [r["driver_wall_s"] - r["wall_s"] for r in res.runs]
                on_ray[w].append({
                    "wall_s": sweep_s, "wall_s_with_start": time.perf_counter() - t0, "ray_start_s": up_s,
                    "load_avg_1m_before": load, "run_wall_s_mean": statistics.fmean(r["wall_s"] for r in res.runs),
                    "overhead_per_run_s": {"mean": statistics.fmean(overhead), "max": max(overhead),
                                           "min": min(overhead)},
                    "failed": len(res.failed)})
                identical &= _weights(root / f"ray-{w}-{rep}", names) == reference

    def median(rows: list[dict[str, Any]], key: str) -> float:
        return statistics.median(r[key] for r in rows)

    result: dict[str, Any] = {
        "runs": args.runs, "steps_per_run": args.steps, "algo": args.algo, "threads_per_run": args.threads,
        "repeat": args.repeat, "identical_weights": identical,
        "serial": {"wall_s": median(serial, "wall_s"), "run_wall_s_mean": median(serial, "run_wall_s_mean"),
                   "each": serial},
        "ray": {str(w): {"wall_s": median(rows, "wall_s"), "ray_start_s": median(rows, "ray_start_s"),
                         "run_wall_s_mean": median(rows, "run_wall_s_mean"),
                         "overhead_per_run_s": {"mean": statistics.median(r["overhead_per_run_s"]["mean"]
                                                                          for r in rows),
                                                "max": max(r["overhead_per_run_s"]["max"] for r in rows)},
                         "each": rows} for w, rows in on_ray.items()},
    }
    base = result["ray"].get("1")
    if base is not None:
        for r in result["ray"].values():
            r["speedup_vs_1_worker"] = base["wall_s"] / r["wall_s"]
        result["overhead_vs_serial_per_run_s"] = (base["wall_s"] - result["serial"]["wall_s"]) / args.runs
    return result


def print_human(r: dict[str, Any]) -> None:
    print(f"{r['runs']} runs of {r['algo'].upper()} ({r['steps_per_run']} steps, {r['threads_per_run']} thread(s) "
          f"each) on {r['machine']['cpus']} CPUs ({r['machine']['cpu_model']}, load {r['machine']['load_avg_1m']:.2f})")
    print(f"serial: {r['serial']['wall_s']:.1f} s")
    for w, x in r["ray"].items():
        sp = f", {x['speedup_vs_1_worker']:.2f}x 1 worker" if "speedup_vs_1_worker" in x else ""
        print(f"Ray, {w} worker(s): {x['wall_s']:.1f} s (+{x['ray_start_s']:.1f} s to start Ray){sp}; "
              f"overhead per run {x['overhead_per_run_s']['mean']:.2f} s (max {x['overhead_per_run_s']['max']:.2f})")
    if "overhead_vs_serial_per_run_s" in r:
        print(f"1 worker vs serial: {r['overhead_vs_serial_per_run_s']:+.2f} s per run")
    print("weights identical in every way" if r["identical_weights"] else "WEIGHTS DIFFER between the ways")
