#!/usr/bin/env python
"""Regenerate the pinned-action regression checkpoint (``tests/test_regression_checkpoint.py``).

A tiny GeoDiff policy (CPU, seed 0, random weights; no training) is saved with its processors to
``tests/artifacts/regression_checkpoint/``, together with a fixed observation batch and the actions
the policy selects for it under a fixed seed (``expected.pt``). The test reloads the checkpoint and
requires the same actions (1e-5): a refactor that changes what a saved GeoDiff policy does fails
it. Rerun this script only for an intended change of the outputs, and say why in the commit::

    PYTHONPATH=. python tests/artifacts/make_regression_checkpoint.py
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import torch

from lerobot.configs import FeatureType, PolicyFeature

ARTIFACT_DIR = Path(__file__).resolve().parent / "regression_checkpoint"
NUM_POINTS = 32
SEED = 0


def make_policy_and_processors():
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.geometry import geometric_feature_dim
    from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
    from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

    cfg = GeodiffConfig(
        pointcloud_num_points=NUM_POINTS, down_dims=(8, 16), horizon=8, n_action_steps=4, drop_n_last_frames=3,
        pointcloud_encoder_dims=(8, 16), pointcloud_feature_dim=8, diffusion_step_embed_dim=8,
        task_embedding_buckets=64, task_embedding_dim=4, num_inference_steps=4, sigma_s=0.005, d_max=0.6,
        device="cpu",
        # The defaults the artifact was made with (the recipe of issue 25 changed them since).
        prediction_type="epsilon", scheduler_warmup_steps=500, pointcloud_obs_steps=1,
    )
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (NUM_POINTS, 3)),
        "observation.geometry": PolicyFeature(FeatureType.STATE, (geometric_feature_dim(cfg.max_clusters),)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    stats = {
        "observation.state": {"min": torch.tensor([-0.5, 0.4, 0.0, -1.0]), "max": torch.tensor([0.5, 1.0, 0.5, 1.0])},
        "observation.pointcloud": {"min": torch.tensor([-0.5, 0.4, 0.0]).expand(NUM_POINTS, 3).clone(),
                                   "max": torch.tensor([0.5, 1.0, 0.5]).expand(NUM_POINTS, 3).clone()},
        "action": {"min": torch.tensor([-1.0, -0.8, -1.0, -1.0]), "max": torch.tensor([1.0, 0.9, 0.6, 1.0])},
    }
    torch.manual_seed(SEED)
    policy = GeodiffPolicy(cfg, dataset_stats=stats)
    pre, post = make_geodiff_pre_post_processors(cfg, stats)
    return policy, pre, post


def fixed_observations() -> list[dict]:
    """Three env steps of a batch of 2: an object blob and a wall, the end-effector approaching."""
    rng = np.random.default_rng(SEED)
    obj = np.array([0.05, 0.65, 0.02]) + rng.normal(scale=0.006, size=(NUM_POINTS // 2, 3))
    wall = np.stack([rng.uniform(0.15, 0.25, NUM_POINTS // 2), rng.uniform(0.55, 0.75, NUM_POINTS // 2),
                     rng.uniform(0.0, 0.15, NUM_POINTS // 2)], axis=1)
    cloud = torch.tensor(np.concatenate([obj, wall]), dtype=torch.float32)
    mask = torch.zeros(NUM_POINTS)
    steps = []
    for t in range(3):
        ee = torch.tensor([[0.0, 0.6, 0.2 - 0.02 * t, 0.5], [0.1, 0.55, 0.15 - 0.02 * t, -0.5]])
        steps.append({
            "observation.pointcloud": cloud.expand(2, -1, -1).clone(),
            "observation.pointcloud_robot_mask": mask.expand(2, -1).clone(),
            "observation.state": ee,
            "task": ["pick the puck and place it", "push the puck"],
        })
    return steps


def select_actions(policy, pre, post, steps: list[dict], n_actions: int = 6) -> torch.Tensor:
    """(n_actions, B, A) actions of ``policy`` on ``steps`` (the last one repeated), seed fixed."""
    policy.eval()
    policy.reset()
    torch.manual_seed(SEED + 1)
    actions = []
    with torch.no_grad():
        for i in range(n_actions):
            observation = {k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in steps[min(i, 2)].items()}
            actions.append(post(policy.select_action(pre(observation))))
    return torch.stack(actions)


def main() -> None:
    policy, pre, post = make_policy_and_processors()
    if ARTIFACT_DIR.exists():
        shutil.rmtree(ARTIFACT_DIR)
    policy.save_pretrained(ARTIFACT_DIR)
    pre.save_pretrained(ARTIFACT_DIR)
    post.save_pretrained(ARTIFACT_DIR)
    steps = fixed_observations()
    torch.save({"steps": steps, "actions": select_actions(policy, pre, post, steps)}, ARTIFACT_DIR / "expected.pt")
    size = sum(f.stat().st_size for f in ARTIFACT_DIR.rglob("*") if f.is_file())
    print(f"wrote {ARTIFACT_DIR} ({size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
