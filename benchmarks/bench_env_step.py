"""Cost of a ``metaworld_pc`` env step with its point cloud against the bare simulator step, per stage.

Prints figures; not a test. Run (one process, so the ratios share the machine's load)::

    MUJOCO_GL=egl OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/bench_env_step.py [--tasks pick-place-v3,shelf-place-v3] [--steps 150]

Per task, seeded random actions, a reset (new layout) every 50 steps. Every iteration times, in a
rotating order:

- bare step: ``simulate_step`` (Meta-World's step, contact metric, no observation);
- cloud step, before: ``env.step`` with ``DepthPointCloudRenderer.fast = False`` (whole-scene
  depth render, every pixel unprojected) and the einsum self-filter, i.e. the previous code path;
- cloud step, fast: ``env.step`` as shipped (static depth kept, only the other geoms rendered,
  only crop-window pixels unprojected, matmul self-filter).

then, on the state reached, each stage of the observation alone: depth (reference / fast),
unprojection + crop (reference / fast), farthest-point sampling, and the robot self-filter
(``RobotBody.point_mask``, and the einsum form it had before, same mask). Medians over iterations.
Ratios: cloud step / bare step, before and fast.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np


def einsum_point_mask(robot, data, points: np.ndarray) -> np.ndarray:
    """``RobotBody.point_mask`` as it was computed before (einsum over (G, P, 3)); same mask."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    position = data.geom_xpos[robot.geom_ids]
    rotation = data.geom_xmat[robot.geom_ids].reshape(-1, 3, 3)
    local = np.einsum("gpi,gij->gpj", xyz[None, :, :] - position[:, None, :], rotation)
    inside = (np.abs(local - robot._centre[:, None, :]) <= robot._half[:, None, :]).all(axis=-1)
    return inside.any(axis=0) & np.isfinite(xyz).all(axis=1)


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def bench_task(task: str, steps: int, seed: int) -> dict[str, float]:
    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv
    from lerobot_geodiff.envs.pointcloud import farthest_point_sample

    env = MetaworldPointCloudEnv(task)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    renderer, robot, data = env._cloud_renderer, env._robot, env.data
    samples: dict[str, list[float]] = {}

    def add(name: str, seconds: float) -> None:
        samples.setdefault(name, []).append(seconds)

    def bare():
        env.simulate_step(rng.uniform(-1, 1, 4).astype(np.float32))

    point_mask = robot.point_mask

    def cloud_step(fast: bool):
        def step():
            # Before: the reference cloud path and the einsum self-filter; after: both as shipped.
            renderer.fast = fast
            robot.point_mask = point_mask if fast else (lambda data, points: einsum_point_mask(robot, data, points))
            env.step(rng.uniform(-1, 1, 4).astype(np.float32))
            robot.point_mask = point_mask
        return step

    timings = [("bare step", bare), ("cloud step, before", cloud_step(False)), ("cloud step, fast", cloud_step(True))]
    for index in range(steps):
        if index and index % 50 == 0:
            env.reset(seed=seed + index)
        order = timings[index % 3 :] + timings[: index % 3]
        for name, fn in order:
            add(name, timed(fn)[1])
        camera = renderer.camera_ids[0]
        low = renderer.crop_low()
        for fast in (False, True):
            renderer.fast = fast
            label = "fast" if fast else "reference"
            add(f"  depth, {label}", timed(lambda: renderer.depth(data, camera))[1])
            cropped, seconds = timed(lambda: renderer.cropped_points(data))
            add(f"  depth + unproject + crop, {label}", seconds)
        add("  farthest-point sample", timed(lambda: farthest_point_sample(cropped, renderer.spec.num_points))[1])
        cloud = farthest_point_sample(cropped, renderer.spec.num_points)
        new_mask, seconds = timed(lambda: robot.point_mask(data, cloud))
        add("  robot self-filter (matmul)", seconds)
        old_mask, seconds = timed(lambda: einsum_point_mask(robot, data, cloud))
        add("  robot self-filter (einsum, before)", seconds)
        assert np.array_equal(new_mask, old_mask)
        add("cropped points", len(cropped))
    env.close()
    return {name: statistics.median(values) for name, values in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="pick-place-v3,shelf-place-v3")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"# bench_env_step: {platform.processor() or platform.machine()}, {args.steps} steps per task, medians")
    for task in args.tasks.split(","):
        result = bench_task(task.strip(), args.steps, args.seed)
        print(f"\n## {task} ({int(result.pop('cropped points'))} cropped points)")
        print(f"{'what':44s} {'ms':>8s}")
        for name, seconds in result.items():
            print(f"{name:44s} {seconds * 1e3:8.2f}")
        bare = result["bare step"]
        for label in ("before", "fast"):
            print(f"cloud step / bare step, {label}: {result[f'cloud step, {label}'] / bare:.2f}")


if __name__ == "__main__":
    main()
