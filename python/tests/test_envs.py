"""The native sim as gymnasium environments."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import vadf


@pytest.mark.parametrize("env_id", ["vadf/PickPlace-v0", "vadf/Push-v0"])
@pytest.mark.parametrize("obs_image", [False, True])
def test_env_passes_gymnasiums_checker(env_id, obs_image):
    env = gymnasium.make(env_id, obs_image=obs_image, max_steps=40)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    assert not [w for w in seen if "Box" in str(w.message)], [str(w.message) for w in seen]
    obs, _ = env.reset(seed=3)
    if obs_image:
        assert obs["image"].dtype == np.uint8 and obs["image"].shape[2] == 3
        state = obs["state"]
    else:
        state = obs
    assert state.dtype == np.float32 and state.shape == (env.unwrapped.robot.spec["state_dim"],)
    # same seed, same start; the episode ends at the step limit at the latest
    again, _ = env.reset(seed=3)
    assert np.array_equal(state, again["state"] if obs_image else again)
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        steps += 1
        assert env.observation_space.contains(obs), obs
        assert isinstance(reward, float) and set(info) == {"success", "true_stage"}
        if terminated or truncated:
            break
    assert steps <= 40 and (terminated == info["success"])
    env.close()


def test_render_returns_the_frame():
    env = gymnasium.make("vadf/PickPlace-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.std() > 0


def test_a_bad_action_is_an_error_not_a_crash():
    robot = vadf.Robot("sim", task="pick-place")
    robot.reset(0)
    with pytest.raises(vadf.ShapeError, match="expected \\[3\\], found \\[2\\]"):
        robot.act([0.0, 0.0])
    with pytest.raises(vadf.VadfError, match="action"):
        robot.act([10.0, 10.0, 0.0])  # outside the sim's limits: refused by default
    with pytest.raises(vadf.ConfigError, match="task"):
        vadf.Robot("sim", task="stack")
