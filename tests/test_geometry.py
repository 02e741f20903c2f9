"""Exact tests of clustering (eq. 1), target selection, the feature vector (eq. 2), the point-cloud SDF
(eqs. 10, 17) and the documented fallbacks."""

import dataclasses
import logging

import numpy as np
import pytest
import torch

from lerobot_geodiff import geometry
from lerobot_geodiff.geometry import (
    EMPTY_SDF_DISTANCE,
    FALLBACK_COUNTS,
    GeometryParams,
    PointCloudSDF,
    cluster_point_cloud,
    geometric_feature_dim,
    geometric_feature_vector,
    geometric_features_batch,
    obstacle_mask,
    robot_cluster_flags,
    select_target,
    support_plane_mask,
    split_geometric_features,
)

PARAMS = GeometryParams()
FAR_EE = np.array([0.0, 0.0, 1.0])  # far above everything: no exclusion, no arm contact


def blob(center, half_width=0.01, step=0.005):
    """Symmetric cubic grid of points around `center` (its mean is exactly `center`)."""
    axis = np.arange(-half_width, half_width + 1e-9, step)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(center, dtype=np.float64) + grid


def slab(low, high, step=0.01):
    """Dense box of points (a wall, a shelf board...)."""
    axes = [np.arange(lo, hi + 1e-9, step) for lo, hi in zip(low, high, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


CENTERS = [(0.0, 0.6, 0.02), (0.2, 0.7, 0.03), (-0.15, 0.8, 0.05)]


# ---------------------------------------------------------------- params


def test_params_validation_names_the_field():
    for field, value in [
        ("eps", 0.0),
        ("eps", float("nan")),
        ("min_samples", 0),
        ("min_samples", 2.5),
        ("ee_exclusion_radius", -0.01),
        ("max_clusters", -1),
        ("max_target_radius", 0.0),
    ]:
        with pytest.raises(ValueError, match=field):
            GeometryParams(**{field: value})
    with pytest.raises(dataclasses.FrozenInstanceError):
        PARAMS.eps = 0.1


# ---------------------------------------------------------------- clustering, eq. 1


def test_three_blobs_give_three_centroids_within_1mm():
    points = np.concatenate([blob(c) for c in CENTERS])
    clusters = cluster_point_cloud(points, PARAMS, FAR_EE)
    assert len(clusters) == 3
    found = clusters.centroids[np.argsort(clusters.centroids[:, 0])]
    expected = np.asarray(CENTERS)[np.argsort(np.asarray(CENTERS)[:, 0])]
    assert np.abs(found - expected).max() < 1e-3
    assert clusters.counts.tolist() == [125, 125, 125]
    np.testing.assert_allclose(clusters.radii, np.sqrt(3) * 0.01)
    np.testing.assert_allclose(clusters.extents, 0.01)
    assert (clusters.labels >= 0).all()


def test_noise_is_dropped():
    points = np.concatenate([blob(CENTERS[0]), [[0.5, 0.5, 0.5]]])
    clusters = cluster_point_cloud(points, PARAMS, FAR_EE)
    assert len(clusters) == 1 and clusters.labels[-1] == -1


def test_ee_exclusion_separates_gripper_from_touched_object():
    obj = blob((0.0, 0.6, 0.02))
    gripper = blob((0.0, 0.6, 0.055), half_width=0.01)  # fingers touching the object's top
    points = np.concatenate([obj, gripper])
    ee = np.array([0.0, 0.6, 0.075])
    merged = cluster_point_cloud(points, dataclasses.replace(PARAMS, ee_exclusion_radius=0.0), ee)
    assert len(merged) == 1  # without exclusion: gripper + object are one cluster
    params = dataclasses.replace(PARAMS, ee_exclusion_radius=0.03)
    clusters = cluster_point_cloud(points, params, ee)
    near_ee = np.linalg.norm(points - ee, axis=1) <= 0.03
    assert (clusters.labels[near_ee] == -1).all()
    assert len(clusters) == 1
    # The surviving object points' centroid stays on the object (only its top could be cut).
    assert np.abs(clusters.centroids[0][:2] - obj.mean(0)[:2]).max() < 1e-3
    assert clusters.centroids[0][2] < 0.04


# ---------------------------------------------------------------- target selection


def test_select_target_skips_arm_and_fixtures_and_prefers_nearest():
    ee = np.array([0.0, 0.6, 0.2])
    obj_near = blob((0.05, 0.62, 0.02))
    obj_far = blob((-0.2, 0.85, 0.02))
    wall = slab((-0.1, 0.75, 0.0), (0.1, 0.76, 0.25))  # tall fixture, radius > 8 cm
    arm = slab((-0.01, 0.58, 0.265), (0.01, 0.6, 0.45))  # starts just outside the 6 cm sphere
    points = np.concatenate([obj_near, obj_far, wall, arm])
    clusters = cluster_point_cloud(points, PARAMS, ee)
    assert len(clusters) == 4
    robot = robot_cluster_flags(clusters, ee, PARAMS)
    assert robot.sum() == 1 and clusters.centroids[robot][0, 2] > 0.3
    chosen = select_target(clusters, ee, PARAMS)
    np.testing.assert_allclose(clusters.centroids[chosen], obj_near.mean(0), atol=1e-9)
    # Gripper moved over the far object: the far one wins.
    ee_far = np.array([-0.2, 0.85, 0.15])
    clusters = cluster_point_cloud(points, PARAMS, ee_far)
    np.testing.assert_allclose(clusters.centroids[select_target(clusters, ee_far, PARAMS)], obj_far.mean(0), atol=1e-9)
    # Only fixtures: no target.
    clusters = cluster_point_cloud(np.concatenate([wall, arm]), PARAMS, ee)
    assert select_target(clusters, ee, PARAMS) == -1


def test_held_object_is_target_not_arm():
    # Object lifted in the gripper: touches the exclusion sphere but stays below the hand.
    ee = np.array([0.0, 0.6, 0.15])
    held = blob((0.0, 0.6, 0.08))
    params = dataclasses.replace(PARAMS, ee_exclusion_radius=0.05)
    clusters = cluster_point_cloud(held, params, ee)
    assert len(clusters) == 1 and not robot_cluster_flags(clusters, ee, params)[0]
    assert select_target(clusters, ee, params) == 0


def test_target_region_drops_rim_fragments():
    ee = np.array([0.0, 0.6, 0.2])
    rim_fragment = blob((-0.58, 0.2, 0.05))  # front rim of the Meta-World table: outside the region
    clusters = cluster_point_cloud(rim_fragment, PARAMS, ee)
    assert len(clusters) == 1 and select_target(clusters, ee, PARAMS) == -1
    inside = dataclasses.replace(PARAMS, target_region_low=(-1.0, 0.0, -0.1))
    assert select_target(clusters, ee, inside) == 0
    with pytest.raises(ValueError, match="target_region_low"):
        GeometryParams(target_region_low=(0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="grasp_offset"):
        GeometryParams(grasp_offset=(0.0, 0.0))


def test_feature_vector_layout_round_trips():
    k = 2
    params = dataclasses.replace(PARAMS, max_clusters=k)
    assert geometric_feature_dim(k) == 9 + 5 * k
    points = np.concatenate([blob(c) for c in CENTERS])
    ee = np.array([0.0, 0.55, 0.2])
    features = geometric_feature_vector(points, ee, params)
    vector = features.vector
    assert vector.dtype == np.float32 and vector.shape == (geometric_feature_dim(k),)
    assert not features.fallback and features.warnings == ()
    parts = split_geometric_features(torch.from_numpy(vector), k)
    target = np.asarray(CENTERS[0])  # nearest to the ee
    np.testing.assert_allclose(parts["target"].numpy(), target, atol=1e-6)
    np.testing.assert_allclose(parts["ee_position"].numpy(), ee, atol=1e-6)
    assert parts["distance"].shape == (1,)
    assert parts["distance"].item() == pytest.approx(np.linalg.norm(target - ee), abs=1e-6)
    assert parts["target_radius"].item() == pytest.approx(np.sqrt(3) * 0.01, abs=1e-6)
    assert parts["target_valid"].item() == 1.0
    # Others nearest-to-ee first: CENTERS[1] (dist ~0.27) before CENTERS[2] (~0.33).
    np.testing.assert_allclose(parts["centroids"].numpy(), np.asarray(CENTERS[1:]), atol=1e-6)
    np.testing.assert_allclose(parts["radii"].numpy(), np.sqrt(3) * 0.01, atol=1e-6)
    assert parts["mask"].dtype == torch.bool and parts["mask"].tolist() == [True, True]

    # Padding and batched leading dims.
    params4 = dataclasses.replace(PARAMS, max_clusters=4)
    vector4 = geometric_feature_vector(points, ee, params4).vector
    batch = torch.from_numpy(np.stack([vector4, vector4])).reshape(2, 1, -1)
    parts4 = split_geometric_features(batch, 4)
    assert parts4["centroids"].shape == (2, 1, 4, 3) and parts4["target_valid"].shape == (2, 1)
    assert parts4["mask"][0, 0].tolist() == [True, True, False, False]
    assert parts4["centroids"][0, 0, 2:].abs().max() == 0 and parts4["radii"][0, 0, 2:].abs().max() == 0
    with pytest.raises(ValueError, match="last dim"):
        split_geometric_features(batch, 3)


def test_features_batch_matches_per_sample():
    rng = np.random.default_rng(0)
    clouds = [np.concatenate([blob(c) for c in CENTERS]), blob(CENTERS[1]), rng.uniform(-1, 1, (64, 3))]
    size = max(len(c) for c in clouds)
    padded = np.stack([np.concatenate([c, np.full((size - len(c), 3), np.nan)]) for c in clouds])
    ees = np.array([[0.0, 0.55, 0.2], [0.2, 0.7, 0.3], [0.0, 0.0, 0.0]])
    batch = geometric_features_batch(torch.tensor(padded, dtype=torch.float32), torch.tensor(ees), PARAMS)
    assert batch.shape == (3, geometric_feature_dim(PARAMS.max_clusters)) and batch.dtype == torch.float32
    for b, cloud in enumerate(clouds):
        single = geometric_feature_vector(cloud.astype(np.float32), ees[b], PARAMS).vector
        np.testing.assert_allclose(batch[b].numpy(), single, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        geometric_features_batch(torch.zeros(2, 5, 3), torch.zeros(3, 3), PARAMS)


# ---------------------------------------------------------------- bad inputs


def _assert_fallback(features, expected_target, reason):
    vector = features.vector
    assert np.isfinite(vector).all()
    assert features.fallback and features.target_index == -1
    parts = split_geometric_features(torch.from_numpy(vector), PARAMS.max_clusters)
    np.testing.assert_allclose(parts["target"].numpy(), expected_target, atol=1e-6)
    assert parts["target_valid"].item() == 0.0 and parts["target_radius"].item() == 0.0
    assert not parts["mask"].any()
    assert reason in features.warnings


def test_empty_cloud_falls_back_to_ee(caplog):
    ee = np.array([0.1, 0.6, 0.2])
    before = FALLBACK_COUNTS["empty_cloud"]
    geometry._last_warning_time.clear()
    with caplog.at_level(logging.WARNING, logger="lerobot_geodiff.geometry"):
        for _ in range(3):
            features = geometric_feature_vector(np.zeros((0, 3)), ee, PARAMS)
    _assert_fallback(features, ee, "empty_cloud")
    assert FALLBACK_COUNTS["empty_cloud"] == before + 3
    assert sum("empty_cloud" in r.message for r in caplog.records) == 1  # rate-limited


def test_nan_and_inf_points_are_dropped():
    clean = np.concatenate([blob(c) for c in CENTERS])
    dirty = clean.copy()
    dirty[::7, 1] = np.nan
    dirty[3::11, 2] = np.inf
    dirty[5::13, 0] = -np.inf
    ee = np.array([0.0, 0.55, 0.2])
    features = geometric_feature_vector(dirty, ee, PARAMS)
    expected = geometric_feature_vector(clean[np.isfinite(dirty).all(1)], ee, PARAMS)
    np.testing.assert_array_equal(features.vector, expected.vector)
    assert "non_finite_points" in features.warnings and not features.fallback
    assert (features.clusters.labels[~np.isfinite(dirty).all(1)] == -1).all()


def test_all_non_finite_cloud_falls_back_to_ee():
    ee = np.array([0.1, 0.6, 0.2])
    features = geometric_feature_vector(np.full((512, 3), np.nan), ee, PARAMS)
    _assert_fallback(features, ee, "non_finite_points")


def test_no_cluster_falls_back_to_grasp_point_or_nearest_point():
    ee = np.array([0.0, 0.6, 0.2])
    far_apart = np.array([[0.3, 0.6, 0.2], [0.0, 0.9, 0.0], [-0.4, 0.4, 0.1]])  # 20+ cm apart: noise
    # Nothing at the gripper: the nearest finite point.
    _assert_fallback(geometric_feature_vector(far_apart, ee, PARAMS), far_apart[0], "no_cluster")
    # A point inside the exclusion sphere (gripper visible, object held/touched): grasp point.
    with_gripper = np.concatenate([[[0.0, 0.6, 0.17]], far_apart])
    grasp_point = ee + np.asarray(PARAMS.grasp_offset)
    at_gripper = geometric_feature_vector(with_gripper, ee, PARAMS)
    _assert_fallback(at_gripper, grasp_point, "target_at_gripper")
    assert "no_cluster" in at_gripper.warnings
    # Only fixtures, the fixture-part rule off: clusters exist, none eligible; the others are
    # still reported.
    wall = slab((-0.1, 0.75, 0.0), (0.1, 0.76, 0.25))
    features = geometric_feature_vector(wall, ee, dataclasses.replace(PARAMS, fixture_part_radius=0.0))
    assert features.fallback and "no_target_candidate" in features.warnings
    parts = split_geometric_features(torch.from_numpy(features.vector), PARAMS.max_clusters)
    assert parts["mask"].tolist() == [True, False, False, False]


def test_non_finite_ee_gives_finite_vector():
    features = geometric_feature_vector(blob(CENTERS[0]), np.array([np.nan, 0.0, 0.0]), PARAMS)
    assert np.isfinite(features.vector).all() and "non_finite_ee" in features.warnings


@pytest.mark.parametrize("shape", [(10, 2), (30,), (2, 5, 3)])
def test_wrong_point_shapes_raise(shape):
    with pytest.raises(ValueError, match=str(shape).replace("(", r"\(").replace(")", r"\)")):
        geometric_feature_vector(np.zeros(shape), np.zeros(3), PARAMS)
    with pytest.raises(ValueError, match="points"):
        cluster_point_cloud(np.zeros(shape), PARAMS)


def test_wrong_ee_shape_raises():
    with pytest.raises(ValueError, match=r"ee_position.*\(4,\)"):
        geometric_feature_vector(blob(CENTERS[0]), np.zeros(4), PARAMS)


# ---------------------------------------------------------------- SDF and obstacle mask


def test_batched_masked_sdf_equals_unbatched():
    rng = np.random.default_rng(0)
    points = torch.tensor(rng.uniform(-0.3, 0.3, (3, 40, 3)))
    mask = torch.tensor(rng.uniform(size=(3, 40)) > 0.4)
    mask[2] = False  # fully masked sample: no obstacle
    queries = torch.tensor(rng.uniform(-0.4, 0.4, (3, 5, 16, 3)))  # (B, N, T, 3)
    batched = PointCloudSDF(points, radius=0.02, mask=mask)(queries)
    assert batched.shape == (3, 5, 16)
    for b in range(2):
        single = PointCloudSDF(points[b][mask[b]], radius=0.02)(queries[b])
        torch.testing.assert_close(batched[b], single)
        exact = torch.cdist(queries[b].reshape(-1, 3), points[b][mask[b]]).min(-1).values.reshape(5, 16) - 0.02
        torch.testing.assert_close(batched[b], exact)
    assert (batched[2] == EMPTY_SDF_DISTANCE).all()


def test_empty_sdf_is_large_with_zero_gradient():
    query = torch.zeros(4, 3, requires_grad=True)
    values = PointCloudSDF(torch.zeros(0, 3), radius=0.01)(query)
    assert (values == EMPTY_SDF_DISTANCE).all()
    values.sum().backward()
    assert query.grad.abs().max() == 0


def test_sdf_ignores_nan_points_and_gradient_is_unit_normal():
    points = torch.tensor([[0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0]])
    sdf = PointCloudSDF(points, radius=0.05)
    query = torch.tensor([[0.03, 0.04, 0.0]], requires_grad=True)
    value = sdf(query)
    assert value.item() == pytest.approx(0.0, abs=1e-7)
    value.sum().backward()
    torch.testing.assert_close(query.grad[0], torch.tensor([0.6, 0.8, 0.0]))


def test_soft_min_sdf_bounds():
    rng = np.random.default_rng(1)
    points = torch.tensor(rng.uniform(-0.2, 0.2, (50, 3)))
    queries = torch.tensor(rng.uniform(-0.3, 0.3, (20, 3)))
    exact = PointCloudSDF(points, radius=0.01)(queries)
    tau = 0.002
    soft = PointCloudSDF(points, radius=0.01, smoothing=tau)(queries)
    assert (soft <= exact + 1e-12).all() and (exact - soft <= tau * np.log(50) + 1e-12).all()


def test_sdf_floor_half_space_and_shape_errors():
    sdf = PointCloudSDF(torch.zeros(0, 3), radius=0.01, floor_z=0.0)
    assert sdf(torch.tensor([0.0, 0.0, -0.02])).item() == pytest.approx(-0.02)
    with pytest.raises(ValueError, match=r"\(M, 3\) or \(B, M, 3\)"):
        PointCloudSDF(torch.zeros(5, 2), radius=0.01)
    with pytest.raises(ValueError, match="mask"):
        PointCloudSDF(torch.zeros(2, 5, 3), radius=0.01, mask=torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="B=2"):
        PointCloudSDF(torch.zeros(2, 5, 3), radius=0.01)(torch.zeros(3, 4, 3))


def test_obstacle_mask_removes_robot_target_and_non_finite():
    target = torch.tensor([[0.0, 0.6, 0.02]])
    ee = torch.tensor([[0.0, 0.6, 0.2]])
    points = torch.tensor(
        [
            [
                [0.0, 0.6, 0.03],  # in target
                [0.0, 0.6, 0.17],  # gripper (on the robot)
                [0.2, 0.6, 0.02],  # obstacle
                [float("nan"), 0.0, 0.0],  # invalid
                [0.0, 0.6, 0.065],  # just outside target radius + margin (0.02 + 0.02)
                [0.0, 0.6, 0.45],  # the arm, 25 cm above the hand (on the robot)
                [0.03, 0.6, 0.16],  # a wall 3 cm beside the fingers (not the robot)
            ]
        ]
    )
    radius = torch.tensor([0.02])
    robot = torch.tensor([[0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]])
    mask = obstacle_mask(points, target, radius, target_margin=0.02, robot_mask=robot)
    assert mask.tolist() == [[False, False, True, False, True, False, True]]
    # Without the env's robot mask: the documented fallback is a ball about the end-effector,
    # which keeps the arm as an obstacle.
    fallback = obstacle_mask(points, target, radius, target_margin=0.02, ee_position=ee, ee_radius=0.035)
    assert fallback.tolist() == [[False, False, True, False, True, True, True]]
    with pytest.raises(ValueError, match="target_radius"):
        obstacle_mask(points, target, torch.tensor([[0.02]]), target_margin=0.02)
    with pytest.raises(ValueError, match="robot_mask"):
        obstacle_mask(points, target, radius, target_margin=0.02, robot_mask=robot[:, :3])


def test_the_floor_a_target_rests_on_is_not_an_obstacle_a_wall_beside_it_is():
    """A puck in a hole (pick-out-of-hole): the hole's floor 5 cm beside it, under the open claws,
    is its support, free; a wall point above that level, a floor point beyond the gripper's reach
    and the robot's own lower fingertip stay what they were. A target level with the lowest points
    has no support below it."""
    target, radius = torch.tensor([[0.0, 0.75, 0.03]]), torch.tensor([0.02])
    points = torch.tensor([[
        [0.0, 0.80, 0.0],  # the floor under the left claw (5 cm)
        [0.03, 0.72, 0.003],  # the floor, 3 mm up (within the tolerance)
        [0.0, 0.80, 0.03],  # a wall beside the fingers, 3 cm above the floor
        [0.0, 0.87, 0.0],  # the floor 12 cm away: beyond target radius + margin + reach (0.10)
        [0.0, 0.70, -0.01],  # a fingertip, lower still, on the robot
    ]])
    robot = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0]])
    mask = obstacle_mask(points, target, radius, target_margin=0.02, robot_mask=robot)
    assert mask.tolist() == [[False, False, True, True, False]]
    off = obstacle_mask(points, target, radius, target_margin=0.02, robot_mask=robot, support_reach=0.0)
    assert off.tolist() == [[True, True, True, True, False]]
    level = obstacle_mask(points, torch.tensor([[0.0, 0.75, 0.005]]), torch.zeros(1), target_margin=0.0,
                          robot_mask=robot)
    assert level.tolist() == [[True, True, True, True, False]]  # 5 mm above the floor: no drop to it
    held = obstacle_mask(points, torch.tensor([[0.0, 0.75, 0.08]]), torch.zeros(1), target_margin=0.02,
                         robot_mask=robot)
    assert held.tolist() == [[True, True, True, True, False]]  # 8 cm above the floor: not resting on it
    # The evaluator's criterion on a grasp whose claw tips reach the floor: no collision.
    from lerobot_geodiff.evaluation import CollisionCriterion

    puck = np.array([[0.0, 0.75, 0.03], [0.01, 0.75, 0.025], [-0.01, 0.75, 0.025], [0.0, 0.76, 0.025]])
    floor = np.array([[0.0, 0.75 + side * 0.056, 0.0] for side in (-1, 1)])  # under each claw, 3 mm off it
    cloud, hand = np.concatenate([puck, floor]), np.array([[0.0, 0.75, 0.06], [0.0, 0.75, 0.046]])
    field = CollisionCriterion().obstacle_field(cloud, hand[0], np.zeros(len(cloud)), 1.0)
    assert field["target_valid"] and np.linalg.norm(field["target"] - puck.mean(0)) < 0.005
    assert not field["obstacle_mask"].any()
    assert not CollisionCriterion().check(cloud, hand[0], hand, np.zeros(len(cloud)), 1.0)[0]
    wall = np.concatenate([cloud, [[0.0, 0.812, 0.06]]])  # a wall point 9 mm beside the claw, above the floor
    assert CollisionCriterion().check(wall, hand[0], hand, np.zeros(len(wall)), 1.0)[0]


def test_an_object_held_at_the_grasp_point_is_not_an_obstacle():
    """Two non-robot points between closed fingertips form no cluster, so the target is the grasp
    point (rule "held": target_valid = 0, radius 0). They are the held object, not an obstacle;
    a wall 6 cm beside them (within hold_distance of the claws' axis) still is: the residue is
    nearer the axis. Without it the wall would be the closed claws' fixture part. The evaluator's
    criterion, given the same gripper opening, agrees: a hand that stays put does not collide,
    one that moves 5.5 cm toward the wall does."""
    from lerobot_geodiff.evaluation import CollisionCriterion

    params = GeometryParams()
    ee = np.array([0.0, 0.6, 0.3])
    grasp = ee + np.asarray(params.grasp_offset)
    robot = ee + np.array([[dx, 0.0, dz] for dx in (-0.02, 0.0, 0.02) for dz in (-0.03, 0.0, 0.05)])
    held = grasp + np.array([[0.006, 0.0, 0.0], [-0.006, 0.004, -0.005]])
    grid = np.linspace(-0.09, 0.09, 7)  # an 18 cm wall: not compact, 6 cm from the claws' axis
    wall = grasp + np.array([[0.06, dy, dz] for dy in grid for dz in grid])
    cloud = torch.from_numpy(np.concatenate([robot, held, wall]).astype(np.float32))[None]
    robot_mask = torch.cat([torch.ones(len(robot)), torch.zeros(len(held) + len(wall))])[None]
    features = geometry.geometric_feature_vector(
        cloud[0].numpy(), ee, params, robot_mask=robot_mask[0].numpy(), gripper_opening=0.3
    )
    parts = geometry.split_geometric_features(torch.from_numpy(features.vector)[None], params.max_clusters)
    assert float(parts["target_valid"][0]) == 0.0 and float(parts["target_radius"][0]) == 0.0
    np.testing.assert_allclose(parts["target"][0].numpy(), grasp, atol=1e-6)
    bare = np.concatenate([robot, wall])
    bare_mask = np.r_[np.ones(len(robot)), np.zeros(len(wall))]
    unheld = geometry.geometric_feature_vector(bare, ee, params, robot_mask=bare_mask, gripper_opening=0.3)
    assert not unheld.fallback and abs(unheld.vector[0] - grasp[0] - 0.06) < 1e-6  # the wall's part
    mask = obstacle_mask(cloud, parts["target"], parts["target_radius"], target_margin=0.02, robot_mask=robot_mask)
    assert mask[0].tolist() == [False] * (len(robot) + len(held)) + [True] * len(wall)

    criterion = CollisionCriterion(geometry_params=params)
    field = criterion.obstacle_field(cloud[0].numpy(), ee, robot_mask[0].numpy(), gripper_opening=0.3)
    np.testing.assert_array_equal(field["obstacle_mask"], mask[0].numpy())
    staying = np.repeat(ee[None], 8, axis=0)
    assert criterion.check(cloud[0].numpy(), ee, staying, robot_mask[0].numpy(), 0.3)[0] is False
    toward = ee + np.linspace(0.0, 0.055, 8)[:, None] * np.array([1.0, 0.0, 0.0])
    assert criterion.check(cloud[0].numpy(), ee, toward, robot_mask[0].numpy(), 0.3)[0] is True


# ---------------------------------------------------------------- target rule: parts, planes, mask, held


def _box_with_handle():
    """A 20 cm box (a fixture) with a 2 cm thick bar protruding 12 cm towards -y (the handle)."""
    box = slab((-0.1, 0.8, 0.0), (0.1, 1.0, 0.2), step=0.02)
    handle = slab((-0.01, 0.68, 0.05), (0.01, 0.8, 0.07), step=0.01)
    return np.concatenate([box, handle]), np.array([0.0, 0.68 + 0.06, 0.06])  # handle centre of its 4 cm tip


def test_a_handle_on_its_box_is_the_target_part_of_the_fixture():
    cloud, _ = _box_with_handle()
    ee = np.array([0.0, 0.55, 0.105])  # grasp point (0, 0.55, 0.06): 13 cm in front of the handle tip
    features = geometric_feature_vector(cloud, ee, PARAMS)
    parts = split_geometric_features(torch.from_numpy(features.vector), PARAMS.max_clusters)
    assert not features.fallback and features.target_index == -1  # a part, not a whole cluster
    # The part: the handle points within 4 cm of its tip (0, 0.68, 0.06), y in [0.68, 0.72]
    # (the box's centroid is at y = 0.9).
    target = parts["target"].numpy()
    np.testing.assert_allclose(target[[0, 2]], [0.0, 0.06], atol=1e-6)
    assert 0.685 < target[1] < 0.715
    assert float(parts["target_radius"]) <= PARAMS.fixture_part_radius + 1e-6
    # Without the rule the box-and-handle is one large cluster: no target.
    off = geometric_feature_vector(cloud, ee, dataclasses.replace(PARAMS, fixture_part_radius=0.0))
    assert off.fallback


def test_an_object_on_a_bin_floor_is_found_once_the_floor_is_removed():
    floor = slab((-0.2, 0.6, 0.01), (0.0, 0.8, 0.01), step=0.015)  # 14 x 14 points, z = 1 cm
    puck = np.array([[-0.1, 0.7, 0.02], [-0.09, 0.7, 0.03], [-0.1, 0.71, 0.03], [-0.11, 0.7, 0.03], [-0.1, 0.69, 0.04]])
    cloud = np.concatenate([floor, puck])
    ee = np.array([0.0, 0.6, 0.25])
    features = geometric_feature_vector(cloud, ee, PARAMS)
    assert not features.fallback
    np.testing.assert_allclose(features.vector[:3], puck.mean(axis=0), atol=1e-9)
    assert (features.clusters.labels[: len(floor)] == -1).all()
    # A plane higher than support_plane_max_z (a shelf board) stays: the puck merges into it, and
    # the board's pieces off its faces (rule 4) give it back, from the merged cluster.
    kept = geometric_feature_vector(cloud, ee, dataclasses.replace(PARAMS, support_plane_max_z=0.0))
    assert kept.target_index == -1 and len(kept.clusters) == 1 and not kept.fallback
    np.testing.assert_allclose(kept.vector[:3], puck.mean(axis=0), atol=1e-9)


def _bin_with_cube(cube_center):
    """A 20 x 20 cm bin as a 512-point sampled cloud shows it once its floor is removed
    (``support_plane_mask``): walls of 20 scattered points up to their rim, a ring of 40 points at
    z = 6 cm; and a 3 cm cube of 8 corner points + centre 3.5 cm from a wall: DBSCAN (eps 5 cm)
    merges them into one fixture."""
    rng = np.random.default_rng(0)
    sides = [((-0.2, 0.6), (-0.2, 0.8)), ((0.0, 0.6), (0.0, 0.8)), ((-0.2, 0.6), (0.0, 0.6)), ((-0.2, 0.8), (0.0, 0.8))]
    walls = [np.column_stack([rng.uniform(lo, hi, (20, 2)), rng.uniform(0.015, 0.05, 20)]) for lo, hi in sides]
    rims = [np.column_stack([rng.uniform(lo, hi, (10, 2)), np.full(10, 0.06)]) for lo, hi in sides]
    corners = np.array([[x, y, z] for x in (-0.015, 0.015) for y in (-0.015, 0.015) for z in (-0.015, 0.015)])
    cube = np.asarray(cube_center) + np.concatenate([corners, np.zeros((1, 3))])
    return np.concatenate([*walls, *rims, cube]), cube


def test_fixture_faces_are_the_walls_not_the_cube():
    cloud, cube = _bin_with_cube((-0.15, 0.7, 0.035))
    bin_points = cloud[: len(cloud) - len(cube)]
    faces = geometry.fixture_face_mask(cloud, PARAMS.eps)
    # Every cube point stays; the faces take most of the walls (a few points where a wall is too
    # sparse to be a plane remain, as scattered pieces).
    assert not faces[len(bin_points):].any() and faces[: len(bin_points)].mean() > 0.8
    assert faces[np.isclose(cloud[:, 2], 0.06)].all()  # the rim's ring
    # A cloud smaller than a face removes nothing.
    assert not geometry.fixture_face_mask(cube, PARAMS.eps).any()


def test_a_cube_merged_with_its_bin_is_the_target_piece():
    cloud, cube = _bin_with_cube((-0.15, 0.7, 0.035))
    ee = np.array([-0.05, 0.7, 0.25])
    params = PARAMS
    clusters = cluster_point_cloud(cloud, params, ee)
    assert len(clusters) == 1 and clusters.radii[0] > PARAMS.max_target_radius  # one merged fixture
    choice = geometry.choose_target(cloud, clusters, ee, params, robot_masked=True, gripper_opening=1.0)
    assert choice.kind == "piece" and choice.valid and choice.cluster_index == 0
    np.testing.assert_allclose(choice.position, cube.mean(axis=0), atol=1e-12)
    # Outside the walls' horizontal extent (a handle in front of its box) the piece does not
    # count: the fixture's part nearest the grasp point is the target (rule 5).
    outside = np.concatenate([cloud[: len(cloud) - len(cube)], cube + np.array([0.0, -0.135, 0.0])])
    clusters = cluster_point_cloud(outside, params, ee)
    choice = geometry.choose_target(outside, clusters, ee, params, robot_masked=True, gripper_opening=1.0)
    assert choice.kind == "part"


def test_separate_objects_at_one_height_are_not_a_plane():
    blobs = [blob((x, 0.7, 0.02)) for x in (-0.15, 0.0, 0.15)]  # 30 cm apart in x, each 2 cm wide
    cloud = np.concatenate(blobs)
    assert not support_plane_mask(cloud, 0.03, PARAMS.eps).any()
    floor = slab((-0.2, 0.6, 0.0), (0.0, 0.8, 0.0), step=0.02)
    removed = support_plane_mask(np.concatenate([floor, cloud]), 0.03, PARAMS.eps)
    assert removed[: len(floor)].all()


def test_robot_mask_replaces_the_exclusion_sphere():
    ee = np.array([0.0, 0.6, 0.1])
    fingers = slab((-0.01, 0.58, 0.02), (0.01, 0.62, 0.09), step=0.01)  # the gripper, down to the object
    cube = blob((0.0, 0.6, 0.0), half_width=0.01)  # touching the fingertips
    far = blob((0.3, 0.8, 0.02))
    cloud = np.concatenate([fingers, cube, far])
    mask = np.zeros(len(cloud))
    mask[: len(fingers)] = 1
    features = geometric_feature_vector(cloud, ee, dataclasses.replace(PARAMS, ee_exclusion_radius=0.0), robot_mask=mask)
    np.testing.assert_allclose(features.vector[:3], [0.0, 0.6, 0.0], atol=1e-9)
    assert (features.clusters.labels[: len(fingers)] == -1).all()
    # Without the mask and with no exclusion, fingers and cube are one cluster.
    merged = geometric_feature_vector(cloud, ee, dataclasses.replace(PARAMS, ee_exclusion_radius=0.0))
    assert not np.allclose(merged.vector[:3], [0.0, 0.6, 0.0], atol=0.01)
    with pytest.raises(ValueError, match="robot_mask"):
        geometric_feature_vector(cloud, ee, PARAMS, robot_mask=mask[:-1])


def test_a_closed_gripper_targets_its_grasp_point_or_the_handle_it_holds():
    wall = slab((-0.1, 0.85, 0.0), (0.1, 0.86, 0.25))
    ee = np.array([0.0, 0.6, 0.2])
    grasp_point = ee + np.asarray(PARAMS.grasp_offset)
    opened = geometric_feature_vector(wall, ee, PARAMS, gripper_opening=1.0)
    assert not opened.fallback and opened.vector[1] > 0.84  # the wall's nearest part
    held = geometric_feature_vector(wall, ee, PARAMS, gripper_opening=0.4)
    assert held.fallback and "target_at_gripper" in held.warnings
    np.testing.assert_allclose(held.vector[:3], grasp_point, atol=1e-6)
    # A compact object in view still wins over the held rule.
    cube = blob((0.2, 0.7, 0.02))
    with_cube = geometric_feature_vector(np.concatenate([wall, cube]), ee, PARAMS, gripper_opening=0.4)
    np.testing.assert_allclose(with_cube.vector[:3], [0.2, 0.7, 0.02], atol=1e-9)
    # Holding the handle: the part within hold_distance of the grasp point.
    cloud, _ = _box_with_handle()
    ee_at_handle = np.array([0.0, 0.66, 0.105])
    no_robot = np.zeros(len(cloud))  # a mask instead of the exclusion sphere, which would cut the handle
    grasped = geometric_feature_vector(cloud, ee_at_handle, PARAMS, robot_mask=no_robot, gripper_opening=0.3)
    assert not grasped.fallback and 0.685 < grasped.vector[1] < 0.715


def test_a_closed_gripper_pulling_a_handle_ahead_of_its_claws_targets_the_handle():
    """handle-pull's expert lifts the handle with the front of its closed claws (3.6-5.2 cm off
    their axis, p10-p90; the policy's up to 6.6 cm): here the handle is at hand height 5.8 cm ahead
    of them, 6.3 cm from the grasp point (beyond hold_distance, 6 cm) but 5.8 cm from the claws'
    axis (hand to grasp point), and a compact object lies 15 cm away. Rule 2's 5 cm misses it."""
    cloud, _ = _box_with_handle()
    distractor = blob((0.15, 0.6, 0.02))
    cloud = np.concatenate([cloud, distractor])
    ee = np.array([0.0, 0.622, 0.07])
    grasp_point = ee + np.asarray(PARAMS.grasp_offset)
    handle_tip = cloud[np.linalg.norm(cloud - [0.0, 0.68, 0.05], axis=1) < 1e-9]
    assert np.linalg.norm(handle_tip - grasp_point, axis=1).min() > PARAMS.hold_distance
    no_robot = np.zeros(len(cloud))
    closed = geometric_feature_vector(cloud, ee, PARAMS, robot_mask=no_robot, gripper_opening=0.3)
    assert not closed.fallback and closed.target_index == -1  # a part of the box-and-handle, not the object
    assert 0.68 <= closed.vector[1] < 0.715 and abs(closed.vector[2] - 0.06) < 0.011
    rule2 = dataclasses.replace(PARAMS, hold_distance=0.05)
    missed = geometric_feature_vector(cloud, ee, rule2, robot_mask=no_robot, gripper_opening=0.3)
    np.testing.assert_allclose(missed.vector[:3], distractor.mean(axis=0), atol=1e-9)
    # The handle's points are the target's, not obstacles; the box behind it stays one.
    parts = split_geometric_features(torch.from_numpy(closed.vector)[None], PARAMS.max_clusters)
    mask = obstacle_mask(torch.from_numpy(cloud)[None], parts["target"], parts["target_radius"], target_margin=0.005,
                         robot_mask=torch.from_numpy(no_robot)[None], ee_position=torch.from_numpy(ee)[None])[0].numpy()
    tip = np.linalg.norm(cloud - [0.0, 0.68, 0.06], axis=1) <= 0.021
    assert tip.sum() >= 9 and not mask[tip].any() and mask[cloud[:, 1] >= 0.8].all()
    # Open, the compact object wins (reaching for it); closed with the object between the claws, it wins too.
    opened = geometric_feature_vector(cloud, ee, PARAMS, robot_mask=no_robot, gripper_opening=1.0)
    np.testing.assert_allclose(opened.vector[:3], distractor.mean(axis=0), atol=1e-9)
    in_claws = blob(tuple(grasp_point))
    holding = geometric_feature_vector(np.concatenate([cloud, in_claws]), ee, PARAMS,
                                       robot_mask=np.zeros(len(cloud) + len(in_claws)), gripper_opening=0.3)
    np.testing.assert_allclose(holding.vector[:3], in_claws.mean(axis=0), atol=1e-9)
    # An object between the claws that is no target candidate (here outside the target region)
    # still holds the fixture off: the held rule's grasp point, not the handle.
    low_region = dataclasses.replace(PARAMS, target_region_high=(0.65, 0.95, 0.01))
    lifted = geometric_feature_vector(np.concatenate([cloud, in_claws]), ee, low_region,
                                      robot_mask=np.zeros(len(cloud) + len(in_claws)), gripper_opening=0.3)
    np.testing.assert_allclose(lifted.vector[:3], grasp_point, atol=1e-6)


def test_batch_passes_mask_and_gripper_per_item():
    wall = slab((-0.1, 0.85, 0.0), (0.1, 0.86, 0.25))
    ee = np.array([0.0, 0.6, 0.2])
    points = torch.from_numpy(np.stack([wall, wall]))
    mask = torch.zeros(2, len(wall))
    mask[1, :] = 1.0  # everything is the robot in the second item
    out = geometric_features_batch(
        points, torch.from_numpy(np.stack([ee, ee])), PARAMS, robot_mask=mask, gripper_opening=torch.tensor([0.4, 1.0])
    )
    np.testing.assert_allclose(out[0].numpy(), geometric_feature_vector(wall, ee, PARAMS, robot_mask=mask[0].numpy(), gripper_opening=0.4).vector)
    np.testing.assert_allclose(out[1].numpy(), geometric_feature_vector(wall, ee, PARAMS, robot_mask=mask[1].numpy(), gripper_opening=1.0).vector)
    assert out[0, 8] == 0.0 and out[1, 8] == 0.0
