"""DDPG: Deep Deterministic Policy Gradient (Lillicrap et al. 2016, arXiv:1509.02971), CleanRL style.

Deterministic actor ``mu_phi(s) = scale * tanh(f_phi(s)) + bias``, one critic ``Q_theta(s, a)``,
target networks ``mu_phi'``, ``Q_theta'`` that trail the online ones by Polyak averaging.

    critic:  y = r + gamma (1 - d) Q_theta'(s', mu_phi'(s'))           (d = terminated, not truncated)
             L(theta) = E[(Q_theta(s, a) - y)^2]
    actor:   J(phi) = E[Q_theta(s, mu_phi(s))]         -> minimise -Q, deterministic policy gradient
    targets: theta' <- tau theta + (1 - tau) theta',   phi' <- tau phi + (1 - tau) phi'
    explore: a = clip(mu_phi(s) + noise), noise Gaussian or Ornstein-Uhlenbeck

As in CleanRL's ``ddpg_continuous_action.py`` the actor and target updates run every
``policy_delay = 2`` critic updates (set 1 for the paper's schedule).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..replay import Batch
from .base import DeterministicPolicyAgent, DeterministicPolicyConfig

__all__ = ["DDPG", "DDPGConfig", "ddpg_target"]


@dataclass
class DDPGConfig(DeterministicPolicyConfig):
    """DDPG settings; defaults are CleanRL's (lr 3e-4 both, noise 0.1, policy_delay 2, learning_starts 25k).

    Every field of :class:`~tether.policies.agents.base.DeterministicPolicyConfig` applies.
    """


def ddpg_target(reward: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, gamma: float) -> torch.Tensor:
    """DDPG's Bellman target ``y = r + gamma (1 - d) Q'(s', mu'(s'))``.

    ``reward``, ``terminated`` ``(B,)``; ``next_q`` ``(B,)`` or ``(1, B)`` (the single target critic).
    """
    return reward + gamma * (1.0 - terminated) * next_q.reshape(reward.shape)


class DDPG(DeterministicPolicyAgent):
    """DDPG agent; see the module docstring for the equations and the base class for the API."""

    algorithm = "ddpg"
    config_cls = DDPGConfig
    config: DDPGConfig

    n_critics = 1

    def update(self, batch: Batch, metrics: bool = True) -> dict[str, float]:
        """One DDPG gradient step on ``batch`` (raw observations; normalised here if enabled)."""
        c = self.config
        obs, act, rew, next_obs, term = self.prepare_batch(batch)

        # ---- critic: y = r + gamma (1 - d) Q'(s', mu'(s')), no gradient through the target
        with torch.no_grad():
            next_q = self.critic_target(next_obs, self.actor_target(next_obs))  # (1, B)
            y = ddpg_target(rew, term, next_q, c.gamma)
        q = self.critic(obs, act)[0]  # (B,)
        critic_loss = (q - y).square().mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.n_updates += 1

        # ---- actor (every policy_delay): maximise Q(s, mu(s)); the critic's weights are held fixed
        actor_loss = None
        if self.n_updates % c.policy_delay == 0:
            actor_loss = -self.critic(obs, self.actor(obs), detach_params=True).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            # ---- targets: theta' <- tau theta + (1 - tau) theta'
            self.polyak_targets()

        if not metrics:
            return {}
        names = ["critic_loss", "q"]
        vals = [critic_loss.detach(), q.detach().mean()]
        if actor_loss is not None:
            names.append("actor_loss")
            vals.append(actor_loss.detach())
        return dict(zip(names, torch.stack(vals).tolist(), strict=True))  # one device sync
