"""`tether train` and `tether eval`: train a DDPG/TD3/SAC policy on a task in the twin; evaluate an artifact.

Every argument is checked before anything is built (exit 2, one line naming it). ``tether train``
writes its outputs into ``--out`` (see :mod:`tether.policies.training`): the directory is the policy
artifact that ``tether eval --policy`` and ``tether deploy --policy`` take.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from tether.tools.cli import EXIT_OK, CommandError, emit_json, info
from tether.tools.cluster import add_ray_arguments, ray_arguments

ROBOT_HELP = "robot name (see `tether robots`), URDF path or robot TOML (see `tether robots init`)"
TASKS = ("reach", "track")
MAX_THREADS = 1024  # torch.set_num_threads: libgomp aborts allocating ~1e9
ALGOS = ("ddpg", "td3", "sac")
ACTION_MODES = ("torque", "gravity_residual", "joint_delta")
RANDOMIZE = ("off", "light", "full")
DEFAULT_ACTION_MODE = "joint_delta"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a DDPG/TD3/SAC policy on a task in the MuJoCo twin",
                       description="Train a policy on the robot's MuJoCo twin (optionally behind the safety layer); "
                                   "progress on stderr; the output directory is the policy artifact.")
    p.add_argument("--robot", required=True, help=ROBOT_HELP)
    p.add_argument("--task", default="reach", help=f"{' | '.join(TASKS)} (default reach)")
    p.add_argument("--algo", default="sac", help=f"{' | '.join(ALGOS)} (default sac)")
    p.add_argument("--steps", required=True, help="env steps in total (counting resumed ones)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (checkpoints, curves, artifact)")
    p.add_argument("--seed", default="0", help="seed (default 0): the same seed gives the same run on CPU")
    p.add_argument("--shielded", action="store_true", help="train with the safety layer filtering every torque")
    p.add_argument("--action-mode", default=DEFAULT_ACTION_MODE,
                   help=f"{' | '.join(ACTION_MODES)} (default {DEFAULT_ACTION_MODE})")
    p.add_argument("--device", default="cpu", help="cpu | cuda (default cpu)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--stop-success", metavar="RATE", help="stop when an evaluation's success rate reaches this")
    p.add_argument("--stop-return", metavar="R", help="stop when an evaluation's mean return reaches this")
    p.add_argument("--eval-every", default="5000", metavar="N", help="env steps between evaluations (default 5000)")
    p.add_argument("--eval-episodes", default="20", metavar="N", help="episodes per evaluation (default 20)")
    p.add_argument("--checkpoint-every", metavar="N", help="env steps between checkpoints (default: --eval-every)")
    p.add_argument("--rate", default="100", metavar="HZ", help="control rate (default 100; physics 1 ms)")
    p.add_argument("--episode-s", metavar="S", help="episode time limit (default: reach 2 s, track 4 s)")
    p.add_argument("--hidden", default="256,256", metavar="W,W", help="hidden layer widths (default 256,256)")
    p.add_argument("--batch-size", default="256", metavar="N", help="batch size (default 256)")
    p.add_argument("--gamma", default="auto", metavar="G",
                   help="discount (default auto: 0.95 at 100 Hz, i.e. a 0.2 s horizon at any rate)")
    p.add_argument("--learning-starts", metavar="N", help="random steps before learning (default: the algorithm's)")
    p.add_argument("--updates-per-step", default="1", metavar="K", help="gradient steps per env step (default 1)")
    p.add_argument("--intervention-penalty", default="0", metavar="W",
                   help="reward weight on |tau_safe - tau_cmd| / tau_max when shielded (default 0)")
    p.add_argument("--randomize", default="off", metavar="SPEC",
                   help=f"domain randomisation: {' | '.join(RANDOMIZE)}, key=lo:hi,... or a TOML file (default off)")
    p.add_argument("--safety-config", metavar="TOML", help="SafetyConfig file ([safety] table) for --shielded")
    p.add_argument("--twin-config", metavar="TOML", help="train on this twin (a file `tether identify` writes); "
                                                        "--randomize draws around it")
    p.add_argument("--keep-best", action="store_true",
                   help="the artifact in --out is the best evaluation's policy (also kept in --out/best), "
                        "not the last one")
    p.add_argument("--threads", default="2", metavar="N", help="torch threads (default 2)")
    p.add_argument("--tensorboard", metavar="DIR", help="also write the curves as TensorBoard scalars in DIR "
                                                        "(pip install 'tether[tensorboard]')")
    p.add_argument("--json", action="store_true", help="print one JSON summary at the end")
    p.set_defaults(func=run_train)

    e = sub.add_parser("eval", help="evaluate a policy artifact on its task (deterministic episodes)",
                       description="Run N deterministic episodes of an artifact's task and report success rate, "
                                   "mean return and safety interventions per episode.")
    e.add_argument("--policy", required=True, metavar="DIR", help="policy artifact directory")
    e.add_argument("--episodes", default="50", metavar="N", help="episodes (default 50)")
    e.add_argument("--seed", default="0", help="episode k resets with seed + k (default 0)")
    e.add_argument("--shielded", action="store_true",
                   help="the safety layer filters every torque (as deployed); without it the layer only watches "
                        "and interventions count the ticks it would have changed the command")
    e.add_argument("--robot", help="refuse unless the artifact is for this robot: a name, URDF path or robot TOML "
                                   "(default: the artifact's, by name)")
    e.add_argument("--rate", metavar="HZ", help="refuse unless the artifact runs at this rate (default: its own)")
    e.add_argument("--randomize", default="off", metavar="SPEC",
                   help=f"evaluate under domain randomisation: {' | '.join(RANDOMIZE)}, key=lo:hi,... or a TOML file")
    e.add_argument("--matrix", nargs="?", const="default", metavar="SPEC",
                   help="a transfer matrix: the episodes on the nominal twin and on each cell of a grid (default: "
                        "mass, payload, friction, latency, q noise and the CAN path; SPEC: cells separated by ';', "
                        "each can, nominal or key=value,...)")
    e.add_argument("--png", metavar="PATH.png", help="--matrix: also write its heat map")
    e.add_argument("--rrd", metavar="PATH.rrd", help="--matrix: also write it as a Rerun recording")
    add_ray_arguments(e, "matrix cells (--matrix)")
    e.add_argument("--twin-config", metavar="TOML", help="evaluate on this twin (a file `tether identify` writes)")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=run_eval)


# ------------------------------------------------------------------------ argument checks

def robot_spec(value: str) -> str:
    """--robot as the run records it: a name as given, a URDF or robot TOML as an absolute path."""
    from tether.robots.catalog import is_robot_file

    return str(Path(value).expanduser().resolve()) if is_robot_file(value) else value


def _number(value: str | None, flag: str, *, integer: bool = False, positive: bool = False,
            nonneg: bool = False, fraction: bool = False, maximum: float | None = None) -> Any:
    from tether.tools.deploy_cmd import number

    return number(value, flag, integer=integer, positive=positive, nonneg=nonneg, fraction=fraction,
                  maximum=maximum)


def randomization_arg(value: str) -> Any:
    """--randomize SPEC as a DomainRandomization (None: off), or CommandError in one line."""
    from tether.policies.tasks import DomainRandomization, TaskError

    if str(value).strip() == "off":
        return None
    try:
        return DomainRandomization.parse(value)
    except TaskError as exc:
        raise CommandError(f"--randomize: {exc}") from None


def _twin_dict(path: str | None, robot_spec_: str) -> dict[str, Any] | None:
    """--twin-config as the TaskConfig's ``twin`` (checked against the robot), or None."""
    if path is None:
        return None
    from tether.robots import load
    from tether.tools.deploy_cmd import twin_config_arg

    return twin_config_arg(path, load(robot_spec_)).to_dict()


