"""Training sweeps: a grid (or list) of ``tether train`` runs, each one a Ray task or, serially, one after another.

A sweep file is TOML. Its ``[sweep]`` table takes ``tether train``'s options (the flag names with ``_`` for
``-``: ``robot``, ``task``, ``algo``, ``seed``, ``steps``, ``eval_every``, ``threads``, ``randomize``,
``shielded = true``, ...); a list value makes that option an axis of the grid, and the runs are every
combination. Optional ``[[runs]]`` tables list runs instead: each is laid over ``[sweep]`` (its lists
are axes too) and may have a ``name``::

    [sweep]
    robot = "double_pendulum"
    steps = 3000
    algo = ["td3", "sac"]
    seed = [0, 1]
    threads = 1

Every run writes into ``OUT/<run-name>/`` exactly what ``tether train --out OUT/<run-name>`` writes (the run
directory is its policy artifact); its progress and, when it fails, its traceback go to
``OUT/logs/<run-name>.log``. ``OUT/sweep.json`` is the sweep's manifest: the sweep file, every run (its
``tether train`` command line, status, error, log, node, summary), the per-configuration summary, the
best artifact, the Ray version, the nodes' CPU models and the tether commit.

A run's result depends on its options only: it sets its torch threads and seeds as ``tether train`` does,
so a run made by the sweep on any node, in any order, has the weights (bit for bit, on the same CPU model)
of ``tether train`` with the same options.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
import math
import os
import re
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tether.tools.cli import CommandError

__all__ = ["RunSpec", "SweepResult", "load_sweep", "run_one", "run_sweep", "summarize", "train_options"]

MANIFEST = "sweep.json"
LOG_DIR = "logs"
#: ``tether train`` options a sweep file may not set: the sweep decides them per run
SWEEP_OWNED = frozenset({"out", "resume", "json", "func"})
#: the keys a run's name leaves out when they do not vary (always shown first when they do)
NAME_ORDER = ("robot", "task", "algo", "seed")
MANIFEST_VERSION = 1


@dataclass
class RunSpec:
    """One run of a sweep: its name, its options as written in the file and ``tether train``'s arguments."""

    name: str
    options: dict[str, Any]
    argv: list[str]
    threads: int = 2
    error: str | None = None  # a setting that ``tether train`` refuses: the run fails without starting

    def config_key(self) -> str:
        """The run's configuration without its seed (runs that differ only in seed are one configuration)."""
        return json.dumps({k: v for k, v in sorted(self.options.items()) if k != "seed"}, sort_keys=True)


@dataclass
class SweepResult:
    runs: list[dict[str, Any]] = field(default_factory=list)
    interrupted: bool = False

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.runs if r["status"] == "failed"]


# ------------------------------------------------------------------------ the sweep file

def _train_parser() -> argparse.ArgumentParser:
    from tether.tools import train_cmd

    root = argparse.ArgumentParser(prog="tether")
    sub = root.add_subparsers(dest="command")
    train_cmd.register(sub)
    return sub.choices["train"]


def train_options() -> dict[str, tuple[str, bool]]:
    """``tether train``'s options a sweep may set: ``{key: (flag, is_switch)}`` (key: the flag's dest)."""
    out = {}
    for action in _train_parser()._actions:
        if not action.option_strings or action.dest in SWEEP_OWNED or action.dest == "help":
            continue
        flag = max(action.option_strings, key=len)
        out[action.dest] = (flag, isinstance(action, argparse._StoreTrueAction))
    return out


def _slug(value: Any) -> str:
    text = str(value).lower() if isinstance(value, bool) else str(value)
    return re.sub(r"[^A-Za-z0-9._]+", "", text.replace(",", "x")) or "x"


def _check_value(where: str, key: str, value: Any, switch: bool) -> None:
    if switch:
        if not isinstance(value, bool):
            raise CommandError(f"{where}: {key} is a switch: true or false, got {value!r}")
    elif isinstance(value, bool) or not isinstance(value, str | int | float):
        raise CommandError(f"{where}: {key} must be a string or a number, got {value!r}")


