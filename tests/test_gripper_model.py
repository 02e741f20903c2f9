"""The whole-gripper collision body (gripper_model), the held object's exclusion and the phase goal."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_geodiff import geometry, gripper_model
from lerobot_geodiff.geometry import GeometryParams, PointCloudSDF, obstacle_mask, phase_goal


def test_constants_are_the_installed_sawyer_mjcf():
    metaworld = pytest.importorskip("metaworld")
    from lerobot_geodiff.patches import apply_metaworld_patches

    apply_metaworld_patches()
    benchmark = metaworld.MT1("pick-place-v3", seed=42)
    env = benchmark.train_classes["pick-place-v3"]()
    derived = gripper_model.boxes_from_model(env.model)
    assert set(derived) == set(gripper_model.SAWYER_GRIPPER_BOXES)
    for name, (centre, half) in gripper_model.SAWYER_GRIPPER_BOXES.items():
        np.testing.assert_allclose(derived[name][0], centre, atol=1e-4)
        np.testing.assert_allclose(derived[name][1], half, atol=1e-4)
    env.close()


def test_opening_follows_the_gripper_channel():
    commands = torch.tensor([[1.0, 1.0, 3.0, -1.0, 0.0, -0.5]])
    expected = [[0.95, 0.90, 0.85, 0.90, 0.90, 0.925]]  # +1 closes by 0.05 a step, clipped to [-1, 1]
    torch.testing.assert_close(gripper_model.opening_from_commands(commands, start=1.0), torch.tensor(expected))
    # Without a start: the steady state of the first command; never below CLOSED_OPENING nor above 1.
    closing = gripper_model.opening_from_commands(torch.ones(1, 3))
    torch.testing.assert_close(closing, torch.full((1, 3), gripper_model.CLOSED_OPENING))
    opening = gripper_model.opening_from_commands(-torch.ones(1, 3))
    torch.testing.assert_close(opening, torch.ones(1, 3))


def test_boxes_move_with_the_hand_and_the_fingers_close_along_y():
    hand = torch.tensor([[0.1, 0.6, 0.2]])
    centres, halves = gripper_model.gripper_boxes(hand, torch.tensor([0.4]))
    names = list(gripper_model.SAWYER_GRIPPER_BOXES)
    right, left, base = names.index("rightclaw"), names.index("leftclaw"), names.index("right_hand")
    torch.testing.assert_close(centres[0, right], torch.tensor([0.1, 0.6 - 0.05 + 0.05 * 0.6, 0.2]))
    torch.testing.assert_close(centres[0, left], torch.tensor([0.1, 0.6 + 0.05 - 0.05 * 0.6, 0.2]))
    torch.testing.assert_close(centres[0, base], hand[0] + torch.tensor(gripper_model.SAWYER_GRIPPER_BOXES["right_hand"][0]))
    torch.testing.assert_close(halves[0, right], torch.tensor([0.015, 0.003, 0.045]))


def test_box_distance_is_the_exact_point_box_distance_minus_the_radius():
    # One box at the origin, half sizes (0.01, 0.02, 0.03); points beside a face, off a corner, inside.
    centres = torch.zeros(3, 1, 3)
    halves = torch.tensor([[[0.01, 0.02, 0.03]]]).expand(3, 1, 3)
    for point, expected in (([0.05, 0.0, 0.0], 0.04), ([0.04, 0.06, 0.0], 0.05), ([0.0, 0.0, 0.02], -0.01)):
        sdf = PointCloudSDF(torch.tensor([point]), radius=0.005)
        assert sdf.box_distance(centres[:1], halves[:1]).item() == pytest.approx(expected - 0.005, abs=1e-7)
    # Batched: (B, N, T, K, 3) boxes -> (B, N, T); gradient pushes the box away from the point.
    sdf = PointCloudSDF(torch.tensor([[[0.05, 0.0, 0.0]]]), radius=0.0)
    boxes = torch.zeros(1, 2, 3, 1, 3, requires_grad=True)
    values = sdf.box_distance(boxes, torch.tensor([0.01, 0.02, 0.03]))
    assert values.shape == (1, 2, 3)
    values.sum().backward()
    torch.testing.assert_close(boxes.grad[0, 0, 0, 0], torch.tensor([-1.0, 0.0, 0.0]))


def _held_puck_scene():
    """A closed gripper holding a puck: its 2 visible rim points 2-3.5 cm from the grasp point (the
    rest masked with the pads; too few for a DBSCAN cluster, so the target is the held rule's grasp
    point, radius 0), and a 20 x 10 cm wall 3 cm beside the closed fingers' outer faces."""
    params = GeometryParams()
    ee = np.array([0.0, 0.6, 0.2])
    grasp = ee + np.asarray(params.grasp_offset)
    # On the side away from the wall: > 5 cm (DBSCAN's eps) from it, so they stay noise, not wall.
    rim = grasp + np.array([[0.0195, 0.0, -0.005], [-0.03, -0.015, -0.01]])
    opening = 0.4  # claws 4 cm apart: their outer faces at +-(0.02 + 0.003)
    outer = 0.05 * opening + 0.003
    grid = np.linspace(-0.1, 0.1, 11)
    # Beside the claws (z <= 0; the gripper base above z = 3.2 cm is 5.4 cm wide, wider than them).
    wall = ee + np.array([[dx, outer + 0.03, dz] for dx in grid for dz in np.linspace(-0.1, 0.0, 6)])
    robot = ee + np.array([[0.0, 0.0, 0.03], [0.0, 0.02, -0.02], [0.0, -0.02, -0.02]])
    cloud = np.concatenate([robot, rim, wall]).astype(np.float32)
    mask = np.r_[np.ones(len(robot)), np.zeros(len(rim) + len(wall))].astype(np.float32)
    return params, ee, grasp, cloud, mask, len(robot), len(rim), opening, outer


