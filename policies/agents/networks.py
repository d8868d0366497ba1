"""Networks shared by DDPG, TD3 and SAC: MLPs, actors, an ensemble of Q critics, Polyak averaging.

Shapes: ``B`` batch, ``n`` critics in the ensemble, ``obs_dim`` / ``act_dim`` vector sizes.
Every actor works internally in the normalised action box ``[-1, 1]^act_dim`` (a tanh output) and maps
to the environment's box with ``a = scale * tanh(.) + bias``, ``scale = (high - low) / 2``,
``bias = (high + low) / 2``. :meth:`export_layers` gives the deployable part as plain
``(W, b)`` pairs of an MLP with ReLU hidden layers and a tanh output (used by policy artifacts).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import gemm

__all__ = [
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "MLP",
    "DeterministicActor",
    "EnsembleLinear",
    "QEnsemble",
    "SquashedGaussianActor",
    "mlp",
    "polyak_update",
    "tanh_log_det_jacobian",
]

# SAC's log-std range (CleanRL / SpinningUp / Yarats): squashed smoothly with tanh instead of clamped.
LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class MLP(nn.Sequential):
    """``nn.Sequential`` of ``Linear`` / ``ReLU`` (other modules are called as they are) with fast paths.

    A 1-D input ``(in,)`` goes through ``addmv`` (matrix-vector) instead of ``addmm`` on a ``(1, in)``
    matrix: at batch 1 that costs less per layer on CPU. A batch
    ``(B, in)`` goes through ``mm`` and an in-place bias add (see ``forward``).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._layers(x, linear_vector if x.ndim == 1 else linear_batched)

    def forward_vector(self, x: torch.Tensor) -> torch.Tensor:
        """``(in,) -> (out,)`` without per-layer module calls (callers may skip ``__call__`` too)."""
        return self._layers(x, linear_vector)

    def _layers(self, x: torch.Tensor, linear: Callable[[nn.Linear, torch.Tensor], torch.Tensor]) -> torch.Tensor:
        for m in self:
            if isinstance(m, nn.Linear) and m.bias is not None:
                x = linear(m, x)
            else:  # as m(x), without the module call for an in-place ReLU
                x = torch.relu_(x) if isinstance(m, nn.ReLU) and m.inplace else m(x)
        return x


def linear_vector(m: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``m(x)`` for one input ``(in,)``: matrix-vector (see :class:`MLP`)."""
    return torch.addmv(m.bias, m.weight, x)


def linear_batched(m: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``m(x)`` for a batch ``(B, in)``: ``x W^T``, then ``+ b`` in place. The same bits as
    nn.Linear's addmm, without writing the broadcast bias into a fresh ``(B, out)`` buffer first
    (see EnsembleLinear.forward). On oneDNN where :mod:`.gemm` says so."""
    if gemm.uses_onednn(x, m.in_features, m.out_features):
        return gemm.linear(x, m.weight, m.bias)
    return torch.mm(x, m.weight.t()).add_(m.bias)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, *, activate_last: bool = False) -> MLP:
    """``Linear -> ReLU`` for each hidden size, then ``Linear(out_dim)`` (ReLU after it if asked)."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:  # in-place ReLU: Linear's backward does not need its output; saves a buffer
        layers += [nn.Linear(d, h), nn.ReLU(inplace=True)]
        d = h
    layers.append(nn.Linear(d, out_dim))
    if activate_last:
        layers.append(nn.ReLU(inplace=True))
    return MLP(*layers)


def _linears(seq: nn.Sequential) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]


class _ActionBox(nn.Module):
    """Affine map between ``[-1, 1]^n`` and the action box ``[low, high]`` (buffers, not parameters)."""

    def __init__(self, action_low: np.ndarray, action_high: np.ndarray) -> None:
        super().__init__()
        low = torch.as_tensor(np.asarray(action_low, dtype=np.float32))
        high = torch.as_tensor(np.asarray(action_high, dtype=np.float32))
        if low.shape != high.shape or low.ndim != 1:
            raise ValueError("action_low and action_high must be 1-D of equal length")
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError("action bounds must be finite with high > low")
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)


class DeterministicActor(_ActionBox):
    """DDPG / TD3 actor ``mu(s) = scale * tanh(f(s)) + bias``, ``f`` an MLP."""

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        action_low: np.ndarray,
        action_high: np.ndarray,
    ) -> None:
        super().__init__(action_low, action_high)
        self.net = mlp(obs_dim, hidden, act_dim)

    def normalized(self, obs: torch.Tensor) -> torch.Tensor:
        """``tanh(f(s))`` in ``[-1, 1]^act_dim``, shape ``(B, act_dim)`` (or ``(act_dim,)``)."""
        return torch.tanh(self.net.forward_vector(obs) if obs.ndim == 1 else self.net(obs))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``(B, obs_dim) -> (B, act_dim)`` in environment units."""
        return torch.addcmul(self.action_bias, self.normalized(obs), self.action_scale)

    def export_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [(m.weight.detach(), m.bias.detach()) for m in _linears(self.net)]


