"""`tether identify`: fit the twin's joint friction, damping, armature, payload and latency to recorded runs.

Every argument and recording is checked before anything is written (exit 2, one line naming it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tether.tools.cli import EXIT_OK, CommandError, emit_json, info


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("identify", help="fit the twin (friction, damping, armature, payload, latency) to recorded runs",
                       description="System identification: fit per-joint Coulomb and viscous friction (damping), "
                                   "armature, a payload's mass and centre of mass and the command latency to the q, dq "
                                   "and torque sent of recorded runs (deploy, hil or CAN; record them with "
                                   "`--policy excite`); write a twin config that deploy, train, eval and hil take as "
                                   "--twin-config.")
    p.add_argument("recordings", nargs="+", metavar="RUN.rrd", help="recordings of one robot at one rate")
    p.add_argument("--out", required=True, metavar="TWIN.toml", help="the twin config to write")
    p.add_argument("--robot", help="the robot (default: the recording's, by name): a name, URDF or robot TOML")
    p.add_argument("--holdout", metavar="RUN.rrd", help="a recording left out of the fit: report how the nominal "
                                                        "and the identified twin replay it")
    p.add_argument("--max-latency", default="5", metavar="TICKS", help="latencies tried, 0..TICKS (default 5)")
    p.add_argument("--min-speed", default="0.05", metavar="RAD_S",
                   help="leave out equations of joints slower than this (default 0.05)")
    p.add_argument("--cutoff-hz", default="20", metavar="HZ",
                   help="low-pass cutoff for recordings over CAN (quantised; default 20)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run_identify)


def run_identify(args: argparse.Namespace) -> int:
    from tether.tools.deploy_cmd import number

    max_latency = number(args.max_latency, "--max-latency", integer=True, nonneg=True, maximum=100)
    min_speed = number(args.min_speed, "--min-speed", nonneg=True)
    cutoff = number(args.cutoff_hz, "--cutoff-hz", positive=True)
    out = Path(args.out)
    if out.suffix != ".toml":
        raise CommandError(f"--out {args.out!r}: a twin config is a .toml file")
    if out.exists() and out.is_dir():
        raise CommandError(f"--out {args.out!r} is a directory")
    if not out.parent.is_dir():
        raise CommandError(f"--out {args.out!r}: no directory {str(out.parent)!r}")
    paths = [*args.recordings, *([args.holdout] if args.holdout else [])]
    for path in paths:
        if not Path(path).is_file():
            raise CommandError(f"{path}: no such recording")
    from tether.robots import load
    from tether.runtime.identify import identify, load_run, replay_error
    from tether.runtime.recording import read_recording

    if args.robot is not None:
        robot = load(args.robot)
    else:
        try:
            name = read_recording(args.recordings[0]).info.get("robot")
        except (ValueError, OSError) as exc:
            raise CommandError(f"{args.recordings[0]}: not a tether recording ({exc})") from None
        if not isinstance(name, str):
            raise CommandError(f"{args.recordings[0]}: the recording names no robot; pass --robot")
        robot = load(name)
    runs = [load_run(p, robot) for p in args.recordings]  # IdentificationError: one line, exit 2
    holdout = load_run(args.holdout, robot) if args.holdout else None
    if holdout is not None and holdout.rate_hz != runs[0].rate_hz:
        raise CommandError(f"--holdout {args.holdout}: recorded at {holdout.rate_hz:g} Hz, the runs at "
                           f"{runs[0].rate_hz:g} Hz")
    if not args.json:
        info(f"identify: {robot.name}, {len(runs)} recording(s), {sum(len(r.q) for r in runs)} ticks at "
             f"{runs[0].rate_hz:g} Hz")
    result = identify(robot, runs, max_latency=max_latency, min_speed=min_speed, cutoff_hz=cutoff)
    twin = result.twin_config()
    summary = result.summary()
    if holdout is not None:
        nominal = replay_error(robot, holdout, None)
        fitted = replay_error(robot, holdout, twin)
        summary["replay"] = {"recording": str(args.holdout), "nominal_rms_rad": nominal, "identified_rms_rad": fitted,
                             "ratio": fitted / nominal if nominal > 0 else None}
    out.write_text(twin.to_toml())
    summary["out"] = str(out)
    if args.json:
        emit_json(summary)
        return EXIT_OK
    par = summary["parameters"]
    print(f"fitted {summary['equations']} equations: residual {summary['residual_rms_nm']:.4f} Nm rms, latency "
          f"{result.latency_ticks} ticks")
    com = ", ".join(f"{c:.4f}" for c in par["payload_com"]["value"])
    print(f"payload {par['payload_kg']['value']:.3f} +- {par['payload_kg']['std']:.3f} kg at [{com}] m (EE frame)")
    print(f"{'joint':<16}{'armature kg m^2':>22}{'damping Nm s/rad':>22}{'Coulomb Nm':>22}")
    for j in robot.joint_names:
        cells = [f"{par[k][j]['value']:.4f} +- {par[k][j]['std']:.4f}" for k in ("armature", "damping",
                                                                                 "friction_coulomb")]
        print(f"{j:<16}{cells[0]:>22}{cells[1]:>22}{cells[2]:>22}")
    if "replay" in summary:
        rp = summary["replay"]
        print(f"replay of {rp['recording']}: nominal twin {rp['nominal_rms_rad'] * 1e3:.3f} mrad rms, identified "
              f"{rp['identified_rms_rad'] * 1e3:.3f} mrad rms")
    print(f"twin config: {out}\n  use it: tether deploy --robot {robot.name} --twin-config {out} ...")
    return EXIT_OK
