"""`tether bench ...`: benchmarks that print JSON and compare against a baseline in the same run.

Each benchmark lives in its own module ``tether.tools.bench_<name>`` with ``add_arguments(parser)``
and ``run(args) -> dict``. Timings are measured, never asserted in tests. Every result carries
``machine`` (:func:`machine_info`): figures from different CPUs are not comparable (the same code
runs a TD3 update ~1.3x faster on one 2-core VM than on another), so each says where it was taken.
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
from pathlib import Path
from typing import Any

from tether.tools.cli import EXIT_OK, emit_json

BENCHMARKS = {
    "safety": "time SafetyLayer.filter over states from a fuzz run, per robot",
    "loop": "control loop in real and simulated time, with and without logging",
    "train": "TD3/SAC update throughput and learning against Stable-Baselines3",
    "can": "CAN cycle (send all, collect all) on the virtual bus at 500 Hz and 1 kHz",
    "sweep": "an N-run training sweep serially and on a local Ray instance with 1 and 2 workers",
    "randomize": "training steps/s with domain randomisation against nominal training, interleaved",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks (JSON, ratios against a same-run baseline)",
                       description="Benchmarks. Each prints one JSON object with --json.")
    bs = p.add_subparsers(dest="bench", metavar="BENCHMARK", required=True)
    for name, help_text in BENCHMARKS.items():
        try:
            mod = importlib.import_module(f"tether.tools.bench_{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"tether.tools.bench_{name}":
                continue
            raise
        bp = bs.add_parser(name, help=help_text, description=mod.__doc__)
        bp.add_argument("--json", action="store_true", help="print one JSON object")
        mod.add_arguments(bp)
        bp.set_defaults(func=_runner(mod))


def _cpu_fields() -> dict[str, str]:
    """The first CPU's ``/proc/cpuinfo`` fields (Linux; empty elsewhere)."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if not line.strip():
                break
            key, _, value = line.partition(":")
            fields[key.strip()] = value.strip()
    except OSError:
        pass
    return fields


def machine_info() -> dict[str, Any]:
    """Where a benchmark ran: CPU count, model, vendor and family/model numbers (a VM may show only
    "AMD EPYC" as the model: the family tells Zen 4 (25) from Zen 5 (26)), the 1-minute load when it
    ended, Python, OS."""
    cpu = _cpu_fields()
    return {"cpus": os.cpu_count(), "cpu_model": cpu.get("model name") or platform.processor() or platform.machine(),
            "cpu_vendor": cpu.get("vendor_id"), "cpu_family": cpu.get("cpu family"),
            "cpu_model_number": cpu.get("model"),
            "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "python": platform.python_version(), "platform": platform.platform()}


def _runner(mod):
    def run(args: argparse.Namespace) -> int:
        result = mod.run(args)
        result["machine"] = machine_info()  # every benchmark's, here (print_human reads it too)
        if args.json:
            emit_json(result)
        else:
            mod.print_human(result) if hasattr(mod, "print_human") else emit_json(result)
        return EXIT_OK

    return run