def load_sweep(path: str | os.PathLike[str]) -> list[RunSpec]:
    """The runs of a sweep file, or CommandError naming what is wrong with the file (nothing has run).

    A value that ``tether train`` refuses (``rate = 300``, ``steps = 0``) does not stop the sweep: that
    run carries the refusal in ``error`` and fails alone."""
    from tether.robots.config import read_toml

    p = Path(path)
    data = read_toml(p, "sweep file", CommandError)
    unknown_tables = sorted(set(data) - {"sweep", "runs"})
    if unknown_tables:
        raise CommandError(f"sweep file {p}: unknown top-level key {unknown_tables[0]!r} (expected [sweep] and "
                           "optionally [[runs]])")
    base = data.get("sweep", {})
    listed = data.get("runs")
    if not isinstance(base, dict):
        raise CommandError(f"sweep file {p}: [sweep] must be a table")
    if listed is not None and (not isinstance(listed, list) or not all(isinstance(r, dict) for r in listed)
                               or not listed):
        raise CommandError(f"sweep file {p}: runs must be a non-empty array of tables ([[runs]])")
    if "sweep" not in data and listed is None:
        raise CommandError(f"sweep file {p}: no [sweep] table")
    known = train_options()
    entries = [(f"sweep file {p} [sweep]", dict(base), None)]
    if listed is not None:
        entries = []
        for i, run in enumerate(listed):
            name = run.get("name")
            if name is not None and (not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*",
                                                                                   name)):
                raise CommandError(f"sweep file {p} [[runs]] #{i + 1}: name {name!r} must be letters, digits, "
                                   "'.', '_' or '-'")
            entries.append((f"sweep file {p} [[runs]] #{i + 1}", {**base, **{k: v for k, v in run.items()
                                                                              if k != "name"}}, name))
    combos: list[tuple[dict[str, Any], str | None]] = []
    for where, table, name in entries:
        for key, value in table.items():
            if key not in known:
                owned = " (the sweep sets it per run)" if key in SWEEP_OWNED else ""
                raise CommandError(f"{where}: unknown key {key!r}{owned}; tether train's options are: "
                                   f"{', '.join(sorted(known))}")
            values = value if isinstance(value, list) else [value]
            if not values:
                raise CommandError(f"{where}: {key} is an empty list")
            for v in values:
                _check_value(where, key, v, known[key][1])
        for need in ("robot", "steps"):
            if need not in table:
                raise CommandError(f"{where}: {need} is not set (tether train needs it)")
        if "safety_config" in table:  # relative to the sweep file, wherever a run runs
            paths = table["safety_config"]
            table["safety_config"] = ([str((p.parent / x).resolve()) for x in paths] if isinstance(paths, list)
                                      else str((p.parent / paths).resolve()))
        axes = [(k, v if isinstance(v, list) else [v]) for k, v in table.items()]
        for values in itertools.product(*(v for _, v in axes)):
            combos.append(({k: v for (k, _), v in zip(axes, values, strict=True)}, name))
    varying = [k for k in {k: None for opts, _ in combos for k in opts}
               if len({json.dumps(o.get(k)) for o, _ in combos}) > 1]
    order = {k: i for i, k in enumerate(varying)}
    varying.sort(key=lambda k: (NAME_ORDER.index(k) if k in NAME_ORDER else len(NAME_ORDER), order[k]))
    specs: list[RunSpec] = []
    seen: dict[str, str] = {}
    for opts, name in combos:
        keys = [k for k in varying if not name or k in _listed_axes(entries, name)]
        parts = [_slug(opts[k]) if k in ("robot", "algo", "task") else
                 f"{k.replace('_', '-')}-{_slug(Path(opts[k]).stem if k == 'safety_config' else opts[k])}"
                 for k in keys if k in opts]
        run_name = "_".join(([name] if name else []) + parts) or "run"
        key = json.dumps(opts, sort_keys=True)
        if run_name == LOG_DIR:
            raise CommandError(f"sweep file {p}: a run cannot be named {LOG_DIR!r} (the sweep's logs go there)")
        if key in seen:
            raise CommandError(f"sweep file {p}: runs {seen[key]!r} and {run_name!r} are the same configuration")
        if run_name in {s.name for s in specs}:
            raise CommandError(f"sweep file {p}: two runs would both be named {run_name!r} (give them names)")
        seen[key] = run_name
        specs.append(_spec(run_name, opts, known))
    return specs


