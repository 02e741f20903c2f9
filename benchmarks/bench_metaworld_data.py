#!/usr/bin/env python

"""Cost of Meta-World point-cloud observations and of building the expert-demo datasets.

Prints:

1. env step time on pick-place, split into physics + scripted policy, depth render, unproject +
   crop, farthest-point sampling, and the observation.geometry features the dataset stores;
2. for the ten Meta-World tasks of the paper's Table III: the scripted policy class, its success
   rate out of ``--tries`` layouts (simulator only), mean episode length, and how far the true
   object position is from the nearest cloud point at reset;
3. a measured generation run (default: the ten Table III tasks, N = 1 kept of 5 each; it also
   checks every task's recorded replay reproduces its candidate rollout): frames/s of recording
   with point clouds, candidate steps/s, bytes per frame on disk;
4. the time to build the Table III set (10 tasks x 10 demos from 50 candidates each),
   extrapolated from (2) and (3), or measured with ``--full``;
5. with ``--goals`` only (nothing else runs): where each Table III task's goal (``obs[36:39]``,
   ``--env.goal_observable``) lies against the cloud at reset over ``--tries`` held-out layouts: its
   spread across layouts and its distance to the nearest non-robot cloud point. The rule of
   ``envs.metaworld_pc.HIDDEN_GOAL_TASKS`` (a goal drawn per layout that no cloud point marks)
   comes from this table.

Run (2 cores, software EGL here):  ``MUJOCO_GL=egl python benchmarks/bench_metaworld_data.py``

Measured object visibility from ``corner2`` (nearest cloud point to ``obs[4:7]``, 3 seeds per task,
at reset and every 10 scripted steps, all 50 tasks; moved here from ``envs/metaworld_pc.py``):

- hidden at reset: **pick-out-of-hole** (16.8 cm): the peg starts inside the hole of the raised
  table, below the table-surface cut; it enters the cloud once lifted out;
- within 3 cm at reset for 44 other tasks (2.0 cm for the 2 cm-radius pucks of pick-place, push,
  reach, sweep-into..., whose centre cannot be closer than their radius to any surface point);
  3-5 cm where ``obs[4:7]`` is not on a visible surface: drawer-close (4.6-4.9 cm, inside the
  drawer), peg-unplug-side (4.0-4.3 cm), window-open (3.4-3.5 cm), handle-press-side and door-open
  (up to 3.5 cm);
- occluded mid-episode: soccer once the ball is in the goal (16 cm, behind the goal frame),
  hand-insert in a failed rollout (9 cm), window-close while the arm covers the handle (4-5 cm).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np

from lerobot_geodiff.data import DemoGenerationConfig, generate_metaworld_dataset
from lerobot_geodiff.data.metaworld_demos import rollout_candidate, scripted_action
from lerobot_geodiff.envs.metaworld_pc import TASK_POLICY_MAPPING, MetaworldPointCloudEnv
from lerobot_geodiff.envs.pointcloud import (
    camera_to_world,
    depth_to_camera_points,
    farthest_point_sample,
    workspace_mask,
)
from lerobot_geodiff.geometry import GeometryParams, geometric_feature_vector

import sys

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.harness.profiles import TABLE_III_METAWORLD_TASKS  # noqa: E402  (the one Table III list)

TABLE_III_TASKS = TABLE_III_METAWORLD_TASKS


def timed(fn, repeats: int) -> float:
    """Mean milliseconds of ``fn()`` over ``repeats`` calls (after one warm-up call)."""
    fn()
    started = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - started) / repeats * 1e3


def step_breakdown(task: str, repeats: int) -> None:
    env = MetaworldPointCloudEnv(task)
    policy = TASK_POLICY_MAPPING[task]()
    try:
        env.reset(seed=0)
        renderer = env._cloud_renderer  # the env's own renderer: same context, same settings
        data = env.unwrapped_metaworld.data
        camera_id = renderer.camera_ids[0]
        params = GeometryParams()

        def physics_step():
            _, _, terminated, truncated, _ = env.simulate_step(scripted_action(policy, env.raw_observation))
            if terminated or truncated:
                env.simulate_reset(0)

        def depth_render():
            renderer._renderer.enable_depth_rendering()
            renderer._renderer.update_scene(data, camera=camera_id, scene_option=renderer._scene_option)
            return renderer._renderer.render()

        depth = depth_render()

        def unproject_crop():
            points = camera_to_world(
                depth_to_camera_points(depth, env.unwrapped_metaworld.model.cam_fovy[camera_id]),
                data.cam_xpos[camera_id],
                data.cam_xmat[camera_id],
            )
            low = np.array(renderer.spec.workspace_low)
            low[2] = renderer.table_z + renderer.spec.table_margin
            return points[workspace_mask(points, low, renderer.spec.workspace_high)]

        cropped = unproject_crop()
        cloud = farthest_point_sample(cropped, renderer.spec.num_points)
        ee = env.raw_observation[:3]
        times = {
            "physics + scripted policy": timed(physics_step, repeats),
            "depth render 128x128": timed(depth_render, repeats),
            "unproject + crop": timed(unproject_crop, repeats),
            f"FPS {len(cropped)} -> {renderer.spec.num_points}": timed(
                lambda: farthest_point_sample(cropped, renderer.spec.num_points), repeats
            ),
            "observation.geometry (DBSCAN)": timed(lambda: geometric_feature_vector(cloud, ee, params), repeats),
        }

        def full_step():
            _, _, terminated, truncated, _ = env.step(scripted_action(policy, env.raw_observation))
            if terminated or truncated:
                env.reset(seed=0)

        env.reset(seed=0)
        full = timed(full_step, repeats)
    finally:
        env.close()
    cloud_ms = times["depth render 128x128"] + times["unproject + crop"] + sum(
        v for k, v in times.items() if k.startswith("FPS")
    )
    print(f"\n== env step on {task} (mean of {repeats}) ==")
    for name, ms in times.items():
        print(f"  {name:<34} {ms:7.2f} ms")
    print(f"  {'env.step (physics + cloud)':<34} {full:7.2f} ms   cloud extraction = {100 * cloud_ms / full:.0f}%")


def table_iii_experts(tries: int) -> dict[str, tuple[float, float]]:
    """Success rate and length of the scripted experts.

    Returns:
        {task: (mean length of successful rollouts, mean length of all rollouts)}: recorded demos
        are successes; candidates include failures, which run to the 500-step cap.
    """
    print(f"\n== Table III tasks: scripted experts ({tries} layouts each, seeds 0..{tries - 1}) ==")
    print(f"  {'task':<22} {'policy':<30} {'success':>8} {'mean len':>8} {'sim st/s':>8} {'obj->cloud @reset':>18}")
    mean_lengths = {}
    for task in TABLE_III_TASKS:
        if task not in TASK_POLICY_MAPPING:
            print(f"  {task:<22} NO SCRIPTED POLICY")
            continue
        policy_cls = TASK_POLICY_MAPPING[task]
        env = MetaworldPointCloudEnv(task)
        try:
            env.unwrapped_metaworld
            started = time.perf_counter()
            rollouts = [rollout_candidate(env, policy_cls(), seed) for seed in range(tries)]
            seconds = time.perf_counter() - started
            observation, _ = env.reset(seed=0)
            distance = float(np.linalg.norm(observation["pointcloud"] - env.object_position(), axis=1).min())
        finally:
            env.close()
        steps = sum(r.length for r in rollouts)
        successes = [r for r in rollouts if r.success]
        mean_lengths[task] = (
            float(np.mean([r.length for r in successes])) if successes else float("nan"),
            steps / len(rollouts),
        )
        print(
            f"  {task:<22} {policy_cls.__name__:<30} {len(successes):>4}/{tries:<3} {mean_lengths[task][0]:>8.0f} "
            f"{steps / seconds:>8.0f} {100 * distance:>15.1f} cm"
        )
    return mean_lengths


def measured_generation(tasks: list[str], episodes: int, workdir: Path):
    output = workdir / "bench_dataset"
    config = DemoGenerationConfig(
        tasks=tasks, output=output, repo_id="local/bench", episodes_per_task=episodes, show_progress=False
    )
    report = generate_metaworld_dataset(config)
    print(f"\n== measured generation: {len(tasks)} task(s) x {episodes} kept of {5 * episodes} ==")
    print(report.table())
    return report


def goal_visibility(tries: int) -> None:
    """Table (5) of the module docstring, on layouts 100000 .. 100000 + tries - 1."""
    from lerobot_geodiff.envs.metaworld_pc import HIDDEN_GOAL_TASKS

    print(f"\n== goal vs cloud at reset, {tries} held-out layouts per task ==")
    print(f"{'task':22s} {'goal spread (std, cm)':>22s} {'nearest non-robot point (cm): median':>38s} {'max':>6s}  hidden")
    for task in TABLE_III_TASKS:
        env = MetaworldPointCloudEnv(task, goal_observable=True)
        try:
            goals, gaps = [], []
            for seed in range(100_000, 100_000 + tries):
                observation, _ = env.reset(seed=seed)
                cloud, robot = observation["pointcloud"], observation["pointcloud_robot_mask"] > 0.5
                goals.append(observation["goal"])
                gaps.append(float(np.linalg.norm(cloud[~robot] - observation["goal"], axis=1).min()))
        finally:
            env.close()
        spread = 100 * np.std(goals, axis=0)
        spread_text = " ".join(f"{v:.1f}" for v in spread)
        print(f"{task:22s} {spread_text:>22s} {100 * np.median(gaps):38.1f} "
              f"{100 * np.max(gaps):6.1f}  {task in HIDDEN_GOAL_TASKS}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--tries", type=int, default=10, help="scripted rollouts per Table III task")
    parser.add_argument("--measure-tasks", default=",".join(TABLE_III_TASKS), help="tasks of the measured run")
    parser.add_argument("--measure-episodes", type=int, default=1, help="N kept of 5N in the measured run")
    parser.add_argument("--full", action="store_true", help="build the whole 10 x 10 Table III set (minutes)")
    parser.add_argument("--goals", action="store_true", help="only the goal-visibility table (5)")
    args = parser.parse_args()
    if args.goals:
        goal_visibility(args.tries)
        return

    print(f"cores: {os.cpu_count()}  MUJOCO_GL={os.environ.get('MUJOCO_GL')}")
    step_breakdown("pick-place-v3", args.repeats)
    mean_lengths = table_iii_experts(args.tries)
    workdir = Path(tempfile.mkdtemp(prefix="bench_mw_"))
    try:
        report = measured_generation(args.measure_tasks.split(","), args.measure_episodes, workdir)
        record_fps = sum(r.frames for r in report.tasks) / sum(r.record_s for r in report.tasks)
        candidate_sps = sum(r.candidate_steps for r in report.tasks) / sum(r.candidate_rollout_s for r in report.tasks)
        bytes_per_frame = report.bytes_on_disk / report.total_frames
        overhead_s = report.wall_s - sum(r.record_s + r.candidate_rollout_s for r in report.tasks)
        print(
            f"\n  recording {record_fps:.1f} frames/s, candidate rollouts {candidate_sps:.0f} steps/s, "
            f"{bytes_per_frame:.0f} bytes/frame, other (env build, assembly, stats) {overhead_s:.1f} s"
        )

        # Table III estimate: 50 candidates per task, all rolled out (failures run to the 500-step
        # cap: the all-rollout mean length includes them), then 10 successful demos recorded.
        demos, candidates = 10, 50
        frames = sum(demos * successful for successful, _ in mean_lengths.values())
        candidate_steps = sum(candidates * overall for _, overall in mean_lengths.values())
        per_task_overhead = overhead_s / len(report.tasks)
        estimate_s = frames / record_fps + candidate_steps / candidate_sps + per_task_overhead * len(mean_lengths)
        print(
            f"\n== Table III set (10 tasks x 10 demos of 50) estimate ==\n"
            f"  ~{frames:.0f} frames, ~{frames * bytes_per_frame / 1e6:.0f} MB on disk, "
            f"~{estimate_s / 60:.1f} min on this machine ({frames / record_fps / 60:.1f} min recording, "
            f"{candidate_steps / candidate_sps / 60:.1f} min candidate rollouts, "
            f"{per_task_overhead * len(mean_lengths) / 60:.1f} min env builds / assembly)"
        )
        if args.full:
            started = time.perf_counter()
            full = measured_generation(list(TABLE_III_TASKS), demos, workdir / "full")
            print(f"\n  measured Table III build: {(time.perf_counter() - started) / 60:.1f} min")
            del full
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
