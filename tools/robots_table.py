"""`tether robots --all --check`: every loadable robot through load -> twin check -> fuzz, or why not.

Each robot's row says whether it loads, whether its twin agrees with Pinocchio within
:data:`tether.robots.check.BOUNDS`, and the violations of a short fuzz campaign, or, at the first
stage that fails, the one-line reason (tether's own error message; anything else as ``Type: message``).
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from typing import Any

#: random states and postures of the twin check in the table (fewer than `robots check`'s defaults)
TABLE_STATES, TABLE_POSTURES = 20, 50


@dataclass
class RobotRow:
    name: str
    dof: int | None = None
    loads: bool = False
    twin_ok: bool | None = None
    fuzz_ticks: int = 0
    fuzz_violations: int | None = None
    fuzz_stops: int | None = None
    why_not: str = ""
    warnings: int = 0

    @property
    def works(self) -> bool:
        return self.loads and bool(self.twin_ok) and self.fuzz_violations == 0

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dof": self.dof, "loads": self.loads, "twin_check": self.twin_ok,
                "fuzz_ticks": self.fuzz_ticks, "fuzz_violations": self.fuzz_violations,
                "fuzz_stops": self.fuzz_stops, "works": self.works, "why_not": self.why_not or None,
                "warnings": self.warnings}


def _one_line(exc: BaseException) -> str:
    from tether.robots.errors import TetherError

    text = re.sub(r"/(?:[^\s/:']+/)+", "", " ".join(str(exc).split()))  # file names, not install paths
    return text if isinstance(exc, TetherError) else f"{type(exc).__name__}: {text}"


def survey_robot(name: str, fuzz_ticks: int = 2000, seed: int = 0) -> RobotRow:
    """One row: load ``name``, check its twin, fuzz it for ``fuzz_ticks`` ticks at 500 Hz."""
    from tether.robots import load
    from tether.robots.check import check_robot
    from tether.runtime.fuzz import run_campaign

    row = RobotRow(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            robot = load(name)
        except Exception as exc:  # the table reports every failure as its row, never a traceback
            row.why_not = "load: " + _one_line(exc)
            return row
        row.loads, row.dof = True, robot.nv
        try:
            rep = check_robot(robot, states=TABLE_STATES, postures=TABLE_POSTURES, seed=seed)
        except Exception as exc:
            row.twin_ok = False
            row.why_not = "twin: " + _one_line(exc)
            return row
        row.twin_ok = rep.ok
        if not rep.ok:
            row.why_not = "twin check: " + "; ".join(rep.failures)
            return row
        try:
            res = run_campaign(robot, "all", ticks=fuzz_ticks, rate_hz=500.0, seed=seed)
        except Exception as exc:
            row.why_not = "fuzz: " + _one_line(exc)
            return row
        row.fuzz_ticks, row.fuzz_violations, row.fuzz_stops = res.ticks, res.total_violations, res.stops
        if res.total_violations:
            row.why_not = "fuzz: " + ", ".join(f"{k} {v}" for k, v in res.violations.items() if v)
    row.warnings = len(caught)
    return row


def table_lines(rows: list[RobotRow]) -> list[str]:
    """The table as Markdown (the README shows it)."""
    out = ["| robot | DOF | loads | twin check | fuzz (violations / ticks) | why not |",
           "| --- | ---: | --- | --- | --- | --- |"]
    for r in rows:
        twin = "" if r.twin_ok is None else ("ok" if r.twin_ok else "FAILED")
        fuzz = "" if r.fuzz_violations is None else f"{r.fuzz_violations} / {r.fuzz_ticks}"
        why = r.why_not.replace("|", "/")
        if len(why) > 160:
            why = why[:157] + "..."
        out.append(f"| {r.name} | {'' if r.dof is None else r.dof} | {'yes' if r.loads else 'no'} | {twin} "
                   f"| {fuzz} | {why} |")
    return out
