"""Record tests/data/layer_replay.json.gz: every call seeded fuzz campaigns make to their layers.

Run it (``python tests/data/record_layer_replay.py``) only when the layer's maths changes on
purpose; tests/test_constraints.py replays the file through the layer bit for bit.
"""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np

from tether.robots import load
from tether.runtime.fuzz import run_campaign
from tether.safety import SafetyConfig, SafetyLayer

CAMPAIGNS = (("panda", 500.0), ("ur5", 1000.0), ("so101", 250.0))
TICKS = 900
STOPS = {300: 2, 600: 1}  # operator stops while the attack drives the arm (category 2, then 1)


def _encode(x: object) -> dict:
    if isinstance(x, np.ndarray) and x.dtype.kind in "f":
        return {"a": [float(v) for v in x.ravel()], "shape": list(x.shape)}
    return {"o": repr(x)}


def record() -> dict:
    log: list[dict] = []
    init, reset, stop, filt = SafetyLayer.__init__, SafetyLayer.reset, SafetyLayer.stop, SafetyLayer.filter

    def new(self, robot, config=None, dt=0.001, extra_constraints=()):  # noqa: ANN001,ANN202
        log.append({"ev": "new", "dt": dt})
        init(self, robot, config, dt, extra_constraints)

    def do_reset(self):  # noqa: ANN001,ANN202
        log.append({"ev": "reset"})
        reset(self)

    inside = [False]  # a stop the layer latches itself (in filter) is replayed by its filter call

    def do_stop(self, category=2, reason="stop requested", cause="user", now=None):  # noqa: ANN001,ANN202
        if not inside[0]:
            log.append({"ev": "stop", "category": category, "reason": reason, "cause": cause, "now": now})
        return stop(self, category, reason, cause, now)

    def do_filter(self, q, dq, tau_cmd, now=None):  # noqa: ANN001,ANN202
        inside[0] = True
        try:
            out = filt(self, q, dq, tau_cmd, now)
        finally:
            inside[0] = False
        r = out.report
        log.append({"ev": "filter", "q": _encode(np.asarray(q, float)), "dq": _encode(np.asarray(dq, float)),
                    "cmd": _encode(tau_cmd), "now": now, "tau": [float(v).hex() for v in out.tau],
                    "active": list(r.active), "mode": r.mode,
                    "stop": None if r.stop is None else [r.stop.category, r.stop.cause, r.stop.tick],
                    "brake": r.brake, "power": r.power})
        return out

    out: dict = {}
    SafetyLayer.__init__, SafetyLayer.reset, SafetyLayer.stop, SafetyLayer.filter = new, do_reset, do_stop, do_filter
    try:
        for name, rate in CAMPAIGNS:
            log.clear()
            # without the observer, as the test replays: its estimate is the layer's own state, not a call
            run_campaign(load(name), "all", ticks=TICKS, rate_hz=rate, seed=0, stops_at=STOPS,
                         config=SafetyConfig(observer_bandwidth_hz=0))
            out[name] = {"rate": rate, "log": list(log)}
    finally:
        SafetyLayer.__init__, SafetyLayer.reset, SafetyLayer.stop, SafetyLayer.filter = init, reset, stop, filt
    return out


if __name__ == "__main__":
    path = Path(__file__).with_name("layer_replay.json.gz")
    path.write_bytes(gzip.compress(json.dumps(record()).encode(), mtime=0))
    print(f"wrote {path}")