def _listed_axes(entries: list[tuple[str, dict[str, Any], str | None]], name: str) -> set[str]:
    """The keys that are lists in the named [[runs]] table (its own axes)."""
    return {k for _, table, n in entries if n == name for k, v in table.items() if isinstance(v, list)}


def _spec(name: str, opts: dict[str, Any], known: dict[str, tuple[str, bool]]) -> RunSpec:
    argv: list[str] = []
    for key, value in opts.items():
        flag, switch = known[key]
        if switch:
            argv += [flag] if value else []
        else:
            argv += [flag, str(value)]
    spec = RunSpec(name=name, options=opts, argv=argv)
    try:
        cfg = _run_config(argv, Path(os.devnull))
        spec.threads = int(cfg.threads or 1)
    except CommandError as exc:
        spec.error = str(exc)
    return spec


def _run_config(argv: Sequence[str], out: Path) -> Any:
    from tether.tools.train_cmd import build_run_config

    return build_run_config(_train_parser().parse_args([*argv, "--out", str(out)]))


# ------------------------------------------------------------------------ one run (in a Ray worker or here)

def run_one(name: str, argv: Sequence[str], run_dir: str, log_path: str) -> dict[str, Any]:
    """Train one run of a sweep as ``tether train *argv --out run_dir`` does; its progress to ``log_path``.

    Never raises for a failure of the run (a refused setting, an error while training): the result says
    ``failed`` with the error in one line and the traceback in the log."""
    from tether.robots.errors import TetherError
    from tether.tools.cluster import node_info
    from tether.tools.train_cmd import ProgressBar

    t0 = time.perf_counter()
    result: dict[str, Any] = {"name": name, "status": "failed", "error": None, "log": log_path, "out": run_dir,
                              "node": node_info(), "pid": os.getpid(), "summary": None}
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w", buffering=1) as log, contextlib.redirect_stderr(log):
        command = ["tether", "train", *argv, "--out", run_dir]
        log.write(" ".join(command) + "\n")
        try:
            from tether.policies.training import RunError, train_run
            from tether.robots import load

            cfg = _run_config(argv, Path(run_dir))
            load(cfg.robot)
            bar = ProgressBar(cfg.steps, stream=log)
            result["summary"] = train_run(cfg, run_dir, progress=bar, command=command)
            result["status"] = "ok"
        except (CommandError, TetherError, RunError) as exc:
            result["error"] = str(exc)
            log.write(f"error: {exc}\n")
        except Exception as exc:
            result["error"] = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}"
            traceback.print_exc(file=log)
    result["wall_s"] = time.perf_counter() - t0
    return result


# ------------------------------------------------------------------------ the sweep

def _failed(spec: RunSpec, error: str, log_path: Path, run_dir: Path, **extra: Any) -> dict[str, Any]:
    return {"name": spec.name, "status": "failed", "error": error, "log": str(log_path), "out": str(run_dir),
            "node": None, "summary": None, "wall_s": 0.0, **extra}


def finished(run_dir: Path, spec: RunSpec) -> dict[str, Any] | None:
    """The summary of a run whose artifact in ``run_dir`` is complete (its weights pass their hash check) and
    was made with the spec's settings; None otherwise (the run is to be made again)."""
    from tether.policies.artifact import MANIFEST_FILE, ArtifactError, load_artifact
    from tether.policies.training import RUN_FILE

    if spec.error or not (run_dir / MANIFEST_FILE).is_file():
        return None
    try:
        art = load_artifact(run_dir)
        saved = json.loads((run_dir / RUN_FILE).read_text())
        cfg = _run_config(spec.argv, run_dir)
    except (ArtifactError, OSError, ValueError, CommandError):
        return None
    if saved.get("config") != json.loads(json.dumps(cfg.to_dict())):
        return None
    train = art.manifest.get("extra", {}).get("train", {})
    return {"steps": train.get("steps"), "wall_s": train.get("wall_s"), "stopped": train.get("stopped"),
            "last_eval": train.get("last_eval"),
            "steps_per_s": (train["steps"] / train["wall_s"]) if train.get("wall_s") else None,
            "artifact": str(run_dir)}


