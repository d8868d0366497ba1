"""The simulated actuators in a process of their own: `tether can-sim --parent` as a child.

Lifecycle: :meth:`SimProcess.start` spawns the child in a session of its own (a Ctrl-C at the
terminal reaches the controller only, which then runs its controlled stop against motors that still
answer) and waits for its ready line (the buses are open). :meth:`SimProcess.stop` closes the
child's standard input (its signal to stop), waits for its final statistics line, then escalates to
SIGTERM and SIGKILL. The child also stops when its standard input closes because this process died,
whichever way: it is never left behind. :meth:`SimProcess.on_exit` calls back from a watcher thread
when the child ends before :meth:`stop` (killed, crashed).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from tether.tools.cli import CommandError

__all__ = ["SimProcess", "describe_exit"]

#: how long the child may take to import, build its twin and layer (a first run compiles) and open its buses (s)
READY_TIMEOUT_S = 300.0


def describe_exit(returncode: int) -> str:
    """``-9`` -> ``killed by SIGKILL``; ``3`` -> ``exited with code 3``."""
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exited with code {returncode}"


class SimProcess:
    """`tether can-sim --parent ARGS...` as a child process (module doc).

    Args:
        args: the can-sim arguments after ``can-sim`` (``--parent`` and ``--json`` are added).
        ready_timeout_s: give up (and kill the child) if it is not ready by then.
    """

    def __init__(self, args: Sequence[str], ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        self.argv = [sys.executable, "-m", "tether.tools.cli", "can-sim", *args, "--parent", "--json"]
        self.ready_timeout_s = float(ready_timeout_s)
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready: dict[str, Any] | None = None
        self.final: dict[str, Any] | None = None
        self.returncode: int | None = None
        self._lines: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self._stderr: deque[str] = deque(maxlen=50)
        self._stopping = threading.Event()
        self._callbacks: list[Callable[[str], None]] = []
        self._threads: list[threading.Thread] = []

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def start(self) -> dict[str, Any]:
        """Spawn, then wait for the ready line; CommandError with the child's own error line if it ends first."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     env=env, start_new_session=True, close_fds=True)
        for target, name in ((self._read_stdout, "can-sim-stdout"), (self._read_stderr, "can-sim-stderr"),
                             (self._watch, "can-sim-watch")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        try:
            deadline = time.monotonic() + self.ready_timeout_s
            while True:
                try:
                    line = self._lines.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    raise CommandError(f"the simulated actuators (tether can-sim, pid {self.proc.pid}) were not ready "
                                       f"within {self.ready_timeout_s:g} s") from None
                if line is None:  # stdout closed: the child ended before it was ready
                    self.proc.wait(timeout=10)
                    raise CommandError(f"the simulated actuators (tether can-sim) did not start "
                                       f"({describe_exit(self.proc.returncode)}): {self.error_line()}")
                if line.get("ready"):
                    self.ready = line
                    return line
        except BaseException:
            self.stop(timeout_s=2.0)
            raise

    def on_exit(self, callback: Callable[[str], None]) -> None:
        """``callback(how)`` (e.g. "killed by SIGKILL: <its last line>") if the child ends before stop()."""
        self._callbacks.append(callback)

    def error_line(self) -> str:
        """The child's last line on stderr (its one-line error), without the ``tether can-sim:`` prefix."""
        lines = list(self._stderr)
        errors = [x for x in lines if x.startswith("tether can-sim: error: ")]
        for line in reversed(errors or lines):
            if line.strip():
                text = line.strip()
                for prefix in ("tether can-sim: error: ", "tether can-sim: "):
                    text = text.removeprefix(prefix)
                return text
        return "no message"

    def stop(self, timeout_s: float = 5.0) -> dict[str, Any] | None:
        """Close its stdin (stop), wait for its last line, then SIGTERM, then SIGKILL; its statistics or None."""
        self._stopping.set()
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            with contextlib.suppress(OSError):
                p.stdin.close()  # type: ignore[union-attr]
            for sig in (None, signal.SIGTERM, signal.SIGKILL):
                if sig is not None:
                    with contextlib.suppress(OSError):
                        os.killpg(p.pid, sig)
                try:
                    p.wait(timeout=timeout_s)
                    break
                except subprocess.TimeoutExpired:
                    continue
        with contextlib.suppress(OSError):
            p.stdin.close()  # type: ignore[union-attr]
        self.returncode = p.wait()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        while True:
            try:
                line = self._lines.get_nowait()
            except queue.Empty:
                break
            if line is not None and not line.get("ready"):
                self.final = line
        return self.final

    # ------------------------------------------------------------------ threads
    def _read_stdout(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for raw in self.proc.stdout:
            try:
                obj = json.loads(raw)
            except ValueError:
                continue
            if isinstance(obj, dict):
                self._lines.put(obj)
        self._lines.put(None)

    def _read_stderr(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for raw in self.proc.stderr:
            self._stderr.append(raw.decode(errors="replace"))

    def _watch(self) -> None:
        assert self.proc is not None
        rc = self.proc.wait()
        if self._stopping.is_set():
            return
        for t in self._threads[:2]:
            t.join(timeout=1.0)  # its last words
        how = f"{describe_exit(rc)}: {self.error_line()}" if rc >= 0 else describe_exit(rc)
        for cb in self._callbacks:
            cb(how)
