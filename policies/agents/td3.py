"""TD3: Twin Delayed DDPG (Fujimoto et al. 2018, arXiv:1802.09477), CleanRL style.

DDPG plus three fixes against overestimation:

    1. clipped double Q-learning: two critics, the target takes their minimum
           y = r + gamma (1 - d) min_{i=1,2} Q_theta'_i(s', a~')
    2. target policy smoothing: a~' = clip(mu_phi'(s') + clip(eps, -c, c) * scale, low, high),
           eps ~ N(0, sigma^2),  sigma = 0.2, c = 0.5 (in units of the action half-range)
    3. delayed policy updates: the actor and all targets move once every d = 2 critic updates

    critics: L(theta_i) = E[(Q_theta_i(s, a) - y)^2],  i = 1, 2  (summed; one optimiser)
    actor:   J(phi) = E[Q_theta_1(s, mu_phi(s))]       (Q1 only, as in the paper)
    targets: theta'_i <- tau theta_i + (1 - tau) theta'_i,  phi' <- tau phi + (1 - tau) phi'
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..replay import Batch
from .base import DeterministicPolicyAgent, DeterministicPolicyConfig

__all__ = ["TD3", "TD3Config", "clipped_double_q_target", "smoothed_target_action"]


@dataclass
class TD3Config(DeterministicPolicyConfig):
    """TD3 settings; defaults are CleanRL's / the paper's.

    Attributes (beyond :class:`~tether.policies.agents.base.DeterministicPolicyConfig`):
        target_noise: std of the target policy smoothing noise (fraction of action half-range), 0.2.
        target_noise_clip: clip of that noise, 0.5.
        policy_delay: 2 (critic updates per actor + target update).
    """

    target_noise: float = 0.2
    target_noise_clip: float = 0.5


def clipped_double_q_target(
    reward: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Clipped double-Q target ``y = r + gamma (1 - d) min_i Q'_i(s', a')``.

    ``reward``, ``terminated`` ``(B,)``; ``next_q`` ``(n, B)``, the target critics' values.
    """
    return reward + gamma * (1.0 - terminated) * next_q.min(dim=0).values


def smoothed_target_action(
    target_action: torch.Tensor,
    action_scale: torch.Tensor,
    low: torch.Tensor,
    high: torch.Tensor,
    noise_std: float,
    noise_clip: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Target policy smoothing ``clip(mu'(s') + clip(eps, -c, c) * scale, low, high)``, ``eps ~ N(0, std^2)``."""
    eps = torch.randn(target_action.shape, generator=generator, device=target_action.device)
    noise = (eps * noise_std).clamp_(-noise_clip, noise_clip) * action_scale
    return torch.clamp(target_action + noise, low, high)


class TD3(DeterministicPolicyAgent):
    """TD3 agent; see the module docstring for the equations and the base class for the API."""

    algorithm = "td3"
    config_cls = TD3Config
    config: TD3Config

    n_critics = 2  # twin critics Q1, Q2

    def update(self, batch: Batch, metrics: bool = True) -> dict[str, float]:
        """One TD3 gradient step on ``batch`` (raw observations; normalised here if enabled)."""
        c = self.config
        obs, act, rew, next_obs, term = self.prepare_batch(batch)

        with torch.no_grad():
            # ---- 2. target policy smoothing: a~' = clip(mu'(s') + clip(eps, -c, c), low, high)
            next_act = smoothed_target_action(
                self.actor_target(next_obs),
                self.actor.action_scale,
                self._act_low_t,
                self._act_high_t,
                c.target_noise,
                c.target_noise_clip,
                self.generator,
            )
            # ---- 1. clipped double Q: y = r + gamma (1 - d) min_i Q'_i(s', a~')
            y = clipped_double_q_target(rew, term, self.critic_target(next_obs, next_act), c.gamma)

        # ---- critics: sum_i E[(Q_i(s, a) - y)^2], both twins in one batched pass and one optimiser
        q = self.critic(obs, act)  # (2, B)
        critic_loss = (q - y).square().mean(dim=1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.n_updates += 1

        # ---- 3. delayed policy update: maximise Q1(s, mu(s)) every policy_delay critic steps
        actor_loss = None
        if self.n_updates % c.policy_delay == 0:
            actor_loss = -self.critic(obs, self.actor(obs), detach_params=True, member=0).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            # ---- targets (delayed too): theta' <- tau theta + (1 - tau) theta'
            self.polyak_targets()

        if not metrics:
            return {}
        names = ["critic_loss", "q1", "q2"]
        qd = q.detach().mean(dim=1)
        vals = [critic_loss.detach(), qd[0], qd[1]]
        if actor_loss is not None:
            names.append("actor_loss")
            vals.append(actor_loss.detach())
        return dict(zip(names, torch.stack(vals).tolist(), strict=True))  # one device sync
