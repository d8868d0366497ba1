"""`tether robots`: list, show and check robot descriptions."""

from __future__ import annotations

import argparse

from tether.tools.cli import EXIT_FAILED, EXIT_OK, CommandError, emit_json, info

ROBOT_HELP = "robot name (see `tether robots`), URDF path or robot TOML (see `tether robots init`)"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robots", help="list, show and check robots",
                       description="List supported robots, show one, or check it against its MuJoCo twin.")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--all", action="store_true", help="also list every example-robot-data loader")
    p.add_argument("--check", action="store_true",
                   help="load, twin-check and fuzz each robot listed; print the table (loads / twin check / "
                        "fuzz / why not); exit 1 if a robot that loads fails its check or fuzz")
    p.add_argument("--only", metavar="NAMES", help="with --check: only these robots (comma-separated names, "
                                                   "URDF paths or robot TOMLs)")
    p.add_argument("--fuzz-ticks", type=int, default=2000, metavar="N", help="with --check: fuzz ticks per robot "
                                                                              "(default 2000)")
    p.add_argument("--markdown", action="store_true", help="with --check: print the table as Markdown")
    p.set_defaults(func=run_list)
    rs = p.add_subparsers(dest="robots_command", metavar="ACTION")
    ls = rs.add_parser("list", help="supported robots (what `tether robots` alone prints)")
    ls.add_argument("--json", action="store_true", help="print one JSON object")
    ls.add_argument("--all", action="store_true", help="also list every example-robot-data loader")
    ls.set_defaults(func=run_list)
    init = rs.add_parser("init", help="print a robot TOML for a URDF (found values, MISSING ones commented)",
                         description="Print a robot TOML for URDF on stdout: `tether robots init arm.urdf > "
                                     "arm.toml`, fill in the MISSING values, then --robot arm.toml anywhere.")
    init.add_argument("urdf", help="the robot's URDF file")
    init.add_argument("--srdf", help="its SRDF (default: one found beside the URDF)")
    init.add_argument("--package-dir", action="append", default=[], metavar="DIR",
                      help="where package:// URIs resolve (repeatable; default: the URDF's parent folders)")
    init.add_argument("--name", help="robot name (default: the URDF's <robot name>)")
    init.set_defaults(func=run_init)
    show = rs.add_parser("show", help="joints, limits, collision pairs, reference configurations")
    show.add_argument("name", help=ROBOT_HELP)
    show.add_argument("--json", action="store_true", help="print one JSON object")
    show.set_defaults(func=run_show)
    check = rs.add_parser("check", help="compare Pinocchio with the MuJoCo twin; exit 1 if a bound is broken")
    check.add_argument("name", help=ROBOT_HELP)
    check.add_argument("--states", type=int, default=100, help="random states for the dynamics check (default 100)")
    check.add_argument("--postures", type=int, default=200, help="random postures, collision check (default 200)")
    check.add_argument("--seed", type=int, default=0)
    check.add_argument("--json", action="store_true", help="print one JSON object")
    check.set_defaults(func=run_check)


def run_list(args: argparse.Namespace) -> int:
    from tether.robots import SUPPORTED, load
    from tether.robots.catalog import available

    if args.check:
        return run_table(args)
    if args.only:
        raise CommandError("--only goes with --check")
    rows = []
    for name in SUPPORTED:
        r = load(name)
        rows.append({"name": name, "dof": r.nv, "source": f"example-robot-data:{r.config.loader or name}",
                     "supported": True})
    if args.all:
        for name in available():
            if name not in SUPPORTED:
                rows.append({"name": name, "dof": None, "source": f"example-robot-data:{name}", "supported": False})
    if args.json:
        emit_json({"robots": rows})
        return EXIT_OK
    print(f"{'name':<28}{'DOF':>4}  source")
    for row in rows:
        dof = "" if row["dof"] is None else row["dof"]
        print(f"{row['name']:<28}{dof:>4}  {row['source']}{'' if row['supported'] else '  (loadable, untested)'}")
    if not args.all:
        print("\n`tether robots --all` lists every example-robot-data loader; "
              "any with effort and velocity limits loads.")
    return EXIT_OK


