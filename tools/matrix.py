"""The transfer matrix of ``tether eval --matrix``: one policy, deterministic episodes, one cell per twin.

Cells (the default grid, :func:`default_cells`): the nominal twin; link masses x0.8 and x1.2; a
payload of 50 % and 100 % of the robot's rated payload (``robot.payload_kg``; no payload cells for a
robot whose config rates none); friction x0.5 and x2 (Coulomb friction loss and viscous damping together: a robot whose
config has no friction loss changes by its damping only); 1 and 2 ticks of command latency; 1 mrad
of position-sensor noise; and ``can``: the simulated MIT actuators of the robot's shipped motor map
answering on python-can's ``virtual`` bus in lock-step (16/12-bit quantisation of every command and
reply), the controller on the CAN backend. Every cell runs the same episodes (reset seeds ``seed +
k``), shielded or not as asked. ``SPEC`` chooses cells: ``;``-separated, each ``can``, ``nominal``
or ``key=value,...`` of :class:`~tether.runtime.mujoco_backend.Perturbations` fields.
With ``--ray`` each cell is a Ray task (:func:`matrix_cell`) that loads the artifact from its directory,
so on a cluster the directory must be on every node; the results are those of the serial matrix.
"""

from __future__ import annotations

import dataclasses
import math
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tether.runtime.backend import Backend
from tether.tools.cli import CommandError

if TYPE_CHECKING:
    from tether.robots import Robot

#: the columns of the table and of the heat map
METRICS = ("success_rate", "mean_final_distance_m", "mean_return", "interventions_per_episode", "stops_per_episode")


@dataclass
class Cell:
    name: str
    perturbation: dict[str, Any] = field(default_factory=dict)
    can: bool = False


def default_cells(robot: Robot) -> list[Cell]:
    rated = robot.config.payload_kg
    payload = [Cell(f"payload {f * rated:g} kg", {"payload_kg": f * rated}) for f in (0.5, 1.0)] if rated else []
    return [
        Cell("nominal"),
        Cell("mass x0.8", {"mass_scale": 0.8}), Cell("mass x1.2", {"mass_scale": 1.2}),
        *payload,
        Cell("friction x0.5", {"friction_scale": 0.5, "damping_scale": 0.5}),
        Cell("friction x2", {"friction_scale": 2.0, "damping_scale": 2.0}),
        Cell("latency 1 tick", {"latency_ticks": 1}), Cell("latency 2 ticks", {"latency_ticks": 2}),
        Cell("q noise 1 mrad", {"q_noise_std": 1e-3}),
        Cell("can (HIL lock-step)", can=True),
    ]


def parse_cells(spec: str | None, robot: Robot) -> list[Cell]:
    """``--matrix [SPEC]`` as cells, or CommandError naming the bad part (unknown key, bad value)."""
    from tether.runtime.mujoco_backend import BackendConfigError, Perturbations

    if spec is None or spec.strip() in ("", "default"):
        return default_cells(robot)
    keys = [f.name for f in dataclasses.fields(Perturbations) if f.name != "payload_com_m"]
    cells: list[Cell] = []
    for part in (p.strip() for p in spec.split(";")):
        if not part:
            continue
        if part in ("can", "nominal"):
            cells.append(Cell("can (HIL lock-step)", can=True) if part == "can" else Cell("nominal"))
            continue
        values: dict[str, Any] = {}
        for item in (i.strip() for i in part.split(",")):
            key, sep, raw = item.partition("=")
            key = key.strip()
            if not sep:
                raise CommandError(f"--matrix cell {part!r}: expected key=value, can or nominal")
            if key not in keys:
                raise CommandError(f"--matrix: unknown key {key!r}; known: {', '.join(keys)}")
            try:
                value: Any = int(raw) if key == "latency_ticks" else float(raw)
            except ValueError:
                raise CommandError(f"--matrix {key}: {raw!r} is not a number") from None
            if isinstance(value, float) and not math.isfinite(value):
                raise CommandError(f"--matrix {key} must be finite, got {raw}")
            values[key] = value
        try:
            Perturbations(**values)
        except BackendConfigError as exc:
            raise CommandError(f"--matrix: {exc}") from None
        cells.append(Cell(", ".join(f"{k}={v:g}" if isinstance(v, int | float) else f"{k}={v}"
                                    for k, v in values.items()), values))
    if not cells:
        raise CommandError("--matrix: the SPEC names no cell")
    return cells


