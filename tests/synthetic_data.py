"""A tiny LeRobotDataset v3 with GeoDiff's features, made from synthetic scenes (no simulator)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lerobot.datasets import LeRobotDataset

from lerobot_geodiff.geometry import GeometryParams, geometric_feature_dim, geometric_feature_vector

from .conftest import synthetic_scene


def make_synthetic_dataset(
    root: Path, repo_id: str = "local/geodiff_tiny", num_points: int = 64, episodes: int = 2, frames: int = 24
) -> LeRobotDataset:
    """Episodes of a straight reach from above towards a synthetic object, with meta/geodiff.json."""
    params = GeometryParams()
    features = {
        "observation.pointcloud": {"dtype": "float32", "shape": (num_points, 3), "names": None},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.geometry": {"dtype": "float32", "shape": (geometric_feature_dim(params.max_clusters),), "names": None},
        "action": {"dtype": "float32", "shape": (4,), "names": None},
        "label.target_position": {"dtype": "float32", "shape": (3,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id, fps=80, root=root, features=features, use_videos=False)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        cloud, obj = synthetic_scene(rng, num_points)
        ee = np.array([0.0, 0.6, 0.2], np.float32)
        for _ in range(frames):
            delta = np.clip((obj - ee) * 10, -1, 1).astype(np.float32)
            dataset.add_frame(
                {
                    "observation.pointcloud": cloud,
                    "observation.state": np.r_[ee, 0.5].astype(np.float32),
                    "observation.geometry": geometric_feature_vector(cloud, ee, params).vector,
                    "action": np.r_[delta, -1.0].astype(np.float32),
                    "label.target_position": obj,
                    "task": "pick the puck",
                }
            )
            ee = (ee + 0.01 * delta).astype(np.float32)
        dataset.save_episode()
    dataset.finalize()
    meta = {"sigma_s": 0.002, "d_max": 0.6, "geometry_params": {"eps": params.eps, "min_samples": params.min_samples,
            "ee_exclusion_radius": params.ee_exclusion_radius, "max_clusters": params.max_clusters}}
    (Path(root) / "meta" / "geodiff.json").write_text(json.dumps(meta))
    return dataset
