"""One training run on a task, as ``tether train`` does it: the env, the agent, evaluation, outputs, resume.

``train_run(RunConfig(...), out_dir)`` trains with :class:`~tether.policies.trainer.Trainer` and writes,
in ``out_dir``::

    run.json            the resolved run: robot (and URDF hash), task config, algorithm, agent config,
                        loop settings, seed; ``--resume`` refuses a run that differs from it
    checkpoint/         Trainer checkpoint (safetensors + JSON; written at episode ends every
                        ``checkpoint_every`` steps and when the run returns): resume continues it
    progress.csv        one row per training episode: step, episode, return, length, success,
                        terminated, interventions, stop, wall_s
    eval.csv            one row per deterministic evaluation: step, success_rate, mean_return, ...
    training.rrd        the same curves as a Rerun recording (timeline ``step``; /train/..., /eval/...)
    manifest.json       the final policy artifact (tether.policies.artifact): the directory itself
    policy.safetensors  is what ``tether eval --policy`` and ``tether deploy --policy`` take
    best/               with ``keep_best``: the artifact of the best evaluation so far (success rate,
                        then mean return); at the end it also becomes the directory's artifact

Evaluation every ``eval_every`` env steps runs ``eval_episodes`` deterministic episodes on a second
env with the same task (reset seeds ``EVAL_SEED + k``: the same episodes every time). Stop criteria
(like MATLAB's ``rlTrainingOptions``): ``stop_success`` (evaluation success rate >=) and
``stop_return`` (evaluation mean return >=). Progress goes to a callback (``tether train`` draws a bar).

Resuming (``resume=True``) loads the checkpoint, keeps the CSV rows up to its step and rewrites the
recording from them, then continues. A run resumed from a checkpoint written at an episode end (all
but the final one, and the final one when the run ended on an episode boundary) continues bit for bit
on CPU: the same weights as an uninterrupted run.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .artifact import MANIFEST_FILE, WEIGHTS_FILE, save_artifact
from .evaluation import evaluate_policy
from .tasks import TaskConfig, TetherEnv

__all__ = ["EVAL_SEED", "RunConfig", "RunError", "default_gamma", "read_curves", "train_run"]

EVAL_SEED = 1_000_000
RUN_FILE = "run.json"
CHECKPOINT_DIR = "checkpoint"
PROGRESS_CSV = "progress.csv"
EVAL_CSV = "eval.csv"
RECORDING = "training.rrd"
PROGRESS_FIELDS = ("step", "episode", "return", "length", "success", "terminated", "interventions", "stop",
                   "wall_s")
EVAL_FIELDS = ("step", "success_rate", "mean_return", "std_return", "interventions_per_episode",
               "stops_per_episode", "mean_length", "mean_final_distance_m", "wall_s")
#: run.json keys that may differ on --resume (they do not change what is computed)
RESUMABLE_CHANGES = frozenset({"steps", "stop_success", "stop_return", "device", "threads", "log_every",
                               "keep_best"})
BEST_DIR = "best"


class RunError(ValueError):
    """A run that cannot start: an output directory in the way, a resume that does not match."""


@dataclass
class RunConfig:
    """What a ``tether train`` run is. ``agent`` holds agent-config fields (``hidden_sizes``, ``batch_size``...)."""

    robot: str
    task: TaskConfig
    algo: str = "sac"
    steps: int = 100_000
    seed: int = 0
    device: str = "cpu"
    agent: dict[str, Any] = field(default_factory=dict)
    updates_per_step: float = 1.0
    eval_every: int = 5000
    eval_episodes: int = 20
    checkpoint_every: int | None = None  # None: eval_every
    stop_success: float | None = None
    stop_return: float | None = None
    threads: int | None = 2
    log_every: int = 1000
    keep_best: bool = False

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["task"] = self.task.to_dict()
        d["agent"] = _jsonable(self.agent)
        return d


def _jsonable(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    return x


#: the discount at 100 Hz that :func:`default_gamma` scales with the rate (a 20-step, 0.2 s horizon): with
#: the dense reach reward it learns several times faster than 0.99 (see tether.policies.tasks)
GAMMA_100HZ = 0.95


def default_gamma(rate_hz: float) -> float:
    """The discount giving the same time horizon at ``rate_hz`` as 0.95 at 100 Hz (``tether train``'s default)."""
    return round(GAMMA_100HZ ** (100.0 / rate_hz), 6)


def agent_config(cfg: RunConfig) -> dict[str, Any]:
    """The agent config fields of a run: the algorithm's defaults with observation normalisation on (the
    replay buffer's 1e6 rows are allocated lazily: only written rows take memory and go in checkpoints)."""
    out: dict[str, Any] = {"normalize_obs": True}
    out.update(cfg.agent)
    return out


def _read_csv(path: Path, max_step: int) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return [row for row in csv.DictReader(f) if int(row["step"]) <= max_step]


def _write_csv(path: Path, fields: Sequence[str], rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        for row in rows:
            w.writerow(row)


RUN_INFO_ENTITY = "/meta/run_info"
SUMMARY_ENTITY = "/meta/summary"
TRAINING_KIND = "training"


class _Curves:
    """Training curves to a Rerun recording: one scalar series per entity on a ``step`` sequence timeline,
    in the training layout (:func:`tether.runtime.layouts.training_blueprint`)."""

    def __init__(self, path: Path, run_info: dict[str, Any], tensorboard_dir: Path | None = None) -> None:
        import rerun as rr

        from tether.runtime.layouts import training_blueprint
        self.tb = None
        if tensorboard_dir is not None:  # the same scalars as TensorBoard events (optional dependency)
            from .tensorboard import open_writer

            self.tb = open_writer(tensorboard_dir, run_info)

        self.rr = rr
        self.rec = rr.RecordingStream("tether", recording_id=f"train-{os.getpid()}-{time.time_ns()}")
        self.rec.save(path, default_blueprint=training_blueprint())
        cfg = run_info.get("config", {})
        body = json.dumps({"kind": TRAINING_KIND, **run_info}, indent=1, default=str)
        md = (f"# tether training: {cfg.get('robot')} {cfg.get('task', {}).get('task', '')} with "
              f"{str(cfg.get('algo', '')).upper()}, {cfg.get('steps')} steps, seed {cfg.get('seed')}\n\n"
              f"```json\n{body}\n```\n")
        self.rec.log(RUN_INFO_ENTITY, rr.TextDocument(md, media_type="text/markdown"), rr.AnyValues(json=body),
                     static=True)
        self.rec.log(SUMMARY_ENTITY, rr.TextDocument("training is running (the summary is written at its end)",
                                                     media_type="text/markdown"), static=True)

    def finish(self, summary: Mapping[str, Any]) -> None:
        """The run's summary, as a document in the layout and as JSON for ``tether inspect``."""
        self.rec.log(SUMMARY_ENTITY, self.rr.TextDocument(training_summary_markdown(summary),
                                                          media_type="text/markdown"),
                     self.rr.AnyValues(json=json.dumps(_jsonable(summary), default=str)), static=True)

    def log(self, step: int, values: Mapping[str, float | None]) -> None:
        self.rec.set_time("step", sequence=int(step))
        for name, v in values.items():
            if v is not None and math.isfinite(float(v)):
                self.rec.log(name, self.rr.Scalars(float(v)))
                if self.tb is not None:
                    self.tb.add_scalar(name.strip("/"), float(v), int(step))

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        self.rec.flush()
        self.rec.disconnect()


def _eval_line(ev: Mapping[str, Any] | None) -> str:
    if not ev:
        return "none"
    return (f"step {int(ev['step'])}: success {float(ev['success_rate']):.2f}, mean return "
            f"{float(ev['mean_return']):.1f}")


def training_summary_markdown(summary: Mapping[str, Any]) -> str:
    wall = summary.get("wall_s")
    lines = [f"# training: {summary.get('steps')} steps, {summary.get('episodes')} episodes",
             "", f"- **wall time**: {wall / 60:.1f} min" if wall is not None else "- **wall time**: n/a",
             f"- **best evaluation**: {_eval_line(summary.get('best_eval'))}",
             f"- **last evaluation**: {_eval_line(summary.get('last_eval'))}"]
    if summary.get("stopped"):
        lines.append(f"- **stopped**: {summary['stopped']}")
    if summary.get("resumed_from_step") is not None:
        lines.append(f"- **resumed from step** {summary['resumed_from_step']}")
    return "\n".join(lines) + "\n"


def _static_json(path: str | os.PathLike[str], entity: str) -> dict[str, Any] | None:
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    rows: list[tuple[bytes, str]] = []
    for store in reader.recordings():
        for chunk in reader.store(store=store).stream():
            if not chunk.is_static or str(chunk.entity_path) != entity:
                continue
            rb = chunk.to_record_batch()
            if "json" not in rb.schema.names:
                continue
            for rid, v in zip(rb.column("rerun.controls.RowId").to_pylist(), rb.column("json").to_pylist(),
                              strict=True):
                if v:
                    rows.append((rid, v[0]))
    if not rows:
        return None
    try:
        return json.loads(max(rows)[1])
    except (TypeError, ValueError):
        return None


def is_training_recording(path: str | os.PathLike[str]) -> bool:
    """A ``training.rrd`` (its run info says so, or it has training curves)."""
    info = _static_json(path, RUN_INFO_ENTITY)
    if info is not None and "kind" in info:
        return info["kind"] == TRAINING_KIND
    return any(e.startswith(("/train/", "/eval/")) for e in read_curves(path))


def summarize_training(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A training recording's summary: steps, best and last evaluation, wall time. From the
    summary the run wrote at its end where there is one, else (a run cut off) from the curves."""
    curves = read_curves(path)
    done = _static_json(path, SUMMARY_ENTITY)
    steps = max((int(s[-1]) for s, _ in curves.values() if len(s)), default=0)
    evals: list[dict[str, Any]] = []
    if "/eval/success_rate" in curves:
        st, succ = curves["/eval/success_rate"]
        ret = dict(zip(*curves.get("/eval/mean_return", (np.zeros(0), np.zeros(0))), strict=True))
        evals = [{"step": int(a), "success_rate": float(b), "mean_return": float(ret.get(a, math.nan))}
                 for a, b in zip(st, succ, strict=True)]
    best = max(evals, key=lambda e: (e["success_rate"], e["mean_return"])) if evals else None
    ret_steps, returns = curves.get("/train/return", (np.zeros(0), np.zeros(0)))
    out = {
        "path": str(path), "kind": TRAINING_KIND, "complete": done is not None,
        "steps": int(done["steps"]) if done else steps,
        "episodes": int(done["episodes"]) if done and done.get("episodes") is not None else len(returns),
        "wall_s": done.get("wall_s") if done else None,
        "stopped": done.get("stopped") if done else None,
        "best_eval": best, "last_eval": evals[-1] if evals else None, "evaluations": len(evals),
        "last_episode_return": float(returns[-1]) if len(returns) else None,
        "curves": sorted(curves),
    }
    return out


def read_curves(path: str | os.PathLike[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The training curves of a ``training.rrd``: ``{entity: (steps, values)}`` sorted by step."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    parts: dict[str, list[tuple[int, float]]] = {}
    for store in reader.recordings():
        for chunk in reader.store(store=store).stream():
            rb = chunk.to_record_batch()
            if chunk.is_static or "step" not in rb.schema.names or "Scalars:scalars" not in rb.schema.names:
                continue
            steps = rb.column("step").to_pylist()
            values = rb.column("Scalars:scalars").to_pylist()
            parts.setdefault(str(chunk.entity_path), []).extend(
                (int(st), float(v[0])) for st, v in zip(steps, values, strict=True) if v)
    out = {}
    for ent, rows in parts.items():
        rows.sort()
        out[ent] = (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]))
    return out


def _num(x: str) -> float | None:
    if x in ("", "None"):
        return None
    if x in ("True", "False"):
        return 1.0 if x == "True" else 0.0
    return float(x)


def check_out_dir(out: Path, resume: bool) -> None:
    """Refuse an output directory that a fresh run would overwrite, or a resume without a checkpoint."""
    started = (out / RUN_FILE).is_file() and not (out / CHECKPOINT_DIR).is_dir()  # stopped before a checkpoint
    if resume:
        if not (out / CHECKPOINT_DIR).is_dir() or not (out / RUN_FILE).is_file():
            why = (f"its run stopped before its first checkpoint (no {CHECKPOINT_DIR}/): remove {out} and start "
                   "again" if started else f"no {CHECKPOINT_DIR}/ and {RUN_FILE}")
            raise RunError(f"--resume: {out} holds no run to resume ({why})")
        return
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if started:
            raise RunError(f"--out {out} exists and is not empty: it holds a run that stopped before its first "
                           f"checkpoint, which cannot be resumed; remove it or choose another directory")
        raise RunError(f"--out {out} exists and is not empty (pass --resume to continue its run, or choose "
                       "another directory)")
    anc = out
    while not anc.exists():
        anc = anc.parent
    if not os.access(anc, os.W_OK):
        raise RunError(f"--out {out}: {anc} is not writable")


def check_resume(out: Path, cfg: RunConfig) -> dict[str, Any]:
    """The saved run; RunError naming the first setting that differs from ``cfg``."""
    try:
        saved = json.loads((out / RUN_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise RunError(f"--resume: cannot read {out / RUN_FILE} ({exc})") from None
    now = json.loads(json.dumps(cfg.to_dict()))
    for key in sorted(set(saved.get("config", {})) | set(now)):
        if key in RESUMABLE_CHANGES:
            continue
        a, b = saved.get("config", {}).get(key), now.get(key)
        if a != b:
            if isinstance(a, dict) and isinstance(b, dict):
                sub = next(k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k))
                raise RunError(f"--resume: {key}.{sub} was {a.get(sub)!r} in the saved run, now {b.get(sub)!r}")
            raise RunError(f"--resume: {key} was {a!r} in the saved run, now {b!r}")
    return saved


def train_run(cfg: RunConfig, out_dir: str | os.PathLike[str], *, resume: bool = False,
              progress: Callable[[str, dict[str, Any]], None] | None = None,
              command: Sequence[str] | None = None, tensorboard_dir: str | os.PathLike[str] | None = None
              ) -> dict[str, Any]:
    """Train, evaluate, checkpoint and export; see the module doc. Returns the run summary (JSON-able).
    ``tensorboard_dir``: also write the curves there as TensorBoard scalars."""
    import torch

    from tether.robots import load

    from .agents import make_agent
    from .trainer import CheckpointError, TrainConfig, Trainer, check_checkpoint

    out = Path(out_dir)
    check_out_dir(out, resume)
    saved = check_resume(out, cfg) if resume else None
    robot = load(cfg.robot)
    if saved is not None and saved.get("urdf_sha256") != robot.urdf_sha256:
        raise RunError(f"--resume: the saved run used another URDF for {cfg.robot} (sha256 "
                       f"{str(saved.get('urdf_sha256'))[:12]}...)")
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    env = TetherEnv(robot, config=cfg.task)
    eval_env = TetherEnv(robot, config=cfg.task)
    acfg = agent_config(cfg)
    agent = make_agent(cfg.algo, env.observation_space.shape[0], robot.nv, -1.0, 1.0, acfg, device=cfg.device,
                       seed=cfg.seed)
    ckpt_every = cfg.eval_every if cfg.checkpoint_every is None else cfg.checkpoint_every
    log_every = math.gcd(cfg.eval_every, cfg.log_every) if cfg.eval_every else cfg.log_every
    tcfg = TrainConfig(updates_per_step=cfg.updates_per_step, log_every=log_every, checkpoint_every=ckpt_every,
                       checkpoint_dir=str(out / CHECKPOINT_DIR), checkpoint_at_end=True, seed=cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    run_info = {"config": cfg.to_dict(), "urdf_sha256": robot.urdf_sha256, "agent_config": _jsonable(acfg),
                "obs_layout": env.obs_layout, "command": list(command) if command else None}
    if saved is None:
        (out / RUN_FILE).write_text(json.dumps(run_info, indent=1) + "\n")

    state: dict[str, Any] = {"wall0": time.perf_counter(), "wall_before": 0.0, "evals": [], "episodes": [],
                             "stop": None, "best_eval": None}
    trainer_holder: list[Trainer] = []

    def wall() -> float:
        return state["wall_before"] + time.perf_counter() - state["wall0"]

    progress_rows: list[dict[str, Any]] = []
    eval_rows: list[dict[str, Any]] = []
    start_step = 0
    if resume:  # before any file of the run is rewritten
        try:
            meta = check_checkpoint(out / CHECKPOINT_DIR, agent)
        except CheckpointError as exc:
            raise RunError(f"--resume: {exc}") from None
        start_step = int(meta["counters"]["step"])
        progress_rows = _read_csv(out / PROGRESS_CSV, start_step)
        eval_rows = _read_csv(out / EVAL_CSV, start_step)
        state["wall_before"] = max([float(r["wall_s"]) for r in progress_rows + eval_rows] or [0.0])
    curves = _Curves(out / RECORDING, run_info, Path(tensorboard_dir) if tensorboard_dir is not None else None)
    recent: deque[dict[str, Any]] = deque(maxlen=20)
    for row in progress_rows:
        vals = {k: _num(str(row[k])) for k in ("return", "length", "success", "interventions")}
        recent.append(vals)
        curves.log(int(row["step"]), {"/train/return": vals["return"], "/train/length": vals["length"],
                                      "/train/interventions": vals["interventions"], "/train/success": vals["success"]})
    for row in eval_rows:
        curves.log(int(row["step"]), {f"/eval/{k}": _num(str(row[k])) for k in
                                      ("success_rate", "mean_return", "interventions_per_episode")})
    pf = (out / PROGRESS_CSV).open("w", newline="")
    ef = (out / EVAL_CSV).open("w", newline="")
    pw, ew = csv.DictWriter(pf, fieldnames=list(PROGRESS_FIELDS)), csv.DictWriter(ef, fieldnames=list(EVAL_FIELDS))
    pw.writeheader()
    ew.writeheader()
    pw.writerows(progress_rows)
    ew.writerows(eval_rows)
    pf.flush()
    ef.flush()
    last_eval: dict[str, Any] | None = None
    if eval_rows:
        last_eval = {k: _num(str(v)) for k, v in eval_rows[-1].items()}
        state["best_eval"] = max(({k: _num(str(v)) for k, v in r.items()} for r in eval_rows),
                                 key=lambda e: (e["success_rate"], e["mean_return"]))
    best: dict[str, Any] | None = None
    if cfg.keep_best and (out / BEST_DIR / MANIFEST_FILE).is_file():
        best_meta = json.loads((out / BEST_DIR / MANIFEST_FILE).read_text())["extra"]["train"]
        if best_meta["steps"] <= start_step:
            best = best_meta["last_eval"]

    def act(obs: np.ndarray) -> np.ndarray:
        return agent.act(obs, deterministic=True)

    def callback(event: str, info: dict[str, Any]) -> bool:
        nonlocal last_eval, best
        stop = False
        if event == "episode":
            st = env.episode_stats
            row = {"step": info["step"], "episode": info["episode"], "return": info["return"],
                   "length": info["length"], "success": info["success"], "terminated": info["terminated"],
                   "interventions": st["interventions"], "stop": st["stop"] or st["failure"] or "",
                   "wall_s": round(wall(), 3)}
            pw.writerow(row)
            recent.append({"return": info["return"], "success": 1.0 if info["success"] else 0.0})
            curves.log(info["step"], {"/train/return": info["return"], "/train/length": info["length"],
                                      "/train/interventions": st["interventions"],
                                      "/train/success": 1.0 if info["success"] else 0.0})
        elif event == "log":
            step = info["step"]
            trainer = trainer_holder[0]
            metrics = {f"/train/loss/{k}": v for k, v in info.get("metrics", {}).items()}
            curves.log(step, {"/train/steps_per_s": info["steps_per_s"], **metrics})
            if cfg.eval_every and step % cfg.eval_every == 0:
                ev = evaluate_policy(eval_env, act, cfg.eval_episodes, EVAL_SEED)
                ev["step"] = step
                ev["wall_s"] = round(wall(), 3)
                last_eval = ev
                top = state["best_eval"]
                if top is None or (ev["success_rate"], ev["mean_return"]) > (top["success_rate"], top["mean_return"]):
                    state["best_eval"] = ev
                ew.writerow({k: ev.get(k) for k in EVAL_FIELDS})
                ef.flush()
                curves.log(step, {f"/eval/{k}": ev[k] for k in ("success_rate", "mean_return",
                                                                 "interventions_per_episode")})
                if cfg.keep_best and (best is None or (ev["success_rate"], ev["mean_return"])
                                      > (best["success_rate"], best["mean_return"])):
                    best = ev
                    export_artifact(out / BEST_DIR, agent, robot, env, cfg,
                                    {"steps": step, "wall_s": wall(), "stopped": None, "last_eval": ev}, command)
                if cfg.stop_success is not None and ev["success_rate"] >= cfg.stop_success:
                    state["stop"] = f"evaluation success rate {ev['success_rate']:.2f} >= {cfg.stop_success:g}"
                    stop = True
                if cfg.stop_return is not None and ev["mean_return"] >= cfg.stop_return:
                    state["stop"] = f"evaluation mean return {ev['mean_return']:.2f} >= {cfg.stop_return:g}"
                    stop = True
                if progress is not None:
                    progress("eval", ev)
            pf.flush()
            if progress is not None:
                succ = [r["success"] for r in recent if r.get("success") is not None]
                progress("log", {"step": step, "total": cfg.steps, "steps_per_s": info["steps_per_s"],
                                 "recent_return": float(np.mean([r["return"] for r in recent])) if recent else None,
                                 "success_rate": float(np.mean(succ)) if succ else None, "episodes": trainer.episodes,
                                 "eval": last_eval, "wall_s": wall()})
        return stop

    trainer = Trainer(env, agent, tcfg, callbacks=[callback])
    trainer_holder.append(trainer)
    try:
        if resume:
            trainer.load_checkpoint(out / CHECKPOINT_DIR)
        result = trainer.run(cfg.steps)
        curves.finish({"steps": result.steps, "episodes": result.episodes, "wall_s": wall(),
                       "steps_per_s": result.steps_per_s, "stopped": state["stop"],
                       "resumed_from_step": start_step if resume else None, "best_eval": state["best_eval"],
                       "last_eval": last_eval})
    finally:
        pf.close()
        ef.close()
        curves.close()
        env.close()
        eval_env.close()
    total_wall = wall()
    summary = {
        "steps": result.steps,
        "episodes": result.episodes,
        "updates": result.updates,
        "wall_s": total_wall,
        "steps_per_s": result.steps_per_s,
        "stopped": state["stop"],
        "resumed_from_step": start_step if resume else None,
        "last_eval": last_eval,
        "best_eval": state["best_eval"],
        "out": str(out),
        "recording": str(out / RECORDING),
    }
    export_artifact(out, agent, robot, env, cfg, summary, command)
    summary["artifact"] = str(out)
    summary["artifact_step"] = result.steps
    if cfg.keep_best and best is not None and (out / BEST_DIR / MANIFEST_FILE).is_file():
        for name in (WEIGHTS_FILE, MANIFEST_FILE):  # weights first: a half-done copy fails its hash check
            shutil.copyfile(out / BEST_DIR / name, out / f".{name}.tmp")
            os.replace(out / f".{name}.tmp", out / name)
        summary["artifact_step"] = int(best["step"])
        summary["artifact_eval"] = best
    return summary


def export_artifact(out: Path, agent: Any, robot: Any, env: TetherEnv, cfg: RunConfig, summary: dict[str, Any],
                    command: Sequence[str] | None) -> None:
    """The artifact's two files into ``out`` (written next to it first, then moved in: weights, then manifest)."""
    import torch

    from .agents import gemm

    extra = {
        "task": cfg.task.to_dict(),
        "train": {"command": list(command) if command else None, "steps": summary["steps"],
                  "wall_s": round(summary["wall_s"], 1), "seed": cfg.seed, "stopped": summary["stopped"],
                  "last_eval": _jsonable(summary["last_eval"]),
                  # what a bit-for-bit rerun needs besides the seed (see policies/agents/gemm.py)
                  "gemm": gemm.backend(), "torch_threads": torch.get_num_threads()},
    }
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".artifact-", dir=out))
    try:
        art = tmp / "a"
        save_artifact(art, agent, robot_name=robot.name, urdf_sha256=robot.urdf_sha256,
                      joint_names=robot.joint_names, obs_layout=env.obs_layout, action_mode=cfg.task.action_mode,
                      rate_hz=cfg.task.control_hz, action_scaling=env.model.action_scaling(), extra=extra)
        os.replace(art / WEIGHTS_FILE, out / WEIGHTS_FILE)
        os.replace(art / MANIFEST_FILE, out / MANIFEST_FILE)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
