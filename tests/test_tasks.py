"""Gymnasium tasks on the real twin: env checker, rewards, success, termination vs truncation, the shield,
domain randomisation, registration, and Stable-Baselines3 training on a registered tether env."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tether.policies  # noqa: F401  (registers the envs)
from tether.policies.tasks import (
    ACTION_MODES,
    DomainRandomization,
    RewardWeights,
    TaskConfig,
    TaskError,
    TaskModel,
    TetherEnv,
)
from tether.robots import SUPPORTED

pytestmark = pytest.mark.filterwarnings("ignore:.*Box observation space")


@pytest.mark.parametrize("task", ["reach", "track"])
@pytest.mark.parametrize("mode", ACTION_MODES)
def test_panda_tasks_pass_the_env_checker(panda, task: str, mode: str) -> None:
    env = TetherEnv(panda, task, action_mode=mode, shielded=mode == "torque")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    names = [n for n, _ in env.obs_layout]
    assert names == ["q", "dq", "target", "ee", "ee_to_target", *(["target_velocity"] if task == "track" else []),
                     "prev_action"]
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float32


@pytest.mark.parametrize("name", SUPPORTED)
def test_reach_runs_on_every_supported_robot(robot_factory, name: str) -> None:
    robot = robot_factory(name)
    env = TetherEnv(robot, "reach", shielded=True)
    obs, _ = env.reset(seed=0)
    assert env.action_space.shape == (robot.nv,)
    target = obs[env.model.obs_dim - robot.nv - 9: env.model.obs_dim - robot.nv - 6]
    for _ in range(5):
        obs, r, term, trunc, info = env.step(np.zeros(robot.nv, dtype=np.float32))
        assert np.isfinite(obs).all() and math.isfinite(r) and not term
    # the target is reachable by construction: forward kinematics of a configuration inside the limits
    assert np.allclose(target, env.episode.center, atol=1e-6)
    if name == "double_pendulum":  # planar: the target lies in the plane its tip moves in
        assert abs(env.episode.center[0] - env.model.ee_position(robot.home)[0]) < 1e-9


def test_gym_make_by_id_with_robot_kwarg_and_module_prefix(robot_factory) -> None:
    env = gym.make("tether/Track-v0", robot="double_pendulum", action_mode="gravity_residual")
    assert env.unwrapped.robot.name == "double_pendulum" and env.unwrapped.config.task == "track"
    env2 = gym.make("tether.policies:tether/Reach-v0", robot=robot_factory("so101"))
    assert env2.unwrapped.config.task == "reach" and env2.action_space.shape == (5,)
    with pytest.raises(TaskError, match="unknown action mode 'velocity'"):
        TetherEnv("panda", "reach", action_mode="velocity")
    with pytest.raises(TaskError, match="unknown task 'push'"):
        TaskConfig(task="push")
    with pytest.raises(TaskError, match="does not divide"):
        TaskConfig(control_hz=300.0)
    with pytest.raises(TaskError, match="must be longer than track_acquire_s"):  # success could never count
        TaskConfig(task="track", episode_s=0.5)
    assert TaskConfig(task="reach", episode_s=0.5).episode_steps == 50  # reach has no acquisition time


def test_reward_is_negative_distance_minus_effort(panda) -> None:
    w = RewardWeights(distance=2.0, action=0.5, success_bonus=7.0, completion_bonus=3.0)
    env = TetherEnv(panda, "reach", action_mode="gravity_residual", rewards=w)
    env.reset(seed=1)
    a = np.full(7, 0.3, dtype=np.float32)
    _, r, term, trunc, info = env.step(a)
    assert r == pytest.approx(-2.0 * info["distance"] - 0.5 * float(np.sum(a.astype(float) ** 2)), rel=1e-9)
    q, _ = env.backend.twin.state()
    assert info["distance"] == pytest.approx(np.linalg.norm(env.model.ee_position(q) - env.episode.center))


def test_success_needs_the_tolerance_held_and_the_bonus_is_paid_inside_it(panda) -> None:
    q0 = np.array(panda.home)
    zero = np.zeros(7, dtype=np.float32)
    for terminate in (False, True):
        w = RewardWeights(success_bonus=1.0, completion_bonus=5.0)
        env = TetherEnv(panda, "reach", action_mode="joint_delta", success_hold_s=0.2, rewards=w,
                        terminate_on_success=terminate)
        env.reset(seed=0, options={"q0": q0, "target": env.model.ee_position(q0) + [0.0, 0.0, 0.015]})
        successes, done = [], False
        while not done:  # a = 0 holds the arm (gravity compensation + damping) 1.5 cm from the target
            _, r, term, trunc, info = env.step(zero)
            successes.append(info["is_success"])
            bonus = 1.0 + (5.0 if len(successes) == 20 else 0.0)  # every step inside, once at the 0.2 s mark
            assert r == pytest.approx(-info["distance"] + bonus)
            done = term or trunc
        assert successes.index(True) == 19 and all(successes[19:])  # 0.2 s at 100 Hz
        if terminate:
            assert term and not trunc and len(successes) == 20
        else:
            assert trunc and not term and len(successes) == env.max_steps
    # 3 cm away: never a success, the time limit truncates
    env.reset(seed=0, options={"q0": q0, "target": env.model.ee_position(q0) + [0.0, 0.0, 0.03]})
    for _ in range(env.max_steps):
        _, r, term, trunc, info = env.step(zero)
        if term or trunc:
            break
    assert trunc and not term and not info["is_success"] and env._steps == env.max_steps == 200


def test_unsafe_commands_terminate_unshielded_but_are_filtered_when_shielded(panda) -> None:
    rng = np.random.default_rng(0)
    actions = [np.sign(rng.uniform(-1, 1, 7)).astype(np.float32) for _ in range(150)]
    raw = TetherEnv(panda, "reach", action_mode="torque")
    raw.reset(seed=4)
    for a in actions:
        _, r, term, trunc, info = raw.step(a)
        if term:
            break
    assert term and not trunc and info["failure"] and raw._steps < 40  # full torque: a velocity limit within 0.4 s
    assert r < -raw.config.rewards.stop_penalty + 1.0
    # an episode that ends unsafe is no success, even after the target was held
    raw.reset(seed=4)
    raw._success = True
    for a in actions:
        _, _, term, _, info = raw.step(a)
        if term:
            break
    assert term and info["failure"] and info["is_success"] is False

    env = TetherEnv(panda, "reach", action_mode="torque", shielded=True)
    env.reset(seed=4)
    lim = panda.urdf_limits
    tau_prev, filtered = None, 0
    layer = env.layer
    for a in actions:
        _, r, term, trunc, info = env.step(a)
        # what reached the actuators is exactly the layer's output, never the raw command
        assert np.array_equal(env.backend.applied_torque, info["tau"])
        if info["safety_mode"] != "pass":
            filtered += 1
            assert not np.allclose(info["tau"], info["tau_cmd"]) and info["intervention"] > 0
        assert np.all(np.abs(info["tau"]) <= layer.tau_max + 1e-9)
        if tau_prev is not None:
            assert np.all(np.abs(info["tau"] - tau_prev) <= layer.rate_max * env.config.control_dt + 1e-6)
        tau_prev = info["tau"]
        q, dq = env.backend.twin.state()
        assert np.all(q >= lim.q_min - 1e-3) and np.all(q <= lim.q_max + 1e-3)
        assert np.all(np.abs(dq) <= lim.v_max * 1.001)
        if term or trunc:
            break
    assert filtered > 100 and env.episode_stats["interventions"] == filtered


def test_intervention_penalty_and_safety_stop_terminates(panda) -> None:
    w = RewardWeights(intervention=1.0)
    env = TetherEnv(panda, "reach", action_mode="torque", shielded=True, rewards=w)
    env.reset(seed=0)
    _, r, *_, info = env.step(np.ones(7, dtype=np.float32))
    assert info["safety_mode"] == "filtered"
    expected = -info["distance"] - 0.07 - np.linalg.norm((info["tau"] - info["tau_cmd"]) / env.model.tau_max)
    assert r == pytest.approx(expected)
    # a latched stop (here a user stop) ends the episode: terminated, with the stop penalty
    env.layer.stop(2, "test stop", now=env.backend.time)
    _, r, term, trunc, info = env.step(np.zeros(7, dtype=np.float32))
    assert term and not trunc and info["stop"] and r < -env.config.rewards.stop_penalty + 1.0


def test_domain_randomisation_changes_the_physics(panda) -> None:
    a = np.full(7, 0.5, dtype=np.float32)

    def rollout(randomization: DomainRandomization | None, seed: int = 0) -> tuple[np.ndarray, dict]:
        env = TetherEnv(panda, "reach", action_mode="gravity_residual", randomization=randomization)
        _, info = env.reset(seed=seed, options={"q0": panda.home})
        for _ in range(30):
            env.step(a)
        return env.backend.twin.state()[0], info

    nominal, info0 = rollout(None)
    heavy, info1 = rollout(DomainRandomization(mass_scale=(1.5, 1.5), payload_kg=(1.0, 1.0)))
    assert info0["perturbations"] == {} and info1["perturbations"] == {"mass_scale": 1.5, "payload_kg": 1.0}
    assert np.linalg.norm(heavy - nominal) > 0.02  # the same torques move a heavier arm differently
    again, _ = rollout(DomainRandomization(mass_scale=(1.5, 1.5), payload_kg=(1.0, 1.0)))
    assert np.array_equal(again, heavy)  # and reproducibly
    # ranges draw a new twin every episode, sensor noise reaches the observation
    env = TetherEnv(panda, "reach", randomization=DomainRandomization.preset("full"))
    draws = [env.reset(seed=s)[1]["perturbations"] for s in range(3)]
    assert len({d["mass_scale"] for d in draws}) == 3 and all("q_noise_std" in d for d in draws)
    noisy = TetherEnv(panda, "reach", randomization=DomainRandomization(q_noise_std=(0.01, 0.01)))
    o1, _ = noisy.reset(seed=0, options={"q0": panda.home})
    clean = TetherEnv(panda, "reach")
    o2, _ = clean.reset(seed=0, options={"q0": panda.home})
    assert 0 < np.abs(o1[:7] - o2[:7]).max() < 0.05
    with pytest.raises(TaskError, match="mass_scale"):
        DomainRandomization(mass_scale=(0.0, 1.0))


def test_track_target_moves_and_success_is_a_tracked_fraction(panda) -> None:
    env = TetherEnv(panda, "track", action_mode="joint_delta")
    obs, _ = env.reset(seed=2)
    ep = env.episode
    p0, v0 = ep.target(0.0)
    p1, _ = ep.target(0.5)
    assert np.linalg.norm(p1 - p0) > 0.01 and np.linalg.norm(v0) == pytest.approx(ep.radius * abs(ep.omega))
    assert np.allclose(obs[-7 - 3:-7], v0, atol=1e-6)  # target velocity is observed
    done = False
    while not done:
        *_, term, trunc, info = env.step(np.zeros(7, dtype=np.float32))
        done = term or trunc
    assert trunc and not term and not info["is_success"]  # standing still does not track a circle


def test_task_model_adapters(panda) -> None:
    q, dq = np.array(panda.home), np.full(7, 0.1)
    a = np.linspace(-1, 1, 7)
    tm = {m: TaskModel(panda, TaskConfig(action_mode=m)) for m in ACTION_MODES}
    tau_max = np.array(panda.limits.tau_max)
    assert np.allclose(tm["torque"].torque(a, q, dq), a * tau_max)
    g = panda.gravity(q)
    assert np.allclose(tm["gravity_residual"].torque(a, q, dq), np.clip(g + 0.3 * a * tau_max, -tau_max, tau_max))
    pd = g + panda.mass_matrix(q) @ (400.0 * 0.1 * a - 40.0 * dq)
    assert np.allclose(tm["joint_delta"].torque(a, q, dq), np.clip(pd, -tau_max, tau_max))
    assert np.allclose(tm["joint_delta"].torque(np.zeros(7), q, np.zeros(7)), g)  # a = 0 holds


@pytest.mark.timeout(180)
def test_stable_baselines3_sac_trains_on_a_registered_tether_env() -> None:
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    torch.set_num_threads(1)
    env = gym.make("tether/Reach-v0", robot="panda", action_mode="joint_delta", episode_s=0.5, shielded=True)
    sb3_check_env(env.unwrapped, warn=False)
    model = SAC("MlpPolicy", env, learning_starts=500, batch_size=64, buffer_size=5000,
                policy_kwargs={"net_arch": [32, 32]}, seed=0, verbose=0, device="cpu")
    model.learn(total_timesteps=2000)
    assert model.num_timesteps == 2000 and model.replay_buffer.size() == 2000
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