def tanh_log_det_jacobian(u: torch.Tensor) -> torch.Tensor:
    """``log(1 - tanh(u)^2)`` elementwise, in the stable form ``2 (log 2 - u - softplus(-2u))``.

    Identity: ``1 - tanh^2 u = 4 / (e^u + e^-u)^2``; the naive form underflows to ``log 0`` for
    ``|u| > ~9`` in float32, this one stays exact (it needs no ``+ eps``).
    """
    return 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))


class SquashedGaussianActor(_ActionBox):
    """SAC actor: ``u ~ N(mu(s), sigma(s)^2)``, ``a = scale * tanh(u) + bias``.

    Change of variables (the SAC paper, appendix C), per action dimension::

        log pi(a|s) = log N(u; mu, sigma) - sum_i log( scale_i * (1 - tanh(u_i)^2) )

    (CleanRL writes ``log(scale * (1 - tanh^2) + 1e-6)``; the exact stable form is used here.)
    Mean and log-std come from one linear head on a shared trunk (one matmul instead of two).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: Sequence[int],
        action_low: np.ndarray,
        action_high: np.ndarray,
    ) -> None:
        super().__init__(action_low, action_high)
        if not hidden:
            raise ValueError("SquashedGaussianActor needs at least one hidden layer")
        self.act_dim = act_dim
        self.trunk = mlp(obs_dim, hidden[:-1], hidden[-1], activate_last=True)
        self.head = nn.Linear(hidden[-1], 2 * act_dim)  # rows [:act_dim] mean, [act_dim:] log-std
        self.register_buffer("log_scale_sum", torch.log(self.action_scale).sum())

    def _head(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.ndim == 1:
            return linear_vector(self.head, self.trunk.forward_vector(obs))
        return linear_batched(self.head, self.trunk(obs))

    def distribution_params(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)`` of the pre-squash Gaussian, each ``(B, act_dim)``."""
        mean, raw = self._head(obs).chunk(2, dim=-1)
        # smooth squash of log_std into [LOG_STD_MIN, LOG_STD_MAX]
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw) + 1.0)
        return mean, log_std

    def forward(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        with_log_prob: bool = True,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Sample ``a`` (reparameterised: ``u = mu + sigma * eps``, ``eps ~ N(0, I)``) and ``log pi(a|s)``.

        Returns ``(action (B, act_dim) in environment units, log_prob (B,) or None)``.
        ``deterministic=True`` returns ``scale * tanh(mu) + bias`` (the evaluation action).
        """
        mean, log_std = self.distribution_params(obs)
        if deterministic:
            u = mean
            eps = torch.zeros_like(mean)
        else:
            eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            u = mean + log_std.exp() * eps
        action = torch.tanh(u) * self.action_scale + self.action_bias
        if not with_log_prob:
            return action, None
        # log N(u; mu, sigma) with (u - mu) / sigma = eps exactly
        log_normal = (-0.5 * eps.square() - log_std - _HALF_LOG_2PI).sum(-1)
        # minus log|det da/du| = sum_i [log scale_i + log(1 - tanh(u_i)^2)]
        log_prob = log_normal - tanh_log_det_jacobian(u).sum(-1) - self.log_scale_sum
        return action, log_prob

    def normalized(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic ``tanh(mu(s))`` in ``[-1, 1]^act_dim``."""
        return torch.tanh(self._head(obs)[..., : self.act_dim])

    def export_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        layers = [(m.weight.detach(), m.bias.detach()) for m in _linears(self.trunk)]
        layers.append((self.head.weight.detach()[: self.act_dim], self.head.bias.detach()[: self.act_dim]))
        return layers


class EnsembleLinear(nn.Module):
    """``n`` independent linear layers evaluated with one batched matmul (a one-output layer, the Q
    head, with one multiply + sum instead: see ``forward``).

    ``weight (n, in, out)``, ``bias (n, 1, out)``; input ``(n, B, in)`` -> ``(n, B, out)``.
    Initialised like ``nn.Linear`` (U(-1/sqrt(in), 1/sqrt(in)) for weight and bias), member by member.
    """

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.n, self.in_features, self.out_features = n, in_features, out_features
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor, detach_params: bool = False, member: int | None = None) -> torch.Tensor:
        w, b = self.weight, self.bias
        if member is not None:  # a single member, e.g. Q1 for TD3's actor loss
            w, b = w[member : member + 1], b[member : member + 1]
        if detach_params:  # gradient flows to the input only (actor loss through a fixed critic)
            w, b = w.detach(), b.detach()
        if self.out_features == 1:
            # A Q head. ATen's batched matmul is several times slower with a one-column right-hand
            # side than the same dot products as multiply + sum.
            return (x * w.transpose(1, 2)).sum(dim=-1, keepdim=True) + b
        if gemm.uses_onednn(x, self.in_features, self.out_features):  # oneDNN, member by member (see gemm)
            return gemm.ensemble_linear(x, w, b)
        # x @ w, then + b in place on the product (still in cache). baddbmm(b, x, w) gives the same
        # bits but first writes the broadcast bias into the fresh (n, B, out) output, which GEMM then
        # reads back: a pass over memory that is cold inside an update at 256x256.
        return torch.bmm(x, w).add_(b)


