"""The env cloud's fast path (static depth kept, crop-window unprojection) against the reference path.

Tolerance: the same cropped points in the same order to 1e-9 m each (in practice bit for bit: the
two-pass depth minimum is the one-pass depth, and the kept pixels are unprojected with the same
arithmetic), hence the same farthest-point sample (to 1e-6 m, float32) and the same robot mask.
Checked on frames from two layouts per task, the second after a reset that moves static geometry
(Meta-World's shelf, Adroit's door frame), so a stale static depth would fail.

Both paths run on the env's own renderer (``fast`` toggled), so no second GL context is opened.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest

from lerobot_geodiff.envs.pointcloud import off_table_mask, ray_box_depth_interval, surface_cut_mask

POINT_TOLERANCE = 1e-9  # m, per cropped point
CLOUD_TOLERANCE = 1e-6  # m, per sampled (float32) point


def both_paths(env):
    """(reference, fast) cropped points, sampled clouds and robot masks of the current state."""
    renderer, data = env._cloud_renderer, env.data
    out = []
    for fast in (False, True):
        renderer.fast = fast
        cropped = renderer.cropped_points(data)
        cloud = renderer(data)
        out.append((cropped, cloud, env.robot_point_mask(cloud)))
    return out


def assert_same(env):
    (ref_cropped, ref_cloud, ref_mask), (cropped, cloud, mask) = both_paths(env)
    assert len(ref_cropped) > 100 and cropped.shape == ref_cropped.shape
    assert np.abs(cropped - ref_cropped).max() <= POINT_TOLERANCE
    assert np.abs(cloud - ref_cloud).max() <= CLOUD_TOLERANCE
    assert np.array_equal(mask, ref_mask)


def run_layouts(env, action_dim: int, moved_static: bool):
    rng = np.random.default_rng(0)
    poses = []
    for seed in (0, 1):
        env.reset(seed=seed)
        static = env._cloud_renderer._static_geoms
        poses.append(env.data.geom_xpos[static].copy())
        assert_same(env)
        for _ in range(3):
            env.step(rng.uniform(-1, 1, action_dim).astype(np.float32))
        assert_same(env)
    # The second layout moved static geometry, so the kept static depth had to be rendered again.
    assert (np.abs(poses[0] - poses[1]).max() > 1e-3) == moved_static


@pytest.mark.parametrize(
    "task, moved_static, kwargs",
    [
        ("pick-place-v3", False, {}),
        ("pick-place-v3", False, {"pointcloud_rgb": True}),  # (N, 6): colours of the kept pixels
        ("shelf-place-v3", True, {}),
        ("sweep-into-v3", False, {}),  # raised table (estimated at 5 cm)
    ],
)
def test_metaworld_fast_cloud_equals_reference(task, moved_static, kwargs):
    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv

    env = MetaworldPointCloudEnv(task, **kwargs)
    try:
        run_layouts(env, 4, moved_static)
    finally:
        env.close()


def test_adroit_fast_cloud_equals_reference():
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv

    env = AdroitPointCloudEnv("door")
    try:
        run_layouts(env, env.action_dim, moved_static=True)
    finally:
        env.close()


def test_ray_box_depth_interval_and_table_cut():
    low, high = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0])
    origin = np.array([0.0, 0.0, 5.0])
    directions = np.array([[0.0, 0.0, -1.0], [0.5, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t_in, t_out = ray_box_depth_interval(directions, origin, low, high)
    # Straight down: z from 2 to 0 -> t in (3, 5). Slanted: leaves through x = 1 at t = 2 < 3 (never
    # inside). Sideways at z = 5 and straight up: never inside.
    assert np.allclose([t_in[0], t_out[0]], [3.0, 5.0])
    assert (t_in[1:] >= t_out[1:]).all()
    # The table cut removes the surface band only: above and below it stay (the inside of a hole).
    z = np.array([0.03, 0.0455, 0.05, 0.0545, 0.06])
    points = np.column_stack([np.zeros_like(z), np.zeros_like(z), z])
    assert off_table_mask(points, 0.05, 0.005).tolist() == [True, False, False, False, True]


def test_surface_cut_keeps_the_rim_of_a_hole_only():
    """A 20 x 20 cm table top at z = 5 cm (1 cm grid) with a 6 x 6 cm hole whose floor is at 2 cm:
    the surface points within 2 cm (xy) of a floor point stay, every other surface point is cut."""
    grid = np.arange(-0.10, 0.1001, 0.01)
    xy = np.array([(x, y) for x in grid for y in grid])
    in_hole = (np.abs(xy) < 0.0301).all(axis=1)
    z = np.where(in_hole, 0.02, 0.05)
    height = z - 0.05
    kept = surface_cut_mask(height, xy, margin=0.005, rim_width=0.02)
    assert kept[in_hole].all()  # below the surface: kept, as by off_table_mask
    gap = np.linalg.norm(xy[~in_hole][:, None] - xy[in_hole][None], axis=-1).min(axis=1)
    assert (kept[~in_hole] == (gap <= 0.02)).all()
    assert 0 < kept[~in_hole].sum() < (~in_hole).sum() // 2  # a ring, not the table
    # No rim width, or no hole at all: exactly the plain surface cut.
    points = np.column_stack([xy, z])
    assert (surface_cut_mask(height, xy, 0.005, 0.0) == off_table_mask(points, 0.05, 0.005)).all()
    assert not surface_cut_mask(np.zeros(len(xy)), xy, 0.005, 0.02).any()
