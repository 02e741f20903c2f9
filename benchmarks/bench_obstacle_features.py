"""How an obstacle no demo had changes GeoDiff's geometric features F (issue 45). A diagnostic.

    python benchmarks/bench_obstacle_features.py [--tasks pick-place-v3:bar,shelf-place-v3:bar]
        [--episodes 5] [--seed 100000] [--every 4] [--max-steps 200] [--crop-radius 0.05,0.1]
        [--dataset DATASET_ROOT ...]

For every task:kind, Meta-World's scripted expert runs on held-out layouts with the obstacle as a
ghost (``obstacle_ghost``: rendered, never touched, so the expert's path is the demos' own), and at
every ``--every``-th frame ``observation.geometry`` is computed twice: from the cloud as the env
gives it, and with the box's points replaced by copies of other points (found from
``env.obstacle_pose()``, simulator state: why this is a diagnostic). It prints the share of frames
where c_target moves by more than 1 / 3 cm, and the share of frames where each of the K
other-cluster slots is filled and where its centroid moves by more than 1 cm.

``--crop-radius`` (metres, comma-separated) prints, per radius r, the share of frames where some
box point lies within r of the end-effector or of c_target (as seen): what the point encoder
sees of the box under ``encoder_crop_radius=r``, and the mean count of the other points it keeps.

``--dataset`` prints, for LeRobotDatasets on disk, the share of frames where each slot is filled:
what the policy's conditioning saw of those slots in training (``condition_on_other_clusters``,
docs/method.md). Simulator only: ~20 s per row on one core.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from lerobot_geodiff import geometry  # noqa: E402
from lerobot_geodiff.geometry import GeometryParams  # noqa: E402

from bench_obstacle_policy import box_points, replace_points  # noqa: E402

DEFAULT_ROWS = "pick-place-v3:bar,shelf-place-v3:bar"


def slot_parts(vectors: np.ndarray, k: int) -> dict:
    """(F, D) geometry vectors -> ``geometry.split_geometric_features``'s named parts, numpy."""
    return {name: part.numpy() for name, part in geometry.split_geometric_features(torch.from_numpy(vectors), k).items()}


def slot_fill(vectors: np.ndarray, k: int) -> np.ndarray:
    """(F, D) geometry vectors -> (K,) share of frames whose slot i is filled (mask entry)."""
    return slot_parts(vectors, k)["mask"].mean(axis=0)


def feature_pairs(task: str, kind: str, seeds, every: int, max_steps: int, params: GeometryParams):
    """(as seen, box hidden) geometry vectors of the expert's frames, two (F, D) arrays, and each
    frame's distances from its box points and from its other points to the nearest of the
    end-effector and c_target (as seen): two lists of F (n,) arrays."""
    from lerobot.sim.integrations.metaworld import TASK_POLICY_MAPPING

    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv

    env = MetaworldPointCloudEnv(task, episode_length=max_steps, obstacle=kind, obstacle_ghost=True)
    expert = TASK_POLICY_MAPPING[task]()
    seen, hidden, box_reach, rest_reach = [], [], [], []
    for seed in seeds:
        observation, _ = env.reset(seed=seed)
        for step in range(max_steps):
            if step % every == 0:
                points, agent = observation["pointcloud"][:, :3], observation["agent_pos"]
                kwargs = dict(robot_mask=observation["pointcloud_robot_mask"],
                              gripper_opening=float(agent[params.gripper_state_index]))
                on_box = box_points(env, points)
                cleared = replace_points(points, on_box)
                seen.append(geometry.geometric_feature_vector(points, agent[:3], params, **kwargs).vector)
                hidden.append(geometry.geometric_feature_vector(cleared, agent[:3], params, **kwargs).vector)
                centres = np.stack([agent[:3], slot_parts(seen[-1][None], params.max_clusters)["target"][0]])
                reach = np.linalg.norm(points[:, None] - centres[None], axis=-1).min(axis=1)  # (P,)
                box_reach.append(reach[on_box])
                rest_reach.append(reach[~on_box])
            observation, _, terminated, truncated, _ = env.step(expert.get_action(env.raw_observation))
            if terminated or truncated:
                break
    env.close()
    return np.stack(seen), np.stack(hidden), box_reach, rest_reach


def dataset_geometry(root: Path) -> np.ndarray:
    """(F, D) ``observation.geometry`` of every frame of a LeRobotDataset on disk."""
    import pyarrow.parquet as pq

    files = sorted(root.glob("data/**/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no data/**/*.parquet (a LeRobotDataset root?)")
    columns = [pq.read_table(f, columns=["observation.geometry"]).column(0).to_pylist() for f in files]
    return np.asarray([row for column in columns for row in column], dtype=np.float32)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=DEFAULT_ROWS, help="comma-separated task:kind")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=100_000)
    parser.add_argument("--every", type=int, default=4)
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--crop-radius", default="", help="comma-separated radii in metres (encoder_crop_radius)")
    parser.add_argument("--dataset", type=Path, action="append", default=[], help="LeRobotDataset root (repeatable)")
    args = parser.parse_args(argv)
    params = GeometryParams()
    k = params.max_clusters
    for root in args.dataset:
        vectors = dataset_geometry(root)
        print(f"{root.name}: {len(vectors)} frames, slots filled {np.round(slot_fill(vectors, k), 3).tolist()}")
    seeds = range(args.seed, args.seed + args.episodes)
    for row in filter(None, args.tasks.split(",")):
        task, kind = row.split(":")
        seen, hidden, box_reach, rest_reach = feature_pairs(task, kind, seeds, args.every, args.max_steps, params)
        seen_parts, hidden_parts = slot_parts(seen, k), slot_parts(hidden, k)
        moved = np.linalg.norm(seen_parts["target"] - hidden_parts["target"], axis=1)
        slot_moved = (np.linalg.norm(seen_parts["centroids"] - hidden_parts["centroids"], axis=2) > 0.01).mean(axis=0)
        print(f"{task} + {kind} (ghost), {len(seen)} expert frames of {args.episodes} layouts:")
        print(f"  c_target moved > 1 cm: {100 * (moved > 0.01).mean():.0f} %, > 3 cm: {100 * (moved > 0.03).mean():.0f} %")
        print(f"  slots filled, box seen: {np.round(slot_fill(seen, k), 3).tolist()}; "
              f"box hidden: {np.round(slot_fill(hidden, k), 3).tolist()}")
        print(f"  slot centroid moved > 1 cm: {np.round(slot_moved, 3).tolist()}")
        for radius in (float(r) for r in filter(None, args.crop_radius.split(","))):
            box_seen = np.mean([bool((reach <= radius).any()) for reach in box_reach])
            kept = np.mean([int((reach <= radius).sum()) for reach in rest_reach])
            print(f"  encoder crop {radius:.3f} m: box points in view on {100 * box_seen:.0f} % of frames; "
                  f"{kept:.0f} other points kept a frame")


if __name__ == "__main__":
    main()