def run_show(args: argparse.Namespace) -> int:
    from tether.robots import load

    r = load(args.name)
    d = r.describe()
    if args.json:
        emit_json(d)
        return EXIT_OK
    print(f"{r.name}: {r.nv} controlled joints (nq={r.nq}), end-effector frame '{r.ee_frame}'")
    print(f"URDF: {d['urdf']}\nSRDF: {d['srdf']}")
    print(f"{'joint':<22}{'q_min':>10}{'q_max':>10}{'v_max':>10}{'tau_max':>10}  unit")
    lim = r.limits
    for i, j in enumerate(r.joints):
        print(f"{j.name:<22}{lim.q_min[i]:>10.4f}{lim.q_max[i]:>10.4f}{lim.v_max[i]:>10.3f}{lim.tau_max[i]:>10.2f}"
              f"  {j.unit}, {j.unit}/s, {'N' if j.unit == 'm' else 'Nm'}")
    if r.locked_joints:
        print("locked: " + ", ".join(f"{k}={v:g}" for k, v in r.locked_joints.items()))
    print(f"self-collision pairs: {len(r.collision.pairs)}"
          + (f" (auto-disabled, touching at home: {', '.join(r.collision.auto_disabled)})"
             if r.collision.auto_disabled else ""))
    print(f"reference configurations (home = '{r.home_name}'):")
    for k, v in d["reference_configurations"].items():
        print(f"  {k}: [{', '.join(f'{x:.4f}' for x in v)}]")
    return EXIT_OK


def run_check(args: argparse.Namespace) -> int:
    from tether.robots import load
    from tether.robots.check import check_robot
    if args.states < 1 or args.postures < 1:
        raise CommandError("--states and --postures must be >= 1")
    r = load(args.name)
    if not args.json:
        info(f"checking {r.name} on {args.states} random states and {args.postures + 1} postures ...")
    rep = check_robot(r, states=args.states, postures=args.postures, seed=args.seed)
    if args.json:
        emit_json(rep.as_dict())
    else:
        print(f"max |M_pin - M_mujoco|      {rep.max_mass_matrix_error:.3g}")
        print(f"max |g_pin - g_mujoco|      {rep.max_gravity_error:.3g} Nm")
        print(f"max |h_pin - h_mujoco|      {rep.max_nonlinear_error:.3g} Nm")
        print(f"max EE pose error           {rep.max_ee_pose_error:.3g}")
        print(f"gravity-hold drift (2 s)    {rep.gravity_hold_drift_rad:.3g} rad")
        print(f"self-collision agreement    {rep.collision_agreement:.1%} over {rep.collision_postures} postures "
              f"({rep.collision_postures_in_collision} in collision)")
        print(f"collision query             p50 {rep.collision_query_us['p50']:.1f} us, "
              f"p99 {rep.collision_query_us['p99']:.1f} us ({rep.collision_pairs} pairs)")
        print("OK" if rep.ok else "FAILED: " + "; ".join(rep.failures))
    return EXIT_OK if rep.ok else EXIT_FAILED


def run_init(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tether.robots.errors import RobotDescriptionError
    from tether.robots.template import robot_toml

    urdf = Path(args.urdf)
    if urdf.suffix.lower() != ".urdf":
        raise CommandError(f"{args.urdf!r} is not a .urdf file")
    if not urdf.is_file():
        raise RobotDescriptionError(str(urdf), "URDF file not found")
    if args.srdf and not Path(args.srdf).is_file():
        raise RobotDescriptionError(args.srdf, "SRDF file not found")
    pkg = [Path(p) for p in args.package_dir] or None
    print(robot_toml(urdf, srdf=args.srdf, package_dirs=pkg, name=args.name), end="")
    return EXIT_OK


def run_table(args: argparse.Namespace) -> int:
    from tether.robots import SUPPORTED
    from tether.robots.catalog import available
    from tether.tools.robots_table import survey_robot, table_lines

    if args.fuzz_ticks < 1:
        raise CommandError("--fuzz-ticks must be >= 1")
    if args.only:
        names = [n.strip() for n in args.only.split(",") if n.strip()]
        if not names:
            raise CommandError("--only needs at least one robot name")
    else:
        names = list(SUPPORTED) + ([n for n in available() if n not in SUPPORTED] if args.all else [])
    rows = []
    for name in names:
        if not args.json:
            info(f"checking {name} ...")
        rows.append(survey_robot(name, fuzz_ticks=args.fuzz_ticks))
    failed = [r.name for r in rows if r.loads and not r.works]
    if args.json:
        emit_json({"robots": [r.as_dict() for r in rows], "works": sum(r.works for r in rows),
                   "refused": sum(not r.loads for r in rows), "failed": failed})
    elif args.markdown:
        print("\n".join(table_lines(rows)))
    else:
        print(f"{'robot':<28}{'DOF':>4}  {'loads':<6}{'twin':<7}{'fuzz':<12}why not")
        for r in rows:
            twin = "" if r.twin_ok is None else ("ok" if r.twin_ok else "FAILED")
            fuzz = "" if r.fuzz_violations is None else f"{r.fuzz_violations}/{r.fuzz_ticks}"
            print(f"{r.name:<28}{'' if r.dof is None else r.dof:>4}  {'yes' if r.loads else 'no':<6}{twin:<7}"
                  f"{fuzz:<12}{r.why_not}")
        print(f"{sum(r.works for r in rows)} of {len(rows)} work end to end; "
              f"{sum(not r.loads for r in rows)} refused at load")
    return EXIT_FAILED if failed else EXIT_OK
