"""`tether inspect`: the summary of a recording, rebuilt from the .rrd alone; or open it in the viewer.

Everything printed comes from the file (``tether.runtime.recording.summarize``), never from a side
file. ``--open`` starts the native viewer, ``--web`` serves the web viewer on 127.0.0.1 only; both
run the rerun CLI with tether's analytics-off environment (``rerun_env``).
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import time
import urllib.parse
from pathlib import Path
from typing import Any

from tether.tools.cli import EXIT_FAILED, EXIT_OK, CommandError, emit_json, info


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inspect", help="summarize a recording (.rrd) or open it in the Rerun viewer",
                       description="Read a tether recording back and print its summary: duration, ticks, rate, "
                                   "interventions per constraint, stops, closest collision approach, timing.")
    p.add_argument("path", help="a recording written by `tether deploy`, `tether hil` or `tether fuzz --log`, "
                                "or a training run's training.rrd")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    view = p.add_mutually_exclusive_group()
    view.add_argument("--open", action="store_true", help="open the recording in the native Rerun viewer")
    view.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 (Ctrl-C stops)")
    p.add_argument("--port", type=int, default=9876, help="viewer gRPC port on 127.0.0.1 (default 9876)")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port on 127.0.0.1 (default 9090)")
    p.set_defaults(func=run_inspect)


def load_summary(path: Path) -> dict[str, Any]:
    from tether.runtime.recording import summarize

    if not path.is_file():
        raise CommandError(f"{path}: no such file" if not path.exists() else f"{path}: not a file")
    try:
        s = summarize(path)
    except FileNotFoundError:
        raise CommandError(f"{path}: no such file") from None
    except (ValueError, OSError, RuntimeError) as exc:
        raise CommandError(str(exc) if str(path) in str(exc) else f"{path}: not a readable recording ({exc})") from None
    if not s["ticks"]:
        raise CommandError(f"{path}: no ticks in this recording (not written by tether deploy?)")
    return s


def load_training_summary(path: Path) -> dict[str, Any] | None:
    """The summary of a training recording, or None where ``path`` is not one."""
    from tether.policies.training import is_training_recording, summarize_training

    if not path.is_file():
        return None
    try:
        return summarize_training(path) if is_training_recording(path) else None
    except (ValueError, OSError, RuntimeError):
        return None  # load_summary says what is wrong with the file


def run_inspect(args: argparse.Namespace) -> int:
    path = Path(args.path)
    for flag in ("port", "web_port"):
        if not 1 <= getattr(args, flag) <= 65535:
            raise CommandError(f"--{flag.replace('_', '-')} must be a TCP port (1-65535)")
    training = load_training_summary(path)
    s = training if training is not None else load_summary(path)
    if args.json:
        emit_json(s)
    elif training is not None:
        print_training_summary(training)
    else:
        print_summary(s)
    if args.open:
        return _open(path, args.port)
    if args.web:
        return _serve_web(path, args.port, args.web_port)
    return EXIT_OK


def _open(path: Path, port: int) -> int:
    from tether.runtime.recording import open_viewer

    proc = open_viewer(path, port=port)
    time.sleep(1.5)  # a viewer without a display exits at once: say so instead of pretending
    code = proc.poll()
    if code not in (None, 0):
        info(f"tether inspect: the Rerun viewer exited with code {code} (no display? try --web)")
        return EXIT_FAILED
    info(f"opened {path} in the Rerun viewer (pid {proc.pid})")
    return EXIT_OK


def _serve_web(path: Path, port: int, web_port: int) -> int:
    from tether.runtime.recording import RecordingFileServer, open_viewer

    # Ctrl-C and SIGTERM stop the server even where SIGINT came in ignored (a job started with '&'
    # by a script ignores it, and Python then never raises KeyboardInterrupt).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    # The page loads the file over HTTP from this process, not from the viewer's gRPC server: that
    # server spins a core for as long as it holds a file (see open_viewer), and idles without one.
    files = RecordingFileServer(path)
    proc = open_viewer(None, web=True, port=port, web_port=web_port)
    # However this process ends (Ctrl-C at any point, an error), the server goes with it: a viewer
    # left behind would keep the ports, and the terminal's pipes, open.
    try:
        url = urllib.parse.quote(files.url, safe="")
        info(f"serving {path}: open http://127.0.0.1:{web_port}/?url={url}  (Ctrl-C stops)")
        code = proc.wait()
    except KeyboardInterrupt:
        return EXIT_OK
    finally:
        files.close()
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    if code:
        info(f"tether inspect: the web viewer exited with code {code} (port {web_port} or {port} in use?)")
        return EXIT_FAILED
    return EXIT_OK


def _us(p: dict[str, float] | None) -> str:
    return "n/a" if not p else f"p50 {p['p50']:.0f}, p99 {p['p99']:.0f}, max {p['max']:.0f} us"


def print_summary(s: dict[str, Any]) -> None:
    dur = f"{s['duration_s']:.3f} s" if s["duration_s"] is not None else "n/a"
    rate = f"{s['rate_hz']:.1f} Hz" if s["rate_hz"] else "n/a"
    nominal = f" (nominal {s['rate_hz_nominal']:g} Hz)" if s.get("rate_hz_nominal") else ""
    print(f"{s['path']}: {s.get('robot') or '?'}, policy {s.get('policy') or '?'}"
          + ("" if s["complete"] else "  [INCOMPLETE: no footer, the writer was killed]"))
    print(f"duration {dur}, {s['ticks']} ticks ({s['first_tick']}-{s['last_tick']}), achieved {rate}{nominal}")
    print(f"tick compute: {_us(s['tick_us'])}; overruns {s['overruns']}")
    for stage, p in s["stage_us"].items():
        print(f"  {stage:<8} {_us(p)}")
    active = sorted(((k, v) for k, v in s["interventions"].items() if v), key=lambda kv: -kv[1])
    print(f"interventions: {s['constraint_ticks']} of {s['ticks']} ticks with a constraint active "
          f"({len(active)} constraint(s)); {s['intervention_ticks']} ticks with a changed command (stops included)")
    for name, n in active:
        print(f"  {name:<48} {n:>7} ticks")
    if s["stops"]:
        for st in s["stops"]:
            print(f"stop at tick {st['tick']} ({st['time_s']:.3f} s): category {st['category']}: {st['reason']}")
    else:
        print("stops: none")
    if s["min_collision_distance_m"] is not None:
        print(f"closest collision approach: {s['min_collision_distance_m'] * 1e3:.1f} mm "
              f"({s['min_collision_pair']}) at tick {s['min_collision_tick']}")
    viol = s.get("violations") or {}
    if viol:
        for kind, v in viol.items():
            print(f"VIOLATION {kind}: {v['checks']} check(s), first at tick {v['first_tick']} ({v['first']})")
    else:
        print("violations: none recorded")
    ev = s["events"]
    if ev["count"]:
        print(f"events: {ev['count']} ({', '.join(f'{k} {v}' for k, v in ev['by_level'].items())})")
    print(f"open it: tether inspect {s['path']} --open   (or --web, or: rerun {s['path']})")


def _eval(ev: dict[str, Any] | None) -> str:
    if not ev:
        return "none"
    return f"step {int(ev['step'])}: success {ev['success_rate']:.2f}, mean return {ev['mean_return']:.1f}"


def print_training_summary(s: dict[str, Any]) -> None:
    wall = f"{s['wall_s'] / 60:.1f} min" if s.get("wall_s") is not None else "n/a"
    print(f"{s['path']}: training run, {s['steps']} steps, {s['episodes']} episodes, wall time {wall}"
          + ("" if s["complete"] else "  [no end-of-run summary: the run did not finish]"))
    print(f"best evaluation: {_eval(s['best_eval'])}")
    print(f"last evaluation: {_eval(s['last_eval'])} ({s['evaluations']} evaluations)")
    if s.get("stopped"):
        print(f"stopped: {s['stopped']}")
    print(f"open it: tether inspect {s['path']} --web   (or --open)")
