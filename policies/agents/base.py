"""What DDPG, TD3 and SAC share: configuration, seeding, acting, exploration noise, (de)serialisation.

The common API (numpy in / numpy out at the environment boundary, torch inside)::

    agent = TD3(obs_dim, act_dim, action_low, action_high, TD3Config(), device="cpu", seed=0)
    a = agent.act(obs, deterministic=False)     # (obs_dim,) -> (act_dim,), or batched (B, .) -> (B, .)
    info = agent.update(batch)                  # one gradient step; dict of floats
    tensors = agent.state_dict()                # flat {name: tensor}: weights, targets, optimisers, RNG
    agent.load_state_dict(tensors); agent.load_json_state(agent.json_state())
    agent.hyperparameters()                     # JSON-able

Seeding: one integer seeds (a) the network initialisation, inside ``torch.random.fork_rng`` so the
global torch RNG is left alone, (b) the agent's own ``torch.Generator`` (target smoothing noise, SAC's
reparameterisation noise) and (c) its ``np.random.Generator`` (exploration noise). Both generator
states go into the checkpoint, so a resumed run continues bit for bit on CPU.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from ..normalize import RunningNormalizer
from ..replay import Batch
from .networks import DeterministicActor, QEnsemble, polyak_update
from .optim import make_adam

__all__ = [
    "DeterministicPolicyAgent",
    "DeterministicPolicyConfig",
    "OUNoise",
    "OffPolicyAgent",
    "OffPolicyConfig",
    "flatten_optimizer",
    "frozen_copy",
    "load_optimizer",
]


@dataclass
class OffPolicyConfig:
    """Settings common to the three algorithms. Defaults reproduce CleanRL's MuJoCo runs.

    Attributes:
        hidden_sizes: hidden widths of every actor and critic MLP (CleanRL: 256x256).
        gamma: discount factor.
        tau: Polyak coefficient of the target networks, ``theta' <- tau theta + (1 - tau) theta'``.
        actor_lr, critic_lr: Adam learning rates.
        batch_size: transitions per gradient step.
        buffer_size: replay capacity (transitions).
        learning_starts: env steps of uniformly random actions before the first update.
        normalize_obs: keep running observation statistics and feed normalised observations.
        obs_clip: clip of normalised observations.
        fused_adam: use the fused Adam kernel (CPU and CUDA, torch >= 2.4): one kernel per step,
            called directly (:class:`~tether.policies.agents.optim.FusedAdam`).
    """

    hidden_sizes: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 1_000_000
    learning_starts: int = 25_000
    normalize_obs: bool = False
    obs_clip: float = 10.0
    fused_adam: bool = True

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OffPolicyConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        kw = dict(d)
        if "hidden_sizes" in kw:
            kw["hidden_sizes"] = tuple(int(h) for h in kw["hidden_sizes"])
        return cls(**kw)


class OUNoise:
    """Ornstein-Uhlenbeck process (DDPG paper): temporally correlated exploration.

    ``x <- x + theta (mu - x) dt + sigma sqrt(dt) N(0, I)``; reset to ``mu`` at each episode start.
    Unit-free: the agent multiplies by the action scale.
    """

    def __init__(self, dim: int, sigma: float, theta: float = 0.15, dt: float = 1e-2, mu: float = 0.0) -> None:
        self.dim, self.sigma, self.theta, self.dt, self.mu = dim, sigma, theta, dt, mu
        self.state = np.full(dim, mu, dtype=np.float64)

    def reset(self) -> None:
        self.state[:] = self.mu

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        dx = self.theta * (self.mu - self.state) * self.dt + self.sigma * math.sqrt(self.dt) * rng.standard_normal(
            self.dim
        )
        self.state = self.state + dx
        return self.state.copy()


def flatten_optimizer(opt: torch.optim.Optimizer, prefix: str) -> dict[str, torch.Tensor]:
    """Optimiser state as ``{f"{prefix}.{param_index}.{key}": tensor}`` (param groups come from config)."""
    out: dict[str, torch.Tensor] = {}
    for pid, st in opt.state_dict()["state"].items():
        for key, val in st.items():
            t = val if isinstance(val, torch.Tensor) else torch.tensor(val)
            out[f"{prefix}.{pid}.{key}"] = t
    return out


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], prefix: str) -> None:
    """Inverse of :func:`flatten_optimizer`; keeps the optimiser's own (config-given) param groups."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    head = prefix + "."
    for name, t in tensors.items():
        if name.startswith(head):
            pid, key = name[len(head) :].split(".", 1)
            state.setdefault(int(pid), {})[key] = t
    sd = opt.state_dict()
    sd["state"] = state
    opt.load_state_dict(sd)


