"""The ``metaworld_pc`` obstacle option (issue 45): placement per layout, in the cloud, its own
contact column, and nothing changed without it.

Fast (a few seconds per env). The obstacle's pose and the contacts are simulator state, read
here as the evaluation reads them (never a policy input).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import draccus
import numpy as np
import pytest

import lerobot_geodiff  # noqa: F401  (registers the env type)
from lerobot.envs.factory import make_env_config
from lerobot_geodiff.envs.metaworld_pc import (
    OBSTACLE_BODY,
    OBSTACLE_PARKED,
    MetaworldPointCloudEnv,
    MetaworldPointCloudEnvConfig,
    obstacle_layout,
)
from lerobot_geodiff.evaluation import _count_contact, evaluation_env, summarize

SEED = 100_003
OLD_METRICS = {"contact_steps", "contact_collided", "object_contact_steps", "object_contact_collided"}


@pytest.fixture(scope="module")
def post_env():
    env = MetaworldPointCloudEnv("pick-place-v3", obstacle="post", table_z=0.0)
    yield env
    env.close()


def _inside_obstacle(env: MetaworldPointCloudEnv, points: np.ndarray, margin: float = 0.005) -> np.ndarray:
    """(P,) bool: points within ``margin`` of the obstacle box (its pose from obstacle_pose())."""
    pose = env.obstacle_pose()
    rel = points[:, :3] - pose["centre"]
    local = np.stack([rel @ pose["along"], rel @ pose["across"], rel[:, 2]], axis=1)
    return (np.abs(local) <= pose["half_size"] + margin).all(axis=1)


def _drive(env: MetaworldPointCloudEnv, target: np.ndarray, steps: int) -> list[dict]:
    infos = []
    for _ in range(steps):
        hand = env.raw_observation[:3]
        action = np.r_[np.clip(10.0 * (target - hand), -1.0, 1.0), -1.0]
        infos.append(env.simulate_step(action)[4])
    return infos


def test_placed_per_layout_seed(post_env):
    post_env.simulate_reset(SEED)
    first = post_env.obstacle_pose()
    post_env.simulate_reset(SEED + 1)
    other = post_env.obstacle_pose()
    post_env.simulate_reset(SEED)
    again = post_env.obstacle_pose()
    np.testing.assert_array_equal(first["centre"], again["centre"])
    np.testing.assert_array_equal(first["along"], again["along"])
    assert np.linalg.norm(first["centre"] - other["centre"]) > 0.005
    # On the object -> goal segment (its midpoint, in xy), standing on the table.
    obj, goal = post_env.object_position(), post_env.goal_position()
    np.testing.assert_allclose(first["centre"][:2], (obj[:2] + goal[:2]) / 2, atol=1e-9)
    assert first["centre"][2] == pytest.approx(first["half_size"][2])
    # The simulator's box is where obstacle_pose() says.
    geom = post_env.model.geom(OBSTACLE_BODY).id
    np.testing.assert_allclose(post_env.data.geom_xpos[geom], first["centre"], atol=1e-9)
    np.testing.assert_allclose(post_env.model.geom_size[geom], first["half_size"])


def test_in_the_cloud_and_not_the_robots(post_env):
    observation, _ = post_env.reset(seed=SEED)
    cloud, mask = observation["pointcloud"], observation["pointcloud_robot_mask"]
    on_obstacle = _inside_obstacle(post_env, cloud)
    assert on_obstacle.sum() >= 10
    assert not mask[on_obstacle].any()


def test_without_the_option_nothing_changes(post_env):
    plain = MetaworldPointCloudEnv("pick-place-v3", table_z=0.0)
    try:
        observation, _ = plain.reset(seed=SEED)
        assert plain.obstacle_pose() is None
        assert mujoco_body_id(plain, OBSTACLE_BODY) < 0
        # The obstacle env's model is Meta-World's plus one body and one geom, appended last.
        assert (post_env.model.nbody, post_env.model.ngeom) == (plain.model.nbody + 1, plain.model.ngeom + 1)
        assert mujoco_body_id(post_env, OBSTACLE_BODY) == plain.model.nbody
        info = plain.simulate_step(np.zeros(4))[4]
        assert "obstacle_collision" not in info and set(info["metrics"]) == OLD_METRICS
        plain.reset(seed=SEED)
        post_env.reset(seed=SEED)
        # Meta-World's reset is untouched (the obstacle waits below the table during it) ...
        np.testing.assert_array_equal(post_env.data.qpos, plain.data.qpos)
        np.testing.assert_array_equal(post_env.raw_observation, plain.raw_observation)
        # ... and the obstacle only adds its own points: moved away, the clouds are the same.
        post_env._place_obstacle(np.asarray(OBSTACLE_PARKED))
        np.testing.assert_array_equal(post_env.point_cloud(), observation["pointcloud"])
    finally:
        plain.close()


def mujoco_body_id(env: MetaworldPointCloudEnv, name: str) -> int:
    import mujoco

    return mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, name)


def test_unknown_kind_and_size_without_kind_are_refused():
    with pytest.raises(ValueError, match="Unknown obstacle kind 'wall'.*post, bar"):
        MetaworldPointCloudEnv("pick-place-v3", obstacle="wall")
    with pytest.raises(ValueError, match="Unknown obstacle kind"):
        make_env_config("metaworld_pc", obstacle="wall")
    with pytest.raises(ValueError, match="needs"):
        make_env_config("metaworld_pc", obstacle_size=(0.01, 0.01, 0.1))
    with pytest.raises(ValueError, match="half_size"):
        obstacle_layout("pick-place-v3", "post", (0.01, -0.02, 0.1))


def test_config_options_reach_the_env():
    cfg = draccus.parse(config_class=MetaworldPointCloudEnvConfig,
                        args=["--obstacle=bar", "--obstacle_size=[0.01,0.1,0.02]"])
    assert cfg.gym_kwargs["obstacle"] == "bar" and tuple(cfg.gym_kwargs["obstacle_size"]) == (0.01, 0.1, 0.02)
    assert make_env_config("metaworld_pc").gym_kwargs["obstacle"] is None


def test_contacts_counted_in_their_own_column(post_env):
    # Not counted: the hand waits at its start.
    post_env.simulate_reset(SEED)
    infos = _drive(post_env, post_env.raw_observation[:3].copy(), 10)
    assert not any(info["obstacle_collision"] for info in infos)
    assert infos[-1]["metrics"]["obstacle_contact_collided"] == 0.0
    # Counted: the hand driven into the post, at half its height.
    post_env.simulate_reset(SEED)
    centre = post_env.obstacle_pose()["centre"]
    infos = _drive(post_env, np.array([centre[0], centre[1], 0.12]), 40)
    hits = [info for info in infos if info["obstacle_collision"]]
    assert hits, "the hand pressed into the post without a contact"
    assert all(info["robot_collision"] for info in hits)  # an obstacle hit is a robot contact too
    bodies = {pair for info in hits for pair in info["obstacle_collision_bodies"].split(";")}
    assert all(pair.endswith(f">{OBSTACLE_BODY}") for pair in bodies)
    metrics = infos[-1]["metrics"]
    assert metrics["obstacle_contact_collided"] == 1.0 and metrics["obstacle_contact_steps"] == len(hits)
    assert set(metrics) == OLD_METRICS | {"obstacle_contact_steps", "obstacle_contact_collided"}
    # A new episode starts from zero.
    post_env.simulate_reset(SEED)
    assert _drive(post_env, post_env.raw_observation[:3].copy(), 1)[0]["metrics"]["obstacle_contact_steps"] == 0.0


def test_lerobot_eval_records_the_column():
    """LeRobot 0.7's make_env (lerobot-eval's envs): the obstacle's metrics reach ``info["metrics"]``,
    which lerobot-eval keeps per episode in eval_info.json."""
    from lerobot.envs.factory import make_env

    cfg = make_env_config("metaworld_pc", obstacle="post", table_z=0.0, video=False)
    vec_env = make_env(cfg, n_envs=1)["pick-place-v3"][0]
    try:
        vec_env.reset(seed=[SEED])
        info = vec_env.step(np.zeros((1, 4), dtype=np.float32))[4]
        assert set(info["metrics"]) == OLD_METRICS | {"obstacle_contact_steps", "obstacle_contact_collided"}
        assert info["metrics"]["obstacle_contact_collided"][0] == 0.0
    finally:
        vec_env.close()


def test_evaluation_reads_the_column():
    """The evaluation's vector env keeps the obstacle's info; its counter and summary columns."""
    from collections import Counter

    env = evaluation_env(make_env_config("metaworld_pc", obstacle="post", table_z=0.0))
    try:
        env.reset(seed=[SEED])
        _, _, _, _, info = env.step(np.zeros((1, 4), dtype=np.float32))
        bodies = Counter()
        assert "obstacle_collision" in info and _count_contact(info, "obstacle_collision", bodies) == 0
    finally:
        env.close()
    info = {"obstacle_collision": np.array([True]), "obstacle_collision_bodies": np.array([f"rightpad>{OBSTACLE_BODY}"])}
    assert _count_contact(info, "obstacle_collision", bodies) == 1 and bodies == {f"rightpad>{OBSTACLE_BODY}": 1}
    episodes = [{"success": True, "collided": False, "steps": 5, "obstacle_contact_collided": True,
                 "obstacle_contact_bodies": {f"rightpad>{OBSTACLE_BODY}": 2}},
                {"success": False, "collided": False, "steps": 5, "obstacle_contact_collided": False}]
    summary = summarize(episodes)
    assert summary["obstacle_contact_collision_rate"] == 0.5
    assert summary["obstacle_contact_bodies"] == {f"rightpad>{OBSTACLE_BODY}": 2}
    # Episodes of an env without an obstacle leave it empty, never 0.
    assert summarize([{"success": True, "collided": False, "steps": 5}])["obstacle_contact_collision_rate"] is None


# ---- distractors (training data): rendered, never touched, placed at random near the path ------


def test_a_ghost_distractor_is_rendered_never_touched_and_drawn_per_seed():
    env = MetaworldPointCloudEnv("pick-place-v3", obstacle="post", obstacle_ghost=True,
                                 obstacle_placement="random", table_z=0.0)
    try:
        poses = {}
        for seed in (SEED, SEED + 1, SEED):
            observation, _ = env.reset(seed=seed)
            pose = env.obstacle_pose()
            assert pose["ghost"]
            if seed in poses:  # the same seed: the same draw
                np.testing.assert_array_equal(poses[seed]["centre"], pose["centre"])
                np.testing.assert_array_equal(poses[seed]["along"], pose["along"])
            poses[seed] = pose
            assert _inside_obstacle(env, observation["pointcloud"]).sum() >= 10  # in the cloud
        assert np.linalg.norm(poses[SEED]["centre"] - poses[SEED + 1]["centre"]) > 0.005
        # Not the path's midpoint: moved along the segment and sideways, and turned.
        obj, goal = env.object_position(), env.goal_position()
        env.reset(seed=SEED)
        assert np.linalg.norm(env.obstacle_pose()["centre"][:2] - (obj[:2] + goal[:2]) / 2) > 1e-3
        # Driven through the ghost post: no contact of any kind.
        centre = env.obstacle_pose()["centre"]
        infos = _drive(env, np.array([centre[0], centre[1], 0.12]), 40)
        assert np.linalg.norm(env.raw_observation[:2] - centre[:2]) < 0.02  # the hand went in
        assert not any(info["obstacle_collision"] for info in infos)
    finally:
        env.close()


def test_a_distractor_present_with_probability_zero_stays_out_of_the_cloud():
    env = MetaworldPointCloudEnv("pick-place-v3", obstacle="bar", obstacle_ghost=True, obstacle_prob=0.0, table_z=0.0)
    plain = MetaworldPointCloudEnv("pick-place-v3", table_z=0.0)
    try:
        observation, _ = env.reset(seed=SEED)
        assert env.obstacle_pose() is None
        np.testing.assert_array_equal(observation["pointcloud"], plain.reset(seed=SEED)[0]["pointcloud"])
    finally:
        env.close(), plain.close()
    with pytest.raises(ValueError, match="need an obstacle kind"):
        MetaworldPointCloudEnv("pick-place-v3", obstacle_ghost=True)
    with pytest.raises(ValueError, match="obstacle_placement"):
        MetaworldPointCloudEnv("pick-place-v3", obstacle="bar", obstacle_placement="anywhere")
    with pytest.raises(ValueError, match="obstacle_prob"):
        MetaworldPointCloudEnv("pick-place-v3", obstacle="bar", obstacle_prob=1.5)
