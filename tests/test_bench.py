"""The benchmarks run and print the JSON their issues specify (short runs; no timing is asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest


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
    b = r["baseline"]  # the direct CBF-QP prototype on the same states, same run
    assert b["prototype_us"]["calls"] == b["filter_us"]["calls"] > 0
    assert b["speedup_p50"] == b["prototype_us"]["p50"] / b["filter_us"]["p50"]
    o = r["observer"]  # the layer with and without its observer on the same states
    assert o["filter_us"]["calls"] == o["filter_us_without_observer"]["calls"] > 0
    assert o["cost_p50"] == o["filter_us"]["p50"] / o["filter_us_without_observer"]["p50"] - 1.0
    m = d["machine"]  # every benchmark says where it ran
    assert m["cpus"] >= 1 and isinstance(m["cpu_model"], str) and m["cpu_model"] and m["python"]
    if sys.platform.startswith("linux"):
        assert m["cpu_vendor"] and m["cpu_family"] is not None


def test_bench_train_throughput_json() -> None:
    """Issue 5's throughput part: both algorithms against SB3, interleaved; the JSON names the GEMM
    tether ran on (its figures depend on it: see policies/agents/gemm.py)."""
    from tether.policies.agents import gemm

    d = bench("train", "--quick", "--parts", "throughput", "--threads", "1")
    tp = d["throughput"]
    assert tp["steps"] == 200 and tp["threads"] == 1
    c = tp["gemm_choice"]  # what was measured (at 1 thread) and chosen (auto), or who chose (TETHER_GEMM)
    assert c["backend"] == tp["gemm"] and c["source"] in ("measured", "cache", "TETHER_GEMM", "set_backend")
    if c["requested"] == "auto":
        assert c["backend"] == gemm._pick(c["measured_us"])
    for algo in ("td3", "sac"):
        assert d["throughput_ratio_vs_sb3"][algo] == tp["throughput_ratio_vs_sb3"][algo] > 0
        assert tp["tether"][algo] > 0 and tp["sb3"][algo] > 0 and tp["chunk_ratio_median"][algo] > 0


def test_the_benchmark_baseline_filters_within_the_box_and_the_rate_bound() -> None:
    from tether.robots import load
    from tether.tools.cbf_prototype import DirectCbfQp

    robot = load("panda")
    proto = DirectCbfQp(robot, dt=0.001)
    tau_max = robot.limits.tau_max
    q, dq = robot.home.copy(), np.zeros(robot.nv)
    tau0 = proto.filter(q, dq, robot.gravity(q))
    np.testing.assert_allclose(tau0, robot.gravity(q), atol=1e-6)  # gravity compensation at rest: untouched
    tau1 = proto.filter(q, dq, 10.0 * tau_max)
    assert np.all(np.abs(tau1) <= tau_max + 1e-9)
    assert np.all(np.abs(tau1 - tau0) <= proto.rate_max * 0.001 + 1e-9)


def test_bench_loop_json() -> None:
    d = bench("loop", "--seconds", "0.3", "--sim-repeats", "2")
    for mode in ("realtime", "simulated"):
        x = d[mode]
        assert {"p50", "p99", "max"} <= set(x["tick_us"]) and x["tick_us"]["p50"] > 0
        assert 0.0 <= x["overrun_fraction"] <= 1.0 and x["realtime_factor"] > 0
        assert x["stops"] == [] or all("reason" in s for s in x["stops"])
    assert isinstance(d["logging_overhead_fraction"], float)
    # the median of the adjacent pairs' ratios, each pair from one run with and one without logging
    on, off = d["simulated"]["realtime_factor_runs"], d["simulated"]["without_logging"]["realtime_factor_runs"]
    pairs = [1.0 - a / b for a, b in zip(on, off, strict=True)]
    assert d["logging_overhead_fraction_runs"] == pytest.approx(pairs)
    assert d["logging_overhead_fraction"] == pytest.approx(float(np.median(pairs)))
    assert set(d["goals"]) == {"tick_p99_us", "overrun_fraction", "simulated_realtime_factor",
                               "logging_overhead_fraction", "tick_over_floor_p50", "tick_over_floor_p99"}
    # the floor's parts, measured in the same run; the tick over it; the control / bookkeeping split
    for mode in ("realtime", "simulated"):
        x = d[mode]
        f = x["floor"]
        assert set(f["parts_us"]) == {"physics", "pinocchio", "policy", "qp"} and f["ticks"] > 0
        assert all(f["parts_us"][p]["p50"] > 0 for p in ("physics", "pinocchio", "policy"))
        assert 0.0 <= f["active_fraction"] <= 1.0
        for p in ("p50", "p99"):
            assert x["tick_over_floor"][p] == pytest.approx(x["tick_us"][p] / f["floor_us"][p])
            assert x["control_over_floor"][p] == pytest.approx(x["control_us"][p] / f["floor_us"][p])
        assert x["control_us"]["p50"] <= x["tick_us"]["p50"] and x["bookkeeping_us"]["p50"] >= 0.0
    # the empty-tick loop on the same clock, next to the real-time runs, spinning for their median tick
    b = d["realtime"]["machine_baseline"]
    assert b["busy_us"] == pytest.approx(d["realtime"]["without_logging"]["tick_us"]["p50"])
    assert b["ticks"] > 0 and 0.0 <= b["overrun_fraction"] <= 1.0
    assert b["overruns"] == round(b["overrun_fraction"] * b["ticks"])
    assert b["wake_late_us"]["p50"] >= 0.0 and b["wake_late_us"]["max"] >= b["wake_late_us"]["p99"]
    assert d["goals"]["overrun_fraction"]["machine_baseline"] == b["overrun_fraction"]


def test_machine_baseline_counts_every_tick_that_outlasts_its_period() -> None:
    from tether.tools.bench_loop import machine_baseline

    late = machine_baseline(1000.0, 0.05, busy_s=1.5e-3)  # each tick spins 1.5 periods: all overrun
    assert late["ticks"] > 0 and late["overruns"] == late["ticks"] and late["overrun_fraction"] == 1.0
    assert late["skipped_periods"] >= late["ticks"]  # each skips at least one whole period
    assert late["ticks"] <= 0.05 * 1000 / 2 + 1  # two periods per tick at least: no catch-up burst