def test_the_held_puck_is_free_and_a_wall_beside_the_fingers_collides():
    params, ee, grasp, cloud, mask, n_robot, n_rim, opening, outer = _held_puck_scene()
    distances = np.linalg.norm(cloud[n_robot : n_robot + n_rim] - grasp, axis=1)
    assert distances.min() >= 0.02 and distances.max() <= 0.035 + 1e-6
    features = geometry.geometric_feature_vector(cloud, ee, params, robot_mask=mask, gripper_opening=opening)
    parts = geometry.split_geometric_features(torch.from_numpy(features.vector)[None], params.max_clusters)
    # The held rule: the grasp point, radius 0, so the old 2 cm exclusion left all 4 rim points.
    np.testing.assert_allclose(parts["target"][0].numpy(), grasp, atol=1e-6)
    points = torch.from_numpy(cloud)[None]
    robot = torch.from_numpy(mask)[None]
    old = obstacle_mask(points, parts["target"], parts["target_radius"], target_margin=0.02, robot_mask=robot)
    assert old[0, n_robot : n_robot + n_rim].all()  # what the ball radius alone would do: no ee given
    ee_t = torch.from_numpy(ee).float()[None]
    new = obstacle_mask(points, parts["target"], parts["target_radius"], target_margin=0.02, robot_mask=robot,
                        ee_position=ee_t)
    assert new[0].tolist() == [False] * (n_robot + n_rim) + [True] * (len(cloud) - n_robot - n_rim)
    # The whole-gripper body: holding still is clear (3 cm - 1 cm radius), moving 2.5 cm toward the wall
    # collides, while the hand and grasp points alone stay 1.8 cm clear (no collision at 5 mm).
    sdf = PointCloudSDF(points, radius=0.01, mask=new)
    still = ee_t.expand(1, 4, 3).clone()
    openings = torch.full((1, 4), opening)
    clearance = sdf.box_distance(*gripper_model.gripper_boxes(still, openings))
    assert clearance.min().item() == pytest.approx(0.02, abs=1e-4)
    toward = still + torch.tensor([0.0, 0.025, 0.0]) * torch.linspace(0, 1, 4)[:, None]
    assert sdf.box_distance(*gripper_model.gripper_boxes(toward, openings)).min().item() < 0.005
    offset = torch.tensor(params.grasp_offset)
    assert torch.minimum(sdf(toward), sdf(toward + offset)).min().item() == pytest.approx(0.018, abs=1e-4)


def test_the_evaluators_criterion_frees_the_held_puck_too():
    from lerobot_geodiff.evaluation import CollisionCriterion

    params, ee, grasp, cloud, mask, n_robot, n_rim, opening, _ = _held_puck_scene()
    field = CollisionCriterion(geometry_params=params).obstacle_field(cloud, ee, mask, gripper_opening=opening)
    assert not field["obstacle_mask"][: n_robot + n_rim].any() and field["obstacle_mask"][n_robot + n_rim :].all()