class _HilEpisode(Backend):
    """One episode's backend for the ``can`` cell: simulated MIT actuators (lock-step) answering the
    CAN backend on fresh ``virtual`` buses; ``twin`` is their arm's true state (the env's reward)."""

    def __init__(self, robot: Robot, rate_hz: float, q0: np.ndarray, seed: int, physics_dt: float,
                 perturbations: Any = None, twin_kwargs: dict[str, Any] | None = None) -> None:
        from tether.runtime.can import MotorMap
        from tether.runtime.can.backend import CanBackend
        from tether.runtime.can.hil import HilSimulator, override_buses

        mm = MotorMap.shipped(robot.name)
        run = uuid.uuid4().hex[:10]
        mm = override_buses(mm, "virtual", {n: f"matrix-{n}-{run}" for n in mm.buses})
        if perturbations is not None and perturbations.latency_ticks:  # the motors count physics steps
            substeps = round(1.0 / (rate_hz * physics_dt))
            perturbations = dataclasses.replace(perturbations, latency_ticks=perturbations.latency_ticks * substeps)
        self.sim = HilSimulator(robot, mm, rate_hz, lockstep=True, q0=q0, seed=seed, physics_dt=physics_dt,
                                perturbations=perturbations, twin_kwargs=twin_kwargs)
        self.can = CanBackend(robot, mm, rate_hz, sync=self.sim.sync)
        self._robot = robot
        self.twin = self.sim.twin.twin
        self.model, self.data = self.sim.twin.model, self.sim.twin.data

    @property
    def robot(self) -> Robot:
        return self._robot

    @property
    def time(self) -> float:
        return self.can.time

    @property
    def enabled_now(self) -> bool:  # type: ignore[override]
        return self.can.enabled_now

    @property
    def untrusted(self) -> np.ndarray | None:
        return self.can.untrusted

    @property
    def started(self) -> bool:
        return self.can.started

    def start(self) -> None:
        self.sim.start()
        self.can.start()

    def read(self) -> Any:
        return self.can.read()

    def write(self, tau: np.ndarray, brake: bool = False) -> None:
        self.can.write(tau, brake)

    def stop(self) -> None:
        try:
            self.can.stop()
        finally:
            self.sim.stop()


def run_matrix(artifact: Any, robot: Robot, cfg: Any, cells: list[Cell], episodes: int, seed: int,
               monitor_safety: bool) -> list[dict[str, Any]]:
    """Evaluate ``artifact`` on every cell; one result dict per cell (``METRICS`` and what it was)."""
    from tether.policies.evaluation import evaluate_policy
    from tether.policies.tasks import DomainRandomization, TetherEnv
    from tether.runtime.can import MotorMap
    from tether.runtime.mujoco_backend import Perturbations

    trained = cfg.randomization
    out = []
    for cell in cells:
        p = Perturbations(**cell.perturbation)
        ranges = {k: (v, v) for k, v in cell.perturbation.items()}
        fixed = DomainRandomization(**ranges) if ranges else None
        kwargs: dict[str, Any] = {}
        if cell.can:
            try:
                MotorMap.shipped(robot.name)
            except FileNotFoundError as exc:
                raise CommandError(f"--matrix can: {exc}") from None
            from tether.runtime.twin_config import TwinConfig

            hil_twin = TwinConfig.from_dict(cfg.twin).twin_kwargs(robot) if cfg.twin is not None else None
            kwargs["backend_factory"] = (lambda q0, p_, s, tk=hil_twin: _HilEpisode(
                robot, cfg.control_hz, q0, s, cfg.physics_dt, p_, tk))
        env = TetherEnv(robot, config=cfg.replace(randomization=fixed), monitor_safety=monitor_safety, **kwargs)
        res = evaluate_policy(env, artifact.act, episodes, seed)
        env.close()
        outside = trained.covers(p) if trained is not None else list(p.as_dict())
        if cell.can:  # no training draws the CAN path's quantisation
            outside.append("can")
        out.append({"name": cell.name, "perturbation": {**p.as_dict(), **({"backend": "can"} if cell.can else {})},
                    "outside_training": outside, "episodes": episodes,
                    **{k: res.get(k) for k in (*METRICS, "failures", "std_return")}})
    return out


