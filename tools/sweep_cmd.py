"""`tether sweep`: a grid of `tether train` runs on Ray (a local instance on 127.0.0.1, or a cluster), or serially.

See :mod:`tether.tools.sweep` for the sweep file and what is written where.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import tomllib
from pathlib import Path
from typing import Any

from tether.tools.cli import EXIT_FAILED, EXIT_OK, CommandError, emit_json, info


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="run a grid of `tether train` runs on Ray (local by default) or serially",
        description="Train every run of a sweep file's grid: each run is one Ray task with its own CPUs "
                    "(its `threads`) and writes into OUT/<run-name>/ what `tether train` writes; at the end a "
                    "summary per configuration (mean ± std over seeds) and the best artifact. By default tether "
                    "starts a local Ray instance on 127.0.0.1 (no dashboard, no usage stats); --address joins an "
                    "existing cluster; --serial runs the grid in this process without Ray.",
        epilog="Sweep file: a [sweep] table of `tether train` options (robot, task, algo, seed, steps, eval_every, "
               "eval_episodes, threads, randomize, ...; a list makes that option an axis of the grid), optionally "
               "[[runs]] tables laid over it. Example:  [sweep] robot = \"double_pendulum\"  steps = 3000  "
               "algo = [\"td3\", \"sac\"]  seed = [0, 1]  threads = 1")
    p.add_argument("sweep_file", metavar="SWEEP.toml", help="the sweep file ([sweep] table, optional [[runs]])")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory: OUT/<run-name>/ per run, "
                                                               "OUT/logs/, OUT/sweep.json")
    p.add_argument("--address", metavar="ADDR",
                   help="an existing Ray cluster: auto | HOST:PORT (of `ray start --head`) | ray://HOST:PORT "
                        "(default: a local instance on 127.0.0.1 that tether starts and stops)")
    p.add_argument("--workers", metavar="N",
                   help="runs at a time (default: CPUs / the largest `threads` of a run; the local instance's "
                        "or the cluster's CPUs)")
    p.add_argument("--serial", action="store_true", help="run the grid in this process, one run after another "
                                                         "(no Ray needed)")
    p.add_argument("--retries", default="0", metavar="N", help="make a failed run again up to N times (default 0)")
    p.add_argument("--resume", action="store_true",
                   help="finish the sweep in --out: skip the runs whose artifact is complete and checked")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")
    p.set_defaults(func=run)


def _int_arg(value: str | None, flag: str, *, positive: bool) -> int | None:
    from tether.tools.deploy_cmd import number

    return number(value, flag, integer=True, positive=positive, nonneg=not positive, maximum=1_000_000)


def run(args: argparse.Namespace) -> int:
    from tether.tools import sweep
    from tether.tools.cluster import (
        RAY_INSTALL_HINT,
        check_address,
        cluster_cpus,
        cluster_nodes,
        node_info,
        ray_installed,
        ray_session,
        tether_commit,
    )

    workers = _int_arg(args.workers, "--workers", positive=True)
    retries = _int_arg(args.retries, "--retries", positive=False) or 0
    address = check_address(args.address)
    if args.serial and (address or workers):
        raise CommandError("--serial runs in this process: it takes neither --address nor --workers")
    specs = sweep.load_sweep(args.sweep_file)
    out = Path(args.out).resolve()
    sweep.check_out(out, args.resume)
    if not args.serial and not ray_installed():
        raise CommandError(f"tether sweep runs on Ray, which is not installed: {RAY_INSTALL_HINT}; or pass "
                           "--serial to run the grid in this process")
    threads = max(s.threads for s in specs)
    doc: dict[str, Any] = {
        "version": sweep.MANIFEST_VERSION,
        "sweep_file": str(Path(args.sweep_file).resolve()),
        "sweep": tomllib.loads(Path(args.sweep_file).read_text()),
        "started": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "tether": tether_commit(),
        "python": platform.python_version(),
        "driver": node_info(),
        "ray": None,
        "planned": [{"name": s.name, "options": s.options, "command": ["tether", "train", *s.argv, "--out",
                                                                       str(out / s.name)]} for s in specs],
        "runs": [],
        "interrupted": False,
    }
    if not args.json:
        where = "serially in this process" if args.serial else (f"on the Ray cluster at {address}" if address
                                                               else "on a local Ray instance (127.0.0.1)")
        info(f"sweep: {len(specs)} runs from {args.sweep_file} {where} -> {out}")

    def on_result(res: dict[str, Any]) -> None:
        doc["runs"].append(res)
        sweep.write_manifest(out, doc)
        if not args.json:
            if res["status"] == "ok":
                what = "already complete" if res.get("skipped") else f"done in {res.get('wall_s') or 0:.1f} s"
                info(f"  {res['name']}: {what}")
            else:
                info(f"  {res['name']}: FAILED: {res['error']} (log: {res['log']})")

    progress = None if args.json else sweep.progress_line()
    result: sweep.SweepResult | None = None
    try:
        if args.serial:
            result = sweep.run_sweep(specs, out, retries=retries, resume=args.resume, progress=progress,
                                     on_result=on_result)
        else:
            local_cpus = (workers or max(1, (os.cpu_count() or 1) // threads)) * threads
            with ray_session(address, None if address else local_cpus, what="tether sweep") as ray:
                slots = workers or max(1, cluster_cpus(ray) // threads)
                doc["ray"] = {"version": ray.__version__, "address": address or "local (127.0.0.1)",
                              "workers": slots, "nodes": cluster_nodes(ray)}
                result = sweep.run_sweep(specs, out, ray=ray, workers=slots, retries=retries, resume=args.resume,
                                         progress=progress, on_result=on_result)
    except KeyboardInterrupt:
        doc["interrupted"] = True
        done = {r["name"] for r in doc["runs"]}
        doc["runs"] += [{"name": s.name, "status": "cancelled"} for s in specs if s.name not in done]
        sweep.write_manifest(out, doc)
        info(f"sweep: interrupted; every run in flight was cancelled; the finished runs' artifacts are in {out} "
             "(--resume finishes the sweep)")
        raise
    assert result is not None
    if doc["ray"] is not None:
        models: dict[str, set[str]] = {}
        for r in result.runs:
            node = r.get("node") or {}
            if node.get("node_id"):
                models.setdefault(node["node_id"], set()).add(node.get("cpu_model"))
        for n in doc["ray"]["nodes"]:
            n["cpu_models"] = sorted(models.get(n["node_id"], set()))
    table, best = sweep.summarize(specs, result.runs)
    doc.update(runs=result.runs, configurations=table, best=best,
               finished=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"))
    sweep.write_manifest(out, doc)
    failed = result.failed
    if args.json:
        emit_json({"out": str(out), "manifest": str(out / sweep.MANIFEST), "runs": result.runs,
                   "configurations": table, "best": best, "failed": len(failed), "ray": doc["ray"],
                   "tether": doc["tether"]})
    else:
        print(sweep.format_table(table))
        for r in failed:
            print(f"FAILED {r['name']}: {r['error']} (log: {r['log']})")
        if best is not None:
            print(f"best: {best['name']} ({best['artifact']})")
        print(f"manifest: {out / sweep.MANIFEST}")
    return EXIT_FAILED if failed else EXIT_OK
