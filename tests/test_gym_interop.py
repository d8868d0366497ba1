"""gymnasium conventions by env id: render_mode frames from MuJoCo's renderer (EGL headless), gym.make,
SB3's make_vec_env + learn, and gymnasium's RecordVideo."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest

import tether.policies  # noqa: F401  (registers tether/Reach-v0, tether/Track-v0)
from tether.policies.render import RenderError

SMALL = {"episode_s": 0.2}  # 20 steps at 100 Hz: the tests are about plumbing, not learning


def test_rgb_array_frames_show_the_twin_and_follow_the_arm():
    env = gym.make("tether/Reach-v0", render_mode="rgb_array", **SMALL)
    assert env.metadata["render_fps"] == 100.0 and "rgb_array" in env.metadata["render_modes"]
    assert ("human" in env.metadata["render_modes"]) == bool(os.environ.get("DISPLAY") or
                                                             os.environ.get("WAYLAND_DISPLAY"))
    env.reset(seed=0)
    first = env.render()
    assert first.shape == (360, 480, 3) and first.dtype == np.uint8
    assert first.std() > 5.0, "the frame shows something, not a flat background"
    green = (first[..., 1].astype(int) - first[..., 0] > 60) & (first[..., 1] > 100)
    assert green.sum() > 20, "the reach target is drawn"
    for _ in range(15):
        env.step(np.ones(env.action_space.shape, np.float32))
    assert np.abs(env.render().astype(int) - first).sum() > 0, "the frame follows the arm"
    env.close()
    from gymnasium.utils.env_checker import check_env

    # gymnasium's checker makes the env in every advertised render mode ("human" only with a display)
    check_env(gym.make("tether/Reach-v0", render_mode="rgb_array", **SMALL).unwrapped)


def test_bad_render_modes_are_refused_in_one_line(monkeypatch):
    with pytest.raises(RenderError, match="unknown render_mode 'rgb'"):
        gym.make("tether/Reach-v0", render_mode="rgb")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RenderError, match="'human' needs a display"):
        gym.make("tether/Reach-v0", render_mode="human")


@pytest.fixture
def one_torch_thread():
    """Tiny networks: one thread (two contend on a shared machine's cores for no gain)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_make_vec_env_by_id_and_sb3_learns_200_steps(one_torch_thread):
    from stable_baselines3 import SAC
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env("tether.policies:tether/Reach-v0", n_envs=2, seed=0, env_kwargs=SMALL)
    assert venv.num_envs == 2
    model = SAC("MlpPolicy", venv, learning_starts=50, batch_size=32, policy_kwargs={"net_arch": [32, 32]},
                seed=0, device="cpu")
    model.learn(total_timesteps=200)
    assert model.num_timesteps >= 200
    obs = venv.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2, 7) and np.isfinite(action).all()
    venv.close()


def test_record_video_writes_an_episode(tmp_path):
    env = gym.make("tether/Reach-v0", render_mode="rgb_array", **SMALL)
    env = gym.wrappers.RecordVideo(env, str(tmp_path), episode_trigger=lambda ep: True, disable_logger=True)
    env.reset(seed=0)
    env.action_space.seed(0)
    done, steps = False, 0
    while not done:  # random torques may end the episode early (a limit broken, unshielded)
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done, steps = terminated or truncated, steps + 1
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
    import imageio.v3 as iio

    frames = iio.imread(videos[0], plugin="pyav") if _has_pyav() else iio.imread(videos[0])
    assert abs(frames.shape[0] - (steps + 1)) <= 1 and frames.shape[1:3] == (360, 480)  # reset + each step


def _has_pyav() -> bool:
    try:
        import av  # noqa: F401
    except ImportError:
        return False
    return True