class QEnsemble(nn.Module):
    """``n`` critics ``Q_i(s, a)``, each an MLP on ``[s, a]``, computed together (``n=2``: twin critics).

    The ensemble holds one parameter tensor per layer for all members, so one optimiser and one
    batched matmul per layer serve both twins. Adam is elementwise, so this is the same update as
    separate optimisers on separate networks.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], n: int = 2) -> None:
        super().__init__()
        self.n = n
        dims = [obs_dim + act_dim, *hidden, 1]
        self.layers = nn.ModuleList(EnsembleLinear(n, i, o) for i, o in zip(dims[:-1], dims[1:], strict=True))

    def forward(
        self,
        obs: torch.Tensor,
        act: torch.Tensor,
        detach_params: bool = False,
        member: int | None = None,
    ) -> torch.Tensor:
        """``(B, obs_dim), (B, act_dim) -> (n, B)`` (or ``(1, B)`` for one ``member``)."""
        x = torch.cat([obs, act], dim=-1)
        k = 1 if member is not None else self.n
        x = x.unsqueeze(0).expand(k, *x.shape)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x, detach_params=detach_params, member=member)
            if i < last:
                x = x.relu_()  # in place: baddbmm's backward does not need its output
        return x.squeeze(-1)


@torch.no_grad()
def polyak_update(target: Iterable[torch.Tensor], online: Iterable[torch.Tensor], tau: float) -> None:
    """Polyak averaging ``theta' <- tau * theta + (1 - tau) * theta'`` (in place, one fused call).

    ``lerp(theta', theta, tau) = theta' + tau (theta - theta')`` is the same expression.
    """
    target, online = list(target), list(online)
    torch._foreach_lerp_(target, online, tau)
