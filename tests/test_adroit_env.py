"""The ``adroit_pc`` LeRobot env type: registration, observations, clouds and object visibility.

Fast (about a second per env): every test builds at most one Adroit env and closes it before the
next one is built (MuJoCo's EGL contexts must not be freed under another live renderer).
Object geometry (geom poses) is simulator state, test-only.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

import lerobot_geodiff  # noqa: F401  (registers the env type)
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import env_to_policy_features, prepare_canonical_observation
from lerobot_geodiff.envs.adroit_pc import (
    TASKS,
    AdroitPointCloudEnv,
    AdroitPointCloudEnvConfig,
    distance_to_geoms,
    normalize_task_name,
    resolve_task_groups,
)

# "Visible" = some cloud point within 2 cm of the object's surface (issue #6).
VISIBILITY_TOLERANCE = 0.02


def test_config_registered_make_env_and_one_step():
    cfg = make_env_config("adroit_pc", task="door")
    assert isinstance(cfg, AdroitPointCloudEnvConfig)
    assert cfg.type == "adroit_pc" and cfg.fps == 100 and cfg.episode_length == 200

    policy_features = env_to_policy_features(cfg)
    assert policy_features["observation.pointcloud"].shape == (512, 3)
    assert policy_features["observation.state"].shape == (31,)
    assert policy_features["action"].shape == (28,)

    vec_env = make_env(cfg, n_envs=1)["door"][0]
    try:
        observation, _ = vec_env.reset(seed=[0])
        batch = prepare_canonical_observation(observation)  # what lerobot-eval's rollout() does
        cloud = batch["observation.pointcloud"]
        assert cloud.shape == (1, 512, 3) and cloud.dtype == torch.float32 and torch.isfinite(cloud).all()
        assert batch["observation.state"].shape == (1, 31) and torch.isfinite(batch["observation.state"]).all()
        # What lerobot-eval's rollout() asks of the sub-envs.
        assert vec_env.call("task_description")[0] == TASKS["door"].description
        assert vec_env.call("task")[0] == "door"
        assert vec_env.call("_max_episode_steps")[0] == 200
        observation, reward, terminated, truncated, info = vec_env.step(np.zeros((1, 28), dtype=np.float32))
        assert "is_success" in info and not info["is_success"][0]
        assert np.isfinite(reward).all()
        assert np.isfinite(prepare_canonical_observation(observation)["observation.pointcloud"].numpy()).all()
    finally:
        vec_env.close()


def test_task_names_and_groups():
    assert normalize_task_name(" Adroit-Hammer ") == "hammer"
    assert normalize_task_name("AdroitHandPen-v1") == "pen"
    assert resolve_task_groups("door, pen") == {"door": ["door"], "pen": ["pen"]}
    assert resolve_task_groups("all") == {"all": ["door", "hammer", "pen"]}
    with pytest.raises(ValueError, match="door, hammer, pen"):
        make_env_config("adroit_pc", task="relocate")
    # One action size per env config.
    with pytest.raises(ValueError, match="different action sizes"):
        make_env_config("adroit_pc", task="door,pen")


@pytest.mark.parametrize("task", ["door", "hammer", "pen"])
def test_cloud_state_and_object_visible_at_reset(task):
    env = AdroitPointCloudEnv(task)
    try:
        action_dim = TASKS[task].action_dim
        layouts = []
        for seed in (0, 5):
            observation, info = env.reset(seed=seed)
            assert info["is_success"] is False
            cloud = observation["pointcloud"]
            assert cloud.shape == (512, 3) and cloud.dtype == np.float32 and np.isfinite(cloud).all()
            spec = env.cloud_spec
            assert (cloud[:, 2] > spec.table_z + spec.table_margin).all()
            assert (cloud > np.array(spec.workspace_low)).all() and (cloud < np.array(spec.workspace_high)).all()
            # Depth unprojection lands on real surfaces: many points lie on the object itself.
            distances = distance_to_geoms(cloud, env.model, env.data, env.object_geom_ids())
            assert distances.min() < VISIBILITY_TOLERANCE
            assert (distances < 2e-3).sum() >= 5

            state = observation["agent_pos"]
            assert state.shape == (3 + action_dim,) and state.dtype == np.float32
            np.testing.assert_allclose(state[:3], env.palm_position(), atol=1e-6)
            np.testing.assert_allclose(state[3:], env.data.qpos[:action_dim], atol=1e-6)
            layouts.append(env.get_physics_state().copy())
            layouts[-1] = (layouts[-1], env.model.body_pos.copy(), env.model.body_quat.copy())

        # Seeds redraw the layout (door frame / nail board / pen goal live in the model).
        (_, pos0, quat0), (_, pos5, quat5) = layouts
        assert np.abs(pos0 - pos5).max() + np.abs(quat0 - quat5).max() > 1e-3

        # Same seed, same layout; physics state round trip; one step stays finite.
        env.reset(seed=0)
        np.testing.assert_allclose(env.model.body_pos, pos0)
        np.testing.assert_allclose(env.model.body_quat, quat0)
        saved = env.get_physics_state()
        observation, reward, terminated, truncated, info = env.step(np.full(action_dim, 5.0, dtype=np.float32))
        assert np.isfinite(observation["pointcloud"]).all() and np.isfinite(reward)
        assert not terminated and not truncated and "final_info" not in info
        env.set_physics_state(saved)
        np.testing.assert_allclose(env.get_physics_state(), saved)
    finally:
        env.close()


def test_episode_length_truncates_and_pixels_option():
    env = AdroitPointCloudEnv("pen", episode_length=2, num_points=64, use_pixels=True)
    try:
        observation, _ = env.reset(seed=0)
        assert observation["pixels"].shape == (84, 84, 3) and observation["pixels"].dtype == np.uint8
        assert observation["pointcloud"].shape == (64, 3)
        for _ in range(2):
            _, _, terminated, truncated, info = env.step(np.zeros(24, dtype=np.float32))
        assert truncated and not terminated
        assert info["final_info"] == {"task": "pen", "is_success": False}
        assert env.render().shape == (256, 256, 3)
    finally:
        env.close()


def test_action_repeat_holds_each_action_for_k_env_steps():
    """``action_repeat=2`` (issue 44, DP3's setting): one step = two env steps of the same action,
    bit for bit; rewards add, success is any of them; ``episode_length`` still counts env steps;
    ``--env.action_repeat=2`` reaches the env through the LeRobot config (fps 50)."""
    from lerobot_geodiff.envs.adroit_pc import check_env_action_repeat

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(3, 28)).astype(np.float32)
    plain = AdroitPointCloudEnv("door", num_points=32, depth_height=16, depth_width=16)
    try:
        plain.reset(seed=3)
        expected_states, expected_rewards = [], []
        for action in actions:
            rewards = [plain.step(action)[1] for _ in range(2)]
            expected_states.append(plain.get_physics_state())
            expected_rewards.append(sum(rewards))
    finally:
        plain.close()

    env = AdroitPointCloudEnv("door", action_repeat=2, episode_length=6, num_points=32, depth_height=16, depth_width=16)
    try:
        assert env._max_episode_steps == 3 and env.episode_env_steps == 6 and env.metadata["render_fps"] == 50
        env.reset(seed=3)
        for t, action in enumerate(actions):
            _, reward, terminated, truncated, _ = env.step(action)
            np.testing.assert_array_equal(env.get_physics_state(), expected_states[t])
            assert reward == pytest.approx(expected_rewards[t], rel=0, abs=1e-12)
        assert truncated and not terminated  # 3 actions x 2 = the 6 env steps of the episode
    finally:
        env.close()
    with pytest.raises(ValueError, match="action_repeat"):
        AdroitPointCloudEnv("door", action_repeat=0)
    with pytest.raises(ValueError, match="episode_length"):
        AdroitPointCloudEnv("door", action_repeat=4, episode_length=3)

    cfg = make_env_config("adroit_pc", task="door", action_repeat=2)
    assert cfg.fps == 50 and cfg.gym_kwargs["action_repeat"] == 2
    assert make_env_config("adroit_pc", task="door").gym_kwargs["action_repeat"] == 1
    with pytest.raises(ValueError, match="divide"):
        make_env_config("adroit_pc", task="door", action_repeat=3)
    vec_env = make_env(cfg, n_envs=1)["door"][0]
    try:
        assert vec_env.call("_max_episode_steps")[0] == 100  # 200 env steps, 2 a step
    finally:
        vec_env.close()
    # A dataset's env meta (no action_repeat key: 1) against the eval env's.
    check_env_action_repeat({"type": "adroit_pc", "task": "door"}, 1)
    check_env_action_repeat({"action_repeat": 2}, 2)
    with pytest.raises(ValueError, match="--env.action_repeat=2"):
        check_env_action_repeat({"action_repeat": 2}, 1)