def _previous_runs(out: Path) -> dict[str, dict[str, Any]]:
    try:
        return {r["name"]: r for r in json.loads((out / MANIFEST).read_text()).get("runs", [])}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def check_out(out: Path, resume: bool) -> None:
    """Refuse an output directory that holds something other than this sweep (unless resuming it)."""
    if resume:
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        what = "a sweep" if (out / MANIFEST).is_file() else "other files"
        raise CommandError(f"--out {out} is not empty: it holds {what} (pass --resume to finish that sweep, "
                           "or choose another directory)")


Progress = Callable[[dict[str, Any]], None]


class _Tally:
    """Runs done / running / failed and an ETA from the wall time of the runs done so far."""

    def __init__(self, total: int, slots: int, progress: Progress | None) -> None:
        self.total, self.slots, self.progress = total, max(1, slots), progress
        self.done = self.failed = self.skipped = 0
        self.walls: list[float] = []
        self.started: dict[str, float] = {}

    def start(self, name: str) -> None:
        self.started[name] = time.perf_counter()

    def finish(self, result: dict[str, Any]) -> None:
        self.started.pop(result["name"], None)
        if result.get("skipped"):
            self.skipped += 1
        elif result["status"] == "ok":
            self.done += 1
        else:
            self.failed += 1
        if result.get("wall_s") and not result.get("skipped"):
            self.walls.append(float(result["wall_s"]))
        self.report()

    def eta_s(self) -> float:
        if not self.walls:
            return math.inf
        mean = sum(self.walls) / len(self.walls)
        now = time.perf_counter()
        waiting = self.total - self.done - self.failed - self.skipped - len(self.started)
        left = waiting * mean + sum(max(mean - (now - t), 0.0) for t in self.started.values())
        return left / self.slots

    def report(self) -> None:
        if self.progress is not None:
            self.progress({"total": self.total, "done": self.done + self.skipped, "skipped": self.skipped,
                           "running": len(self.started), "failed": self.failed, "eta_s": self.eta_s()})


def _prepare(out: Path, spec: RunSpec) -> tuple[Path, Path]:
    """The run's directory (emptied: what is there is an unfinished or failed attempt) and its log path."""
    run_dir, log_path = out / spec.name, out / LOG_DIR / f"{spec.name}.log"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    return run_dir, log_path


