"""The ``metaworld_pc`` LeRobot env type: registration, observations, and depth-cloud geometry.

Fast (a few seconds per env): every test builds at most one Meta-World env and closes it.
The object position used here (Meta-World ``obs[4:7]``) is simulator state, test-only.
"""

from __future__ import annotations

import logging
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import mujoco
import numpy as np
import pytest
import torch

import lerobot_geodiff  # noqa: F401  (registers the env type)
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import env_to_policy_features, prepare_canonical_observation, preprocess_observation
from lerobot_geodiff.envs.metaworld_pc import (
    TASK_POLICY_MAPPING,
    MetaworldPointCloudEnv,
    MetaworldPointCloudEnvConfig,
    resolve_task_groups,
)
from lerobot_geodiff.envs.pointcloud import camera_to_world, depth_to_camera_points, farthest_point_sample
from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.geometry import GeometryParams, geometric_feature_vector, obstacle_mask

# The pick-place / push / reach object is a puck of radius 2 cm and half-height 2 cm centred at
# obs[4:7]: no surface point can be closer than 2 cm to the centre. "Within 2 cm" therefore means
# within 2 cm of the puck's surface, i.e. 4 cm of its centre; the measured nearest cloud point is
# 2.0-2.4 cm from the centre, so 3 cm (1 cm of sampling slack beyond the surface) is what we assert.
PUCK_RADIUS = 0.02
VISIBILITY_TOLERANCE = PUCK_RADIUS + 0.01


@pytest.fixture(scope="module")
def pick_place_env():
    env = MetaworldPointCloudEnv("pick-place-v3")
    yield env
    env.close()


def nearest_cloud_distance(cloud: np.ndarray, position: np.ndarray) -> float:
    return float(np.linalg.norm(cloud[:, :3] - position, axis=1).min())


def test_config_registered_and_make_env_preprocess():
    cfg = make_env_config("metaworld_pc", task="pick-place-v3")
    assert isinstance(cfg, MetaworldPointCloudEnvConfig)
    assert cfg.type == "metaworld_pc"
    assert cfg.fps == 80 and cfg.episode_length == 500

    policy_features = env_to_policy_features(cfg)
    assert policy_features["observation.pointcloud"].shape == (512, 3)
    assert policy_features["observation.state"].shape == (4,)
    # LeRobot 0.7's lerobot-eval draws its videos from the observation's RGB frame (env.video).
    assert policy_features["observation.image"].shape == (3, 256, 256)
    assert "observation.image" not in env_to_policy_features(make_env_config("metaworld_pc", video=False))

    envs = make_env(cfg, n_envs=1)
    vec_env = envs["pick-place-v3"][0]
    try:
        assert vec_env.metadata["canonical_observations"]  # LeRobot 0.7's LocalVectorEnv
        observation, info = vec_env.reset(seed=[0])
        batch = prepare_canonical_observation(observation)  # what lerobot-eval's rollout() does
        assert batch["observation.pointcloud"].shape == (1, 512, 3)
        assert batch["observation.pointcloud"].dtype == torch.float32
        assert torch.isfinite(batch["observation.pointcloud"]).all()
        assert batch["observation.state"].shape == (1, 4)
        assert batch["observation.image"].shape == (1, 3, 256, 256) and batch["observation.image"].max() <= 1
        mask = batch["observation.pointcloud_robot_mask"]
        assert mask.shape == (1, 512) and set(mask.unique().tolist()) <= {0.0, 1.0}
        # What lerobot-eval's rollout() asks of the sub-envs.
        assert vec_env.call("task_description")[0] == "Pick and place a puck to a goal"
        assert vec_env.call("_max_episode_steps")[0] == 500
        assert len(vec_env.render()) == 1  # the video frame
        observation, reward, terminated, truncated, info = vec_env.step(np.zeros((1, 4), dtype=np.float32))
        assert "is_success" in info and not info["is_success"][0]
        # The contact metric reaches lerobot-eval's per-episode records.
        assert set(info["metrics"]) == {"contact_steps", "contact_collided", "object_contact_steps", "object_contact_collided"}
        assert prepare_canonical_observation(observation)["observation.pointcloud"].shape == (1, 512, 3)
    finally:
        vec_env.close()


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="pick-place-v3") as excinfo:
        make_env_config("metaworld_pc", task="pick-plaec-v3")
    assert "Unknown Meta-World task" in str(excinfo.value)


