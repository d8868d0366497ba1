"""Generic off-policy training loop over one gymnasium environment, with checkpoints that resume exactly.

The loop (one env step, then ``updates_per_step`` gradient steps)::

    s = env.reset(seed)                                    first episode only; later resets unseeded
    repeat:
        a = uniform random                if step < learning_starts   (warm-up)
            agent.act(s, deterministic=False)  otherwise              (exploration noise inside)
        s', r, terminated, truncated = env.step(a)
        buffer.add(s, a, r, s', terminated)                 s' is the true next state, also at truncation
        if step > learning_starts: agent.update(buffer.sample(batch))   x updates_per_step
        if terminated or truncated: s = env.reset()        by hand; no autoreset involved

Termination vs truncation: gymnasium 1.x ``env.step`` on a single (non-vector) env returns the real
last observation on both, so storing the returned ``s'`` with the ``terminated`` flag alone is correct:
the target bootstraps through a time-limit cut and not through a real terminal state. (Vector envs
are refused: under their default next-step autoreset the step after an episode end is a reset that
must not be stored, and under same-step autoreset the true s' is only in ``info["final_obs"]``.)

Reproducibility: ``seed`` seeds ``torch.manual_seed``, ``env.reset(seed=)``, ``env.action_space.seed``
and the replay buffer's sampler; the agent carries its own seeded generators. On CPU, two runs with
the same seeds give bit-identical weights. Checkpoints hold the agent (weights, targets, Adam moments,
generator states), the replay buffer, the normaliser, every RNG state (numpy bit-generator states as
JSON, torch states as uint8 tensors) and the counters, written without pickle (safetensors + JSON).
A checkpoint asked for by ``checkpoint_every`` is written at the next episode end, so a resumed run
continues bit for bit; the one written when ``run`` returns may be mid-episode: resuming it starts a
fresh episode (the stored transitions are kept).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import safetensors.torch
import torch

from .agents.base import OffPolicyAgent
from .evaluation import evaluate_policy
from .replay import ReplayBuffer

__all__ = ["CHECKPOINT_VERSION", "CheckpointError", "TrainConfig", "TrainResult", "Trainer", "check_checkpoint",
           "train"]

CHECKPOINT_VERSION = 1
_TENSORS = "checkpoint.safetensors"
_META = "checkpoint.json"

#: ``callback(event, info) -> stop?``; events: "episode", "eval", "log".
Callback = Callable[[str, dict[str, Any]], bool | None]


@dataclass
class TrainConfig:
    """Loop settings. ``None`` for batch_size / buffer_size / learning_starts takes the agent config's.

    Attributes:
        updates_per_step: gradient steps per env step (0.5 = one every second step, 2 = two).
        eval_every: env steps between deterministic evaluations on ``eval_env`` (0 = never).
        eval_episodes, eval_seed: evaluation episode ``k`` resets with ``seed = eval_seed + k``.
        log_every: env steps between "log" callback events.
        metrics_every: updates between metric read-outs (each one is a host sync on CUDA).
        checkpoint_every: env steps between checkpoints into ``checkpoint_dir`` (each written at the
            next episode end); 0 = none but the final one.
        checkpoint_at_end: also write one when ``run`` returns (possibly mid-episode).
        seed: seeds torch, the env, its action space and the replay sampler.
        torch_threads: ``torch.set_num_threads`` (None leaves it).
    """

    batch_size: int | None = None
    buffer_size: int | None = None
    learning_starts: int | None = None
    updates_per_step: float = 1.0
    eval_every: int = 0
    eval_episodes: int = 5
    eval_seed: int = 1_000_000
    log_every: int = 1000
    metrics_every: int = 100
    checkpoint_every: int = 0
    checkpoint_dir: str | None = None
    checkpoint_at_end: bool = True
    seed: int = 0
    torch_threads: int | None = None


@dataclass
class TrainResult:
    """What :meth:`Trainer.run` returns (cumulative over resumes, except ``wall_s``/``steps_per_s``)."""

    steps: int
    episodes: int
    updates: int
    wall_s: float
    steps_per_s: float
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)
    episode_successes: list[bool | None] = field(default_factory=list)
    evals: list[dict[str, Any]] = field(default_factory=list)
    last_metrics: dict[str, float] = field(default_factory=dict)
    stopped: str | None = None


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed by this agent: missing or unreadable files, another
    version, algorithm, size or configuration. Says which."""