def run_sweep(specs: list[RunSpec], out: str | os.PathLike[str], *, ray: Any = None, workers: int = 1,
              retries: int = 0, resume: bool = False, progress: Progress | None = None,
              on_result: Callable[[dict[str, Any]], None] | None = None) -> SweepResult:
    """Make every run of ``specs`` into ``out``: as Ray tasks (``ray``: the connected module, at most
    ``workers`` at a time, each with its ``threads`` as CPUs) or, with ``ray=None``, one after another here.

    A failed run (refused setting, exception, killed worker) is retried up to ``retries`` times, then
    reported with its error and log; the others go on. ``resume`` skips the runs whose artifact is complete
    and checked (:func:`finished`). KeyboardInterrupt cancels the runs in flight (their directories are
    removed on the next ``resume``), records them as ``cancelled`` and re-raises; finished runs are untouched.
    """
    out = Path(out).resolve()
    previous = _previous_runs(out) if resume else {}
    result = SweepResult()
    tally = _Tally(len(specs), workers, progress)
    todo: list[RunSpec] = []
    for spec in specs:
        run_dir, log_path = out / spec.name, out / LOG_DIR / f"{spec.name}.log"
        if spec.error:
            res = _failed(spec, spec.error, log_path, run_dir)
            log_path.parent.mkdir(parents=True, exist_ok=True)
            log_path.write_text(f"tether train {' '.join(spec.argv)} --out {run_dir}\nerror: {spec.error}\n")
        elif resume and (summary := finished(run_dir, spec)) is not None:
            prev = previous.get(spec.name, {})
            res = {"name": spec.name, "status": "ok", "error": None, "log": str(log_path), "out": str(run_dir),
                   "node": prev.get("node"), "wall_s": prev.get("wall_s", 0.0), "skipped": True,
                   "summary": prev.get("summary") if prev.get("status") == "ok" else summary}
        else:
            todo.append(spec)
            continue
        result.runs.append(res)
        tally.finish(res)
        if on_result:
            on_result(res)
    attempts = dict.fromkeys((s.name for s in todo), 0)

    def record(spec: RunSpec, res: dict[str, Any]) -> bool:
        """Keep a result; True when the run is to be made again instead."""
        res["attempts"] = attempts[spec.name] + 1
        if spec.name in tally.started:  # submit to result, as the driver sees it (the run's wall_s is in the task)
            res["driver_wall_s"] = time.perf_counter() - tally.started[spec.name]
        if res["status"] != "ok" and attempts[spec.name] < retries:
            attempts[spec.name] += 1
            return True
        res["options"] = spec.options
        result.runs.append(res)
        tally.finish(res)
        if on_result:
            on_result(res)
        return False

    if ray is None:
        for spec in todo:
            while True:
                run_dir, log_path = _prepare(out, spec)
                tally.start(spec.name)
                tally.report()
                try:
                    res = run_one(spec.name, spec.argv, str(run_dir), str(log_path))
                except KeyboardInterrupt:
                    result.runs.append(_failed(spec, "cancelled (interrupted)", log_path, run_dir,
                                               status="cancelled"))
                    result.interrupted = True
                    raise
                if not record(spec, res):
                    break
        return result

    task = ray.remote(run_one)
    waiting = list(todo)
    in_flight: dict[Any, RunSpec] = {}
    try:
        while waiting or in_flight:
            while waiting and len(in_flight) < max(1, workers):
                spec = waiting.pop(0)
                run_dir, log_path = _prepare(out, spec)
                ref = task.options(num_cpus=spec.threads, max_retries=0, name=f"tether-sweep:{spec.name}").remote(
                    spec.name, spec.argv, str(run_dir), str(log_path))
                in_flight[ref] = spec
                tally.start(spec.name)
            tally.report()
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=5.0)
            for ref in ready:
                spec = in_flight.pop(ref)
                try:
                    res = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died (killed, out of memory) or was lost
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    res = _failed(spec, f"{type(exc).__name__}: {first}", out / LOG_DIR / f"{spec.name}.log",
                                  out / spec.name)
                if record(spec, res):
                    waiting.insert(0, spec)
    except KeyboardInterrupt:
        for ref, spec in in_flight.items():
            ray.cancel(ref, force=True)
            result.runs.append(_failed(spec, "cancelled (interrupted)", out / LOG_DIR / f"{spec.name}.log",
                                       out / spec.name, status="cancelled"))
        for spec in waiting:
            result.runs.append(_failed(spec, "not started (interrupted)", out / LOG_DIR / f"{spec.name}.log",
                                       out / spec.name, status="cancelled"))
        result.interrupted = True
        raise
    return result


# ------------------------------------------------------------------------ summary

def _mean_std(xs: list[float]) -> tuple[float | None, float | None]:
    if not xs:
        return None, None
    m = sum(xs) / len(xs)
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs))


