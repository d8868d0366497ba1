"""The agents' GEMM backend (policies/agents/gemm.py): oneDNN's float32 layers compute what torch's
compute (values and every gradient, within float32 rounding of a float64 reference), the choice of
backend is explicit and checked, and a seeded run is reproducible on either backend."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from tether.policies.agents import TD3, TD3Config, gemm
from tether.policies.agents.networks import QEnsemble, mlp
from tether.policies.replay import Batch

pytestmark = pytest.mark.skipif(
    gemm._LINEAR_POINTWISE is None or not torch.backends.mkldnn.is_available(), reason="torch without oneDNN"
)

# float32 against a float64 reference: sums of ~300 products of O(1) terms
RTOL, ATOL = 2e-4, 2e-5


@pytest.fixture
def onednn() -> Iterator[None]:
    before = gemm.backend()
    gemm.set_backend("onednn")
    yield
    gemm.set_backend(before)


def _graph_names(t: torch.Tensor) -> set[str]:
    """Names of every autograd node behind ``t``."""
    seen: set[str] = set()
    stack = [t.grad_fn]
    visited = set()
    while stack:
        fn = stack.pop()
        if fn is None or id(fn) in visited:
            continue
        visited.add(id(fn))
        seen.add(type(fn).__name__)
        stack.extend(f for f, _ in fn.next_functions)
    return seen


def test_mlp_on_onednn_matches_float64_in_values_and_gradients(onednn: None) -> None:
    """Layers wide enough for oneDNN (300 -> 256 -> 320) go through it, forward and backward; the narrow
    last layer stays on torch; the input gradient (the actor's path) is right too. The input
    is a column slice of a packed batch (strided, as replay batches are)."""
    torch.manual_seed(0)
    net = mlp(300, (256, 320), 3)
    packed = torch.randn(80, 400)
    x = packed[:, 10:310].clone().requires_grad_()
    x_strided = packed.clone().requires_grad_()
    for inp, leaf in ((x, x), (x_strided[:, 10:310], x_strided)):
        assert gemm.uses_onednn(inp, 300, 256) and not gemm.uses_onednn(inp, 320, 3)
        y = net(inp)
        assert "_OneDnnLinearBackward" in _graph_names(y)
        net64 = mlp(300, (256, 320), 3).double()
        net64.load_state_dict({k: v.double() for k, v in net.state_dict().items()})
        x64 = inp.detach().double().requires_grad_()
        y64 = torch.nn.Sequential.forward(net64, x64)
        torch.testing.assert_close(y.double(), y64, rtol=RTOL, atol=ATOL)
        w = torch.randn_like(y64)
        grads = torch.autograd.grad((y * w.float()).sum(), [leaf, *net.parameters()])
        grads64 = torch.autograd.grad((y64 * w).sum(), [x64, *net64.parameters()])
        g_in = grads[0] if leaf is inp else grads[0][:, 10:310]
        assert leaf is inp or float(grads[0][:, :10].abs().max()) == 0.0
        torch.testing.assert_close(g_in.double(), grads64[0], rtol=RTOL, atol=ATOL)
        for g, g64 in zip(grads[1:], grads64[1:], strict=True):
            torch.testing.assert_close(g.double(), g64, rtol=RTOL, atol=ATOL)
    with torch.no_grad():  # no-grad (target networks, evaluation) takes the same kernel
        torch.testing.assert_close(net(x).double(), y64, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("member", [None, 0, 1])
@pytest.mark.parametrize("detach_params", [False, True])
def test_q_ensemble_on_onednn_matches_float64(onednn: None, member: int | None, detach_params: bool) -> None:
    """The twin critics' wide layer, member by member in oneDNN: values, the parameters' gradients
    (in their (n, in, out) shape; a member left out gets exactly zero) and the action gradient."""
    torch.manual_seed(1)
    ens = QEnsemble(10, 3, (256, 256), n=2)
    obs = torch.randn(72, 10)
    act = torch.randn(72, 3, requires_grad=True)
    q = ens(obs, act, detach_params=detach_params, member=member)
    assert "_OneDnnEnsembleLinearBackward" in _graph_names(q)

    ens64 = QEnsemble(10, 3, (256, 256), n=2).double()
    ens64.load_state_dict({k: v.double() for k, v in ens.state_dict().items()})
    act64 = act.detach().double().requires_grad_()
    q64 = ens64(obs.double(), act64, detach_params=detach_params, member=member)  # float64: torch's bmm
    torch.testing.assert_close(q.double(), q64, rtol=RTOL, atol=ATOL)

    w = torch.randn_like(q64)
    params = [] if detach_params else list(ens.parameters())
    params64 = [] if detach_params else list(ens64.parameters())
    grads = torch.autograd.grad((q * w.float()).sum(), [act, *params])
    grads64 = torch.autograd.grad((q64 * w).sum(), [act64, *params64])
    for g, g64 in zip(grads, grads64, strict=True):
        assert g.shape == g64.shape
        torch.testing.assert_close(g.double(), g64, rtol=RTOL, atol=ATOL)
    if member is not None and not detach_params:
        assert all(float(g[1 - member].abs().max()) == 0.0 for g in grads[1:])


def _batch(n: int, obs_dim: int, act_dim: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    packed = torch.randn(n, 2 * obs_dim + act_dim + 2, generator=g)  # column views, as the replay buffer's
    return Batch(packed[:, :obs_dim], packed[:, obs_dim : obs_dim + act_dim].clamp(-1, 1),
                 packed[:, -2], packed[:, obs_dim + act_dim : -2], (packed[:, -1] > 1.5).float())


def _td3(seed: int) -> TD3:
    cfg = TD3Config(hidden_sizes=(256, 256), batch_size=80, learning_starts=0, buffer_size=100, policy_delay=2)
    return TD3(5, 2, -np.ones(2), np.ones(2), cfg, seed=seed)


def test_td3_losses_agree_across_backends_and_runs_repeat_bit_for_bit() -> None:
    """On the same TD3 agent and batch, torch's GEMM and oneDNN's give the same critic and actor
    gradients within float32 rounding (values that differ in the last bits: really another kernel);
    two 6-update runs on oneDNN from one seed end on identical weights, optimiser moments included.
    (Weights after Adam steps are not compared across backends: Adam moves a weight whose gradient is
    ~0 by ~lr whatever the sign a rounding gives it.)"""
    before = gemm.backend()
    agent, batch = _td3(seed=4), _batch(80, 5, 2, seed=0)
    y = torch.randn(80)
    out: dict[str, list[torch.Tensor]] = {}
    try:
        for name in ("torch", "onednn"):
            gemm.set_backend(name)
            q = agent.critic(batch.obs, batch.actions)
            critic_grads = torch.autograd.grad((q - y).square().mean(dim=1).sum(), list(agent.critic.parameters()))
            actor_loss = -agent.critic(batch.obs, agent.actor(batch.obs), detach_params=True, member=0).mean()
            actor_grads = torch.autograd.grad(actor_loss, list(agent.actor.parameters()))
            out[name] = [q.detach(), *critic_grads, *actor_grads]
        runs = []
        gemm.set_backend("onednn")
        for _ in range(2):
            agent = _td3(seed=4)
            for k in range(6):
                agent.update(_batch(80, 5, 2, seed=k), metrics=False)
            runs.append(agent.state_dict())
    finally:
        gemm.set_backend(before)
    assert not torch.equal(out["onednn"][0], out["torch"][0])
    for a, b in zip(out["onednn"], out["torch"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))
    assert runs[0].keys() == runs[1].keys()
    assert all(torch.equal(runs[0][k], runs[1][k]) for k in runs[0])


def test_backend_choice_is_explicit_and_checked(onednn: None) -> None:
    assert gemm.backend() == "onednn"
    with pytest.raises(ValueError, match="auto, onednn, torch"):
        gemm.set_backend("mkl")
    assert gemm.backend() == "onednn"  # a refused choice changes nothing
    assert gemm.set_backend("torch") == "torch"
    net = mlp(4, (256,), 256)
    assert not gemm.uses_onednn(torch.zeros(80, 256), 256, 256)
    assert "_OneDnnLinearBackward" not in _graph_names(net(torch.randn(80, 4)))
    gemm.set_backend("onednn")
    assert gemm.uses_onednn(torch.zeros(80, 256), 256, 256)
    assert "_OneDnnLinearBackward" in _graph_names(net(torch.randn(80, 4)))
    # float64, narrow layers and small batches stay on torch
    assert not gemm.uses_onednn(torch.zeros(80, 256, dtype=torch.float64), 256, 256)
    assert not gemm.uses_onednn(torch.zeros(8, 256), 256, 256)
    assert not gemm.uses_onednn(torch.zeros(80, 256), 256, 1)
    assert not gemm.uses_onednn(torch.zeros(80, 128), 128, 128)
    chosen = gemm.set_backend("auto")  # measured (or read from this session's cache): the faster one
    c = gemm.choice()
    assert c["requested"] == "auto" and c["source"] in ("measured", "cache") and chosen == c["backend"]
    assert chosen == gemm._pick(c["measured_us"])


@pytest.mark.parametrize(("value", "expect"), [("torch", "torch"), (" OneDNN ", "onednn")])
def test_environment_variable_picks_the_backend(value: str, expect: str) -> None:
    env = {**os.environ, "TETHER_GEMM": value}
    out = subprocess.run([sys.executable, "-c", "from tether.policies.agents import gemm; print(gemm.backend())"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == expect


def test_unknown_environment_backend_is_refused_by_name() -> None:
    env = {**os.environ, "TETHER_GEMM": "blas"}
    out = subprocess.run([sys.executable, "-c", "import tether.policies.agents"], env=env, capture_output=True,
                         text=True)
    assert out.returncode != 0
    assert "GEMM backend must be one of auto, onednn, torch, got 'blas'" in out.stderr


def test_second_derivative_is_refused_not_wrong(onednn: None) -> None:
    """The oneDNN layers' backward is not itself differentiable: create_graph asks for what it cannot
    give, and torch says so instead of returning a wrong (zero) second derivative."""
    net = mlp(4, (256,), 256)
    x = torch.randn(80, 4, requires_grad=True)
    (g,) = torch.autograd.grad(net(x).square().sum(), [x], create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable|not differentiable|double backward"):
        g.sum().backward()


def _auto_in_a_process(env: dict[str, str]) -> dict:
    # first use inside inference mode, as an agent's first action is: the measurement has its own grad mode
    code = ("import json, torch\nwith torch.inference_mode():\n    from tether.policies.agents import gemm\n"
            "    print(json.dumps(gemm.choice()))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_auto_is_measured_once_then_read_from_the_cache(tmp_path) -> None:
    """The first process on this machine measures both GEMMs and keeps the faster (oneDNN only when it
    is MIN_GAIN faster) in $XDG_CACHE_HOME/tether/gemm.json; the next one reads it. A cache for another
    machine (CPU, torch, threads) or a damaged file is measured again, never trusted or raised."""
    env = {k: v for k, v in os.environ.items() if k not in ("TETHER_GEMM", "TETHER_GEMM_CACHE", "TETHER_CACHE_DIR")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    path = tmp_path / "xdg" / "tether" / "gemm.json"
    first = _auto_in_a_process(env)
    assert first["source"] == "measured" and first["cache"] == str(path) and path.is_file()
    m = first["measured_us"]
    assert m["torch_us"] > 0 and ("onednn_us" in m) == (gemm._LINEAR_POINTWISE is not None)
    assert first["backend"] == gemm._pick(m) == json.loads(path.read_text())["entries"][0]["backend"]
    assert first["backend"] == ("onednn" if m["onednn_us"] < (1 - gemm.MIN_GAIN) * m["torch_us"] else "torch")
    second = _auto_in_a_process(env)
    assert second["source"] == "cache" and second["backend"] == first["backend"] and second["measured_us"] == m
    stale = json.loads(path.read_text())
    stale["entries"][0]["key"]["torch"] = "0.0.1"
    path.write_text(json.dumps(stale))
    assert _auto_in_a_process(env)["source"] == "measured"
    entries = json.loads(path.read_text())["entries"]  # the other machine's entry stays beside this one's
    assert [e["key"]["torch"] for e in entries] == ["0.0.1", first["key"]["torch"]]
    path.write_text("{not json")
    again = _auto_in_a_process(env)
    assert again["source"] == "measured" and json.loads(path.read_text())["entries"][0]["key"] == first["key"]


def test_tether_gemm_overrides_the_measurement_and_writes_nothing(tmp_path) -> None:
    env = {**os.environ, "TETHER_GEMM": "torch", "XDG_CACHE_HOME": str(tmp_path)}
    env.pop("TETHER_GEMM_CACHE", None)
    env.pop("TETHER_CACHE_DIR", None)
    c = _auto_in_a_process(env)
    assert c == {"backend": "torch", "requested": "torch", "source": "TETHER_GEMM"}
    assert not list(tmp_path.rglob("*"))