def matrix_cell(job: dict[str, Any]) -> dict[str, Any]:
    """One cell of ``tether eval --matrix --ray`` (a Ray task): the artifact and the robot loaded (and
    checked against each other) in this worker from ``job``'s paths, then :func:`run_matrix` on the cell."""
    from tether.policies.artifact import load_artifact
    from tether.robots import load

    robot = load(job["robot"])
    art = load_artifact(Path(job["policy"]), expect_robot=robot.name, expect_urdf_sha256=robot.urdf_sha256,
                        expect_joint_names=robot.joint_names)
    return run_matrix(art, robot, job["config"], [job["cell"]], job["episodes"], job["seed"],
                      monitor_safety=job["monitor_safety"])[0]


def print_table(cells: list[dict[str, Any]]) -> None:
    head = f"{'cell':<24}{'success':>8}{'final cm':>10}{'return':>9}{'interv/ep':>11}{'stops/ep':>10}"
    print(head)
    for c in cells:
        inter = c["interventions_per_episode"]
        stops = c["stops_per_episode"]
        mark = " *" if c["outside_training"] else ""
        print(f"{c['name'][:23]:<24}{c['success_rate']:>8.2f}{c['mean_final_distance_m'] * 100:>10.2f}"
              f"{c['mean_return']:>9.1f}{'-' if inter is None else f'{inter:.2f}':>11}"
              f"{'-' if stops is None else f'{stops:.2f}':>10}{mark}")
    if any(c["outside_training"] for c in cells):
        print("* outside what the policy was trained with (its manifest's randomization)")


def heatmap_png(cells: list[dict[str, Any]], path: Path, title: str) -> None:
    """The cells x metrics as a heat map (each column normalised to its own range; the numbers printed)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise CommandError("--png needs matplotlib: pip install 'tether[plots]'") from None
    values = np.array([[np.nan if c[m] is None else float(c[m]) for m in METRICS] for c in cells])
    shade = np.zeros_like(values)
    for j, m in enumerate(METRICS):
        col = values[:, j]
        lo, hi = np.nanmin(col), np.nanmax(col)
        good_high = m in ("success_rate", "mean_return")
        norm = (col - lo) / (hi - lo) if hi > lo else np.ones_like(col)
        shade[:, j] = norm if good_high else 1.0 - norm
    fig, ax = plt.subplots(figsize=(1.6 * len(METRICS) + 2.5, 0.45 * len(cells) + 1.5))
    ax.imshow(shade, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    ax.set_xticks(range(len(METRICS)), ["success", "final dist (cm)", "return", "interventions/ep", "stops/ep"])
    ax.set_yticks(range(len(cells)), [c["name"] + (" *" if c["outside_training"] else "") for c in cells])
    for i in range(len(cells)):
        for j, m in enumerate(METRICS):
            v = values[i, j] * (100 if m == "mean_final_distance_m" else 1)
            ax.text(j, i, "-" if np.isnan(v) else f"{v:.2f}", ha="center", va="center", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def matrix_recording(cells: list[dict[str, Any]], path: Path, title: str) -> None:
    """The same in a Rerun recording: the heat map of success per cell as a tensor, and each metric as
    a bar chart over the cells (cell order in ``/matrix/cells``)."""
    import json

    import rerun as rr

    rec = rr.RecordingStream("tether-matrix", recording_id=f"matrix-{uuid.uuid4().hex[:8]}")
    rec.save(str(path))
    rec.log("/matrix/cells", rr.TextDocument(json.dumps({"title": title, "cells": cells}), media_type="text/plain"),
            rr.AnyValues(json=json.dumps({"title": title, "cells": cells})), static=True)
    grid = np.array([[np.nan if c[m] is None else float(c[m]) for m in METRICS] for c in cells])
    rec.log("/matrix/heatmap", rr.Tensor(grid, dim_names=["cell", "metric"]), static=True)
    for j, m in enumerate(METRICS):
        rec.log(f"/matrix/{m}", rr.BarChart(np.nan_to_num(grid[:, j])), static=True)
    rec.flush()
    rec.disconnect()