def test_task_lists_and_groups_mirror_lerobot():
    groups = resolve_task_groups("pick-place-v3, metaworld-push-v3")
    assert groups == {"pick-place-v3": ["pick-place-v3"], "metaworld-push-v3": ["push-v3"]}
    easy = resolve_task_groups("easy")["easy"]
    assert len(easy) > 1 and all(name.endswith("-v3") for name in easy)
    # Every task has a scripted policy (the dataset generator relies on it).
    assert all(name in TASK_POLICY_MAPPING for name in easy)


def test_reset_seed_fixes_the_layout(pick_place_env):
    pick_place_env.reset(seed=3)
    first = pick_place_env.object_position(), pick_place_env.goal_position()
    pick_place_env.reset(seed=4)
    other = pick_place_env.object_position()
    pick_place_env.reset(seed=3)
    again = pick_place_env.object_position(), pick_place_env.goal_position()
    np.testing.assert_allclose(first[0], again[0])
    np.testing.assert_allclose(first[1], again[1])
    assert np.linalg.norm(first[0] - other) > 1e-3


def test_cloud_shape_bounds_and_table_removed(pick_place_env):
    observation, _ = pick_place_env.reset(seed=0)
    cloud = observation["pointcloud"]
    assert cloud.shape == (512, 3) and cloud.dtype == np.float32
    assert np.isfinite(cloud).all()
    spec = pick_place_env.cloud_spec
    assert abs(pick_place_env.table_height) < 1e-3  # estimated from depth; Meta-World's table top is z = 0
    assert (cloud[:, 2] > pick_place_env.table_height + spec.table_margin).all()
    assert (cloud > np.array(spec.workspace_low)).all() and (cloud < np.array(spec.workspace_high)).all()
    assert observation["agent_pos"].shape == (4,)
    np.testing.assert_allclose(observation["agent_pos"], pick_place_env.raw_observation[:4], atol=1e-6)
    # FPS keeps distinct points when the crop is larger than P.
    assert len(np.unique(cloud, axis=0)) == 512


def test_unprojection_matches_simulator_geometry(pick_place_env):
    """Depth pixels that hit the table land at z = 0, those that hit the puck land on the puck."""
    pick_place_env.reset(seed=1)
    env = pick_place_env.unwrapped_metaworld
    model, data = env.model, env.data
    camera_id = model.camera("corner2").id
    renderer = mujoco.Renderer(model, 128, 128)
    try:
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera=camera_id)
        depth = renderer.render()
        renderer.disable_depth_rendering()
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=camera_id)
        geom_ids = renderer.render()[..., 0].reshape(-1)
    finally:
        renderer.close()
    points = camera_to_world(
        depth_to_camera_points(depth, model.cam_fovy[camera_id]), data.cam_xpos[camera_id], data.cam_xmat[camera_id]
    )
    table_top = [g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body("tablelink").id]
    # Inside the top face's rectangle (x in +-0.7, y in 0.2..1.0), away from the side faces.
    interior = (np.abs(points[:, 0]) < 0.65) & (points[:, 1] > 0.25) & (points[:, 1] < 0.95)
    on_table = np.isin(geom_ids, table_top) & interior & (np.abs(points[:, 2]) < 0.01)
    assert on_table.sum() > 1000
    assert np.abs(points[on_table, 2]).max() < 1e-3

    on_puck = geom_ids == model.geom("objGeom").id
    assert on_puck.sum() > 10
    puck = pick_place_env.object_position()
    radial = np.linalg.norm(points[on_puck, :2] - puck[:2], axis=1)
    assert radial.max() < PUCK_RADIUS + 2e-3
    assert (np.abs(points[on_puck, 2] - puck[2]) < PUCK_RADIUS + 2e-3).all()


