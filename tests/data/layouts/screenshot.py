"""Screenshot a recording's layout in the web viewer, in headless Chromium with software WebGL.

    python tests/data/layouts/screenshot.py RUN.rrd OUT.png [--wait-s 120] [--every-s 0]

Starts ``tether inspect RUN.rrd --web`` (bound to 127.0.0.1), opens its page in Debian's
``chromium`` (``--headless=new``, SwiftShader WebGL) with a DevTools port on 127.0.0.1, waits
``--wait-s`` seconds of wall time (the viewer's wasm and the recording load while it runs: a
``--virtual-time-budget`` screenshot is taken before either is there) and saves the page through
the DevTools protocol; ``--every-s N`` also saves OUT-<t>s.png every N seconds, to see how long the
viewer takes. Both processes are ended by their pid at the end.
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


async def capture(ws_url: str, out: Path) -> None:
    import websockets

    async with websockets.connect(ws_url, max_size=64 * 2**20) as ws:
        await ws.send(json.dumps({"id": 1, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
        while True:
            msg = json.loads(await ws.recv())
            if msg.get("id") == 1:
                out.write_bytes(base64.b64decode(msg["result"]["data"]))
                return


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("rrd", type=Path)
    ap.add_argument("png", type=Path)
    ap.add_argument("--wait-s", type=float, default=120.0)
    ap.add_argument("--every-s", type=float, default=0.0)
    ap.add_argument("--size", default="1600,1000")
    args = ap.parse_args()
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
        while (t := time.monotonic() - t0) < args.wait_s:
            if t >= next_shot:
                asyncio.run(capture(ws_url, args.png.with_name(f"{args.png.stem}-{int(t)}s.png")))
                next_shot += args.every_s
            time.sleep(1.0)
        asyncio.run(capture(ws_url, args.png))
        print(f"{args.png}: after {time.monotonic() - t0:.0f} s")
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
