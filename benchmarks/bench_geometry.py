"""Timings of the geometry + physics path, and target-selection accuracy on Meta-World.

Prints figures; not a test. Run (2 CPU threads, as on the eval machine)::

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_geometry.py
    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_geometry.py --tasks pick-place-v3,push-v3 --seeds 100,101
    .venv/bin/python benchmarks/bench_geometry.py --skip-accuracy   # timings only, no simulator

Timings (median over repeats, per call):
- features: clustering (eq. 1) + target selection + feature vector (eq. 2) for one 512-point cloud
  (without the robot mask); the old and the new target rule are also timed over sampled frames;
- SDF build: obstacle mask + PointCloudSDF for one cloud;
- scoring: 5 candidates x 16 steps, delta actions -> positions, eq. 6 (S, G, C) and argmax (eq. 11);
- per decision: features + SDF build + scoring (what one policy decision adds on CPU);
- physics loss: eqs. 15-17 forward + backward, batch 64 x 16 steps, 512-point obstacle clouds.

On a CPU shared with other busy processes, torch's and scikit-learn's OpenMP threads spin-wait
against each other and against the load: run with ``OMP_WAIT_POLICY=PASSIVE`` (or ``--threads 1``)
for stable figures -- with the default active wait and 2 threads, the per-decision path measured
13-24 ms instead of ~3 ms on the 2-core dev machine under load 3.

Selection accuracy: scripted Meta-World episodes (lerobot's expert policies) on ``metaworld_pc``
clouds; a frame is a hit when the chosen c_target lies within 3 cm of the true object (read only for
scoring): its position ``obs[4:7]``, except where that is a site at one end of an elongated object
(``ELONGATED_OBJECTS``: handle-pull's ``handleRight``, 5 cm along its 14 cm grip, where the expert
grasps), whose true object is the axis of that geom (the grip bar; the site column prints the hit
share against ``obs[4:7]`` beside it). Split by phase: "approach" = hand farther than 10 cm from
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
from lerobot_geodiff.dataset_meta import LEGACY_GEOMETRY_PARAMS
from lerobot_geodiff.geometry import GeometryParams

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.harness.profiles import TABLE_III_METAWORLD_TASKS  # noqa: E402  (the one Table III list)

TABLE_III_TASKS = ",".join(TABLE_III_METAWORLD_TASKS)
HIT_RADIUS = 0.03
CONTACT_DISTANCE = 0.10
# task -> the mesh of the object's geom whose long axis is the true object (module docstring).
ELONGATED_OBJECTS = {"handle-pull-v3": "handle_press_grip"}


def object_segment(env, task: str) -> tuple[np.ndarray, np.ndarray]:
    """(start, end) of the true object: the long axis of ``ELONGATED_OBJECTS[task]``'s geom (its
    bounding box's longest half size either side of its centre), else ``obs[4:7]`` twice."""
    import mujoco

    if task not in ELONGATED_OBJECTS:
        position = env.object_position()
        return position, position
    model, data = env.model, env.simulator.data
    mesh = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, ELONGATED_OBJECTS[task])
    geom = int(np.flatnonzero((model.geom_dataid == mesh) & (model.geom_type == mujoco.mjtGeom.mjGEOM_MESH))[0])
    longest = int(np.argmax(model.geom_size[geom]))
    half = model.geom_size[geom][longest] * data.geom_xmat[geom].reshape(3, 3)[:, longest]
    return data.geom_xpos[geom] - half, data.geom_xpos[geom] + half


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
    """(cloud, agent_pos, robot mask, object, (start, end) of the true object) frames of scripted
    episodes, per task."""
    from lerobot.sim.integrations.metaworld import TASK_POLICY_MAPPING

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
                    frames[task].append((
                        observation["pointcloud"][:, :3].copy(), observation["agent_pos"].copy(),
                        observation["pointcloud_robot_mask"].copy(), env.object_position(),
                        object_segment(env, task),
                    ))
                observation, _, terminated, truncated, _ = env.step(expert.get_action(raw))
                if terminated or truncated:
                    break
        env.close()
    return frames


def features_of(cloud, agent, mask, params: GeometryParams, rule: str):
    """The feature vector by the current rule ("new": robot mask + gripper opening) or the rule
    before them ("old": exclusion sphere and arm heuristic, no support planes, no fixture parts)."""
    if rule == "old":
        old = dataclasses.replace(params, **LEGACY_GEOMETRY_PARAMS)
        return geometry.geometric_feature_vector(cloud, agent[:3], old)
    opening = None if params.gripper_state_index is None else float(agent[params.gripper_state_index])
    return geometry.geometric_feature_vector(cloud, agent[:3], params, robot_mask=mask, gripper_opening=opening)


