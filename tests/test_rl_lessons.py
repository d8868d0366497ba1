"""The lesson's results, as tests (issue 5): soft Bellman contraction, Boltzmann optimum,
TD3's clipped double-Q against DDPG's overestimation, tanh squashing and SAC's log-prob correction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tether.policies.agents import clipped_double_q_target, ddpg_target
from tether.policies.agents.networks import SquashedGaussianActor, tanh_log_det_jacobian
from tether.policies.agents.td3 import smoothed_target_action


# ------------------------------------------------------------------ 1. soft Bellman backup contracts
def _random_mdp(rng: np.random.Generator, n_s: int, n_a: int) -> tuple[np.ndarray, np.ndarray]:
    p = rng.random((n_s, n_a, n_s)) ** 3  # skewed transition rows
    p /= p.sum(axis=-1, keepdims=True)
    r = rng.normal(size=(n_s, n_a))
    return p, r


def _soft_backup(q: np.ndarray, p: np.ndarray, r: np.ndarray, gamma: float, alpha: float) -> np.ndarray:
    """(T Q)(s, a) = r(s, a) + gamma sum_s' P(s'|s, a) V(s'),  V(s) = alpha log sum_a exp(Q(s, a) / alpha)."""
    z = q / alpha
    m = z.max(axis=1, keepdims=True)
    v = alpha * (m[:, 0] + np.log(np.exp(z - m).sum(axis=1)))
    return r + gamma * p @ v


@pytest.mark.parametrize("gamma,alpha", [(0.9, 0.1), (0.99, 1.0), (0.5, 5.0)])
def test_soft_bellman_backup_is_gamma_contraction(gamma: float, alpha: float) -> None:
    rng = np.random.default_rng(0)
    p, r = _random_mdp(rng, n_s=6, n_a=4)
    worst = 0.0
    for _ in range(500):
        q1 = rng.normal(scale=rng.choice([0.1, 1.0, 10.0]), size=(6, 4))
        q2 = q1 + rng.normal(scale=rng.choice([1e-3, 1.0, 10.0]), size=(6, 4))
        ratio = (
            np.abs(_soft_backup(q1, p, r, gamma, alpha) - _soft_backup(q2, p, r, gamma, alpha)).max()
            / np.abs(q1 - q2).max()
        )
        worst = max(worst, ratio)
    assert worst <= gamma + 1e-12
    assert worst > 0.5 * gamma  # the bound is nearly attained: the test is not vacuous

    # iterating converges geometrically to the unique soft fixed point Q* = T Q*
    q = np.zeros((6, 4))
    prev_gap = None
    for _ in range(int(math.log(1e-13) / math.log(gamma)) + 50):
        q_next = _soft_backup(q, p, r, gamma, alpha)
        gap = np.abs(q_next - q).max()
        if prev_gap is not None and prev_gap > 1e-12:
            assert gap <= gamma * prev_gap + 1e-12
        prev_gap, q = gap, q_next
    assert np.abs(_soft_backup(q, p, r, gamma, alpha) - q).max() < 1e-6 * max(1.0, np.abs(q).max())


# --------------------------------------------------- 2. entropy-regularised optimum is Boltzmann
@pytest.mark.parametrize("alpha", [0.1, 0.5, 2.0])
def test_single_state_entropy_regularised_optimum_is_boltzmann(alpha: float) -> None:
    q = torch.tensor([1.0, 0.3, -0.5, 0.9, 0.0], dtype=torch.float64)
    logits = torch.zeros_like(q, requires_grad=True)
    # gradient ascent on J(pi) = E_pi[Q] + alpha H(pi) over softmax logits (quasi-Newton steps)
    opt = torch.optim.LBFGS(
        [logits], lr=1.0, max_iter=1000, tolerance_grad=1e-15, tolerance_change=1e-18, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        pi = torch.softmax(logits, 0)
        objective = (pi * q).sum() - alpha * (pi * torch.log_softmax(logits, 0)).sum()
        opt.zero_grad()
        (-objective).backward()
        return -objective

    for _ in range(5):
        opt.step(closure)
    pi = torch.softmax(logits, 0).detach()
    boltzmann = torch.exp(q / alpha) / torch.exp(q / alpha).sum()
    assert torch.allclose(pi, boltzmann, atol=1e-6)
    # and the optimal value is the soft maximum alpha log sum exp(Q / alpha)
    best = (pi * q).sum() - alpha * (pi * pi.log()).sum()
    assert float(best) == pytest.approx(float(alpha * torch.logsumexp(q / alpha, 0)), abs=1e-9)


# ---------------------------------------- 3. clipped double-Q overestimates less than one critic
def test_td3_min_of_two_targets_overestimates_less_than_ddpg() -> None:
    """True Q(s', a) = 0 for every action; the critics are the truth plus independent noise.

    The actor picks the action its (noisy) critic Q1 rates best, as a trained actor does, so the
    single-critic DDPG target inherits E[max of noise] > 0. TD3's target takes min(Q1, Q2) at that
    action: Q2's noise is independent of the choice, and the minimum cannot exceed it.
    """
    g = torch.Generator().manual_seed(0)
    n_states, n_actions, sigma, gamma = 20_000, 16, 1.0, 0.99
    q1 = sigma * torch.randn(n_states, n_actions, generator=g)
    q2 = sigma * torch.randn(n_states, n_actions, generator=g)
    greedy = q1.argmax(dim=1, keepdim=True)  # actor maximising Q1
    q1_at, q2_at = q1.gather(1, greedy)[:, 0], q2.gather(1, greedy)[:, 0]
    reward = torch.zeros(n_states)
    terminated = torch.zeros(n_states)
    y_ddpg = ddpg_target(reward, terminated, q1_at.unsqueeze(0), gamma)
    y_td3 = clipped_double_q_target(reward, terminated, torch.stack([q1_at, q2_at]), gamma)
    # true target is exactly 0: the mean is the bias
    bias_ddpg, bias_td3 = float(y_ddpg.mean()), float(y_td3.mean())
    assert bias_ddpg > 1.5 * sigma  # E[max of 16 N(0,1)] ~ 1.77
    assert bias_td3 < 0.0  # E[min(Q1, Q2)] at the greedy action is below the truth here
    assert abs(bias_td3) < bias_ddpg
    assert torch.all(y_td3 <= y_ddpg)  # pointwise: the min never exceeds the single critic
    # termination stops the bootstrap in both
    done = torch.ones(n_states)
    assert torch.all(clipped_double_q_target(reward + 1, done, torch.stack([q1_at, q2_at]), gamma) == 1)
    assert torch.all(ddpg_target(reward + 1, done, q1_at, gamma) == 1)


def test_td3_target_smoothing_is_clipped_gaussian_noise_inside_the_action_box() -> None:
    """a~' = clip(mu'(s') + clip(eps, -c, c) * scale, low, high), eps ~ N(0, sigma^2), per action
    dimension with its own half-range ``scale``: mid-box, the noise is the clipped Gaussian (its
    moments and its clip); at a bound, the action stays in the box."""
    g = torch.Generator().manual_seed(1)
    low, high = torch.tensor([-2.0, 0.0]), torch.tensor([2.0, 1.0])
    scale = (high - low) / 2
    sigma, c, n = 0.2, 0.5, 200_000
    mid = torch.tensor([0.0, 0.5]).expand(n, 2)
    noise = (smoothed_target_action(mid, scale, low, high, sigma, c, g) - mid) / scale
    assert float(noise.abs().max()) <= c + 1e-6 and float(noise.abs().max()) > 0.99 * c  # clipped at c
    assert torch.allclose(noise.mean(dim=0), torch.zeros(2), atol=3e-3)
    # std of N(0, 0.2^2) clipped at 0.5 (2.5 sigma): sqrt of the truncated second moment + tail mass
    z = c / sigma
    pdf, tail = math.exp(-z * z / 2) / math.sqrt(2 * math.pi), math.erfc(z / math.sqrt(2))
    std_clipped = sigma * math.sqrt((1 - tail) - 2 * z * pdf + z * z * tail)
    assert torch.allclose(noise.std(dim=0), torch.full((2,), std_clipped), rtol=1e-2)
    at_bound = smoothed_target_action(high.expand(n, 2), scale, low, high, sigma, c, g)
    assert torch.all(at_bound <= high) and torch.all(at_bound >= low)
    assert 0.45 < float((at_bound == high).float().mean()) < 0.55  # the upward half is clipped onto the bound


# ---------------------------------------------------------------- 4. tanh squashing and log-prob
def test_tanh_squash_gradient_matches_autograd() -> None:
    a_max = 2.5
    u = torch.linspace(-6, 6, 1001, dtype=torch.float64, requires_grad=True)
    (a_max * torch.tanh(u)).sum().backward()
    analytic = a_max * (1 - torch.tanh(u.detach()) ** 2)
    assert torch.allclose(u.grad, analytic, rtol=1e-12, atol=1e-15)
    # the project's stable log|d tanh/du| equals log(1 - tanh^2 u) where the naive form is exact ...
    ud = u.detach()
    assert torch.allclose(tanh_log_det_jacobian(ud), torch.log(1 - torch.tanh(ud) ** 2), rtol=1e-9, atol=1e-9)
    # ... and stays finite (about 2 (log 2 - |u|)) where float32's naive form is log(0) = -inf
    big = torch.tensor([12.0, -15.0, 40.0])
    assert torch.isinf(torch.log(1 - torch.tanh(big) ** 2)).all()
    stable = tanh_log_det_jacobian(big)
    assert torch.isfinite(stable).all()
    assert torch.allclose(stable, 2 * (math.log(2) - big.abs()), atol=1e-4)


def _actor_1d(low: float, high: float, mean: float, std: float) -> SquashedGaussianActor:
    """The project's SAC actor with a constant Gaussian (mean, std) whatever the observation."""
    actor = SquashedGaussianActor(2, 1, (8,), np.array([low]), np.array([high]))
    with torch.no_grad():
        actor.head.weight.zero_()
        # log_std = MIN + (MAX - MIN)(tanh(raw) + 1) / 2  ->  raw for the wanted std
        t = (math.log(std) + 5.0) / 3.5 - 1.0
        actor.head.bias.copy_(torch.tensor([mean, math.atanh(t)]))
    return actor


def test_sac_log_prob_matches_numerical_density() -> None:
    low, high, mean, std = -2.0, 3.0, 0.6, 0.9
    actor = _actor_1d(low, high, mean, std)
    n = 400_000
    obs = torch.zeros(n, 2)
    with torch.no_grad():
        a, logp = actor(obs, generator=torch.Generator().manual_seed(0))
    a, logp = a[:, 0].double().numpy(), logp.double().numpy()
    assert a.min() >= low and a.max() <= high

    # (a) histogram density of the samples against the mean of exp(log pi) within each bin
    bins = np.linspace(low, high, 41)
    counts, _ = np.histogram(a, bins)
    width = bins[1] - bins[0]
    hist_density = counts / (n * width)
    idx = np.clip(np.digitize(a, bins) - 1, 0, len(bins) - 2)
    model_density = np.bincount(idx, weights=np.exp(logp), minlength=len(bins) - 1) / np.maximum(counts, 1)
    well_sampled = counts > 2000
    assert well_sampled.sum() > 25
    rel = np.abs(hist_density[well_sampled] - model_density[well_sampled]) / model_density[well_sampled]
    assert rel.max() < 0.06

    # (b) pointwise against the change of variables written out independently in numpy
    scale, bias = (high - low) / 2, (high + low) / 2
    y = (a - bias) / scale
    inner = np.abs(y) < 0.999  # atanh amplifies float32 rounding at the very edges
    u = np.arctanh(y[inner])
    ref = (
        -0.5 * ((u - mean) / std) ** 2
        - math.log(std)
        - 0.5 * math.log(2 * math.pi)
        - np.log(scale * (1 - y[inner] ** 2))
    )
    assert np.allclose(logp[inner], ref, atol=2e-3)

    # (c) the density integrates to one over the action box (trapezoid on the analytic form)
    grid = np.linspace(low, high, 200_001)[1:-1]
    yg = (grid - bias) / scale
    ug = np.arctanh(yg)
    dens = np.exp(-0.5 * ((ug - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi)) / (scale * (1 - yg**2))
    assert np.trapezoid(dens, grid) == pytest.approx(1.0, abs=1e-3)