def check_checkpoint(path: str | os.PathLike[str], agent: OffPolicyAgent) -> dict[str, Any]:
    """The checkpoint's metadata if ``agent`` can continue it, else :class:`CheckpointError`: the
    algorithm, the observation and action sizes and bounds and every setting of the agent's config
    (a normaliser, the discount, the noise, ... changed in between would go unnoticed, or fail
    half-way through the restore) must be those it was saved with."""
    path = Path(path)
    for name in (_META, _TENSORS):
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: {name} is missing")
    try:
        meta = json.loads((path / _META).read_text())
        hp = meta["hyperparameters"]
        saved = {k: hp[k] for k in ("obs_dim", "act_dim", "action_low", "action_high")}
        saved_config, algorithm = hp["config"], meta["algorithm"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: unreadable {_META} ({type(exc).__name__}: {exc})") from None
    if meta.get("format") != "tether.checkpoint" or meta.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: not a tether checkpoint of version {CHECKPOINT_VERSION}")
    if algorithm != agent.algorithm or (saved["obs_dim"], saved["act_dim"]) != (agent.obs_dim, agent.act_dim):
        raise CheckpointError(
            f"{path}: checkpoint is {algorithm} with dims ({saved['obs_dim']}, {saved['act_dim']}), "
            f"the agent is {agent.algorithm} ({agent.obs_dim}, {agent.act_dim})"
        )
    now = json.loads(json.dumps(agent.hyperparameters()))  # the JSON form the checkpoint holds
    for key in ("action_low", "action_high"):
        if saved[key] != now[key]:
            raise CheckpointError(f"{path}: checkpoint has {key} {saved[key]}, the agent {now[key]}")
    for key in sorted(set(saved_config) | set(now["config"])):
        a, b = saved_config.get(key), now["config"].get(key)
        if a != b:
            raise CheckpointError(f"{path}: the checkpoint's agent has {key}={a!r}, this agent {key}={b!r}")
    return meta


class Trainer:
    """Stateful loop: ``run(total_steps)`` continues from the current step; checkpoints resume it.

    Args:
        env: one gymnasium env with a ``Box`` action space matching the agent (not a vector env).
        agent: a DDPG / TD3 / SAC agent built for ``env``'s spaces.
        config: loop settings.
        eval_env: separate env for deterministic evaluation (``eval_every > 0``).
        buffer: replay buffer to use (default: a fresh one of ``buffer_size``).
        callbacks: ``f(event, info)``; returning True stops the run (e.g. a success-rate criterion).
    """

    def __init__(
        self,
        env: gym.Env,
        agent: OffPolicyAgent,
        config: TrainConfig | None = None,
        *,
        eval_env: gym.Env | None = None,
        buffer: ReplayBuffer | None = None,
        callbacks: Sequence[Callback] = (),
    ) -> None:
        if isinstance(env, gym.vector.VectorEnv):
            raise TypeError("Trainer takes a single env, not a VectorEnv (autoreset would corrupt s')")
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (agent.act_dim,):
            raise ValueError(f"env action space {space} does not match the agent's act_dim {agent.act_dim}")
        if env.observation_space.shape != (agent.obs_dim,):
            raise ValueError(f"env observation shape {env.observation_space.shape} != ({agent.obs_dim},)")
        self.env, self.agent, self.eval_env = env, agent, eval_env
        self.config = cfg = config if config is not None else TrainConfig()
        ac = agent.config
        self.batch_size = cfg.batch_size or ac.batch_size
        self.learning_starts = ac.learning_starts if cfg.learning_starts is None else cfg.learning_starts
        capacity = cfg.buffer_size or ac.buffer_size
        self.buffer = buffer if buffer is not None else ReplayBuffer(agent.obs_dim, agent.act_dim, capacity, cfg.seed)
        self.callbacks = list(callbacks)
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        env.action_space.seed(cfg.seed)
        # counters (all saved in checkpoints)
        self.step = 0
        self.episodes = 0
        self.updates = 0
        self._update_budget = 0.0
        self._seeded = False  # first reset uses cfg.seed
        self._obs: np.ndarray | None = None
        self._ep_return, self._ep_len = 0.0, 0
        self._ckpt_pending = False
        self.result = TrainResult(0, 0, 0, 0.0, 0.0)

    # ---------------------------------------------------------------------------------- the loop
    def _reset(self) -> np.ndarray:
        if self._seeded:
            obs, _ = self.env.reset()
        else:
            obs, _ = self.env.reset(seed=self.config.seed)
            self._seeded = True
        self.agent.reset_episode()
        norm = self.agent.normalizer
        if norm is not None:
            norm.update(obs)
        self._ep_return, self._ep_len = 0.0, 0
        return obs

    def _emit(self, event: str, info: dict[str, Any]) -> bool:
        stop = False
        for cb in self.callbacks:
            stop = bool(cb(event, info)) or stop
        return stop

    def run(self, total_steps: int) -> TrainResult:
        """Train until ``self.step == total_steps`` (or a callback stops it); returns the cumulative result."""
        cfg, env, agent, buf, res = self.config, self.env, self.agent, self.buffer, self.result
        norm = agent.normalizer
        device = agent.device
        t0 = time.perf_counter()
        start_step = self.step
        t_log, step_log = t0, self.step
        recent: deque[float] = deque(res.episode_returns[-10:], maxlen=10)
        res.stopped = None
        while self.step < total_steps:
            if self._obs is None:
                self._obs = self._reset()
            obs = self._obs
            if self.step < self.learning_starts:
                action = env.action_space.sample()
            else:
                action = agent.act(obs, deterministic=False)
            next_obs, reward, terminated, truncated, info = env.step(action)
            buf.add(obs, action, float(reward), next_obs, bool(terminated))  # true s' even when truncated
            if norm is not None:
                norm.update(next_obs)
            self._obs = next_obs
            self.step += 1
            self._ep_return += float(reward)
            self._ep_len += 1
            stop = False
            if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                self._ckpt_pending = True

            if self.step > self.learning_starts:
                self._update_budget += cfg.updates_per_step
                while self._update_budget >= 1.0:
                    self._update_budget -= 1.0
                    self.updates += 1
                    want = cfg.metrics_every > 0 and self.updates % cfg.metrics_every == 0
                    m = agent.update(buf.sample(self.batch_size, device), metrics=want)
                    if want:
                        res.last_metrics = m

            if terminated or truncated:
                self.episodes += 1
                success = info.get("is_success")
                res.episode_returns.append(self._ep_return)
                res.episode_lengths.append(self._ep_len)
                res.episode_successes.append(None if success is None else bool(success))
                recent.append(self._ep_return)
                self._obs = None
                stop |= self._emit(
                    "episode",
                    {
                        "step": self.step,
                        "episode": self.episodes,
                        "return": self._ep_return,
                        "length": self._ep_len,
                        "success": success,
                        "terminated": bool(terminated),
                    },
                )

            if self.eval_env is not None and cfg.eval_every and self.step % cfg.eval_every == 0:
                ev = evaluate_policy(self.eval_env, lambda o: agent.act(o, deterministic=True), cfg.eval_episodes,
                                     cfg.eval_seed)
                ev["step"] = self.step
                res.evals.append(ev)
                stop |= self._emit("eval", ev)
            if cfg.log_every and self.step % cfg.log_every == 0:
                now = time.perf_counter()
                succ = [s for s in res.episode_successes[-10:] if s is not None]
                stop |= self._emit(
                    "log",
                    {
                        "step": self.step,
                        "episodes": self.episodes,
                        "steps_per_s": (self.step - step_log) / max(now - t_log, 1e-9),
                        "recent_return": float(np.mean(recent)) if recent else None,
                        "success_rate": float(np.mean(succ)) if succ else None,
                        "metrics": dict(res.last_metrics),
                    },
                )
                t_log, step_log = now, self.step
            if self._obs is None and self._ckpt_pending and cfg.checkpoint_dir:
                self.save_checkpoint(cfg.checkpoint_dir)  # at an episode boundary: exact resume
            if stop:
                res.stopped = "callback"
                break

        wall = time.perf_counter() - t0
        res.steps, res.episodes, res.updates = self.step, self.episodes, self.updates
        res.wall_s = wall
        res.steps_per_s = (self.step - start_step) / wall if wall > 0 else 0.0
        if cfg.checkpoint_dir and cfg.checkpoint_at_end:
            self.save_checkpoint(cfg.checkpoint_dir)
        return res

    # ------------------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, path: str | os.PathLike[str]) -> Path:
        """Write ``path/checkpoint.safetensors`` + ``path/checkpoint.json`` atomically (no pickle)."""
        path = Path(path)
        agent = self.agent
        tensors = {f"agent.{k}": v for k, v in agent.state_dict().items()}
        tensors["replay.data"] = torch.from_numpy(self.buffer.arrays()["data"])
        tensors["rng.torch_cpu"] = torch.get_rng_state()
        if agent.device.type == "cuda":
            tensors["rng.torch_cuda"] = torch.cuda.get_rng_state(agent.device)
        res = self.result
        meta = {
            "format": "tether.checkpoint",
            "checkpoint_version": CHECKPOINT_VERSION,
            "algorithm": agent.algorithm,
            "hyperparameters": agent.hyperparameters(),
            "train_config": dataclasses.asdict(self.config),
            "counters": {
                "step": self.step,
                "episodes": self.episodes,
                "updates": self.updates,
                "update_budget": self._update_budget,
                "seeded": self._seeded,
                "mid_episode": self._obs is not None,
            },
            "agent": agent.json_state(),
            "replay": self.buffer.json_state(),
            "rng": {
                "action_space": self.env.action_space.np_random.bit_generator.state,
                "env": self.env.np_random.bit_generator.state,
            },
            "history": {
                "episode_returns": res.episode_returns,
                "episode_lengths": res.episode_lengths,
                "episode_successes": res.episode_successes,
                "evals": res.evals,
            },
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            safetensors.torch.save_file(tensors, str(tmp / _TENSORS))
            (tmp / _META).write_text(json.dumps(meta, indent=1))
            old = None
            if path.exists():
                old = path.with_name(f".{path.name}.old.{os.getpid()}")
                os.replace(path, old)
            os.replace(tmp, path)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._ckpt_pending = False
        return path

    def load_checkpoint(self, path: str | os.PathLike[str]) -> None:
        """Restore everything :meth:`save_checkpoint` wrote; the next :meth:`run` continues from it.
        :class:`CheckpointError` (nothing restored) for one this agent cannot continue: see
        :func:`check_checkpoint`."""
        path = Path(path)
        meta = check_checkpoint(path, self.agent)
        agent = self.agent
        tensors = safetensors.torch.load_file(str(path / _TENSORS), device="cpu")
        agent.load_state_dict({k[len("agent.") :]: v for k, v in tensors.items() if k.startswith("agent.")})
        agent.load_json_state(meta["agent"])
        self.buffer.load({"data": tensors["replay.data"].numpy()}, meta["replay"])
        torch.set_rng_state(tensors["rng.torch_cpu"])
        if "rng.torch_cuda" in tensors and agent.device.type == "cuda":
            torch.cuda.set_rng_state(tensors["rng.torch_cuda"], agent.device)
        self.env.action_space.np_random.bit_generator.state = meta["rng"]["action_space"]
        self.env.np_random.bit_generator.state = meta["rng"]["env"]
        c = meta["counters"]
        self.step, self.episodes, self.updates = int(c["step"]), int(c["episodes"]), int(c["updates"])
        self._update_budget = float(c["update_budget"])
        self._seeded = bool(c["seeded"])
        self._obs = None  # the next run() starts an episode (exact when saved at an episode boundary)
        h = meta["history"]
        self.result = TrainResult(
            self.step,
            self.episodes,
            self.updates,
            0.0,
            0.0,
            list(h["episode_returns"]),
            list(h["episode_lengths"]),
            list(h["episode_successes"]),
            list(h["evals"]),
        )


def train(
    env: gym.Env,
    agent: OffPolicyAgent,
    steps: int,
    config: TrainConfig | None = None,
    *,
    eval_env: gym.Env | None = None,
    callbacks: Sequence[Callback] = (),
    resume_from: str | os.PathLike[str] | None = None,
) -> TrainResult:
    """Train ``agent`` on ``env`` for ``steps`` env steps in total (counting resumed ones)."""
    trainer = Trainer(env, agent, config, eval_env=eval_env, callbacks=callbacks)
    if resume_from is not None:
        trainer.load_checkpoint(resume_from)
    return trainer.run(steps)