@pytest.mark.parametrize("task", ["pick-place-v3", "push-v3", "reach-v3"])
def test_object_visible_at_reset_and_mid_episode(task):
    env = MetaworldPointCloudEnv(task)
    try:
        policy = TASK_POLICY_MAPPING[task]()
        for seed in (0, 7):
            observation, _ = env.reset(seed=seed)
            assert nearest_cloud_distance(observation["pointcloud"], env.object_position()) < VISIBILITY_TOLERANCE
            for _ in range(25):  # the scripted policy is then approaching / holding the object
                observation, *_ = env.step(policy.get_action(env.raw_observation))
            assert nearest_cloud_distance(observation["pointcloud"], env.object_position()) < VISIBILITY_TOLERANCE
    finally:
        env.close()


def test_raised_table_is_estimated_and_cut():
    env = MetaworldPointCloudEnv("sweep-into-v3", num_points=256)
    try:
        observation, _ = env.reset(seed=0)
        # sweep-into's table top (with the hole the puck goes into) is at z = 5 cm.
        assert abs(env.table_height - 0.05) < 2e-3
        dense = env._cloud_renderer.cropped_points(env.unwrapped_metaworld.data)
        # The table plane itself is gone (what is below it, inside the hole, stays), but for the
        # hole's rim: surface points within 2 cm (xy) of a point below the top, which fingers can hit.
        on_top = np.abs(dense[:, 2] - env.table_height) <= 0.005
        below = dense[:, 2] < env.table_height - 0.005
        assert len(dense) < 3000 and below.any() and 0 < on_top.sum() < 200
        gap = np.linalg.norm(dense[on_top, None, :2] - dense[None, below, :2], axis=-1).min(axis=1)
        assert (gap <= env._cloud_renderer.spec.rim_width).all()
        assert nearest_cloud_distance(observation["pointcloud"], env.object_position()) < VISIBILITY_TOLERANCE
    finally:
        env.close()


def test_pick_out_of_hole_shows_the_peg_in_its_hole():
    """The peg sits 3 cm below the raised table's top: the surface cut keeps what is below it."""
    env = MetaworldPointCloudEnv("pick-out-of-hole-v3", num_points=256)
    try:
        observation, _ = env.reset(seed=0)
        assert env.object_position()[2] < env.table_height - 0.02
        assert nearest_cloud_distance(observation["pointcloud"], env.object_position()) < VISIBILITY_TOLERANCE
        # The hole's rim is in the cloud, and the obstacle model (geometry.obstacle_mask, as GeoDiff
        # builds it from this observation) counts it: a finger landing on the raised top is a collision.
        cloud, state = observation["pointcloud"], observation["agent_pos"]
        rim = np.abs(cloud[:, 2] - env.table_height) <= 0.005
        features = geometric_feature_vector(cloud, state[:3], GeometryParams(),
                                            robot_mask=observation["pointcloud_robot_mask"], gripper_opening=state[3]).vector
        obstacles = obstacle_mask(
            torch.as_tensor(cloud)[None], torch.as_tensor(features[:3])[None], torch.as_tensor(features[7:8]),
            target_margin=GeodiffConfig().target_exclusion_margin,
            robot_mask=torch.as_tensor(observation["pointcloud_robot_mask"])[None],
            ee_position=torch.as_tensor(state[:3], dtype=torch.float32)[None],
        )[0].numpy()
        # Only the rim points within the target's reach (its radius + the exclusion margin) are free.
        reach = features[7] + GeodiffConfig().target_exclusion_margin
        beyond = rim & (np.linalg.norm(cloud - features[:3], axis=1) > reach)
        assert beyond.sum() >= 5 and obstacles[beyond].all()
    finally:
        env.close()


