"""Shared fixtures: offline, headless, small synthetic inputs."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.geometry import geometric_feature_dim

NUM_POINTS = 64
MAX_CLUSTERS = 4


def synthetic_scene(rng: np.random.Generator, num_points: int = NUM_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """A Meta-World-like cloud: one small object on the table and one wall-like obstacle (m)."""
    obj_center = np.array([rng.uniform(-0.1, 0.1), rng.uniform(0.6, 0.7), 0.02])
    obj = obj_center + rng.normal(scale=0.006, size=(num_points // 2, 3))
    wall = np.stack(
        [
            rng.uniform(-0.05, 0.05, num_points - num_points // 2) + 0.2,
            rng.uniform(0.55, 0.75, num_points - num_points // 2),
            rng.uniform(0.0, 0.15, num_points - num_points // 2),
        ],
        axis=1,
    )
    return np.concatenate([obj, wall]).astype(np.float32), obj_center.astype(np.float32)


def make_config(**overrides) -> GeodiffConfig:
    """A tiny GeoDiff config with input/output features set, as make_policy would."""
    kwargs = dict(
        pointcloud_num_points=NUM_POINTS,
        down_dims=(16, 32),
        horizon=8,
        n_action_steps=4,
        drop_n_last_frames=3,
        pointcloud_encoder_dims=(16, 32),
        pointcloud_feature_dim=16,
        diffusion_step_embed_dim=16,
        sigma_s=0.005,
        d_max=0.6,
        device="cpu",
    )
    kwargs.update(overrides)
    cfg = GeodiffConfig(**kwargs)
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (NUM_POINTS, 3)),
        "observation.geometry": PolicyFeature(FeatureType.STATE, (geometric_feature_dim(MAX_CLUSTERS),)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    return cfg


def make_stats() -> dict[str, dict[str, torch.Tensor]]:
    return {
        "observation.state": {"min": torch.tensor([-0.5, 0.4, 0.0, -1.0]), "max": torch.tensor([0.5, 1.0, 0.5, 1.0])},
        "observation.pointcloud": {
            "min": torch.tensor([-0.5, 0.4, 0.0]).expand(NUM_POINTS, 3),
            "max": torch.tensor([0.5, 1.0, 0.5]).expand(NUM_POINTS, 3),
        },
        "action": {"min": -torch.ones(4), "max": torch.ones(4)},
    }


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
