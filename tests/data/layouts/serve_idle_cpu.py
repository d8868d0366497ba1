"""CPU the web viewer's server (`tether inspect RUN.rrd --web`) uses with no browser connected.

    python tests/data/layouts/serve_idle_cpu.py RUN.rrd [--settle-s 20] [--measure-s 30]

Starts the server, waits ``--settle-s``, then reads the CPU time (utime + stime from /proc) of the
rerun process and of ``tether inspect`` itself (it serves the file to the page) over ``--measure-s``
and prints one JSON object: the share of one core each used. Ends the server by its pid.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, ValueError):
                continue
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("rrd", type=Path)
    ap.add_argument("--settle-s", type=float, default=20.0)
    ap.add_argument("--measure-s", type=float, default=30.0)
    args = ap.parse_args()
    tether = shutil.which("tether", path=str(Path(sys.executable).parent)) or "tether"
    server = subprocess.Popen([tether, "inspect", str(args.rrd), "--web", "--port", str(free_port()),
                               "--web-port", str(free_port())], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        time.sleep(args.settle_s)
        (viewer,) = children(server.pid)
        c0, i0, t0 = cpu_s(viewer), cpu_s(server.pid), time.monotonic()
        time.sleep(args.measure_s)
        wall = time.monotonic() - t0
        print(json.dumps({"rrd": str(args.rrd), "settle_s": args.settle_s, "measure_s": args.measure_s,
                          "server_cpu_core_fraction": round((cpu_s(viewer) - c0) / wall, 4),
                          "inspect_process_cpu_core_fraction": round((cpu_s(server.pid) - i0) / wall, 4)}))
        return 0
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)


if __name__ == "__main__":
    sys.exit(main())