class OffPolicyAgent(abc.ABC):
    """Base class. Subclasses build ``self.actor`` (with ``normalized``/``export_layers``) and the
    critics in :meth:`_build`, name what is saved in :meth:`_modules` / :meth:`_optimizers`, and
    implement :meth:`update` (the algorithm itself) and :meth:`_explore`.
    """

    algorithm: ClassVar[str] = ""
    config_cls: ClassVar[type[OffPolicyConfig]] = OffPolicyConfig

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        action_low: np.ndarray | float,
        action_high: np.ndarray | float,
        config: OffPolicyConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ) -> None:
        self.config = config if config is not None else self.config_cls()
        if not isinstance(self.config, self.config_cls):
            raise TypeError(f"{type(self).__name__} needs a {self.config_cls.__name__}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.action_low = np.broadcast_to(np.asarray(action_low, dtype=np.float32), (self.act_dim,)).copy()
        self.action_high = np.broadcast_to(np.asarray(action_high, dtype=np.float32), (self.act_dim,)).copy()
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("device 'cuda' requested but torch.cuda.is_available() is False")
        self.seed = int(seed) if seed is not None else int(np.random.SeedSequence().entropy % (2**62))
        self.n_updates = 0
        self.normalizer = (
            RunningNormalizer(self.obs_dim, clip=self.config.obs_clip) if self.config.normalize_obs else None
        )
        self._scale_np = (self.action_high - self.action_low) / 2.0
        self._bias_np = (self.action_high + self.action_low) / 2.0
        # networks are initialised from the seed without touching the caller's global torch RNG
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self._build()
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(self.seed + 1)
        self.np_rng = np.random.default_rng(self.seed + 2)
        self._act_low_t = torch.as_tensor(self.action_low, device=self.device)
        self._act_high_t = torch.as_tensor(self.action_high, device=self.device)
        self._init_exploration()

    # ------------------------------------------------------------------------------ to implement
    @abc.abstractmethod
    def _build(self) -> None:
        """Create the networks, their targets and optimisers on ``self.device``."""

    @abc.abstractmethod
    def _modules(self) -> dict[str, nn.Module]:
        """The modules a checkpoint saves, by name."""

    @abc.abstractmethod
    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """The optimisers a checkpoint saves, by name."""

    def _init_exploration(self) -> None:
        return None

    def _extra_tensors(self) -> dict[str, torch.Tensor]:
        return {}

    def _load_extra_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        return None

    @abc.abstractmethod
    def update(self, batch: Batch, metrics: bool = True) -> dict[str, float]:
        """One gradient step of the algorithm on ``batch``; its metrics when ``metrics``."""

    @abc.abstractmethod
    def _explore(self, obs_t: torch.Tensor) -> torch.Tensor:
        """Stochastic action for data collection: normalised obs ``(obs_dim,)`` or ``(B, obs_dim)`` ->
        ``(act_dim,)`` or ``(B, act_dim)``, clipped to the action box."""

    def polyak_targets(self) -> None:
        """``theta' <- tau theta + (1 - tau) theta'`` for every (target, online) pair of the algorithm."""
        polyak_update(self._target_params, self._online_params, self.config.tau)

    # ------------------------------------------------------------------------------------ acting
    def _obs_tensor(self, obs: np.ndarray) -> torch.Tensor:
        # 1-D stays 1-D: the networks' matrix-vector fast path (see networks.MLP)
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        if self.normalizer is not None:
            x = self.normalizer.normalize_torch(x)
        return x

    def prepare_batch(self, batch: Batch) -> Batch:
        """Normalise a sampled batch's observations with the current statistics (identity if off)."""
        if self.normalizer is None:
            return batch
        return batch._replace(
            obs=self.normalizer.normalize_torch(batch.obs), next_obs=self.normalizer.normalize_torch(batch.next_obs)
        )

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action for raw observation(s): ``(obs_dim,) -> (act_dim,)`` or ``(B, obs_dim) -> (B, act_dim)``.

        In environment units, inside ``[action_low, action_high]``. ``deterministic=True`` is the
        evaluation / deployment action (no noise); otherwise exploration is added.
        """
        with torch.inference_mode():
            x = self._obs_tensor(obs)
            if deterministic:
                a = torch.addcmul(self.actor.action_bias, self.actor.normalized(x), self.actor.action_scale)
            else:
                a = self._explore(x)
            a = self._clip_action(a)  # also guards the 1-ulp overshoot of scale * tanh + bias
            return a.cpu().numpy() if self.device.type != "cpu" else a.numpy()

    def reset_episode(self) -> None:
        """Called by the trainer at every episode start (resets OU noise)."""
        return None

    def export_actor_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Deterministic actor as ``[(W (out, in), b (out,)), ...]`` float32 numpy: ReLU between
        layers, tanh after the last; maps *normalised* observations to ``[-1, 1]^act_dim``."""
        return [(w.cpu().numpy().copy(), b.cpu().numpy().copy()) for w, b in self.actor.export_layers()]

    # ---------------------------------------------------------------------------- serialisation
    def hyperparameters(self) -> dict[str, Any]:
        """JSON-able description: algorithm, sizes, bounds and the full config."""
        return {
            "algorithm": self.algorithm,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "action_low": self.action_low.tolist(),
            "action_high": self.action_high.tolist(),
            "seed": self.seed,
            "config": self.config.to_dict(),
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Flat ``{name: tensor}`` (CPU, contiguous, safetensors-ready): networks, targets,
        optimiser moments, update counter, the agent's torch generator state."""
        out: dict[str, torch.Tensor] = {}
        for name, module in self._modules().items():
            for k, v in module.state_dict().items():
                out[f"{name}.{k}"] = v
        for name, opt in self._optimizers().items():
            out.update(flatten_optimizer(opt, f"optim.{name}"))
        out.update(self._extra_tensors())
        if self.normalizer is not None:
            for k, v in self.normalizer.state_dict().items():
                out[f"normalizer.{k}"] = torch.from_numpy(v)
        out["n_updates"] = torch.tensor([self.n_updates], dtype=torch.int64)
        out["rng.torch"] = self.generator.get_state()
        return {k: v.detach().to("cpu").contiguous().clone() for k, v in out.items()}

    def load_state_dict(self, tensors: dict[str, torch.Tensor]) -> None:
        """Inverse of :meth:`state_dict` (strict: missing or unexpected network tensors raise)."""
        for name, module in self._modules().items():
            head = name + "."
            sub = {k[len(head) :]: v for k, v in tensors.items() if k.startswith(head)}
            module.load_state_dict(sub, strict=True)
        for name, opt in self._optimizers().items():
            load_optimizer(opt, tensors, f"optim.{name}")
        self._load_extra_tensors(tensors)
        if self.normalizer is not None:
            self.normalizer.load_state_dict(
                {k: tensors[f"normalizer.{k}"].numpy() for k in ("mean", "var", "m2", "count")}
            )
        self.n_updates = int(tensors["n_updates"].reshape(-1)[0])
        rng = tensors["rng.torch"].to(torch.uint8).cpu()
        # a CPU (Mersenne) and a CUDA (Philox) generator state differ in size: across device types
        # the weights and optimisers move, the noise stream does not
        if rng.numel() == self.generator.get_state().numel():
            self.generator.set_state(rng)

    def json_state(self) -> dict[str, Any]:
        """The JSON half of the agent's state: numpy RNG (exploration noise) and normaliser config."""
        return {
            "np_rng": self.np_rng.bit_generator.state,
            "normalizer": self.normalizer.config() if self.normalizer is not None else None,
        }

    def load_json_state(self, state: dict[str, Any]) -> None:
        self.np_rng.bit_generator.state = state["np_rng"]
        if self.normalizer is not None and state.get("normalizer"):
            self.normalizer.frozen = bool(state["normalizer"].get("frozen", False))

    # ---------------------------------------------------------------------------------- helpers
    def _clip_action(self, a: torch.Tensor) -> torch.Tensor:
        return torch.clamp(a, self._act_low_t, self._act_high_t)


def frozen_copy(module: nn.Module) -> nn.Module:
    """A target network: a deep copy that never receives gradients."""
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


@dataclass
class DeterministicPolicyConfig(OffPolicyConfig):
    """Exploration settings of deterministic-actor agents (DDPG, TD3).

    Attributes:
        exploration_noise: std of the Gaussian noise (``sigma`` of the OU process), as a fraction of
            the action half-range ``(high - low) / 2`` (CleanRL: 0.1).
        noise_type: ``"gaussian"`` (i.i.d. per step, CleanRL/TD3 paper) or ``"ou"`` (Ornstein-Uhlenbeck,
            DDPG paper).
        ou_theta, ou_dt: OU mean reversion and time step (OpenAI baselines / SB3: 0.15, 1e-2).
        policy_delay: critic updates per actor + target update.
    """

    exploration_noise: float = 0.1
    noise_type: str = "gaussian"
    ou_theta: float = 0.15
    ou_dt: float = 1e-2
    policy_delay: int = 2

    def __post_init__(self) -> None:
        if self.noise_type not in ("gaussian", "ou"):
            raise ValueError(f"noise_type must be 'gaussian' or 'ou', got {self.noise_type!r}")
        if self.policy_delay < 1:
            raise ValueError("policy_delay must be >= 1")


class DeterministicPolicyAgent(OffPolicyAgent):
    """A deterministic actor with ``n_critics`` critics, both with targets (DDPG: 1, TD3: 2), and its
    acting: ``a = clip(mu(s) + scale * noise, low, high)``."""

    config: DeterministicPolicyConfig
    n_critics: ClassVar[int] = 1

    def _build(self) -> None:
        c = self.config
        self.actor = DeterministicActor(self.obs_dim, self.act_dim, c.hidden_sizes, self.action_low, self.action_high)
        self.critic = QEnsemble(self.obs_dim, self.act_dim, c.hidden_sizes, n=self.n_critics)
        self.actor.to(self.device)
        self.critic.to(self.device)
        self.actor_target = frozen_copy(self.actor)
        self.critic_target = frozen_copy(self.critic)
        self.actor_opt = make_adam(list(self.actor.parameters()), c.actor_lr, c.fused_adam)
        self.critic_opt = make_adam(list(self.critic.parameters()), c.critic_lr, c.fused_adam)
        self._online_params = [*self.actor.parameters(), *self.critic.parameters()]
        self._target_params = [*self.actor_target.parameters(), *self.critic_target.parameters()]

    def _modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
                "critic_target": self.critic_target}

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "critic": self.critic_opt}

    def _init_exploration(self) -> None:
        c = self.config
        self._ou = OUNoise(self.act_dim, c.exploration_noise, c.ou_theta, c.ou_dt) if c.noise_type == "ou" else None

    def _explore(self, obs_t: torch.Tensor) -> torch.Tensor:
        mu = self.actor(obs_t)
        shape = tuple(mu.shape)  # (act_dim,) or (B, act_dim)
        if self._ou is not None:
            noise = np.broadcast_to(self._ou.sample(self.np_rng), shape)
        else:
            noise = self.config.exploration_noise * self.np_rng.standard_normal(shape)
        noise_t = torch.as_tensor((noise * self._scale_np).astype(np.float32), device=mu.device)
        return self._clip_action(mu + noise_t)

    def reset_episode(self) -> None:
        if self._ou is not None:
            self._ou.reset()

    def _extra_tensors(self) -> dict[str, torch.Tensor]:
        return {"noise.ou_state": torch.from_numpy(self._ou.state.copy())} if self._ou is not None else {}

    def _load_extra_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        if self._ou is not None:
            self._ou.state = tensors["noise.ou_state"].numpy().astype(np.float64).copy()
