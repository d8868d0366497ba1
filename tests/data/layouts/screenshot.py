"""Screenshot a recording's layout in the web viewer, in headless Chromium with software WebGL.

    python tests/data/layouts/screenshot.py RUN.rrd OUT.png [--wait-s 120] [--every-s 0] [--settle]

Starts ``tether inspect RUN.rrd --web`` (bound to 127.0.0.1), opens its page in Debian's
``chromium`` (``--headless=new``, SwiftShader WebGL) with a DevTools port on 127.0.0.1, waits
``--wait-s`` seconds of wall time (the viewer's wasm and the recording load while it runs: a
``--virtual-time-budget`` screenshot is taken before either is there) and saves the page through
the DevTools protocol; ``--every-s N`` also saves OUT-<t>s.png every N seconds, to see how long the
viewer takes. ``--settle`` measures the open time of a run's recording: a capture every
``--every-s`` seconds (default 2) until the layout's summary panel shows the run's summary (the
recorder writes it with the closing layout, last: all data is in and drawn), then one JSON line
with ``open_s`` (seconds from the browser's start, the viewer's own loading included), the
browser's CPU seconds by then and the load average. Both processes are ended by their pid at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def capture_png(ws_url: str) -> bytes:
    import websockets

    async with websockets.connect(ws_url, max_size=64 * 2**20) as ws:
        await ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
        while True:
            msg = json.loads(await ws.recv())
            if msg.get("id") == 1:
                return base64.b64decode(msg["result"]["data"])


async def capture(ws_url: str, out: Path) -> None:
    out.write_bytes(await capture_png(ws_url))


def group_cpu_s(pgid: int) -> float:
    """User + system CPU seconds of every live process in a process group (Linux /proc)."""
    total, tick = 0.0, os.sysconf("SC_CLK_TCK")
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:  # fields after the name: state, ppid, pgrp, ...
            total += (int(fields[11]) + int(fields[12])) / tick
    return total


def summary_shown(png: bytes, min_dark_share: float = 0.01) -> bool:
    """Whether the layout's summary panel (left column, under the 3D view) shows the run's summary: the
    recorder writes it and the closing layout last, so it is drawn once the whole file is in. Text
    is dark pixels on the light panel; its "(empty)" before that is grey (the loading page: dark)."""
    import io

    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("L"))
    h, w = img.shape
    panel = img[int(0.53 * h): int(0.72 * h), : int(0.4 * w)]
    return float(np.mean(panel > 200)) > 0.5 and float(np.mean(panel < 90)) >= min_dark_share  # dark on light


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("rrd", type=Path)
    ap.add_argument("png", type=Path)
    ap.add_argument("--wait-s", type=float, default=120.0)
    ap.add_argument("--every-s", type=float, default=0.0)
    ap.add_argument("--size", default="1600,1000")
    ap.add_argument("--settle", action="store_true", help="print the open time as JSON (see the module doc)")
    args = ap.parse_args()
    if args.settle and not args.every_s:
        args.every_s = 2.0
    grpc, web, devtools = free_port(), free_port(), free_port()
    tether = shutil.which("tether", path=str(Path(sys.executable).parent)) or "tether"
    errlog = tempfile.NamedTemporaryFile(prefix="tether-inspect-", suffix=".log", delete=False)  # noqa: SIM115
    server = subprocess.Popen([tether, "inspect", str(args.rrd), "--web", "--port", str(grpc), "--web-port", str(web)],
                              stdout=subprocess.DEVNULL, stderr=errlog, start_new_session=True)
    profile = tempfile.mkdtemp(prefix="tether-chromium-")
    browser = None
    try:
        url = None  # the page `tether inspect --web` says to open
        deadline = time.monotonic() + 120
        while url is None and time.monotonic() < deadline and server.poll() is None:
            found = re.search(r"open (http://127\.0\.0\.1:\d+/\?url=\S+)", Path(errlog.name).read_text())
            url = found.group(1) if found else None
            time.sleep(0.5)
        if url is None:
            print("tether inspect --web did not say where to open it", file=sys.stderr)
            return 1
        time.sleep(2.0)  # the viewer's server starts after the line is printed
        browser = subprocess.Popen(
            ["chromium", "--headless=new", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist", f"--window-size={args.size}",
             "--hide-scrollbars", f"--remote-debugging-port={devtools}", "--remote-debugging-address=127.0.0.1",
             f"--user-data-dir={profile}", "--no-first-run", url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        t0 = time.monotonic()
        ws_url = None
        while ws_url is None and time.monotonic() - t0 < 30:
            try:
                pages = json.load(urllib.request.urlopen(f"http://127.0.0.1:{devtools}/json/list", timeout=2))
                ws_url = next(p["webSocketDebuggerUrl"] for p in pages if p.get("type") == "page")
            except (OSError, StopIteration, ValueError):
                time.sleep(0.5)
        if ws_url is None:
            print("chromium's DevTools did not answer", file=sys.stderr)
            return 1
        next_shot = args.every_s or float("inf")
        load_before = os.getloadavg()
        opened: tuple[float, float] | None = None  # (s since the browser started, its CPU s)
        not_yet = 0.0  # the last capture without the summary (a capture itself takes seconds)
        while (t := time.monotonic() - t0) < args.wait_s and opened is None:
            if t >= next_shot:
                png = asyncio.run(capture_png(ws_url))
                if args.settle and summary_shown(png):
                    opened = (t, group_cpu_s(browser.pid))
                    args.png.write_bytes(png)
                elif args.settle:
                    not_yet = t
                elif not args.settle:
                    args.png.with_name(f"{args.png.stem}-{int(t)}s.png").write_bytes(png)
                next_shot = max(next_shot + args.every_s, time.monotonic() - t0)
            time.sleep(0.1 if args.settle else 1.0)
        if args.settle:
            if opened is None:
                args.png.write_bytes(asyncio.run(capture_png(ws_url)))
            print(json.dumps({"rrd": str(args.rrd), "bytes": args.rrd.stat().st_size,
                              "open_s": None if opened is None else round(opened[0], 1),
                              "not_shown_at_s": round(not_yet, 1),
                              "browser_cpu_s": round(group_cpu_s(browser.pid) if opened is None else opened[1], 1),
                              "waited_s": round(time.monotonic() - t0, 1), "every_s": args.every_s,
                              "load_avg_before": [round(x, 2) for x in load_before],
                              "load_avg_after": [round(x, 2) for x in os.getloadavg()]}))
        else:
            args.png.write_bytes(asyncio.run(capture_png(ws_url)))
        print(f"{args.png}: after {time.monotonic() - t0:.0f} s", file=sys.stderr if args.settle else sys.stdout)
        return 0
    finally:
        for proc in (browser, server):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
        shutil.rmtree(profile, ignore_errors=True)
        errlog.close()
        os.unlink(errlog.name)


if __name__ == "__main__":
    sys.exit(main())
