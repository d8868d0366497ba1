"""The GEMM behind every batched linear layer of the agents: torch's default or oneDNN's.

On CPU, torch multiplies float32 matrices with MKL's ``sgemm``. MKL picks its kernels by CPU vendor,
and on AMD processors it does not run its AVX-512 kernels; oneDNN, which torch also ships, picks its
kernels by instruction set and is faster there (`tether bench train` reports which ran). Both are
IEEE float32 GEMMs: the results differ only in rounding (summation order), as between any two BLAS
libraries.

``backend()`` says which one the agents use:

* ``"onednn"``: the batched layers (forward and backward) call oneDNN's matmul through
  ``torch.ops.mkldnn._linear_pointwise``, for float32 CPU tensors; anything else (float64, CUDA)
  goes through torch as before;
* ``"torch"``: ``torch.mm`` / ``torch.bmm`` everywhere (MKL on CPU).

The default, ``"auto"``, is whichever is faster on this machine: at first use, a short measurement
(:func:`measure`: the agents' 256-wide layer, forward and backward, batch 256, both GEMMs
interleaved, about a tenth of a second) picks it, and the choice is cached in
``<cache>/gemm.json`` (``TETHER_CACHE_DIR``, else ``$XDG_CACHE_HOME/tether``, else
``~/.cache/tether``; ``TETHER_GEMM_CACHE`` names the file itself), keyed by the CPU, torch's
version and the thread count, so later processes read it instead of measuring. The environment
variable ``TETHER_GEMM`` (``auto``, ``onednn`` or ``torch``) or :func:`set_backend` chooses;
:func:`choice` says what was measured and chosen, and why. A seeded CPU run is reproducible for
one backend (and thread count); the two backends give runs that differ in the last bits and then
diverge, as runs on two machines do.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import torch
from torch.autograd.function import once_differentiable

__all__ = ["BACKENDS", "backend", "choice", "ensemble_linear", "linear", "measure", "set_backend", "uses_onednn"]

BACKENDS = ("auto", "onednn", "torch")


def _find_linear_pointwise() -> object | None:
    try:
        return torch.ops.mkldnn._linear_pointwise.default
    except (AttributeError, RuntimeError):  # a torch built without oneDNN
        return None


_LINEAR_POINTWISE = _find_linear_pointwise()


def _cpu_vendor() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("vendor_id"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _onednn_ok() -> bool:
    return _LINEAR_POINTWISE is not None and torch.backends.mkldnn.is_available()


#: oneDNN is chosen only when it is this much faster (a tie keeps torch's own GEMM)
MIN_GAIN = 0.03
#: the measured layer: width x width, batch rows, the agents' defaults
MEASURE_WIDTH, MEASURE_BATCH = 256, 256


def cache_path() -> Path:
    """Where the measured choice is kept (see the module doc)."""
    explicit = os.environ.get("TETHER_GEMM_CACHE")
    if explicit:
        return Path(explicit).expanduser()
    root = os.environ.get("TETHER_CACHE_DIR")
    if root:
        return Path(root).expanduser() / "gemm.json"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "tether" / "gemm.json"


def _machine_key() -> dict[str, Any]:
    """What a cached measurement holds for: another CPU, torch or thread count measures again."""
    return {"cpu": _cpu_model(), "vendor": _cpu_vendor(), "torch": torch.__version__,
            "threads": torch.get_num_threads()}


def measure(rounds: int = 5, iters: int = 3, budget_s: float = 1.0) -> dict[str, float]:
    """Microseconds per forward + backward pass of one ``MEASURE_WIDTH``-wide layer on a batch of
    ``MEASURE_BATCH`` rows, on each GEMM, interleaved round by round (a load change hits both); the
    fastest round of each. Rounds after ``budget_s`` are left out (a loaded machine)."""
    # first use may come inside an agent's no-grad / inference-mode action: the measurement has its own
    with torch.inference_mode(False), torch.enable_grad():
        return _measure(rounds, iters, budget_s)


def _measure(rounds: int, iters: int, budget_s: float) -> dict[str, float]:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(MEASURE_BATCH, MEASURE_WIDTH, generator=g, requires_grad=True)
    w = (torch.randn(MEASURE_WIDTH, MEASURE_WIDTH, generator=g) * 0.05).requires_grad_()
    b = torch.zeros(MEASURE_WIDTH, requires_grad=True)

    def one(use_onednn: bool) -> None:
        y = linear(x, w, b) if use_onednn else torch.nn.functional.linear(x, w, b)
        y.sum().backward()

    names = ("torch", "onednn") if _onednn_ok() else ("torch",)
    times: dict[str, list[float]] = {n: [] for n in names}
    for n in names:  # first calls (kernel selection, allocation) are not timed
        for _ in range(2):
            one(n == "onednn")
    start = time.perf_counter()
    for r in range(rounds):
        if r and time.perf_counter() - start > budget_s:
            break
        for n in (names if r % 2 == 0 else names[::-1]):
            t0 = time.perf_counter()
            for _ in range(iters):
                one(n == "onednn")
            times[n].append((time.perf_counter() - t0) / iters * 1e6)
    # the fastest round: other processes only ever add time to a round
    return {f"{n}_us": min(v) for n, v in times.items()}


def _pick(measured: dict[str, float]) -> str:
    o = measured.get("onednn_us")
    return "onednn" if o is not None and o < measured["torch_us"] * (1.0 - MIN_GAIN) else "torch"


def _auto() -> tuple[str, dict[str, Any]]:
    """The measured choice: from the cache when it holds for this machine, else measured and cached."""
    key, path = _machine_key(), cache_path()
    entries: list[Any] = []  # one per machine key (thread counts differ between runs)
    try:
        entries = [e for e in json.loads(path.read_text())["entries"] if isinstance(e, dict)]
        for cached in entries:
            if cached.get("key") == key and cached.get("backend") in ("torch", "onednn") and (
                    cached["backend"] == "torch" or _onednn_ok()):
                return cached["backend"], {"source": "cache", "measured_us": cached.get("measured_us"),
                                           "cache": str(path), "key": key}
    except (OSError, ValueError, TypeError, KeyError):
        entries = []  # none yet, unreadable or another format: measured again
    measured = measure()
    chosen = _pick(measured)
    info: dict[str, Any] = {"source": "measured", "measured_us": measured, "cache": str(path), "key": key}
    entries = [e for e in entries if e.get("key") != key] + [{"key": key, "backend": chosen, "measured_us": measured}]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(json.dumps({"entries": entries}))
        tmp.replace(path)  # atomic: a concurrent reader sees the old file or the new one
    except OSError as exc:
        info["cache_error"] = f"not cached: {exc.strerror or exc}"
    return chosen, info


_requested = os.environ.get("TETHER_GEMM", "auto").strip().lower() or "auto"
_backend: str | None = None  # resolved at first use (auto measures then)
_choice: dict[str, Any] = {}


def _resolve(choice: str, source: str) -> str:
    global _backend, _choice
    if choice not in BACKENDS:
        raise ValueError(f"GEMM backend must be one of {', '.join(BACKENDS)}, got {choice!r}")
    if choice == "onednn" and not _onednn_ok():
        raise RuntimeError("GEMM backend 'onednn' requested but this torch has no oneDNN (mkldnn) linear")
    if choice == "auto":
        chosen, info = _auto()
    else:
        chosen, info = choice, {"source": source}
    _backend, _choice = chosen, {"backend": chosen, "requested": choice, **info}
    return chosen


if _requested not in BACKENDS:  # a bad TETHER_GEMM is refused at import, by name
    raise ValueError(f"GEMM backend must be one of {', '.join(BACKENDS)}, got {_requested!r}")


def backend() -> str:
    """``"onednn"`` or ``"torch"``: the GEMM the agents' batched layers use on CPU float32."""
    return _backend if _backend is not None else _resolve(_requested, "TETHER_GEMM")


