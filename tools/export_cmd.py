"""`tether export` and `tether import-sb3`: policies out to ONNX, Stable-Baselines3 policies in."""

from __future__ import annotations

import argparse
from pathlib import Path

from tether.tools.cli import EXIT_OK, CommandError, emit_json, info


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a policy artifact to ONNX (checked in onnxruntime)",
                       description="Write a policy artifact's deterministic actor (normaliser included) as ONNX: "
                                   "obs (batch, obs_dim) float32 -> action (batch, act_dim) in [-1, 1]. The file is "
                                   "run in onnxruntime and refused unless it matches the artifact to 1e-5. Needs "
                                   "pip install 'tether[onnx]'.")
    p.add_argument("artifact", metavar="ARTIFACT", help="policy artifact directory")
    p.add_argument("--onnx", required=True, metavar="OUT.onnx", help="output file")
    p.add_argument("--force", action="store_true", help="replace OUT.onnx if it exists")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_export)

    q = sub.add_parser("import-sb3", help="make a tether artifact from a Stable-Baselines3 SAC/TD3/DDPG zip",
                       description="Read only the zip's policy.pth (torch.load(weights_only=True); its pickled "
                                   "'data' is never read) and write its deterministic actor as a tether artifact "
                                   "for the task it was trained on, which `tether deploy` runs behind the safety "
                                   "layer. Give the task as the env was made: by id (tether/Reach-v0) the task "
                                   "defaults apply.")
    q.add_argument("model", metavar="MODEL.zip", help="a Stable-Baselines3 model saved with model.save()")
    q.add_argument("--task", required=True, help="reach | track")
    q.add_argument("--robot", default="panda", help="robot name, URDF path or robot TOML (default panda, the env "
                                                    "ids' robot)")
    q.add_argument("--out", required=True, metavar="DIR", help="artifact directory to write")
    q.add_argument("--action-mode", help="torque | gravity_residual | joint_delta (default: the task's, "
                                         "gravity_residual)")
    q.add_argument("--rate", metavar="HZ", help="control rate it was trained at (default: the task's, 100)")
    q.add_argument("--episode-s", metavar="S", help="episode length it was trained with (default: the task's)")
    q.add_argument("--force", action="store_true", help="replace DIR if it exists")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=run_import_sb3)


def run_export(args: argparse.Namespace) -> int:
    out = Path(args.onnx)
    if out.suffix != ".onnx":
        raise CommandError(f"--onnx {args.onnx!r} must end in .onnx")
    if out.exists() and not args.force:
        raise CommandError(f"--onnx {args.onnx!r} exists (--force replaces it)")
    if not Path(args.artifact).is_dir():
        raise CommandError(f"{args.artifact!r} is not a policy artifact directory")
    from tether.policies.interop import export_onnx

    rep = export_onnx(args.artifact, out)
    if args.json:
        emit_json(rep)
    else:
        print(f"wrote {out}: obs ({rep['obs_dim']}) -> action ({rep['act_dim']}), opset {rep['opset']}; "
              f"onnxruntime {rep['onnxruntime']} matches the artifact to {rep['max_abs_error']:.2g} "
              f"(tolerance {rep['tolerance']:g}) on {rep['samples']} observations")
    return EXIT_OK


def run_import_sb3(args: argparse.Namespace) -> int:
    from tether.tools.train_cmd import ACTION_MODES, TASKS, _choice, _number

    _choice(args.task, "--task", TASKS)
    changes: dict[str, object] = {"task": args.task}
    if args.action_mode is not None:
        changes["action_mode"] = _choice(args.action_mode, "--action-mode", ACTION_MODES)
    if args.rate is not None:
        changes["control_hz"] = _number(args.rate, "--rate", positive=True)
    if args.episode_s is not None:
        changes["episode_s"] = _number(args.episode_s, "--episode-s", positive=True)
    out = Path(args.out)
    if out.exists() and not args.force:
        raise CommandError(f"--out {args.out!r} exists (--force replaces it)")
    if not Path(args.model).is_file():
        raise CommandError(f"{args.model!r}: no such file")
    from tether.policies.interop import import_sb3
    from tether.policies.tasks import TaskConfig, TaskError
    from tether.robots import load

    try:
        cfg = TaskConfig.from_dict({**TaskConfig().to_dict(), **changes})
    except TaskError as exc:
        raise CommandError(str(exc)) from None
    robot = load(args.robot)
    rep = import_sb3(args.model, out, robot, cfg, overwrite=args.force)
    if args.json:
        emit_json(rep)
    else:
        info(f"read {Path(args.model).name}: policy.pth only (weights_only), the pickled 'data' left unread")
        print(f"wrote {out}: {rep['algorithm']} actor {rep['obs_dim']} -> {rep['hidden_sizes']} -> {rep['act_dim']} "
              f"for {rep['robot']} {rep['task']} ({rep['action_mode']}, {rep['rate_hz']:g} Hz)\n"
              f"  deploy it: tether deploy --robot {args.robot} --policy {out} --duration 5")
    return EXIT_OK