def test_a_fixture_in_reach_of_a_touched_target_stays_an_obstacle_past_the_gap():
    grasp = torch.tensor([[0.0, 0.6, 0.155]])
    ee = grasp - torch.tensor(GeometryParams().grasp_offset)
    # Object points at 1, 2.5, 3.9 cm (each < 1.5 cm beyond the last), a fixture point at 6 cm.
    points = grasp[:, None] + torch.tensor([[[0.01, 0, 0], [0.025, 0, 0], [0.039, 0, 0], [0.06, 0, 0]]])
    target = grasp + torch.tensor([[0.02, 0.0, 0.0]])
    mask = obstacle_mask(points, target, torch.zeros(1), target_margin=0.0, ee_position=ee)
    assert mask.tolist() == [[False, False, False, True]]
    # A target 3.5 cm from the grasp point is not in the hand: only its own ball is free.
    far = grasp + torch.tensor([[0.035, 0.0, 0.0]])
    mask = obstacle_mask(points, far, torch.zeros(1), target_margin=0.005, ee_position=ee)
    assert mask.tolist() == [[True, True, False, True]]


def test_phase_goal_never_pulls_toward_the_object_in_the_hand():
    grasp = torch.tensor([[0.0, 0.6, 0.1], [0.0, 0.6, 0.1], [0.0, 0.6, 0.1], [0.0, 0.6, 0.1]])
    target = grasp + torch.tensor([[0.2, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0]])
    valid = torch.tensor([1.0, 1.0, 0.0, 0.0])
    goal, active = phase_goal(target, valid, grasp)
    assert active.tolist() == [True, False, False, False]  # reach; touched; held; fallback point
    torch.testing.assert_close(goal, target)
    place = torch.tensor([[9.0, 9.0, 9.0], [0.3, 0.8, 0.2], [float("nan")] * 3, [0.3, 0.8, 0.2]])
    goal, active = phase_goal(target, valid, grasp, place)
    # A given goal serves the in-hand rows only (a NaN row: none); reaching keeps c_target.
    assert active.tolist() == [True, True, False, False]
    torch.testing.assert_close(goal[:2], torch.stack([target[0], place[1]]))
    with pytest.raises(ValueError, match="given_goal"):
        phase_goal(target, valid, grasp, place[:2])


def test_the_self_filter_shell_is_thinner_than_the_collision_shell():
    """The env's self-filter hides points within SELF_FILTER_MARGIN of a robot geom; the gripper
    body flags points within sdf_point_radius + collision_margin of its boxes. An obstacle between
    the two shells is seen and flagged; the blind shell is the thinner one."""
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.envs.robot_body import SELF_FILTER_MARGIN

    cfg = GeodiffConfig()
    assert SELF_FILTER_MARGIN < cfg.sdf_point_radius + cfg.collision_margin


def test_box_distance_keeps_only_points_that_can_hold_the_minimum_and_stays_exact(monkeypatch):
    """The pruned box distance (64 nearest points to each box set's centre, where provably exact)
    equals the distance over all points, values and gradients, on clouds of 512 points; a body
    whose minimum could lie beyond the 64 (points spread evenly around it) falls back to all."""
    from lerobot_geodiff import geometry

    kept = []
    original = geometry.PointCloudSDF._nearest_to_boxes

    def spy(self, *args):
        out = original(self, *args)
        kept.append(out[0].shape[-2])
        return out

    monkeypatch.setattr(geometry.PointCloudSDF, "_nearest_to_boxes", spy)
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(3, 512, 3, generator=generator) * 2 - 1  # a 2 m cube, the hands inside it
    mask = torch.rand(3, 512, generator=generator) > 0.3
    sdf = geometry.PointCloudSDF(points, radius=0.01, mask=mask)
    hand = (torch.rand(3, 7, 3, generator=generator) - 0.5).requires_grad_(True)
    pruned = sdf.box_distance(*gripper_model.gripper_boxes(hand))
    (grad_pruned,) = torch.autograd.grad(pruned.sum(), hand)
    assert kept == [64]  # pruned, and proven exact for every box set
    monkeypatch.setattr(geometry, "BOX_DISTANCE_POINTS", 10**6)
    full = sdf.box_distance(*gripper_model.gripper_boxes(hand))
    (grad_full,) = torch.autograd.grad(full.sum(), hand)
    assert kept == [64, 512]
    assert torch.equal(pruned, full) and torch.equal(grad_pruned, grad_full)
    monkeypatch.setattr(geometry, "BOX_DISTANCE_POINTS", 64)
    # 600 points on a sphere 1 m around a 1 m box: no 64 nearest can be proven enough.
    ring = torch.nn.functional.normalize(torch.randn(600, 3, generator=generator), dim=-1)
    big = geometry.PointCloudSDF(ring[None], radius=0.0).box_distance(torch.zeros(1, 1, 1, 3), torch.ones(1, 1, 1, 3))
    assert kept[-1] == 600 and torch.isfinite(big).all()