def summarize(specs: list[RunSpec], runs: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    """Per configuration (the runs that differ only in seed): mean and std over its finished runs of the final
    evaluation's success rate and return, mean steps/s and wall time; and the best run (success, then return)."""
    by_name = {r["name"]: r for r in runs}
    groups: dict[str, list[RunSpec]] = {}
    for spec in specs:
        groups.setdefault(spec.config_key(), []).append(spec)
    table = []
    best: dict[str, Any] | None = None
    for key, members in groups.items():
        ok = [by_name[s.name] for s in members if by_name.get(s.name, {}).get("status") == "ok"]
        evals = [(r["summary"] or {}).get("last_eval") or {} for r in ok]
        succ = [e["success_rate"] for e in evals if e.get("success_rate") is not None]
        ret = [e["mean_return"] for e in evals if e.get("mean_return") is not None]
        sps = [r["summary"]["steps_per_s"] for r in ok if (r["summary"] or {}).get("steps_per_s")]
        wall = [float(r["wall_s"]) for r in ok if r.get("wall_s")]
        (sm, ss), (rm, rs) = _mean_std(succ), _mean_std(ret)
        table.append({"configuration": json.loads(key), "runs": [s.name for s in members],
                      "seeds": [s.options.get("seed", 0) for s in members], "finished": len(ok),
                      "failed": len(members) - len(ok), "success_mean": sm, "success_std": ss, "return_mean": rm,
                      "return_std": rs, "steps_per_s": _mean_std(sps)[0], "wall_s": _mean_std(wall)[0]})
        for r, e in zip(ok, evals, strict=True):
            score = (e.get("success_rate") if e.get("success_rate") is not None else -math.inf,
                     e.get("mean_return") if e.get("mean_return") is not None else -math.inf)
            if best is None or score > best["score"]:
                best = {"name": r["name"], "artifact": r["out"], "success_rate": e.get("success_rate"),
                        "mean_return": e.get("mean_return"), "score": score}
    if best is not None:
        best.pop("score")
    return table, best


def format_table(table: list[dict[str, Any]]) -> str:
    """The summary as text: one line per configuration."""

    def pm(m: float | None, s: float | None, fmt: str) -> str:
        return "-" if m is None else f"{m:{fmt}} ± {s:{fmt}}"

    rows = [("configuration", "seeds", "ok", "success", "return", "steps/s", "wall")]
    keys = {k: None for t in table for k in t["configuration"]}
    shown = [k for k in keys if len({json.dumps(t["configuration"].get(k)) for t in table}) > 1] or list(keys)
    for t in table:
        cfg = " ".join(f"{k}={t['configuration'][k]}" for k in shown if k in t["configuration"])
        rows.append((cfg, ",".join(str(s) for s in t["seeds"]), f"{t['finished']}/{t['finished'] + t['failed']}",
                     pm(t["success_mean"], t["success_std"], ".2f"), pm(t["return_mean"], t["return_std"], ".1f"),
                     "-" if t["steps_per_s"] is None else f"{t['steps_per_s']:.0f}",
                     "-" if t["wall_s"] is None else f"{t['wall_s']:.1f} s"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def write_manifest(out: Path, doc: dict[str, Any]) -> None:
    """``OUT/sweep.json``, replaced whole (written next to it, then moved in)."""
    from tether.tools.cli import _json_safe

    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".{MANIFEST}.tmp"
    tmp.write_text(json.dumps(_json_safe(doc), indent=1, allow_nan=False) + "\n")
    os.replace(tmp, out / MANIFEST)


def progress_line(stream: io.TextIOBase | Any = None) -> Progress:
    """A progress callback printing ``runs done/running/failed, ETA`` on stderr when it changes."""
    stream = stream or sys.stderr
    last: list[Any] = ["", None]

    def report(p: dict[str, Any]) -> None:
        from tether.tools.train_cmd import _fmt_s

        text = (f"sweep: {p['done']}/{p['total']} done, {p['running']} running, {p['failed']} failed"
                + (f" ({p['skipped']} already complete)" if p["skipped"] else "") + f", ETA {_fmt_s(p['eta_s'])}")
        if (p["done"], p["failed"]) != last[1]:
            stream.write(text + "\n")
            stream.flush()
        last[0], last[1] = text, (p["done"], p["failed"])

    return report
