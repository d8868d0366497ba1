"""The benchmarks run and print the JSON their issues specify (short runs; no timing is asserted)."""

from __future__ import annotations

import json
import subprocess
import sys


def bench(*argv: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "tether.tools.cli", "bench", *argv, "--json"], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_bench_safety_json() -> None:
    d = bench("safety", "--robot", "double_pendulum", "--ticks", "150")
    r = d["robots"]["double_pendulum"]
    for key in ("filter_us", "filter_us_without_collision"):
        assert r[key]["p50"] > 0 and r[key]["p99"] >= r[key]["p50"]
    assert d["fuzz_ticks_per_s"] > 0


def test_bench_loop_json() -> None:
    d = bench("loop", "--seconds", "0.3", "--sim-repeats", "1")
    for mode in ("realtime", "simulated"):
        x = d[mode]
        assert {"p50", "p99", "max"} <= set(x["tick_us"]) and x["tick_us"]["p50"] > 0
        assert 0.0 <= x["overrun_fraction"] <= 1.0 and x["realtime_factor"] > 0
        assert x["stops"] == [] or all("reason" in s for s in x["stops"])
    assert isinstance(d["logging_overhead_fraction"], float)
    assert set(d["goals"]) == {"tick_p99_us", "overrun_fraction", "simulated_realtime_factor",
                               "logging_overhead_fraction"}
