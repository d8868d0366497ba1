"""A trained artifact as a runtime policy: what ``tether deploy --policy DIR`` runs.

``ArtifactPolicy.act(observation)`` does what the task's env does between two physics steps, with the
runtime's inputs (the loop's measured q, dq and clock time):

1. targets: the task's episode sampler, seeded with the deploy seed; a new episode (a new reach
   target, or a new circle to track) starts every ``episode_s`` from the robot's current state, so
   a long deployment keeps reaching / tracking;
2. the observation: :meth:`TaskModel.observation` (normalised joints, velocities, target and EE
   positions, previous action), exactly the env's;
3. the numpy actor (normaliser included) -> an action in [-1, 1]^nv;
4. the action adapter (:meth:`TaskModel.torque`) -> a torque command, which the loop's safety layer
   filters like any other policy's.

Loading checks everything a wrong deployment could get wrong (:func:`ArtifactPolicy.load`), so the
loop never starts with a policy it cannot run.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tether.runtime.policy import Observation, Policy

from .artifact import ArtifactError, PolicyArtifact, load_artifact
from .tasks import Episode, TaskConfig, TaskError, TaskModel

if TYPE_CHECKING:
    from tether.robots import Robot

__all__ = ["ArtifactPolicy", "task_config_of"]


def task_config_of(artifact: PolicyArtifact) -> TaskConfig:
    """The TaskConfig an artifact was trained with (``manifest.extra.task``), or ArtifactError."""
    extra = artifact.manifest.get("extra")
    task = extra.get("task") if isinstance(extra, dict) else None
    if not isinstance(task, dict):
        raise ArtifactError("invalid_manifest", "manifest lacks 'extra.task' (the task the policy was trained on)",
                            artifact.path)
    try:
        cfg = TaskConfig.from_dict(task)
    except (TaskError, TypeError, ValueError) as exc:
        raise ArtifactError("invalid_manifest", f"manifest 'extra.task' is not a task this tether knows ({exc})",
                            artifact.path) from None
    if cfg.action_mode != artifact.action_mode:
        raise ArtifactError("invalid_manifest", f"action mode {artifact.action_mode!r} differs from the task's "
                            f"{cfg.action_mode!r}", artifact.path)
    if not math.isclose(1.0 / cfg.control_dt, artifact.rate_hz, rel_tol=1e-9):
        raise ArtifactError("invalid_manifest", f"rate {artifact.rate_hz:g} Hz differs from the task's "
                            f"{cfg.control_hz:g} Hz", artifact.path)
    return cfg


def check_against_robot(artifact: PolicyArtifact, model: TaskModel) -> None:
    """The task rebuilt for this robot must have the artifact's observation layout and torque scaling."""
    want = [(s.name, s.size) for s in artifact.obs_layout]
    if want != list(model.layout):
        raise ArtifactError("obs_layout_mismatch", f"policy observation layout {want} differs from the task's "
                            f"{list(model.layout)} on {model.robot.name}", artifact.path)
    tau = artifact.action_scaling.get("tau_max")
    if not isinstance(tau, list) or len(tau) != model.nv or not np.allclose(tau, model.tau_max, rtol=1e-9, atol=0):
        raise ArtifactError("action_scaling_mismatch", f"policy scales torques to tau_max {tau}, this robot's "
                            f"limits are {model.tau_max.tolist()} (robot config changed?)", artifact.path)


class ArtifactPolicy(Policy):
    """Runs a verified artifact; see the module doc. Build it with :meth:`load`."""

    def __init__(self, artifact: PolicyArtifact, robot: Robot, config: TaskConfig, seed: int = 0) -> None:
        self.artifact, self.robot, self.config = artifact, robot, config
        self.model = TaskModel(robot, config)
        check_against_robot(artifact, self.model)
        self.seed = int(seed)
        self.name = f"{config.task}-{artifact.algorithm}"
        self._actor = artifact.policy
        self.episode_s = config.episode_length_s
        self.reset()

    @classmethod
    def load(cls, path: str | os.PathLike[str], robot: Robot, rate_hz: float, seed: int = 0) -> ArtifactPolicy:
        art = load_artifact(Path(path), expect_robot=robot.name, expect_urdf_sha256=robot.urdf_sha256,
                            expect_joint_names=robot.joint_names, expect_rate_hz=rate_hz)
        return cls(art, robot, task_config_of(art), seed)

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self.episode: Episode | None = None
        self._t0 = 0.0
        self._prev = np.zeros(self.robot.nv, dtype=np.float32)
        self.episodes = 0
        #: (target position m, EE distance m) at the end of each finished episode, for reports and tests
        self.history: list[dict[str, Any]] = []
        self.last_action = np.zeros(self.robot.nv, dtype=np.float32)

    def _new_episode(self, q: np.ndarray, time_s: float) -> None:
        if self.episode is not None:
            target, _ = self.episode.target(time_s - self._t0)
            self.history.append({"time_s": time_s, "target": target.tolist(),
                                 "distance_m": float(np.linalg.norm(self.model.ee_position(q) - target))})
        self.episode = self.model.sample_episode(self._rng, q0=q)
        self._t0 = time_s
        self._prev = np.zeros(self.robot.nv, dtype=np.float32)
        self.episodes += 1

    def set_episode(self, episode: Episode, time_s: float) -> None:
        """Run ``episode`` (a target of your choosing: ``TaskModel.sample_episode`` or an
        :class:`~tether.policies.tasks.Episode`) from loop time ``time_s`` on, as a fresh env episode."""
        self.episode, self._t0 = episode, float(time_s)
        self._prev = np.zeros(self.robot.nv, dtype=np.float32)

    def target(self, time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The current target (position m, velocity m/s) at loop time ``time_s``."""
        assert self.episode is not None
        return self.episode.target(time_s - self._t0)

    def act(self, obs: Observation) -> np.ndarray:
        if self.episode is None or obs.time - self._t0 >= self.episode_s - 1e-9:
            self._new_episode(obs.q, obs.time)
        target, vel = self.target(obs.time)
        x = self.model.observation(obs.q, obs.dq, target, vel, self._prev)
        a = self._actor(x)
        self._prev = a.astype(np.float32)
        self.last_action = self._prev
        return self.model.torque(a, obs.q, obs.dq)