def choice() -> dict[str, Any]:
    """What is in use and why: ``backend``, ``requested`` (auto / onednn / torch), ``source``
    (``measured``, ``cache``, ``TETHER_GEMM`` or ``set_backend``) and, for auto, ``measured_us``
    (each GEMM's time per layer pass), the ``cache`` file and the machine ``key`` it holds for."""
    backend()
    return dict(_choice)


def set_backend(choice: str) -> str:
    """Choose the GEMM (``"auto"``, ``"onednn"`` or ``"torch"``); returns the one in use. Applies
    to every later forward pass (a backward pass runs with the GEMM of its forward pass)."""
    return _resolve(choice, "set_backend")


#: the narrowest layer and the smallest batch that go to oneDNN. Narrower, the copies and the Python
#: autograd node around each oneDNN call outweigh its faster kernel (measured with `tether bench
#: train`). So the first layer (a few observation inputs), the Q head and
#: the 64-wide networks of the shipped Panda policy stay on torch.
MIN_WIDTH = 256
MIN_BATCH = 64


def uses_onednn(x: torch.Tensor, in_features: int, out_features: int) -> bool:
    """Whether a batched layer ``in_features -> out_features`` on ``x (..., B, in)`` runs on oneDNN:
    the backend says so, ``x`` is float32 on the CPU, both widths are >= MIN_WIDTH and ``B`` >= MIN_BATCH."""
    return ((_backend or backend()) == "onednn" and x.dtype == torch.float32 and x.device.type == "cpu"
            and min(in_features, out_features) >= MIN_WIDTH and x.shape[-2] >= MIN_BATCH)


