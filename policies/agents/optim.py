"""Adam with torch's fused kernel, called without the per-step overhead of ``torch.optim.Adam``.

``torch.optim.Adam(fused=True).step`` spends much of its time in Python around the one kernel it
runs: torch wraps every optimiser's ``step`` in a ``record_function`` (a profiler label) and the
hook loops, and the step rebuilds the lists of parameters, gradients and moments and groups them by
device and dtype. For the small networks of off-policy RL that costs as much as the kernel
(`tether bench train` measures the updates).
:class:`FusedAdam` is a ``torch.optim.Adam(fused=True)`` whose ``step`` keeps those lists between
steps and calls the same kernel (``torch._fused_adam_``) on them, so the arithmetic, the state
(``step``, ``exp_avg``, ``exp_avg_sq`` per parameter) and ``state_dict`` are Adam's own, bit for
bit. Whatever the fast path does not cover goes to Adam's own step inside torch's wrapper: step
hooks (global or this optimiser's) or a running profiler, a closure, a parameter without a
gradient, several parameter groups, amsgrad, weight decay, maximize, capturable or differentiable
mode, a tensor learning rate, a torch without the kernel.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch.optim import optimizer as _torch_optimizer

__all__ = ["FusedAdam", "make_adam"]

_FUSED_KERNEL = getattr(torch, "_fused_adam_", None)


def _hooked_adam_step(opt: torch.optim.Adam, closure: Callable[[], float] | None) -> Any:
    """``torch.optim.Adam.step`` with torch's hook and profiler wrapper, as a plain Adam runs it."""
    step = getattr(torch.optim.Adam.step, "__wrapped__", torch.optim.Adam.step)  # wrapped once an Adam exists
    return torch.optim.Optimizer.profile_hook_step(step)(opt, closure)


class FusedAdam(torch.optim.Adam):
    """``torch.optim.Adam(params, lr, fused=True)`` with a leaner ``step`` (see the module doc)."""

    def __init__(self, params: list[torch.nn.Parameter] | list[torch.Tensor], lr: float) -> None:
        super().__init__(params, lr=lr, fused=True)
        self._lists: tuple[list[torch.Tensor], ...] | None = None

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._lists = None  # the moments are new tensors now

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        super().add_param_group(param_group)
        self._lists = None

    def _fast_lists(self) -> tuple[list[torch.Tensor], ...] | None:
        """(params, exp_avgs, exp_avg_sqs, steps), or None where Adam's own step must run. The
        settings are checked every step (a user may change them); the tensor lists are kept."""
        group = self.param_groups[0]
        if (_FUSED_KERNEL is None or len(self.param_groups) != 1 or group["amsgrad"] or group["weight_decay"]
                or group["maximize"] or group["capturable"] or group["differentiable"]
                or isinstance(group["lr"], torch.Tensor)):
            return None
        if self._lists is not None and len(self._lists[0]) == len(group["params"]):
            return self._lists
        params = list(group["params"])
        states = [self.state.get(p) for p in params]
        if not params or not all(states):
            return None  # before the first step: Adam's own step creates the state
        if len({(p.device, p.dtype) for p in params}) != 1:  # Adam would group them: one call per group
            return None
        self._lists = (params, [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states],
                       [s["step"] for s in states])
        return self._lists

    def _observed(self) -> bool:
        """Step hooks or a running profiler: they get torch's wrapper, as with any optimiser."""
        return bool(self._optimizer_step_pre_hooks or self._optimizer_step_post_hooks
                    or _torch_optimizer._global_optimizer_pre_hooks or _torch_optimizer._global_optimizer_post_hooks
                    or torch.autograd._profiler_enabled())

    @torch.no_grad()
    def step(self, closure: Callable[[], float] | None = None) -> float | None:  # type: ignore[override]
        lists = self._fast_lists() if closure is None and not self._observed() else None
        if lists is None:
            return _hooked_adam_step(self, closure)
        params, exp_avgs, exp_avg_sqs, steps = lists
        grads = [p.grad for p in params]
        if any(g is None for g in grads):
            return _hooked_adam_step(self, closure)
        group = self.param_groups[0]
        beta1, beta2 = group["betas"]
        torch._foreach_add_(steps, 1)
        _FUSED_KERNEL(params, grads, exp_avgs, exp_avg_sqs, [], steps, amsgrad=False, lr=group["lr"],  # type: ignore[misc]
                      beta1=beta1, beta2=beta2, weight_decay=0.0, eps=group["eps"], maximize=False,
                      grad_scale=None, found_inf=None)
        return None

    # torch.optim.Optimizer wraps a step not marked ``hooked`` in its hook and profiler wrapper; this
    # one calls that wrapper itself whenever a hook or the profiler is there to see it
    step.hooked = True  # type: ignore[attr-defined]


def make_adam(params: list[torch.nn.Parameter] | list[torch.Tensor], lr: float, fused: bool) -> torch.optim.Adam:
    """Adam; fused (one kernel for all tensors, :class:`FusedAdam`) where torch supports it, else
    multi-tensor foreach."""
    if fused:
        try:
            return FusedAdam(params, lr=lr)
        except (RuntimeError, ValueError):  # old torch / unsupported device: fall back
            pass
    return torch.optim.Adam(params, lr=lr, foreach=True)
