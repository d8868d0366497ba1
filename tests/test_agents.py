"""DDPG / TD3 / SAC agents, replay buffer, normaliser, trainer, checkpoints and policy artifacts.

The learning tests run on gymnasium's Pendulum-v1 with 64x64 networks (the defaults are 256x256) and
learning rates of 1e-3, so each fits in well under a minute on two shared CPU cores; one torch
thread keeps them polite to whatever else runs there.
"""

from __future__ import annotations

import json
import pickle
import re
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import safetensors.numpy
import safetensors.torch
import torch

from tether.policies.agents import ALGORITHMS, DDPG, SAC, TD3, make_agent
from tether.policies.artifact import ArtifactError, load_artifact, save_artifact
from tether.policies.evaluation import evaluate_policy
from tether.policies.normalize import RunningNormalizer
from tether.policies.replay import ReplayBuffer
from tether.policies.trainer import CheckpointError, TrainConfig, Trainer

POLICIES_DIR = Path(__file__).resolve().parents[1] / "policies"
TINY: dict[str, Any] = {"hidden_sizes": (32, 32), "batch_size": 32, "learning_starts": 100, "buffer_size": 5000}


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _agent(algo: str, obs_dim: int = 3, act_dim: int = 1, low: Any = -2.0, high: Any = 2.0, seed: int = 0, **kw):
    return make_agent(algo, obs_dim, act_dim, low, high, {**TINY, **kw}, seed=seed)


