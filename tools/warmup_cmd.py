"""`tether warmup`: compile the safety kernels (numba, cached on disk) so that the first real run starts at once.

The commands that run the safety layer call :func:`ensure_kernels` first: when most of the kernels
have no usable on-disk cache (a fresh install, or kernels changed since), it says so on stderr
("compiling safety kernels (first run only) ...") and compiles them by running a short fuzz
campaign, which goes through every path of the layer (limits, collision, stops, invalid commands),
then prints the time it took.
"""

from __future__ import annotations

import argparse
import contextlib
import time

from tether.tools.cli import EXIT_OK, emit_json, info

#: commands that build a safety layer (the CLI warms the kernels up before them)
SAFETY_COMMANDS = frozenset({"deploy", "fuzz", "train", "eval", "hil", "can-sim"})
WARMUP_ROBOT, WARMUP_TICKS = "panda", 300


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("warmup", help="compile the safety kernels now (otherwise the first run does, ~1 min)",
                       description="Compile and cache the safety layer's numba kernels, so that the first deploy, "
                                   "fuzz or train starts at once. Prints how long it took.")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def kernels_cached() -> tuple[int, int]:
    """(kernels with an on-disk cache matching their source, kernels) of tether.safety.kernels."""
    from numba.core.registry import CPUDispatcher

    from tether.safety import kernels

    dispatchers = [v for v in vars(kernels).values() if isinstance(v, CPUDispatcher)]
    cached = 0
    for d in dispatchers:
        # numba's cache index, empty when missing or written for another source version; a private
        # API: if it moved, the kernel counts as not cached
        with contextlib.suppress(Exception):
            cached += bool(d._cache._cache_file._load_index())
    return cached, len(dispatchers)


def compile_kernels() -> float:
    """Run every safety-layer path once (a short fuzz campaign on the Panda); returns the seconds it took."""
    from tether.robots import load
    from tether.runtime.fuzz import run_campaign

    t0 = time.perf_counter()
    run_campaign(load(WARMUP_ROBOT), "all", ticks=WARMUP_TICKS, rate_hz=500.0, seed=0)
    return time.perf_counter() - t0


def ensure_kernels() -> float | None:
    """Compile the kernels unless most are cached, saying so on stderr; the seconds it took, or None."""
    cached, total = kernels_cached()
    if 2 * cached >= total:  # a few kernels compile at import (explicit signatures), some serve rare paths
        return None
    info(f"compiling safety kernels (first run only; {total} kernels, about a minute) ...")
    elapsed = compile_kernels()
    info(f"compiled safety kernels in {elapsed:.0f} s (cached for the next runs)")
    return elapsed


def run(args: argparse.Namespace) -> int:
    before, total = kernels_cached()
    t0 = time.perf_counter()
    if not args.json:
        info(f"compiling safety kernels ({before} of {total} cached) ...")
    compile_kernels()
    elapsed = time.perf_counter() - t0
    after, _ = kernels_cached()
    if args.json:
        emit_json({"kernels": total, "cached_before": before, "cached_after": after, "seconds": elapsed})
    else:
        print(f"safety kernels ready: {after} of {total} cached, {elapsed:.1f} s")
    return EXIT_OK