def test_episode_length_truncates_and_reports_final_info():
    env = MetaworldPointCloudEnv("reach-v3", episode_length=3, num_points=64)
    try:
        env.reset(seed=0)
        for step in range(3):
            _, _, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        assert truncated and not terminated
        assert info["final_info"] == {"task": "reach-v3", "is_success": False}
        # Actions outside [-1, 1] are clipped, not rejected.
        env.reset(seed=0)
        env.step(np.full(4, 5.0, dtype=np.float32))
    finally:
        env.close()


def test_pixels_and_rgb_points_options():
    cfg = make_env_config("metaworld_pc", task="push-v3", use_pixels=True, pointcloud_rgb=True, num_points=128)
    assert env_to_policy_features(cfg)["observation.image"].shape == (3, 84, 84)
    env = MetaworldPointCloudEnv("push-v3", **cfg.gym_kwargs)
    try:
        observation, _ = env.reset(seed=0)
        assert observation["pixels"].shape == (84, 84, 3) and observation["pixels"].dtype == np.uint8
        cloud = observation["pointcloud"]
        assert cloud.shape == (128, 6)
        assert (cloud[:, 3:] >= 0).all() and (cloud[:, 3:] <= 1).all()
        batch = preprocess_observation({k: v[None] for k, v in observation.items()})
        assert batch["observation.image"].shape == (1, 3, 84, 84)
        assert env.render().shape == (256, 256, 3)
    finally:
        env.close()


def test_empty_crop_falls_back_to_zeros(caplog):
    env = MetaworldPointCloudEnv("reach-v3", workspace_low=(5.0, 5.0, 5.0), workspace_high=(6.0, 6.0, 6.0))
    try:
        with caplog.at_level(logging.WARNING):
            observation, _ = env.reset(seed=0)
        assert np.array_equal(observation["pointcloud"], np.zeros((512, 3), dtype=np.float32))
        assert "empty" in caplog.text
    finally:
        env.close()


def test_farthest_point_sample_pads_by_repetition():
    points = np.arange(12, dtype=np.float64).reshape(4, 3)
    sampled = farthest_point_sample(points, 10)
    assert sampled.shape == (10, 3) and sampled.dtype == np.float32
    np.testing.assert_array_equal(sampled[:4], points)
    np.testing.assert_array_equal(sampled[4:8], points)
    many = np.random.default_rng(0).uniform(size=(1000, 3))
    np.testing.assert_array_equal(farthest_point_sample(many, 50), farthest_point_sample(many, 50))


def test_goal_observable_reports_meta_worlds_goal_and_only_when_asked():
    """--env.goal_observable=true: ``goal`` is Meta-World's fully observable obs[36:39], the task's
    goal (the simulator's _target_pos, read here for the check only), at reset and after steps;
    off by default, and refused by a suite without an unseen goal."""
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv

    env = MetaworldPointCloudEnv("pick-place-v3", num_points=64, goal_observable=True)
    try:
        for seed in (3, 4):
            observation, _ = env.reset(seed=seed)
            assert observation["goal"].dtype == np.float32 and observation["goal"].shape == (3,)
            np.testing.assert_allclose(observation["goal"], env.goal_position(), atol=1e-6)
            observation, *_ = env.step(np.zeros(4, dtype=np.float32))
            np.testing.assert_allclose(observation["goal"], env.goal_position(), atol=1e-6)
        assert env.observation_space["goal"].shape == (3,)
    finally:
        env.close()
    cfg = make_env_config("metaworld_pc", task="pick-place-v3", goal_observable=True)
    assert env_to_policy_features(cfg)["observation.goal"].shape == (3,)
    assert "observation.goal" not in env_to_policy_features(make_env_config("metaworld_pc", task="pick-place-v3"))
    with pytest.raises(ValueError, match="reports no goal position"):
        AdroitPointCloudEnv("door", goal_observable=True)
