"""Distractor boxes in training clouds (cloud_augmentation, GeodiffConfig.augment_distractor_prob)."""

from __future__ import annotations

import math

import pytest
import torch

from lerobot_geodiff import cloud_augmentation as aug
from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
from tests.conftest import make_config, make_stats
from tests.test_policy import _batch


def _local(points, centre, yaw):
    rel = points - centre
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], -1)


def test_box_points_lie_on_the_surface_and_cover_every_face():
    torch.manual_seed(0)
    centre, half, yaw = torch.tensor([[0.1, 0.6, 0.2]]), torch.tensor([[0.15, 0.02, 0.05]]), 0.7
    points = aug.box_surface_points(centre, half, torch.tensor([yaw]), 4000)[0]
    local = _local(points, centre[0], yaw)
    assert (local.abs() <= half[0] + 1e-6).all()
    on_face = (local.abs() - half[0]).abs() < 1e-6  # (n, 3): which face coordinate is at +-half
    assert (on_face.sum(-1) >= 1).all()
    # Faces by area: the two 0.30 x 0.10 faces normal to y hold 0.03 / (0.03 + 0.004 + 0.012) of the points.
    share = on_face[:, 1].float().mean().item()
    assert share == pytest.approx(0.03 / 0.046, abs=0.03)
    assert set(torch.sign(local[on_face[:, 0], 0]).tolist()) == {-1.0, 1.0}


def test_boxes_take_only_free_points_and_leave_the_input_alone():
    torch.manual_seed(1)
    b, s, p = 64, 2, 200
    clouds = torch.rand(b, s, p, 3) * torch.tensor([0.6, 0.4, 0.3]) + torch.tensor([-0.3, 0.4, 0.0])
    target = torch.tensor([0.2, 0.7, 0.02]).expand(b, 3)
    clouds[:, :, :20] = target[:, None, None] + 0.01 * torch.randn(b, s, 20, 3)  # the target's points
    robot = torch.zeros(b, p)
    robot[:, 20:60] = 1
    ee, goal = torch.tensor([-0.2, 0.5, 0.2]).expand(b, 3), torch.tensor([0.0, 0.8, 0.2]).expand(b, 3)
    before = clouds.clone()
    out = aug.insert_distractor_boxes(clouds, ee, goal, target, 1.0, robot)
    assert torch.equal(clouds, before)
    changed = (out != clouds).any(-1)  # (B, S, P)
    assert not changed[..., :60].any()  # never the target's or the robot's points
    counts = changed[:, -1].sum(-1)
    drawn = counts > 0
    assert drawn.float().mean() > 0.5  # prob 1: a box unless it would hold the target
    assert ((counts[drawn] >= aug.POINTS_RANGE[0]) & (counts[drawn] <= aug.POINTS_RANGE[1])).all()
    assert torch.equal(changed[:, 0], changed[:, 1])  # the same points in both observation steps
    assert torch.equal(aug.insert_distractor_boxes(clouds, ee, goal, target, 0.0, robot), clouds)


def test_no_box_holds_the_target():
    torch.manual_seed(2)
    b = 256
    clouds = torch.rand(b, 1, 100, 3)
    ee = torch.zeros(b, 3)
    target = torch.zeros(b, 3) + 0.05  # the way's start is next to the target: many boxes would hold it
    out = aug.insert_distractor_boxes(clouds, ee, target, target, 1.0)
    assert (out != clouds).any(-1).any(-1).float().mean() < 0.5


def test_training_encodes_the_boxed_clouds_and_the_physics_reads_the_recorded_ones(rng, monkeypatch):
    policy = GeodiffPolicy(make_config(augment_distractor_prob=1.0), dataset_stats=make_stats())
    model = policy.diffusion
    batch = _batch(policy.config, rng)
    seen = {}
    encode, scene_physics = model.pointcloud_encoder.encode, model.scene_physics
    monkeypatch.setattr(model.pointcloud_encoder, "encode", lambda c: (seen.setdefault("encoded", c), encode(c))[1])
    monkeypatch.setattr(model, "scene_physics", lambda b: (seen.setdefault("physics", b["observation.pointcloud"]), scene_physics(b))[1])
    model.train()
    torch.manual_seed(0)
    model.compute_loss(batch)
    recorded = model.normalize_positions(batch["observation.pointcloud"][:, -policy.config.pointcloud_obs_steps:])
    assert not torch.equal(seen["encoded"], recorded)
    assert torch.equal(seen["physics"], batch["observation.pointcloud"])
    model.eval()
    assert model.distractor_view(batch) is batch


@pytest.mark.parametrize("kwargs, match", [(dict(augment_distractor_prob=1.5), "augment_distractor_prob"),
                                           (dict(augment_distractor_prob=0.5, use_pointcloud=False, use_clusters=False),
                                            "use_pointcloud")])
def test_augmentation_settings_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_config(**kwargs)


def test_clutter_boxes_are_thin_or_small_and_take_the_envs_point_density():
    torch.manual_seed(3)
    b = 2000
    half = aug._clutter_half_extents(b, torch.zeros(1))
    longest, thinnest = half.amax(-1), half.amin(-1)
    bars = longest > aug.BLOCK_RANGE[1]
    assert (thinnest <= max(aug.THIN_RANGE[1], aug.BLOCK_RANGE[1])).all() and (longest <= aug.LONG_RANGE[1]).all()
    assert 0.4 < bars.float().mean() < 0.67  # 2/3 bars or posts, some of them shorter than a block's top
    # The 30 x 2 x 2 cm bar on pick-place's path: 0.0188 m^2 without its bottom face -> 30 points.
    bar = torch.tensor([[0.01, 0.15, 0.01]])
    assert aug.face_areas(bar, bottom=False).sum().item() == pytest.approx(0.0188)
    assert round(aug.CLUTTER_DENSITY * 0.0188) == 30
    # No point on the bottom face (z = -0.01) without it; about a third of them there with it.
    on_bottom = [((aug.box_surface_points(torch.zeros(1, 3), bar, torch.zeros(1), 600, bottom=flag)[0][:, 2] + 0.01).abs()
                  < 1e-7).float().mean().item() for flag in (False, True)]
    assert on_bottom[0] == 0.0 and on_bottom[1] == pytest.approx(0.006 / 0.0248, abs=0.06)


def test_clutter_kind_runs_through_training(rng):
    policy = GeodiffPolicy(make_config(augment_distractor_prob=1.0, augment_distractor_kind="clutter"),
                           dataset_stats=make_stats())
    policy.diffusion.train()
    batch = _batch(policy.config, rng)
    assert not torch.equal(policy.diffusion.distractor_view(batch)["observation.pointcloud"], batch["observation.pointcloud"])
    with pytest.raises(ValueError, match="augment_distractor_kind"):
        make_config(augment_distractor_kind="spheres")
