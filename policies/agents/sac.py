"""SAC: Soft Actor-Critic with automatic temperature (Haarnoja et al. 2018, arXiv:1812.05905), CleanRL style.

Maximum-entropy objective ``J(pi) = sum_t E[r_t + alpha H(pi(.|s_t))]``. Tanh-squashed Gaussian actor,
twin critics with targets, no actor target.

    policy:  u = mu_phi(s) + sigma_phi(s) * eps, eps ~ N(0, I);   a = scale * tanh(u) + bias
             log pi(a|s) = log N(u; mu, sigma) - sum_i log(scale_i (1 - tanh(u_i)^2))
                           (1 - tanh^2 u in the stable form 2 (log 2 - u - softplus(-2u)))
    critics: soft Bellman target, a' ~ pi(.|s') from the *current* policy,
             y = r + gamma (1 - d) (min_{i=1,2} Q_theta'_i(s', a') - alpha log pi(a'|s'))
             L(theta_i) = E[(Q_theta_i(s, a) - y)^2]
    actor:   reparameterised:  J(phi) = E_s,eps[alpha log pi(a~|s) - min_i Q_theta_i(s, a~)]
    alpha:   J(alpha) = E[-alpha (log pi(a~|s) + H_target)],  H_target = -dim(A); optimised in log alpha
    targets: theta'_i <- tau theta_i + (1 - tau) theta'_i

Defaults are CleanRL's ``sac_continuous_action.py``: q_lr 1e-3 (also for alpha), policy_lr 3e-4,
the actor updated ``policy_delay = 2`` times every second step (same number of actor steps as
updating every step), learning_starts 5000. The paper / SB3 schedule is ``critic_lr = alpha_lr = 3e-4,
policy_delay = 1``. Unlike CleanRL the temperature step reuses the actor step's ``log pi`` (detached)
instead of sampling the policy once more.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..replay import Batch
from .base import OffPolicyAgent, OffPolicyConfig, frozen_copy
from .networks import QEnsemble, SquashedGaussianActor
from .optim import make_adam

__all__ = ["SAC", "SACConfig", "soft_q_target"]


@dataclass
class SACConfig(OffPolicyConfig):
    """SAC settings (defaults: CleanRL).

    Attributes (beyond :class:`~tether.policies.agents.base.OffPolicyConfig`):
        critic_lr: 1e-3 (CleanRL ``q_lr``); actor_lr 3e-4.
        alpha_lr: temperature learning rate (CleanRL uses ``q_lr``).
        autotune: learn alpha toward ``target_entropy``; otherwise alpha is fixed at ``alpha``.
        alpha: fixed temperature when ``autotune`` is off (CleanRL 0.2).
        init_alpha: starting temperature when autotuning (log alpha = 0, as CleanRL and SB3).
        target_entropy: ``None`` means ``-act_dim``.
        policy_delay: actor/alpha updated ``policy_delay`` times every ``policy_delay`` critic steps.
        target_update_interval: critic steps per Polyak update.
        learning_starts: 5000.
    """

    critic_lr: float = 1e-3
    alpha_lr: float = 1e-3
    autotune: bool = True
    alpha: float = 0.2
    init_alpha: float = 1.0
    target_entropy: float | None = None
    policy_delay: int = 2
    target_update_interval: int = 1
    learning_starts: int = 5_000

    def __post_init__(self) -> None:
        if self.policy_delay < 1 or self.target_update_interval < 1:
            raise ValueError("policy_delay and target_update_interval must be >= 1")
        if self.init_alpha <= 0 or self.alpha < 0:
            raise ValueError("alpha must be >= 0 and init_alpha > 0")


def soft_q_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor,
    alpha: torch.Tensor | float,
    gamma: float,
) -> torch.Tensor:
    """Soft Bellman target ``y = r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s'))``.

    ``reward``, ``terminated``, ``next_log_prob`` ``(B,)``; ``next_q`` ``(n, B)``.
    """
    soft_v = next_q.min(dim=0).values - alpha * next_log_prob
    return reward + gamma * (1.0 - terminated) * soft_v


class SAC(OffPolicyAgent):
    """SAC agent; see the module docstring for the equations and the base class for the API."""

    algorithm = "sac"
    config_cls = SACConfig
    config: SACConfig

    def _build(self) -> None:
        c = self.config
        self.actor = SquashedGaussianActor(
            self.obs_dim, self.act_dim, c.hidden_sizes, self.action_low, self.action_high
        ).to(self.device)
        self.critic = QEnsemble(self.obs_dim, self.act_dim, c.hidden_sizes, n=2).to(self.device)
        self.critic_target = frozen_copy(self.critic)
        self.actor_opt = make_adam(list(self.actor.parameters()), c.actor_lr, c.fused_adam)
        self.critic_opt = make_adam(list(self.critic.parameters()), c.critic_lr, c.fused_adam)
        init = c.init_alpha if c.autotune else max(c.alpha, 1e-30)
        self.log_alpha = torch.tensor([init], device=self.device).log().requires_grad_(c.autotune)
        self.alpha_opt = make_adam([self.log_alpha], c.alpha_lr, c.fused_adam) if c.autotune else None
        self.target_entropy = float(c.target_entropy) if c.target_entropy is not None else -float(self.act_dim)
        self._online_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())

    def _modules(self) -> dict[str, nn.Module]:
        return {"actor": self.actor, "critic": self.critic, "critic_target": self.critic_target}

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts: dict[str, torch.optim.Optimizer] = {"actor": self.actor_opt, "critic": self.critic_opt}
        if self.alpha_opt is not None:
            opts["alpha"] = self.alpha_opt
        return opts

    def _extra_tensors(self) -> dict[str, torch.Tensor]:
        return {"log_alpha": self.log_alpha}

    def _load_extra_tensors(self, tensors: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            self.log_alpha.copy_(tensors["log_alpha"].to(self.device))

    @property
    def alpha(self) -> float:
        """Current temperature (a host sync on CUDA: not for the hot loop)."""
        return float(self.log_alpha.detach().exp())

    def _explore(self, obs_t: torch.Tensor) -> torch.Tensor:
        return self.actor(obs_t, with_log_prob=False, generator=self.generator)[0]

    def update(self, batch: Batch, metrics: bool = True) -> dict[str, float]:
        """One SAC gradient step on ``batch`` (raw observations; normalised here if enabled)."""
        c = self.config
        obs, act, rew, next_obs, term = self.prepare_batch(batch)
        alpha = self.log_alpha.detach().exp()  # (1,), a tensor: no host sync

        # ---- critics: soft Bellman target with a' ~ pi(.|s') from the current policy
        with torch.no_grad():
            next_act, next_log_prob = self.actor(next_obs, generator=self.generator)
            y = soft_q_target(rew, term, self.critic_target(next_obs, next_act), next_log_prob, alpha, c.gamma)
        q = self.critic(obs, act)  # (2, B)
        critic_loss = (q - y).square().mean(dim=1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.n_updates += 1

        actor_loss = alpha_loss = log_prob = None
        if self.n_updates % c.policy_delay == 0:
            for _ in range(c.policy_delay):  # CleanRL: compensate the delay with as many actor steps
                # ---- actor: E[alpha log pi(a~|s) - min_i Q_i(s, a~)], a~ reparameterised;
                #      the critics' weights are constants here (gradient only w.r.t. a~)
                pi_act, log_prob = self.actor(obs, generator=self.generator)
                q_pi = self.critic(obs, pi_act, detach_params=True).min(dim=0).values
                actor_loss = (alpha * log_prob - q_pi).mean()
                self.actor_opt.zero_grad(set_to_none=True)
                actor_loss.backward()
                self.actor_opt.step()

                # ---- temperature: J(alpha) = E[-alpha (log pi + H_target)], gradient in log alpha
                if self.alpha_opt is not None:
                    alpha_loss = -(self.log_alpha.exp() * (log_prob.detach() + self.target_entropy)).mean()
                    self.alpha_opt.zero_grad(set_to_none=True)
                    alpha_loss.backward()
                    self.alpha_opt.step()
                    alpha = self.log_alpha.detach().exp()

        # ---- targets: theta'_i <- tau theta_i + (1 - tau) theta'_i
        if self.n_updates % c.target_update_interval == 0:
            self.polyak_targets()

        if not metrics:
            return {}
        qd = q.detach().mean(dim=1)
        names = ["critic_loss", "q1", "q2", "alpha"]
        vals = [critic_loss.detach(), qd[0], qd[1], alpha.reshape(())]
        if actor_loss is not None and log_prob is not None:
            names += ["actor_loss", "entropy"]
            vals += [actor_loss.detach(), -log_prob.detach().mean()]
        if alpha_loss is not None:
            names.append("alpha_loss")
            vals.append(alpha_loss.detach())
        return dict(zip(names, torch.stack(vals).tolist(), strict=True))  # one device sync