def _mm_t(a: torch.Tensor, b_t: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``a @ b_t.T (+ bias)`` in oneDNN, ``a (M, K)``, ``b_t (N, K)``.

    oneDNN takes ``b_t`` row- or column-major as it is, but a strided ``a`` runs ~2x slower than a
    copy would, and a ``b_t`` with other strides (the transposed observations of a packed replay
    batch, stride (1, 9)) takes a generic path that is ~40x slower: both are made contiguous first.
    """
    if not (b_t.is_contiguous() or b_t.t().is_contiguous()):
        b_t = b_t.contiguous()
    return _LINEAR_POINTWISE(a.contiguous(), b_t, bias, "none", [], "")  # type: ignore[operator]


class _OneDnnLinear(torch.autograd.Function):
    """``y = x W^T + b`` with oneDNN's GEMM in the forward and the backward pass:
    ``dL/dx = g W``, ``dL/dW = g^T x``, ``dL/db = sum_B g`` for ``g = dL/dy``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, weight)
        return _mm_t(x, weight, bias)

    @staticmethod
    @once_differentiable  # a second derivative would have to differentiate oneDNN: refused by name
    def backward(ctx, grad_y: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        x, weight = ctx.saved_tensors
        need_x, need_w, need_b = ctx.needs_input_grad
        grad_x = _mm_t(grad_y, weight.t()) if need_x else None  # g W
        grad_w = _mm_t(grad_y.t(), x.t()) if need_w else None  # g^T x
        grad_b = grad_y.sum(0) if need_b else None
        return grad_x, grad_w, grad_b


def _member_products(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``stack_i (x_i W_i + b_i)``: the ensemble's forward pass, one oneDNN GEMM per member."""
    return torch.stack([_mm_t(x[i], weight[i].t(), bias[i, 0]) for i in range(weight.shape[0])])


def _tracks_grad(*tensors: torch.Tensor) -> bool:
    """Whether autograd must see this call (else the layer calls oneDNN directly: target networks,
    evaluation)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _stack_grads(members: list[torch.Tensor]) -> torch.Tensor:
    """``torch.stack(members)`` for a backward pass's gradients; one member (TD3's actor loss through
    Q1) is a view, not a copy. (Not for a forward output: the critics apply ReLU in place on it,
    which autograd refuses on a view made inside a Function.)"""
    return members[0].unsqueeze(0) if len(members) == 1 else torch.stack(members)


class _OneDnnEnsembleLinear(torch.autograd.Function):
    """``y_i = x_i W_i + b_i`` for each member ``i`` of an ensemble (``W (n, in, out)``, ``b (n, 1,
    out)``, ``x (n, B, in)``), one oneDNN GEMM per member in both passes; the gradients come back in
    the parameters' own shapes (per-member views would make autograd zero-fill a full-size gradient
    per member and add them up)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(x, weight)
        return _member_products(x, weight, bias)

    @staticmethod
    @once_differentiable  # a second derivative would have to differentiate oneDNN: refused by name
    def backward(ctx, grad_y: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        x, weight = ctx.saved_tensors
        need_x, need_w, need_b = ctx.needs_input_grad
        n = weight.shape[0]
        grad_x = _stack_grads([_mm_t(grad_y[i], weight[i]) for i in range(n)]) if need_x else None  # g_i W_i^T
        grad_w = _stack_grads([_mm_t(x[i].t(), grad_y[i].t()) for i in range(n)]) if need_w else None  # x_i^T g_i
        grad_b = grad_y.sum(1, keepdim=True) if need_b else None
        return grad_x, grad_w, grad_b


def ensemble_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x @ weight + bias`` member by member, ``x (n, B, in)``, ``weight (n, in, out)``, ``bias (n, 1,
    out)``, in oneDNN; callers check :func:`uses_onednn` first."""
    if _tracks_grad(x, weight, bias):
        return _OneDnnEnsembleLinear.apply(x, weight, bias)  # type: ignore[no-any-return]
    return _member_products(x, weight, bias)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``x @ weight.T + bias`` for ``x (B, in)``, ``weight (out, in)`` (a transposed view is fine),
    ``bias (out,)``, in oneDNN (see the module doc); callers check :func:`uses_onednn` first."""
    if _tracks_grad(x, weight, bias):
        return _OneDnnLinear.apply(x, weight, bias)  # type: ignore[no-any-return]
    return _mm_t(x, weight, bias)
