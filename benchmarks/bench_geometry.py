"""Timings of the geometry + physics path, and target-selection accuracy on Meta-World.

Prints figures; not a test. Run (2 CPU threads, as on the eval machine)::

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_geometry.py
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_geometry.py --tasks pick-place-v3,push-v3 --seeds 100,101
    .venv/bin/python benchmarks/bench_geometry.py --skip-accuracy   # timings only, no simulator

Timings (median over repeats, per call):
- features: clustering (eq. 1) + target selection + feature vector (eq. 2) for one 512-point cloud;
- SDF build: obstacle mask + PointCloudSDF for one cloud;
- scoring: 5 candidates x 16 steps, delta actions -> positions, eq. 6 (S, G, C) and argmax (eq. 11);
- per decision: features + SDF build + scoring (what one policy decision adds on CPU);
- physics loss: eqs. 15-17 forward + backward, batch 64 x 16 steps, 512-point obstacle clouds.

On a CPU shared with other busy processes, torch's and scikit-learn's OpenMP threads spin-wait
against each other and against the load: run with ``OMP_WAIT_POLICY=PASSIVE`` (or ``--threads 1``)
for stable figures -- with the default active wait and 2 threads, the per-decision path measured
13-24 ms instead of ~3 ms on the 2-core dev machine under load 3.

Selection accuracy: scripted Meta-World episodes (lerobot's expert policies) on ``metaworld_pc``
clouds; a frame is a hit when the chosen c_target lies within 3 cm of the true object position
(``obs[4:7]``, read only for scoring). Split by phase: "approach" = hand farther than 10 cm from
the object, "contact" = within 10 cm (grasped / pushed objects, where the target is usually the
grasp-point fallback). The default seeds (100+) differ from those the defaults were tuned on (0-2).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import statistics
import time

import numpy as np
import torch

from lerobot_geodiff import geometry, physics
from lerobot_geodiff.geometry import GeometryParams

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.harness.profiles import TABLE_III_METAWORLD_TASKS  # noqa: E402  (the one Table III list)

TABLE_III_TASKS = ",".join(TABLE_III_METAWORLD_TASKS)
HIT_RADIUS = 0.03
CONTACT_DISTANCE = 0.10


def median_ms(fn, repeats: int, warmup: int = 5) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return 1e3 * statistics.median(samples)


def synthetic_cloud(rng: np.random.Generator, num_points: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """A Meta-World-like cloud: table rim, an arm column, a small object. Used without a simulator."""
    rim = np.stack([rng.uniform(-0.7, 0.4, 200), np.full(200, 0.98), rng.uniform(0.01, 0.12, 200)], -1)
    arm = np.stack([rng.normal(0.0, 0.02, 250), rng.normal(0.6, 0.02, 250), rng.uniform(0.17, 0.6, 250)], -1)
    obj = rng.normal((0.05, 0.65, 0.02), 0.01, (num_points - 450, 3))
    return np.concatenate([rim, arm, obj]).astype(np.float32), np.array([0.0, 0.6, 0.2])


def collect_episodes(tasks: list[str], seeds: list[int], every: int, max_steps: int):
    """(cloud, ee, object) frames of scripted episodes, per task."""
    from lerobot.envs.metaworld import TASK_POLICY_MAPPING

    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv

    frames: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for task in tasks:
        env = MetaworldPointCloudEnv(task, episode_length=max_steps)
        expert = TASK_POLICY_MAPPING[task]()
        frames[task] = []
        for seed in seeds:
            observation, _ = env.reset(seed=seed)
            for step in range(max_steps):
                raw = env.raw_observation
                if step % every == 0:
                    frames[task].append((observation["pointcloud"][:, :3].copy(), raw[:3].copy(), env.object_position()))
                observation, _, terminated, truncated, _ = env.step(expert.get_action(raw))
                if terminated or truncated:
                    break
        env.close()
    return frames


def selection_accuracy(frames, params: GeometryParams) -> dict[str, dict[str, float]]:
    table = {}
    for task, task_frames in frames.items():
        hits = {"approach": [], "contact": []}
        fallbacks = []
        for cloud, ee, obj in task_frames:
            features = geometry.geometric_feature_vector(cloud, ee, params)
            phase = "contact" if np.linalg.norm(ee - obj) <= CONTACT_DISTANCE else "approach"
            hits[phase].append(np.linalg.norm(features.vector[:3] - obj) < HIT_RADIUS)
            fallbacks.append(features.fallback)
        everything = hits["approach"] + hits["contact"]
        table[task] = {
            "all": float(np.mean(everything)),
            "approach": float(np.mean(hits["approach"])) if hits["approach"] else float("nan"),
            "contact": float(np.mean(hits["contact"])) if hits["contact"] else float("nan"),
            "fallback": float(np.mean(fallbacks)),
            "frames": len(everything),
        }
    return table


def run_timings(cloud: np.ndarray, ee: np.ndarray, params: GeometryParams, repeats: int) -> list[tuple[str, float]]:
    rng = torch.Generator().manual_seed(0)
    cloud_t = torch.from_numpy(cloud).unsqueeze(0)  # (1, P, 3)
    ee_t = torch.from_numpy(ee).float().unsqueeze(0)  # (1, 3)
    num_candidates, horizon = 5, 16
    actions = torch.rand(1, num_candidates, horizon, 4, generator=rng) * 2 - 1  # (B, N, T, A)

    def features():
        return geometry.geometric_features_batch(cloud_t, ee_t, params)

    feature_vec = features()
    parts = geometry.split_geometric_features(feature_vec, params.max_clusters)

    def sdf_build():
        mask = geometry.obstacle_mask(
            cloud_t, parts["target"], parts["target_radius"], target_margin=0.02,
            target_valid=parts["target_valid"] > 0.5, ee_position=parts["ee_position"], ee_radius=0.08,
        )
        return geometry.PointCloudSDF(cloud_t, radius=0.01, mask=mask)

    sdf = sdf_build()

    def scoring():
        start = parts["ee_position"].unsqueeze(1).expand(1, num_candidates, 3)
        positions = physics.delta_actions_to_positions(actions, start)  # (B, N, T, 3)
        result = physics.trajectory_score(
            positions, parts["target"].unsqueeze(1), sdf,
            alpha=0.5, beta=0.5, sigma_s=0.005, d_max=1.0, margin=0.005,
        )
        return physics.select_best(result.score, result.collides, result.min_clearance)

    def per_decision():
        nonlocal feature_vec
        vec = features()
        p = geometry.split_geometric_features(vec, params.max_clusters)
        mask = geometry.obstacle_mask(cloud_t, p["target"], p["target_radius"], target_margin=0.02,
                                      ee_position=p["ee_position"], ee_radius=0.08)
        field = geometry.PointCloudSDF(cloud_t, radius=0.01, mask=mask)
        start = p["ee_position"].unsqueeze(1).expand(1, num_candidates, 3)
        positions = physics.delta_actions_to_positions(actions, start)
        result = physics.trajectory_score(
            positions, p["target"].unsqueeze(1), field, alpha=0.5, beta=0.5, sigma_s=0.005, d_max=1.0, margin=0.005
        )
        return physics.select_best(result.score, result.collides, result.min_clearance)

    batch = 64
    clouds = cloud_t.expand(batch, -1, -1).contiguous() + 0.001 * torch.randn(batch, cloud.shape[0], 3, generator=rng)
    obstacle = torch.rand(batch, cloud.shape[0], generator=rng) > 0.1
    loss_sdf = geometry.PointCloudSDF(clouds, radius=0.01, mask=obstacle)
    targets = clouds[:, 0]
    loss_actions = (torch.rand(batch, horizon, 4, generator=rng) * 2 - 1).requires_grad_(True)
    loss_start = clouds[:, 1]

    def physics_loss():
        positions = physics.delta_actions_to_positions(loss_actions, loss_start)  # (B, T, 3)
        loss = (
            physics.continuity_loss(positions)
            + physics.goal_loss(positions, targets)
            + physics.collision_loss(loss_sdf(positions))
        )
        loss.backward()
        loss_actions.grad = None

    return [
        ("features (cluster + target + vector), 1 x 512 pts", median_ms(features, repeats)),
        ("SDF build (obstacle mask + PointCloudSDF)", median_ms(sdf_build, repeats)),
        ("scoring 5 candidates x 16 steps (eqs. 6-11)", median_ms(scoring, repeats)),
        ("per decision: features + SDF + scoring", median_ms(per_decision, repeats)),
        ("physics loss fwd+bwd, 64 x 16 steps, 512-pt SDF", median_ms(physics_loss, max(10, repeats // 5))),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default=TABLE_III_TASKS, help="comma-separated Meta-World v3 tasks")
    parser.add_argument("--seeds", default="100,101,102", help="comma-separated layout seeds")
    parser.add_argument("--every", type=int, default=3, help="score every n-th step")
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-accuracy", action="store_true", help="timings only (no simulator)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.ERROR)  # fallbacks are expected here; keep the table readable
    params = GeometryParams()
    print(f"GeometryParams: {params}")
    print(f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}, load average {os.getloadavg()[0]:.1f}")

    frames = None
    if not args.skip_accuracy:
        started = time.perf_counter()
        frames = collect_episodes(args.tasks.split(","), [int(s) for s in args.seeds.split(",")], args.every, args.max_steps)
        print(f"collected {sum(len(v) for v in frames.values())} frames in {time.perf_counter() - started:.0f} s")
        cloud, ee, _ = next(iter(frames.values()))[0]
        cloud_source = "first frame of " + next(iter(frames))
    else:
        cloud, ee = synthetic_cloud(np.random.default_rng(0))
        cloud_source = "synthetic cloud"

    print(f"\nTimings on CPU, torch threads = {args.threads}, {cloud_source}, median of {args.repeats}:")
    print(f"{'step':52s} {'ms':>8s}")
    for name, ms in run_timings(cloud, ee, params, args.repeats):
        print(f"{name:52s} {ms:8.2f}")

    if frames is None:
        return
    brief = dataclasses.replace(params, eps=0.02)
    default_table = selection_accuracy(frames, params)
    brief_table = selection_accuracy(frames, brief)
    print(f"\nTarget selection: share of frames with c_target within {100 * HIT_RADIUS:.0f} cm of the true object")
    print(f"{'task':20s} {'frames':>6s} {'all':>6s} {'approach':>9s} {'contact':>8s} {'fallback':>9s} {'eps=0.02':>9s}")
    for task, row in default_table.items():
        print(
            f"{task:20s} {row['frames']:6d} {row['all']:6.2f} {row['approach']:9.2f} {row['contact']:8.2f}"
            f" {row['fallback']:9.2f} {brief_table[task]['all']:9.2f}"
        )
    mean = np.mean([row["all"] for row in default_table.values()])
    mean_brief = np.mean([row["all"] for row in brief_table.values()])
    print(f"{'mean over tasks':20s} {'':6s} {mean:6.2f} {'':9s} {'':8s} {'':9s} {mean_brief:9.2f}")


if __name__ == "__main__":
    main()