def _filled_buffer(obs_dim: int = 3, act_dim: int = 1, n: int = 500, seed: int = 0) -> ReplayBuffer:
    rb = ReplayBuffer(obs_dim, act_dim, 1000, seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        rb.add(
            rng.normal(size=obs_dim),
            rng.uniform(-2, 2, act_dim),
            rng.normal(),
            rng.normal(size=obs_dim),
            rng.random() < 0.1,
        )
    return rb


# --------------------------------------------------------------------------------- agents: API
@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_shapes_dtypes_and_update_metrics(algo: str) -> None:
    ag = _agent(algo, obs_dim=5, act_dim=3, low=-1.0, high=1.0)
    a = ag.act(np.zeros(5))
    assert a.shape == (3,) and a.dtype == np.float32
    assert ag.act(np.zeros((7, 5)), deterministic=True).shape == (7, 3)
    assert ag.act(np.zeros((7, 5)), deterministic=False).shape == (7, 3)
    rb = _filled_buffer(5, 3)
    for _ in range(4):
        info = ag.update(rb.sample(32))
    assert all(isinstance(v, float) and np.isfinite(v) for v in info.values())
    assert "critic_loss" in info and "actor_loss" in info
    if algo == "sac":
        assert {"alpha", "alpha_loss", "entropy"} <= set(info)
    assert ag.update(rb.sample(32), metrics=False) == {}
    json.dumps(ag.hyperparameters())  # JSON-able
    # batch-1 fast path (matrix-vector) equals the batched path
    obs = np.random.default_rng(0).normal(size=(4, 5)).astype(np.float32)
    one = np.stack([ag.act(o, deterministic=True) for o in obs])
    np.testing.assert_allclose(one, ag.act(obs, deterministic=True), atol=1e-6)


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_actions_respect_asymmetric_bounds(algo: str) -> None:
    low, high = np.array([-3.0, 0.5]), np.array([1.0, 0.7])
    ag = (
        _agent(algo, obs_dim=4, act_dim=2, low=low, high=high, exploration_noise=5.0)
        if algo != "sac"
        else _agent(algo, obs_dim=4, act_dim=2, low=low, high=high)
    )
    obs = np.random.default_rng(1).normal(scale=100.0, size=(2000, 4))  # saturates the tanh
    for det in (True, False):
        a = ag.act(obs, deterministic=det)
        assert np.all(a >= low.astype(np.float32)) and np.all(a <= high.astype(np.float32))
    assert np.ptp(ag.act(obs, deterministic=False)[:, 0]) > 1.0  # not collapsed to a bound


def test_ou_noise_is_correlated_and_resets() -> None:
    ag = _agent("ddpg", noise_type="ou", exploration_noise=0.3)
    obs = np.zeros(3)
    base = ag.act(obs, deterministic=True)
    noise = np.array([ag.act(obs)[0] - base[0] for _ in range(300)])
    lag1 = np.corrcoef(noise[:-1], noise[1:])[0, 1]
    assert lag1 > 0.9  # an OU process with theta dt = 1.5e-3 is strongly autocorrelated
    ag.reset_episode()
    assert np.all(ag._ou.state == 0.0)
    with pytest.raises(ValueError):
        _agent("ddpg", noise_type="pink")


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_seeding_is_deterministic_and_leaves_global_rng_alone(algo: str) -> None:
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a1, a2, b = _agent(algo, seed=7), _agent(algo, seed=7), _agent(algo, seed=8)
    assert torch.equal(torch.get_rng_state(), before)
    s1, s2, sb = a1.state_dict(), a2.state_dict(), b.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert not torch.equal(s1["critic.layers.0.weight"], sb["critic.layers.0.weight"])
    obs = np.ones(3)
    assert np.array_equal([a1.act(obs) for _ in range(5)], [a2.act(obs) for _ in range(5)])
    rb1, rb2 = _filled_buffer(seed=1), _filled_buffer(seed=1)
    for _ in range(5):
        assert a1.update(rb1.sample(32)) == a2.update(rb2.sample(32))


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_state_dict_round_trips_through_safetensors(algo: str, tmp_path: Path) -> None:
    ag = _agent(algo, normalize_obs=True)
    ag.normalizer.update(np.random.default_rng(0).normal(size=(50, 3)))
    rb = _filled_buffer()
    for _ in range(3):
        ag.update(rb.sample(32))
    safetensors.torch.save_file(ag.state_dict(), str(tmp_path / "a.safetensors"))
    other = _agent(algo, seed=99, normalize_obs=True)
    other.load_state_dict(safetensors.torch.load_file(str(tmp_path / "a.safetensors")))
    other.load_json_state(json.loads(json.dumps(ag.json_state())))
    s, o = ag.state_dict(), other.state_dict()
    assert s.keys() == o.keys() and all(torch.equal(s[k], o[k]) for k in s)
    # continuing both gives identical updates (optimiser moments and generators restored too)
    rb1, rb2 = _filled_buffer(seed=5), _filled_buffer(seed=5)
    assert ag.update(rb1.sample(32)) == other.update(rb2.sample(32))
    assert np.array_equal(ag.act(np.ones(3)), other.act(np.ones(3)))


def test_make_agent_validates() -> None:
    assert isinstance(_agent("td3"), TD3) and isinstance(_agent("sac"), SAC) and isinstance(_agent("ddpg"), DDPG)
    with pytest.raises(ValueError, match="unknown algorithm"):
        make_agent("ppo", 3, 1, -1, 1)
    with pytest.raises(ValueError, match="unknown"):
        make_agent("td3", 3, 1, -1, 1, {"lerning_rate": 1.0})
    with pytest.raises(ValueError, match="bounds"):
        make_agent("td3", 3, 1, 1.0, -1.0)


@pytest.mark.parametrize("member", [None, 0, 1])
@pytest.mark.parametrize("detach_params", [False, True])
def test_q_ensemble_equals_separate_critics_in_values_and_gradients(member: int | None, detach_params: bool) -> None:
    """The twin critics' batched layers (the one-column Q head included, which takes its own kernel)
    compute what per-member ``Linear`` layers compute: values, and gradients to the parameters and
    to the action input (the actor's loss path: one member, parameters detached)."""
    from tether.policies.agents.networks import QEnsemble

    torch.manual_seed(3)
    ens = QEnsemble(5, 2, (16, 16), n=2).double()
    obs, act = torch.randn(7, 5, dtype=torch.float64), torch.randn(7, 2, dtype=torch.float64, requires_grad=True)
    q = ens(obs, act, detach_params=detach_params, member=member)
    members = [member] if member is not None else [0, 1]
    assert q.shape == (len(members), 7)

    def separate(k: int, x: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(ens.layers):
            w, b = layer.weight[k], layer.bias[k, 0]
            if detach_params:
                w, b = w.detach(), b.detach()
            x = torch.nn.functional.linear(x, w.T, b)
            x = x.relu() if i < len(ens.layers) - 1 else x
        return x.squeeze(-1)

    act_ref = act.detach().clone().requires_grad_()
    q_ref = torch.stack([separate(k, torch.cat([obs, act_ref], dim=-1)) for k in members])
    torch.testing.assert_close(q, q_ref, rtol=1e-12, atol=1e-12)

    weights = torch.randn_like(q)
    grads = torch.autograd.grad((q * weights).sum(), [act, *([] if detach_params else ens.parameters())])
    grads_ref = torch.autograd.grad((q_ref * weights).sum(), [act_ref, *([] if detach_params else ens.parameters())])
    assert len(grads) == len(grads_ref)
    for g, g_ref in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(g, g_ref, rtol=1e-12, atol=1e-12)
    if member is not None and not detach_params:  # the other member's parameters get exactly zero
        assert all(float(g[1 - member].abs().max()) == 0.0 for g in grads[1:])


def test_mlp_batched_forward_equals_sequential_in_values_and_gradients() -> None:
    """MLP's batched path (x W^T, then + b in place) computes what nn.Sequential computes, for the
    networks mlp() builds and for other modules in it (no bias, a Tanh, a ReLU that is not in place:
    the caller's input is left alone); and the 1-D matrix-vector path agrees with the batched one."""
    from tether.policies.agents.networks import MLP, mlp

    torch.manual_seed(5)
    nets = [mlp(6, (32, 32), 3).double(),
            MLP(torch.nn.ReLU(), torch.nn.Linear(6, 8, bias=False), torch.nn.Tanh(), torch.nn.Linear(8, 2)).double()]
    for net in nets:
        x = torch.randn(9, 6, dtype=torch.float64, requires_grad=True)
        x_before = x.detach().clone()
        y = net(x)
        assert torch.equal(x.detach(), x_before)  # nothing in place on the input
        x_ref = x.detach().clone().requires_grad_()
        y_ref = torch.nn.Sequential.forward(net, x_ref)
        torch.testing.assert_close(y, y_ref, rtol=1e-12, atol=1e-12)
        weights = torch.randn_like(y)
        grads = torch.autograd.grad((y * weights).sum(), [x, *net.parameters()])
        grads_ref = torch.autograd.grad((y_ref * weights).sum(), [x_ref, *net.parameters()])
        for g, g_ref in zip(grads, grads_ref, strict=True):
            torch.testing.assert_close(g, g_ref, rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        for net in nets:
            v = torch.randn(6, dtype=torch.float64)
            v_before = v.clone()
            torch.testing.assert_close(net(v), net(v.unsqueeze(0))[0], rtol=1e-12, atol=1e-12)
            assert torch.equal(v, v_before)


def test_fused_adam_steps_exactly_like_torch_adam_and_round_trips_its_state() -> None:
    """FusedAdam's direct kernel call is torch.optim.Adam(fused=True), bit for bit: the weights and the
    moments after several steps, after a state_dict round trip into a fresh optimiser, and where it
    hands over to Adam's own step (a parameter without a gradient, a step hook)."""
    from tether.policies.agents.optim import FusedAdam

    torch.manual_seed(0)
    shapes = [(16, 8), (16,), (1, 16)]
    init = [torch.randn(s) for s in shapes]
    grads = [[torch.randn(s) for s in shapes] for _ in range(8)]

    def run(make: Any, steps: range, params: list[torch.Tensor], opt: Any = None) -> Any:
        opt = opt or make(params)
        for k in steps:
            for p, g in zip(params, grads[k], strict=True):
                p.grad = None if (k == 5 and p.ndim == 1) else g.clone()  # step 5: one parameter has no grad
            opt.step()
        return opt

    ref_params = [t.clone().requires_grad_() for t in init]
    ref = run(lambda ps: torch.optim.Adam(ps, lr=1e-2, fused=True), range(8), ref_params)
    params = [t.clone().requires_grad_() for t in init]
    opt = run(lambda ps: FusedAdam(ps, lr=1e-2), range(4), params)
    assert opt._lists is not None  # the fast path ran
    resumed = FusedAdam(params, lr=1e-2)
    resumed.load_state_dict(opt.state_dict())
    hook_calls: list[int] = []  # a step hook sees every step (it takes torch's own wrapper)
    resumed.register_step_post_hook(lambda o, args, kwargs: hook_calls.append(len(o.state)))
    run(None, range(4, 8), params, resumed)
    assert hook_calls == [3, 3, 3, 3]
    resumed.param_groups[0]["weight_decay"] = 0.1  # a setting the kernel call does not pass: Adam's own step
    assert resumed._fast_lists() is None
    for p, p_ref in zip(params, ref_params, strict=True):
        assert torch.equal(p, p_ref)
        for key in ("exp_avg", "exp_avg_sq", "step"):
            assert torch.equal(resumed.state[p][key], ref.state[p_ref][key])


def test_sac_temperature_moves_toward_target_entropy() -> None:
    ag = _agent("sac", alpha_lr=3e-2)
    rb = _filled_buffer()
    alphas = [ag.update(rb.sample(32))["alpha"] for _ in range(60)]
    # a fresh policy's entropy is far above -dim(A) = -1, so alpha must fall
    assert alphas[-1] < alphas[0] < 1.0 + 1e-6
    assert ag.target_entropy == -1.0


# --------------------------------------------------------------------------- replay & normaliser
class _CounterEnv(gym.Env):
    """obs = [t, episode]; terminates at t == 3 in even episodes, else runs into the time limit."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.episode = -1
        self.t = 0

    def _obs(self) -> np.ndarray:
        return np.array([self.t, self.episode], dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        terminated = self.episode % 2 == 0 and self.t == 3
        return self._obs(), float(self.t), terminated, False, {}


def test_trainer_stores_terminated_not_truncated_with_true_final_obs() -> None:
    env = gym.wrappers.TimeLimit(_CounterEnv(), max_episode_steps=5)
    ag = _agent("td3", obs_dim=2, act_dim=1, low=-1.0, high=1.0, learning_starts=10_000)
    tr = Trainer(env, ag, TrainConfig(seed=0, log_every=0))
    tr.run(16)  # episodes: 0 terminates after 3 steps, 1 is truncated after 5, 2 terminates, 3 ...
    b = tr.buffer.get(np.arange(16))
    obs, nxt, term = b.obs.numpy(), b.next_obs.numpy(), b.terminated.numpy()
    ep0, ep1, ep2 = slice(0, 3), slice(3, 8), slice(8, 11)
    assert term[ep0].tolist() == [0, 0, 1]
    assert term[ep1].tolist() == [0, 0, 0, 0, 0]  # truncation is not termination: bootstrap
    assert nxt[7].tolist() == [5, 1]  # the true last observation of the cut episode ...
    assert obs[8].tolist() == [0, 2]  # ... and the next episode starts from its reset observation
    assert term[ep2].tolist() == [0, 0, 1]
    # within an episode s'_t = s_{t+1}; across a boundary the next row starts from the reset
    assert np.array_equal(obs[4:8], nxt[3:7]) and np.array_equal(obs[9:11], nxt[8:10])
    assert nxt[2].tolist() == [3, 0] and obs[3].tolist() == [0, 1]
    assert tr.result.episode_lengths[:3] == [3, 5, 3]
    assert tr.result.episode_returns[:2] == [6.0, 15.0]
    with pytest.raises(TypeError):
        Trainer(gym.vector.SyncVectorEnv([lambda: gym.make("Pendulum-v1")]), _agent("td3"))


def test_replay_buffer_wraps_and_batches_match() -> None:
    rb = ReplayBuffer(2, 1, capacity=8, seed=0)
    for i in range(11):
        rb.add(np.array([i, -i]), np.array([0.5 * i]), float(i), np.array([i + 1, -i - 1]), i % 4 == 0)
    assert len(rb) == 8 and rb.ptr == 3
    b = rb.get(np.arange(8))
    assert b.rewards.tolist() == [8, 9, 10, 3, 4, 5, 6, 7]  # slots 0-2 overwritten by transitions 8-10
    assert b.terminated.tolist() == [1, 0, 0, 0, 1, 0, 0, 0]
    assert torch.equal(b.next_obs[:, 0], b.obs[:, 0] + 1)
    other = ReplayBuffer(2, 1, capacity=8, seed=0)
    i = np.arange(11)
    other.add_batch(np.stack([i, -i], 1), 0.5 * i[:, None], i.astype(float), np.stack([i + 1, -i - 1], 1), i % 4 == 0)
    assert np.array_equal(other.arrays()["data"], rb.arrays()["data"]) and other.ptr == rb.ptr
    s = rb.sample(64)
    assert s.obs.shape == (64, 2) and s.actions.shape == (64, 1) and s.rewards.shape == (64,)
    assert s.obs.dtype == torch.float32 and set(s.rewards.tolist()) <= {3.0, 4, 5, 6, 7, 8, 9, 10}
    restored = ReplayBuffer(2, 1, capacity=8)
    restored.load(rb.arrays(), json.loads(json.dumps(rb.json_state())))
    assert torch.equal(restored.sample(16).obs, rb.sample(16).obs)  # sampler RNG restored too
    with pytest.raises(ValueError):
        ReplayBuffer(2, 1, capacity=8).sample(4)


def test_normalizer_matches_numpy_mean_and_var() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(loc=[3.0, -1.0, 100.0], scale=[0.5, 2.0, 30.0], size=(1000, 3))
    norm = RunningNormalizer(3, clip=5.0)
    np.testing.assert_array_equal(norm.normalize(data[:2]), np.clip(data[:2], -5, 5).astype(np.float32))  # identity
    i = 0
    for n in rng.integers(1, 50, size=200):  # uneven chunks, single rows included
        norm.update(data[i : i + n] if n > 1 else data[i])
        i += n
        if i >= len(data):
            break
    seen = data[: min(i, len(data))]
    np.testing.assert_allclose(norm.mean, seen.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.var, seen.var(0), rtol=1e-10)
    assert norm.count == len(seen)
    z = norm.normalize(seen)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(z.std(0), 1.0, atol=1e-4)
    assert np.abs(norm.normalize(np.array([1e9, -1e9, 0.0]))).max() == 5.0  # clipped
    t = norm.normalize_torch(torch.tensor(seen[:10], dtype=torch.float32))
    np.testing.assert_allclose(t.numpy(), z[:10], atol=1e-5)
    norm.frozen = True
    norm.update(data * 100)
    np.testing.assert_allclose(norm.mean, seen.mean(0), rtol=1e-12)
    back = RunningNormalizer.from_state(norm.state_dict(), norm.config())
    np.testing.assert_array_equal(back.mean, norm.mean)
    np.testing.assert_allclose(back.var, norm.var, rtol=1e-15)
    assert back.frozen


# ------------------------------------------------------------------ trainer: seeds & checkpoints
def _pendulum_run(algo: str, seed: int, steps: int, ckpt: Path | None = None, resume: Path | None = None, **cfg):
    env = gym.make("Pendulum-v1")
    agent_kw = {"noise_type": "ou"} if algo == "ddpg" else {}
    ag = _agent(algo, seed=seed if resume is None else seed + 1000, normalize_obs=True, **agent_kw)
    tc = TrainConfig(seed=seed, log_every=0, metrics_every=10, checkpoint_dir=str(ckpt) if ckpt else None, **cfg)
    tr = Trainer(env, ag, tc)
    if resume is not None:
        tr.load_checkpoint(resume)
    res = tr.run(steps)
    return tr, res


def _same_state(a: Trainer, b: Trainer) -> None:
    sa, sb = a.agent.state_dict(), b.agent.state_dict()
    assert sa.keys() == sb.keys()
    diff = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert not diff, f"tensors differ: {diff[:5]}"
    assert np.array_equal(a.buffer.arrays()["data"], b.buffer.arrays()["data"])


def test_same_seed_same_weights_bit_for_bit() -> None:
    a, ra = _pendulum_run("td3", 3, 400)
    b, rb = _pendulum_run("td3", 3, 400)
    _same_state(a, b)
    assert ra.episode_returns == rb.episode_returns
    c, _ = _pendulum_run("td3", 4, 400)
    assert not torch.equal(a.agent.state_dict()["actor.net.0.weight"], c.agent.state_dict()["actor.net.0.weight"])


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_resume_continues_exactly_like_an_uninterrupted_run(algo: str, tmp_path: Path) -> None:
    full, rfull = _pendulum_run(algo, 5, 600)
    # checkpoint requested at step 250 is written at the episode end at 400; the run goes on to 450
    _, _ = _pendulum_run(algo, 5, 450, ckpt=tmp_path / "ck", checkpoint_every=250, checkpoint_at_end=False)
    meta = json.loads((tmp_path / "ck" / "checkpoint.json").read_text())
    assert meta["counters"]["step"] == 400 and meta["counters"]["mid_episode"] is False
    assert not list(tmp_path.glob(".ck*"))  # atomic write left no temporaries
    resumed, rres = _pendulum_run(algo, 5, 600, resume=tmp_path / "ck")  # fresh env, differently seeded agent
    _same_state(full, resumed)
    assert rres.episode_returns == rfull.episode_returns and rres.steps == 600 and rres.updates == rfull.updates


def test_mid_episode_checkpoint_resumes_with_a_new_episode(tmp_path: Path) -> None:
    _pendulum_run("sac", 0, 250, ckpt=tmp_path / "ck")  # ends mid-episode (200-step episodes)
    meta = json.loads((tmp_path / "ck" / "checkpoint.json").read_text())
    assert meta["counters"]["mid_episode"] is True
    tr, res = _pendulum_run("sac", 0, 450, resume=tmp_path / "ck")
    assert res.steps == 450 and res.episodes == 2  # 1 before + 1 fresh 200-step episode after resuming
    with pytest.raises(ValueError, match="checkpoint is sac"):
        Trainer(gym.make("Pendulum-v1"), _agent("td3")).load_checkpoint(tmp_path / "ck")

    # the same algorithm and sizes, another configuration: refused by name before anything is restored
    # (a normaliser dropped silently, or a KeyError half-way through the restore, before)
    for kw, name in (({"normalize_obs": False}, "normalize_obs"), ({"normalize_obs": True, "gamma": 0.9}, "gamma")):
        other = Trainer(gym.make("Pendulum-v1"), _agent("sac", **kw))
        before = {k: v.clone() for k, v in other.agent.state_dict().items()}
        with pytest.raises(CheckpointError, match=f"checkpoint's agent has {name}="):
            other.load_checkpoint(tmp_path / "ck")
        assert all(torch.equal(before[k], v) for k, v in other.agent.state_dict().items()) and other.step == 0
    (tmp_path / "ck" / "checkpoint.safetensors").unlink()
    with pytest.raises(CheckpointError, match="checkpoint.safetensors is missing"):
        Trainer(gym.make("Pendulum-v1"), _agent("sac", normalize_obs=True)).load_checkpoint(tmp_path / "ck")


def test_callbacks_and_evaluation() -> None:
    env, eval_env = gym.make("Pendulum-v1"), gym.make("Pendulum-v1")
    seen: list[tuple[str, int]] = []

    def cb(event: str, info: dict[str, Any]) -> bool:
        seen.append((event, info["step"]))
        return event == "eval" and info["step"] >= 300

    tr = Trainer(
        env,
        _agent("sac"),
        TrainConfig(eval_every=150, eval_episodes=2, log_every=100),
        eval_env=eval_env,
        callbacks=[cb],
    )
    res = tr.run(1000)
    assert res.stopped == "callback" and res.steps == 300
    assert ("episode", 200) in seen and ("eval", 150) in seen and ("log", 100) in seen
    assert [e["step"] for e in res.evals] == [150, 300] and len(res.evals[0]["returns"]) == 2
    act = lambda o: tr.agent.act(o, deterministic=True)  # noqa: E731
    ev1, ev2 = evaluate_policy(eval_env, act, 2, seed=1), evaluate_policy(eval_env, act, 2, seed=1)
    assert ev1["returns"] == ev2["returns"] and ev1["success_rate"] is None


# ----------------------------------------------------------------------------------- artifacts
JOINTS = [f"panda_joint{i}" for i in range(1, 4)]
LAYOUT = [("q", 3), ("dq", 3), ("target", 2)]


def _artifact(tmp_path: Path, algo: str = "sac", name: str = "art", **kw: Any) -> tuple[Any, Path]:
    ag = _agent(algo, obs_dim=8, act_dim=3, low=-1.0, high=1.0, normalize_obs=True, **kw)
    ag.normalizer.update(np.random.default_rng(0).normal(loc=1.0, scale=3.0, size=(200, 8)))
    rb = _filled_buffer(8, 3)
    for _ in range(3):
        ag.update(rb.sample(32))
    path = save_artifact(
        tmp_path / name,
        ag,
        robot_name="panda",
        urdf_sha256="0f" * 32,
        joint_names=JOINTS,
        obs_layout=LAYOUT,
        action_mode="torque",
        rate_hz=250.0,
        action_scaling={"tau_max": [87.0, 87.0, 87.0]},
        extra={"task": "reach"},
    )
    return ag, path


@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_artifact_round_trip_numpy_equals_torch(algo: str, tmp_path: Path) -> None:
    ag, path = _artifact(tmp_path, algo)
    art = load_artifact(
        path,
        expect_robot="panda",
        expect_urdf_sha256="0f" * 32,
        expect_joint_names=JOINTS,
        expect_rate_hz=250,
        expect_obs_layout=LAYOUT,
    )
    assert (art.robot_name, art.joint_names, art.rate_hz, art.algorithm) == ("panda", JOINTS, 250.0, algo)
    assert (art.obs_dim, art.act_dim, art.action_mode) == (8, 3, "torque")
    assert art.action_scaling == {"tau_max": [87.0, 87.0, 87.0]}
    assert [s.name for s in art.obs_layout] == ["q", "dq", "target"] and art.obs_layout[2].start == 6
    m = art.manifest
    assert m["network"]["layers"] == [8, 32, 32, 3] and m["hyperparameters"]["algorithm"] == algo
    assert m["observation"]["normalization"]["kind"] == "running_mean_std"
    obs = np.random.default_rng(3).normal(loc=1.0, scale=6.0, size=(256, 8)).astype(np.float32)
    with torch.no_grad():  # the torch reference: the agent's own actor on normalised observations
        ref = ag.actor.normalized(ag.normalizer.normalize_torch(torch.from_numpy(obs))).numpy()
    np.testing.assert_allclose(art.act(obs), ref, atol=1e-6)
    np.testing.assert_allclose(art.act(obs[0]), ref[0], atol=1e-6)
    assert art.act(obs[0]).shape == (3,) and np.abs(art.act(obs)).max() <= 1.0
    np.testing.assert_allclose(art.act(obs), ag.act(obs, deterministic=True), atol=1e-6)  # bounds are [-1, 1]


def test_artifact_without_normaliser_and_save_validation(tmp_path: Path) -> None:
    ag = _agent("td3", obs_dim=8, act_dim=3, low=-1.0, high=1.0)
    kw = dict(
        robot_name="r", urdf_sha256="x", joint_names=JOINTS, obs_layout=LAYOUT, action_mode="joint_delta", rate_hz=100
    )
    art = load_artifact(save_artifact(tmp_path / "a", ag, **kw))
    obs = np.random.default_rng(0).normal(size=(5, 8)).astype(np.float32)
    np.testing.assert_allclose(art.act(obs), ag.act(obs, deterministic=True), atol=1e-6)
    with pytest.raises(FileExistsError):
        save_artifact(tmp_path / "a", ag, **kw)
    save_artifact(tmp_path / "a", ag, overwrite=True, **kw)
    with pytest.raises(ValueError, match="action mode"):
        save_artifact(tmp_path / "b", ag, **{**kw, "action_mode": "velocity"})
    with pytest.raises(ValueError, match="joint names"):
        save_artifact(tmp_path / "b", ag, **{**kw, "joint_names": JOINTS[:2]})
    with pytest.raises(ValueError, match="layout"):
        save_artifact(tmp_path / "b", ag, **{**kw, "obs_layout": [("q", 3)]})


def _edit_manifest(path: Path, fn) -> None:
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


def _rewrite_weights(path: Path, fn) -> None:
    """Change the tensors and record their new hash, as a careless tool would: only shape/value checks remain."""
    import hashlib

    t = safetensors.numpy.load_file(str(path / "policy.safetensors"))
    fn(t)
    safetensors.numpy.save_file(t, str(path / "policy.safetensors"))
    sha = hashlib.sha256((path / "policy.safetensors").read_bytes()).hexdigest()
    _edit_manifest(path, lambda m: m["weights"].__setitem__("sha256", sha))


def _refused(path: Path, code: str, match: str, **expect: Any) -> None:
    with pytest.raises(ArtifactError, match=match) as e:
        load_artifact(path, **expect)
    assert e.value.code == code, str(e.value)


def _truncate(p: Path) -> None:
    data = (p / "policy.safetensors").read_bytes()
    (p / "policy.safetensors").write_bytes(data[: len(data) // 2])


def _flip_byte(p: Path) -> None:
    data = bytearray((p / "policy.safetensors").read_bytes())
    data[-5] ^= 0x55  # inside the last tensor's data: still parses, different bytes
    (p / "policy.safetensors").write_bytes(bytes(data))


def _swap_weights(p: Path) -> None:
    other = _artifact(p.parent, name=p.name + "_other", seed=1)[1]
    (p / "policy.safetensors").write_bytes((other / "policy.safetensors").read_bytes())


def _grow_obs(m: dict) -> None:
    m["observation"]["dim"] = 9
    m["observation"]["layout"][-1]["size"] = 3
    m["network"]["layers"][0] = 9


def _manifest(fn):
    return lambda p: _edit_manifest(p, fn)


def _bf16_weights(path: Path) -> None:
    """One tensor in bfloat16 (numpy has no such dtype), hash recorded: a tool that exports bf16."""
    import hashlib

    import safetensors.torch

    t = safetensors.torch.load_file(str(path / "policy.safetensors"))
    t["actor.layers.0.weight"] = t["actor.layers.0.weight"].bfloat16()
    safetensors.torch.save_file(t, str(path / "policy.safetensors"))
    sha = hashlib.sha256((path / "policy.safetensors").read_bytes()).hexdigest()
    _edit_manifest(path, lambda m: m["weights"].__setitem__("sha256", sha))


def _normalization(key: str, value: Any):
    return _manifest(lambda m: m["observation"]["normalization"].__setitem__(key, value))


def _weights(fn):
    return lambda p: _rewrite_weights(p, fn)


# (case, how the artifact is damaged, expected code, message regex)
BROKEN = [
    ("no_manifest", lambda p: (p / "manifest.json").unlink(), "missing_file", "manifest.json is missing"),
    ("no_weights", lambda p: (p / "policy.safetensors").unlink(), "missing_file", "policy.safetensors is missing"),
    ("bad_json", lambda p: (p / "manifest.json").write_text("{not json"), "corrupted_manifest", "not valid JSON"),
    ("truncated", _truncate, "corrupted_weights", "corrupted or truncated"),
    ("garbage", lambda p: (p / "policy.safetensors").write_bytes(b"\0" * 64), "corrupted_weights", "corrupted"),
    ("flipped_byte", _flip_byte, "hash_mismatch", "sha256"),
    ("swapped", _swap_weights, "hash_mismatch", "modified or swapped"),
    (
        "layer_sizes",
        _manifest(lambda m: m["network"].__setitem__("layers", [8, 64, 64, 3])),
        "shape_mismatch",
        r"actor.layers.0.weight has shape \(32, 8\).*\(64, 8\)",
    ),
    ("obs_dim", _manifest(_grow_obs), "shape_mismatch", r"\(32, 9\)"),
    (
        "act_dim",
        _manifest(lambda m: m["action"].__setitem__("dim", 4)),
        "shape_mismatch",
        "3 joint names but action dim 4",
    ),
    (
        "net_vs_obs",
        _manifest(lambda m: m["network"]["layers"].__setitem__(0, 7)),
        "shape_mismatch",
        "network maps 7 -> 3 but the observation has 8",
    ),
    (
        "extra_tensor",
        _weights(lambda t: t.__setitem__("actor.layers.9.weight", np.zeros((2, 2), np.float32))),
        "shape_mismatch",
        "unexpected",
    ),
    ("nan", _weights(lambda t: t["actor.layers.1.bias"].__setitem__(0, np.nan)), "non_finite", "NaN"),
    ("algo", _manifest(lambda m: m.__setitem__("algorithm", "ppo")), "unknown_algorithm", "unknown algorithm 'ppo'"),
    (
        "mode",
        _manifest(lambda m: m["action"].__setitem__("mode", "velocity")),
        "unknown_action_mode",
        "unknown action mode 'velocity'",
    ),
    (
        "version",
        _manifest(lambda m: m.__setitem__("manifest_version", 2)),
        "unsupported_version",
        "manifest version 2 is not supported",
    ),
    ("no_robot", _manifest(lambda m: m.pop("robot")), "invalid_manifest", "lacks 'robot'"),
    ("bf16", _bf16_weights, "corrupted_weights", "dtype numpy cannot hold"),
    ("negative_eps", _normalization("eps", -1000.0), "invalid_manifest", r"eps must be in \(0, 1\]"),
    ("zero_clip", _normalization("clip", 0.0), "invalid_manifest", "clip must be > 0"),
    ("huge_eps", _normalization("eps", 1e300), "invalid_manifest", "eps must be in"),
]


@pytest.mark.parametrize("case,damage,code,match", BROKEN, ids=[b[0] for b in BROKEN])
def test_damaged_artifact_is_refused(case: str, damage, code: str, match: str, tmp_path: Path) -> None:
    _, path = _artifact(tmp_path, name=case)
    load_artifact(path)  # fine before
    damage(path)
    _refused(path, code, match)


# (expectation of the deployment target, code, message regex)
MISMATCH = [
    ({"expect_robot": "ur5"}, "robot_mismatch", "trained for robot 'panda'.*'ur5'"),
    ({"expect_urdf_sha256": "aa" * 32}, "urdf_mismatch", "URDF"),
    ({"expect_joint_names": [*JOINTS, "j4"]}, "joint_count_mismatch", "policy has 3 joints, the robot has 4"),
    (
        {"expect_joint_names": [JOINTS[1], JOINTS[0], JOINTS[2]]},
        "joint_order_mismatch",
        "joint 0 is 'panda_joint1'.*'panda_joint2'",
    ),
    ({"expect_rate_hz": 1000}, "rate_mismatch", "trained at 250 Hz, the control loop runs at 1000 Hz"),
    ({"expect_obs_layout": [("q", 3), ("dq", 3), ("goal", 2)]}, "obs_layout_mismatch", "layout"),
]


def test_artifact_for_another_target_is_refused(tmp_path: Path) -> None:
    _, path = _artifact(tmp_path)
    _refused(tmp_path / "nowhere", "missing_file", "does not exist")
    for expect, code, match in MISMATCH:
        _refused(path, code, match, **expect)
    load_artifact(path, expect_robot="panda", expect_joint_names=JOINTS, expect_rate_hz=250.0)


def test_loading_never_unpickles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _, path = _artifact(tmp_path)

    def boom(*a: Any, **k: Any) -> None:
        raise AssertionError("unpickling attempted")

    for mod, name in [(pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"), (torch, "load")]:
        monkeypatch.setattr(mod, name, boom)
    load_artifact(path)
    # checkpoints too
    tr = Trainer(gym.make("Pendulum-v1"), _agent("td3"), TrainConfig(log_every=0))
    tr.run(50)
    tr.save_checkpoint(tmp_path / "ck")
    Trainer(gym.make("Pendulum-v1"), _agent("td3"), TrainConfig(log_every=0)).load_checkpoint(tmp_path / "ck")


def test_no_pickle_based_loading_in_the_policies_package() -> None:
    offenders = []
    for f in POLICIES_DIR.rglob("*.py"):
        text = f.read_text()
        # torch.load only with weights_only=True (its restricted loader: tensors and plain containers)
        if re.search(r"torch\.load\((?!(?:[^()]|\([^()]*\))*weights_only=True)|import pickle|pickle\.load|"
                     r"np\.load\(.*allow_pickle=True", text):
            offenders.append(f.name)
    assert not offenders


# ------------------------------------------------------------------------------------ learning
def _learn(algo: str, max_steps: int, target: float, seed: int = 0, **kw: Any) -> list[float]:
    env, eval_env = gym.make("Pendulum-v1"), gym.make("Pendulum-v1")
    cfg = {"hidden_sizes": (64, 64), "learning_starts": 1000, **kw}
    ag = make_agent(algo, 3, 1, env.action_space.low, env.action_space.high, cfg, seed=seed)
    evals: list[float] = []

    def stop_when_good(event: str, info: dict[str, Any]) -> bool:
        if event != "eval":
            return False
        evals.append(info["mean_return"])
        return info["mean_return"] > target

    Trainer(
        env,
        ag,
        TrainConfig(seed=seed, eval_every=1000, eval_episodes=5, log_every=0),
        eval_env=eval_env,
        callbacks=[stop_when_good],
    ).run(max_steps)
    return evals


@pytest.mark.timeout(240)
def test_td3_learns_pendulum() -> None:
    evals = _learn("td3", 10_000, -300.0, actor_lr=1e-3, critic_lr=1e-3)
    assert max(evals) > -400, evals


@pytest.mark.timeout(240)
def test_sac_learns_pendulum() -> None:
    evals = _learn("sac", 10_000, -300.0)
    assert max(evals) > -400, evals


@pytest.mark.timeout(240)
def test_ddpg_learns_pendulum() -> None:
    evals = _learn("ddpg", 10_000, -400.0, actor_lr=1e-3, critic_lr=1e-3)
    assert evals[0] < -900 and max(evals) > -500, evals  # random-ish start, clear improvement


# ----------------------------------------------------------------------------------------- CUDA
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("algo", sorted(ALGORITHMS))
def test_cuda_training_and_cpu_round_trip(algo: str, tmp_path: Path) -> None:
    ag = make_agent(algo, 3, 1, -2.0, 2.0, {**TINY, "normalize_obs": True}, device="cuda", seed=0)
    tr = Trainer(gym.make("Pendulum-v1"), ag, TrainConfig(log_every=0, checkpoint_dir=str(tmp_path / "ck")))
    tr.run(300)
    assert next(ag.actor.parameters()).is_cuda
    cpu = make_agent(algo, 3, 1, -2.0, 2.0, {**TINY, "normalize_obs": True}, seed=1)
    Trainer(gym.make("Pendulum-v1"), cpu, TrainConfig(log_every=0)).load_checkpoint(tmp_path / "ck")
    obs = np.random.default_rng(0).normal(size=(16, 3))
    np.testing.assert_allclose(cpu.act(obs, True), ag.act(obs, True), atol=1e-5)
