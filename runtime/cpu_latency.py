"""Keep the CPUs out of idle states with a slow wake-up while a real-time loop runs (Linux PM QoS).

A CPU with nothing to run enters an idle state; waking it (a timer, another thread's futex wake,
an interrupt) costs that state's exit latency, and in a virtual machine a halted vCPU returns through
the hypervisor, with cold caches. A control loop wakes CPUs every period: the CAN backend's
simulated motors and the controller hand each frame over through a futex, so every frame can pay
it. Linux's PM QoS interface takes a bound on that latency: writing a 32-bit number of microseconds
to ``/dev/cpu_dma_latency`` and keeping the file open lets the cpuidle governor use only idle
states that exit within the bound (0: poll, never halt). Closing the file, or the process ending in
any way, drops the request. ``cyclictest`` (rt-tests) holds ``0`` for the same reason, and real-time
guides for ros2_control and libfranka hosts disable deep C-states outright.

On a VM whose cpuidle driver (``haltpoll``) halts at once without the request, holding it
shortens the CAN cycle and cuts missed replies (`tether bench can` measures both).

The device is root-only on most systems. Without access the request is simply not held, and
:attr:`CpuLatencyRequest.status` says why; nothing else changes.
"""

from __future__ import annotations

import os
import struct

DEVICE = "/dev/cpu_dma_latency"


#: the largest bound the device takes: a signed 32-bit integer of us
MAX_LATENCY_US = 2**31 - 1


class CpuLatencyRequest:
    """A PM QoS CPU wake-up latency request (us), held from :meth:`acquire` to :meth:`release`.

    Never raises on a system without the device or without permission: ``held`` is then False and
    ``status`` gives the reason. Usable as a context manager.
    """

    def __init__(self, max_latency_us: int = 0, path: str = DEVICE) -> None:
        if (isinstance(max_latency_us, bool) or not isinstance(max_latency_us, int)
                or not 0 <= max_latency_us <= MAX_LATENCY_US):
            raise ValueError(f"CPU wake-up latency must be an integer from 0 to {MAX_LATENCY_US} us, "
                             f"got {max_latency_us!r}")
        self.max_latency_us = max_latency_us
        self.path = path
        self._fd: int | None = None
        self.status = "not requested"

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> bool:
        """Open the device and write the bound; True if the request is now held."""
        if self._fd is not None:
            return True
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            self.status = f"not held: cannot open {self.path} ({exc.strerror or exc})"
            return False
        try:
            os.write(fd, struct.pack("=i", self.max_latency_us))
        except (OSError, struct.error) as exc:  # struct.error: a bound set after __init__ checked it
            os.close(fd)
            self.status = f"not held: cannot write {self.path} ({exc.strerror or exc})"
            return False
        self._fd = fd
        self.status = f"held: CPU wake-up latency <= {self.max_latency_us} us"
        return True

    def release(self) -> None:
        """Drop the request (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
            self.status = f"released (was <= {self.max_latency_us} us)"

    def __enter__(self) -> CpuLatencyRequest:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def current_latency_us(path: str = DEVICE) -> int | None:
    """The kernel's current aggregate bound (us), or None where the device cannot be read."""
    try:
        with open(path, "rb") as f:
            raw = f.read(4)
    except OSError:
        return None
    return struct.unpack("=i", raw)[0] if len(raw) == 4 else None