def _choice(value: str, flag: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise CommandError(f"{flag} {value!r} is not known; choose one of: {', '.join(choices)}")
    return value


def _hidden(value: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(x) for x in value.split(","))
    except ValueError:
        raise CommandError(f"--hidden {value!r}: expected comma-separated widths, e.g. 256,256") from None
    if not sizes or any(s < 1 or s > 4096 for s in sizes):
        raise CommandError(f"--hidden {value!r}: widths must be 1..4096")
    return sizes


def _device(value: str) -> str:
    _choice(value, "--device", ("cpu", "cuda"))
    if value == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise CommandError("--device cuda: torch sees no CUDA device here (this torch build: "
                               f"{torch.__version__})")
    return value


def _safety_fields(path: str) -> dict[str, Any]:
    """The SafetyConfig fields a TOML file sets (validated; JSON-able, for the run and the manifest)."""
    import dataclasses

    from tether.safety import SafetyConfig

    if not Path(path).is_file():
        raise CommandError(f"--safety-config {path!r}: no such file")
    cfg = SafetyConfig.from_toml(path)  # ConfigError (a TetherError) names a bad key: exit 2
    default = SafetyConfig()
    return {f.name: (list(v) if isinstance(v, tuple) else v) for f in dataclasses.fields(cfg)
            if (v := getattr(cfg, f.name)) != getattr(default, f.name)}


def build_run_config(args: argparse.Namespace) -> Any:
    """The RunConfig of ``tether train``'s arguments, or CommandError naming the first bad one."""
    from tether.policies.tasks import RewardWeights, TaskConfig, TaskError
    from tether.policies.training import RunConfig

    task = _choice(args.task, "--task", TASKS)
    algo = _choice(args.algo, "--algo", ALGOS)
    mode = _choice(args.action_mode, "--action-mode", ACTION_MODES)
    steps = _number(args.steps, "--steps", integer=True, positive=True)
    seed = _number(args.seed, "--seed", integer=True, nonneg=True)
    stop_success = _number(args.stop_success, "--stop-success", fraction=True)
    stop_return = _number(args.stop_return, "--stop-return")
    eval_every = _number(args.eval_every, "--eval-every", integer=True, nonneg=True)
    eval_episodes = _number(args.eval_episodes, "--eval-episodes", integer=True, positive=True)
    ckpt = _number(args.checkpoint_every, "--checkpoint-every", integer=True, nonneg=True)
    rate = _number(args.rate, "--rate", positive=True)
    episode_s = _number(args.episode_s, "--episode-s", positive=True)
    hidden = _hidden(args.hidden)
    batch = _number(args.batch_size, "--batch-size", integer=True, positive=True)
    gamma = None if args.gamma == "auto" else _number(args.gamma, "--gamma", fraction=True)
    starts = _number(args.learning_starts, "--learning-starts", integer=True, nonneg=True)
    ups = _number(args.updates_per_step, "--updates-per-step", positive=True)
    penalty = _number(args.intervention_penalty, "--intervention-penalty", nonneg=True)
    threads = _number(args.threads, "--threads", integer=True, positive=True, maximum=MAX_THREADS)
    randomization = randomization_arg(args.randomize)
    if (stop_success is not None or stop_return is not None or args.keep_best) and not eval_every:
        raise CommandError("--stop-success / --stop-return / --keep-best need evaluations (--eval-every > 0)")
    if penalty and not args.shielded:
        raise CommandError("--intervention-penalty needs --shielded (there are no interventions without the layer)")
    device = _device(args.device)
    safety = _safety_fields(args.safety_config) if args.safety_config else {}
    if safety and not args.shielded:
        raise CommandError("--safety-config needs --shielded (the layer is only in the loop when shielded)")
    try:
        tc = TaskConfig(task=task, action_mode=mode, control_hz=rate, episode_s=episode_s, shielded=args.shielded,
                        rewards=RewardWeights(intervention=penalty), safety=safety,
                        randomization=randomization, twin=_twin_dict(args.twin_config, args.robot))
    except TaskError as exc:
        raise CommandError(str(exc).replace("task control_hz", "--rate").replace("task episode_s", "--episode-s")
                           ) from None
    if gamma is None:
        from tether.policies.training import default_gamma

        gamma = default_gamma(rate)
    agent: dict[str, Any] = {"hidden_sizes": list(hidden), "batch_size": batch, "gamma": gamma}
    if starts is not None:
        agent["learning_starts"] = starts
    return RunConfig(robot=robot_spec(args.robot), task=tc, algo=algo, steps=steps, seed=seed, device=device,
                     agent=agent,
                     updates_per_step=ups, eval_every=eval_every, eval_episodes=eval_episodes, checkpoint_every=ckpt,
                     stop_success=stop_success, stop_return=stop_return, threads=threads,
                     keep_best=bool(args.keep_best))


# ------------------------------------------------------------------------ progress bar

class ProgressBar:
    """One status line on stderr: redrawn in place on a terminal, a new line per update otherwise."""

    def __init__(self, total: int, stream: Any = None, width: int = 24) -> None:
        self.total, self.width = total, width
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()

    def __call__(self, event: str, data: dict[str, Any]) -> None:
        if event == "eval":
            ret = data["mean_return"]
            inter = data.get("interventions_per_episode")
            extra = f", {inter:.1f} interventions/episode" if inter is not None else ""
            self._print(f"eval @ {data['step']}: success {data['success_rate']:.2f}, return {ret:.1f}{extra}",
                        final=True)
            return
        step, total = data["step"], data["total"]
        frac = min(step / total, 1.0)
        bar = "#" * round(frac * self.width) + "." * (self.width - round(frac * self.width))
        sps = data["steps_per_s"]
        eta = (total - step) / sps if sps > 0 else math.inf
        ret = data.get("recent_return")
        succ = data.get("success_rate")
        text = (f"[{bar}] {step}/{total} steps  {sps:.0f} steps/s  return {'-' if ret is None else f'{ret:.1f}'}  "
                f"success {'-' if succ is None else f'{succ:.2f}'}  ETA {_fmt_s(eta)}")
        self._print(text)

    def _print(self, text: str, final: bool = False) -> None:
        if self.tty:
            self.stream.write("\r\033[K" + text + ("\n" if final else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    m, sec = divmod(int(s), 60)
    return f"{m}m{sec:02d}s" if m else f"{sec}s"


# ------------------------------------------------------------------------ commands

def run_train(args: argparse.Namespace) -> int:
    cfg = build_run_config(args)
    from tether.policies.training import RunError, check_out_dir, check_resume, train_run
    from tether.robots import load

    out = Path(args.out)
    try:
        check_out_dir(out, args.resume)
        load(cfg.robot)  # unknown robot: exit 2 before anything is written
        if args.resume:
            check_resume(out, cfg)
    except RunError as exc:
        raise CommandError(str(exc)) from None
    if args.tensorboard is not None:
        from tether.policies.tensorboard import TensorBoardMissing, check_available

        try:
            check_available()
        except TensorBoardMissing as exc:
            raise CommandError(str(exc)) from None
        tb = Path(args.tensorboard)
        if tb.exists() and not tb.is_dir():
            raise CommandError(f"--tensorboard {args.tensorboard!r} is a file, not a directory")
    command = ["tether", "train", *sys.argv[2:]] if sys.argv[1:2] == ["train"] else None
    bar = None if args.json else ProgressBar(cfg.steps)
    if not args.json:
        info(f"train: {cfg.robot} {cfg.task.task} ({cfg.task.action_mode}, {cfg.task.control_hz:g} Hz"
             f"{', shielded' if cfg.task.shielded else ''}) with {cfg.algo.upper()} for {cfg.steps} steps -> {out}")
    try:
        summary = train_run(cfg, out, resume=args.resume, progress=bar, command=command,
                            tensorboard_dir=args.tensorboard)
    except RunError as exc:
        raise CommandError(str(exc)) from None
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        emit_json(summary)
    else:
        ev = summary.get("last_eval") or {}
        succ = ev.get("success_rate")
        print(f"trained {summary['steps']} steps ({summary['episodes']} episodes) in {summary['wall_s'] / 60:.1f} min"
              + (f"; stopped: {summary['stopped']}" if summary["stopped"] else ""))
        if succ is not None:
            print(f"last evaluation (step {int(ev['step'])}): success {succ:.2f}, return {ev['mean_return']:.1f}")
        if summary.get("artifact_eval"):
            print(f"kept the best evaluation's policy (step {summary['artifact_step']}, success "
                  f"{summary['artifact_eval']['success_rate']:.2f})")
        print(f"policy artifact: {out}\n  evaluate it: tether eval --policy {shlex.quote(str(out))} --episodes 50\n"
              f"  deploy it:   tether deploy --robot {cfg.robot} --policy {shlex.quote(str(out))} --duration 5")
        rrd = shlex.quote(summary["recording"])
        print(f"training curves: {summary['recording']}\n  open it:     tether inspect {rrd} --web   (or --open; "
              f"its summary: tether inspect {rrd})")
    return EXIT_OK


def _outside_training(trained: Any, evaluated: Any) -> list[str]:
    """The randomisation keys whose evaluated range leaves the trained one (``key lo:hi not in lo:hi``)."""
    if evaluated is None:
        return []
    from tether.policies.tasks import DomainRandomization

    base = trained if trained is not None else DomainRandomization()
    out = []
    for key in DomainRandomization.field_names():
        lo, hi = getattr(evaluated, key)
        tlo, thi = getattr(base, key)
        if lo < tlo - 1e-12 or hi > thi + 1e-12:
            out.append(f"{key} {lo:g}:{hi:g} (trained {tlo:g}:{thi:g})")
    return out


def _run_matrix(args: argparse.Namespace, art: Any, robot: Any, cfg: Any, cells: Any, episodes: int, seed: int,
                policy_dir: Path, robot_spec: str, address: str | None) -> int:
    from tether.tools.matrix import heatmap_png, matrix_cell, matrix_recording, print_table, run_matrix

    if not args.json:
        info(f"eval --matrix: {len(cells)} cells x {episodes} episodes of {robot.name} {cfg.task} "
             f"({art.algorithm}, {art.rate_hz:g} Hz{', shielded' if args.shielded else ''})"
             + (f" as {len(cells)} Ray tasks" if args.ray else ""))
    if args.ray:
        from tether.tools.cluster import ray_map

        jobs = [{"policy": str(policy_dir.resolve()), "robot": robot_spec, "config": cfg, "cell": cell,
                 "episodes": episodes, "seed": seed, "monitor_safety": not args.shielded} for cell in cells]
        results = ray_map(matrix_cell, jobs, address=address, workers=args.workers,
                          what="tether eval --matrix --ray")
    else:
        results = run_matrix(art, robot, cfg, cells, episodes, seed, monitor_safety=not args.shielded)
    trained = cfg.randomization
    title = (f"{policy_dir.name}: {robot.name} {cfg.task}, {episodes} episodes per cell, seed {seed}"
             f"{', shielded' if args.shielded else ''}")
    if args.png:
        heatmap_png(results, Path(args.png), title)
    if args.rrd:
        matrix_recording(results, Path(args.rrd), title)
    nominal = next((c["success_rate"] for c in results if not c["perturbation"]), None)
    worst = min(results, key=lambda c: c["success_rate"])
    out = {"policy": str(policy_dir), "robot": robot.name, "task": cfg.task, "algorithm": art.algorithm,
           "rate_hz": art.rate_hz, "episodes": episodes, "seed": seed, "shielded": bool(args.shielded),
           "trained_randomization": trained.to_dict() if trained is not None else None,
           "nominal_success_rate": nominal, "worst_cell": worst["name"], "worst_success_rate": worst["success_rate"],
           "cells": results, "png": args.png, "rrd": args.rrd}
    if args.json:
        emit_json(out)
    else:
        print_table(results)
        if nominal is not None:
            print(f"worst cell: {worst['name']} ({worst['success_rate']:.2f}; nominal {nominal:.2f}, "
                  f"{(nominal - worst['success_rate']) * 100:.0f} points lower)")
        for flag, value in (("heat map", args.png), ("recording", args.rrd)):
            if value:
                print(f"{flag}: {value}")
    return EXIT_OK


def run_eval(args: argparse.Namespace) -> int:
    episodes = _number(args.episodes, "--episodes", integer=True, positive=True)
    seed = _number(args.seed, "--seed", integer=True, nonneg=True)
    rate = _number(args.rate, "--rate", positive=True)
    randomization = randomization_arg(args.randomize)
    if args.matrix is None and (args.png or args.rrd):
        raise CommandError("--png / --rrd need --matrix")
    if args.matrix is None and args.ray:
        raise CommandError("--ray spreads the cells of --matrix: it needs --matrix")
    address = ray_arguments(args)
    if args.matrix is not None and randomization is not None:
        raise CommandError("--matrix and --randomize: the matrix's cells are the twins it evaluates on")
    for flag, value, suffix in (("--png", args.png, ".png"), ("--rrd", args.rrd, ".rrd")):
        path = Path(value) if value is not None else None
        if path is not None and (path.suffix != suffix or not path.parent.is_dir() or path.is_dir()):
            raise CommandError(f"{flag} {value!r}: expected a {suffix} file in an existing directory")
    policy_dir = Path(args.policy)
    if not policy_dir.is_dir():
        raise CommandError(f"--policy {args.policy!r} is not a directory")
    from tether.policies.artifact import load_artifact
    from tether.policies.deploy import check_against_robot, task_config_of
    from tether.policies.evaluation import evaluate_policy
    from tether.policies.tasks import TaskModel, TetherEnv
    from tether.robots import load

    # the artifact's own claims first (corrupted files, unknown robot), then this machine's robot
    from tether.robots.catalog import is_robot_file
    from tether.robots.errors import UnknownRobotError

    if args.robot is not None and is_robot_file(args.robot):  # a URDF or robot TOML: its robot's name counts
        robot = load(args.robot)
        art = load_artifact(policy_dir, expect_robot=robot.name, expect_rate_hz=rate)
    else:
        art = load_artifact(policy_dir, expect_robot=args.robot, expect_rate_hz=rate)
        try:
            robot = load(art.robot_name)
        except UnknownRobotError:
            raise CommandError(f"the policy was trained for robot {art.robot_name!r}, which is not a robot name "
                               "tether knows: pass --robot with its URDF or robot TOML") from None
    art = load_artifact(policy_dir, expect_robot=robot.name, expect_urdf_sha256=robot.urdf_sha256,
                        expect_joint_names=robot.joint_names, expect_rate_hz=rate)
    cfg = task_config_of(art)
    trained = cfg.randomization
    from tether.tools.deploy_cmd import twin_config_arg

    twin_config = twin_config_arg(args.twin_config, robot)
    if twin_config is not None:
        cfg = cfg.replace(twin=twin_config.to_dict())
    if args.matrix is not None:
        from tether.tools.matrix import parse_cells

        cells = parse_cells(args.matrix, robot)
    cfg = cfg.replace(shielded=bool(args.shielded))
    check_against_robot(art, TaskModel(robot, cfg))
    if args.matrix is not None:
        robot_spec = str(Path(args.robot).resolve()) if args.robot is not None and is_robot_file(args.robot) \
            else robot.name  # what a Ray worker loads the same robot from
        return _run_matrix(args, art, robot, cfg, cells, episodes, seed, policy_dir, robot_spec, address)
    outside = _outside_training(trained, randomization)
    if outside and not args.json:
        info(f"eval: outside what the policy was trained with: {', '.join(outside)}")
    env = TetherEnv(robot, config=cfg.replace(randomization=randomization), monitor_safety=not args.shielded)
    result = evaluate_policy(env, art.act, episodes, seed)
    env.close()
    result.update(policy=str(policy_dir), robot=robot.name, task=cfg.task, algorithm=art.algorithm,
                  action_mode=cfg.action_mode, rate_hz=art.rate_hz, randomize=args.randomize, seed=seed,
                  randomization=randomization.to_dict() if randomization is not None else None,
                  trained_randomization=trained.to_dict() if trained is not None else None,
                  outside_training=outside)
    if args.json:
        emit_json(result)
    else:
        inter = result["interventions_per_episode"]
        how = "applied" if args.shielded else "would-be (layer watching)"
        print(f"{episodes} episodes of {robot.name} {cfg.task} ({art.algorithm}, {cfg.action_mode}, "
              f"{art.rate_hz:g} Hz{', shielded' if args.shielded else ''}) in {result['wall_s']:.1f} s")
        if outside:
            print(f"outside training: {'; '.join(outside)}")
        print(f"success rate {result['success_rate']:.2f}, mean return {result['mean_return']:.1f} "
              f"(std {result['std_return']:.1f}), final distance {result['mean_final_distance_m'] * 100:.1f} cm")
        print(f"safety: {inter:.2f} {how} interventions per episode, {result['stops_per_episode']:.2f} stops per "
              f"episode, {result['failures']} failures")
    return EXIT_OK