def selection_accuracy(frames, params: GeometryParams, rule: str = "new") -> dict[str, dict[str, float]]:
    """Per task: hit share by phase; "point" = share of frames whose target is a point (held /
    at-gripper / nearest-point fallback, target_valid = 0) and the hit share among those."""
    table = {}
    for task, task_frames in frames.items():
        hits = {"approach": [], "contact": []}
        site_hits = {"approach": [], "contact": []}
        point_hits = []
        for cloud, agent, mask, obj, (start, end) in task_frames:
            features = features_of(cloud, agent, mask, params, rule)
            phase = "contact" if np.linalg.norm(agent[:3] - obj) <= CONTACT_DISTANCE else "approach"
            target = features.vector[:3].astype(np.float64)
            hit = geometry.segment_distance(target[None], start, end)[0] < HIT_RADIUS
            hits[phase].append(hit)
            site_hits[phase].append(np.linalg.norm(target - obj) < HIT_RADIUS)
            if features.fallback:
                point_hits.append(hit)
        everything = hits["approach"] + hits["contact"]
        table[task] = {
            "all": float(np.mean(everything)),
            "approach": float(np.mean(hits["approach"])) if hits["approach"] else float("nan"),
            "contact": float(np.mean(hits["contact"])) if hits["contact"] else float("nan"),
            "n_approach": len(hits["approach"]),
            "site_approach": float(np.mean(site_hits["approach"])) if site_hits["approach"] else float("nan"),
            "point": len(point_hits) / len(everything),
            "point_hit": float(np.mean(point_hits)) if point_hits else float("nan"),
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
            ee_position=parts["ee_position"], ee_radius=0.08,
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
    parser.add_argument("--hold-distance", type=float, default=None,
                        help="GeometryParams.hold_distance of the new rule (m; default: the datasets')")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.ERROR)  # fallbacks are expected here; keep the table readable
    params = GeometryParams()
    if args.hold_distance is not None:
        params = dataclasses.replace(params, hold_distance=args.hold_distance)
    print(f"GeometryParams: {params}")
    print(f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}, load average {os.getloadavg()[0]:.1f}")

    frames = None
    if not args.skip_accuracy:
        started = time.perf_counter()
        frames = collect_episodes(args.tasks.split(","), [int(s) for s in args.seeds.split(",")], args.every, args.max_steps)
        print(f"collected {sum(len(v) for v in frames.values())} frames in {time.perf_counter() - started:.0f} s")
        cloud, agent, _, _, _ = next(iter(frames.values()))[0]
        ee = agent[:3]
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
    # Per-decision target-rule cost, old vs new, interleaved over the same frames (a ratio in one run).
    sample = [frame for task_frames in frames.values() for frame in task_frames[::5]]
    cost = {"old": [], "new": []}
    for _ in range(3):
        for cloud_f, agent_f, mask_f, _, _ in sample:
            for rule in ("old", "new"):
                start = time.perf_counter()
                features_of(cloud_f, agent_f, mask_f, params, rule)
                cost[rule].append(time.perf_counter() - start)
    old_ms, new_ms = (1e3 * statistics.median(cost[r]) for r in ("old", "new"))
    print(f"\nfeatures per decision over {len(sample)} frames x 3: old rule {old_ms:.2f} ms, new rule {new_ms:.2f} ms,"
          f" new / old = {new_ms / old_ms:.2f}")

    tables = {rule: selection_accuracy(frames, params, rule) for rule in ("old", "new")}
    print(f"\nTarget selection: share of frames with c_target within {100 * HIT_RADIUS:.0f} cm of the true object;"
          f" approach = hand > {100 * CONTACT_DISTANCE:.0f} cm from it, contact = within;"
          " point = share of frames whose target is a point (held / fallback), hit = hits among those;"
          " site = approach hits against obs[4:7] where the true object is a geom axis (ELONGATED_OBJECTS)")
    print(f"{'':20s} {'':6s} | {'old rule':^27s} | {'new rule (robot mask, gripper, planes, parts)':^45s}")
    print(f"{'task':20s} {'frames':>6s} | {'approach':>8s} {'contact':>8s} {'all':>6s} | {'approach':>8s} {'(n)':>5s}"
          f" {'contact':>8s} {'all':>6s} {'point':>6s} {'hit':>6s} {'site':>6s}")
    for task, new in tables["new"].items():
        old = tables["old"][task]
        print(
            f"{task:20s} {new['frames']:6d} | {old['approach']:8.2f} {old['contact']:8.2f} {old['all']:6.2f} |"
            f" {new['approach']:8.2f} {new['n_approach']:5d} {new['contact']:8.2f} {new['all']:6.2f}"
            f" {new['point']:6.2f} {new['point_hit']:6.2f} {new['site_approach']:6.2f}"
        )
    for key in ("approach", "contact", "all"):
        means = {rule: np.nanmean([row[key] for row in tables[rule].values()]) for rule in tables}
        print(f"mean over tasks, {key:8s}: old {means['old']:.3f}  new {means['new']:.3f}")


if __name__ == "__main__":
    main()
