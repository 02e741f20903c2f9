"""Cost of the depth -> point cloud preprocessor step against the env's own cloud path, in one run.

Prints figures; not a test. Run (2 CPU threads)::

    MUJOCO_GL=egl OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/bench_depth_cloud.py

Frames: ``--frames`` mid-episode Meta-World pick-place frames (128 x 128 depth of ``corner2``,
P = 512), random actions from seeded resets. Timings are medians over frames / repeats.

Per decision (one frame):
- env render + cloud: ``DepthPointCloudRenderer.__call__`` (MuJoCo depth render, unproject, crop,
  table cut, FPS), what ``metaworld_pc`` pays per step;
- env cloud from depth: the same without the render (unproject, crop, table cut, FPS);
- depth step: ``DepthToPointCloudProcessorStep`` on a (1, 1, 128, 128) uint16 millimetre frame
  (a live camera's, through LeRobot's ``prepare_observation_for_inference``), cache off.
Ratio: depth step / env cloud from depth (same work; the step also fits the support plane).

Per training item (``n_obs_steps`` = 2 frames per item, batch ``--batch``):
- cloud dataset: the preprocessor on a batch that stores the cloud and its geometric features
  (the generators' datasets): the geometry step passes through;
- depth dataset, cache cold / warm: the depth step on (B, 2, 1, 128, 128) float32 mm frames
  (LeRobotDataset's default output unit), ``cache_size`` 0 / all frames cached;
- geometry from the cloud: the geometry step on (B, 2, 512, 3) clouds (a depth dataset without
  stored ``observation.geometry`` pays it every item);
- one training step: ``GeodiffPolicy.forward`` + backward on the preprocessed batch (default config).
Ratios: (training step + preprocessing) / (training step + cloud-dataset preprocessing).
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch
from bench_geometry import median_ms as _median_ms  # run as a script: benchmarks/ is on sys.path

KEY = "observation.images.corner2_depth"


def median_ms(fn, repeats: int, warmup: int = 1) -> float:
    """bench_geometry's timer with one warm-up call by default."""
    return _median_ms(fn, repeats, warmup=warmup)


def collect_frames(num_frames: int):
    """(depth (H, W) float32 m, state (4,), env cloud (P, 3)) per frame, and the calibration."""
    import mujoco

    from lerobot_geodiff.calibration import Calibration, mujoco_camera_calibration
    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv

    env = MetaworldPointCloudEnv("pick-place-v3")
    rng = np.random.default_rng(0)
    frames, env_times, env_depth_times = [], [], []
    observation, _ = env.reset(seed=0)
    sim, renderer = env.unwrapped_metaworld, env._cloud_renderer
    camera_id = renderer.camera_ids[0]
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0
    depth_renderer = mujoco.Renderer(sim.model, renderer.spec.height, renderer.spec.width)
    depth_renderer.enable_depth_rendering()
    calibration = Calibration({KEY: mujoco_camera_calibration(sim.model, sim.data, camera_id, 128, 128)}, "world")
    from lerobot_geodiff.envs.pointcloud import camera_to_world, depth_to_camera_points, farthest_point_sample, workspace_mask

    spec = renderer.spec
    low = np.array(spec.workspace_low)
    low[2] = max(low[2], renderer.table_z + spec.table_margin)
    for index in range(num_frames):
        if index % 10 == 0:
            observation, _ = env.reset(seed=index)
        observation, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        env_times.append(median_ms(lambda: renderer(sim.data), 1, warmup=0))
        depth_renderer.update_scene(sim.data, camera=camera_id, scene_option=option)
        depth = depth_renderer.render().copy()

        def env_from_depth(depth=depth):
            points = camera_to_world(depth_to_camera_points(depth, sim.model.cam_fovy[camera_id]),
                                     sim.data.cam_xpos[camera_id], sim.data.cam_xmat[camera_id])
            return farthest_point_sample(points[workspace_mask(points, low, spec.workspace_high)], spec.num_points)

        env_depth_times.append(median_ms(env_from_depth, 1, warmup=0))
        frames.append((depth, observation["agent_pos"].copy(), observation["pointcloud"].copy()))
    depth_renderer.close()
    env.close()
    return frames, calibration, statistics.median(env_times), statistics.median(env_depth_times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.geometry import geometric_feature_dim
    from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
    from lerobot_geodiff.processor_geodiff import DepthToPointCloudProcessorStep, geometry_step, make_geodiff_pre_post_processors

    frames, calibration, env_ms, env_depth_ms = collect_frames(args.frames)
    step = DepthToPointCloudProcessorStep(depth_keys=(KEY,), calibration=calibration.to_dict(), depth_unit="mm")
    live = [torch.from_numpy(np.round(d * 1000).astype(np.uint16)[..., None]).permute(2, 0, 1)[None] for d, _, _ in frames]
    step_ms = statistics.median(median_ms(lambda x=x: step.observation({KEY: x}), args.repeats) for x in live)
    print(f"per decision (one 128x128 frame -> 512 points), median over {len(frames)} frames:")
    print(f"  env render + cloud      {env_ms:7.2f} ms")
    print(f"  env cloud from depth    {env_depth_ms:7.2f} ms")
    print(f"  depth step (uint16 mm)  {step_ms:7.2f} ms   ratio to env cloud from depth: {step_ms / env_depth_ms:.2f}x")

    cfg = GeodiffConfig(sigma_s=0.005, d_max=0.6, device="cpu")
    geo_dim = geometric_feature_dim(cfg.max_clusters)
    cfg.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (4,)),
                          "observation.pointcloud": PolicyFeature(FeatureType.STATE, (512, 3)),
                          "observation.geometry": PolicyFeature(FeatureType.STATE, (geo_dim,))}
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    stats = {"observation.state": {"min": torch.tensor([-0.5, 0.4, 0.0, -1.0]), "max": torch.tensor([0.5, 1.0, 0.5, 1.0])},
             "action": {"min": -torch.ones(4), "max": torch.ones(4)}}
    policy = GeodiffPolicy(cfg, dataset_stats=stats)
    pre, _ = make_geodiff_pre_post_processors(cfg, stats)
    rng = np.random.default_rng(1)
    picks = rng.integers(1, len(frames), size=args.batch)
    pairs = [(picks - 1), picks]  # n_obs_steps = 2 consecutive frames (resets every 10 make a few pairs cross)
    depth = torch.stack([torch.stack([torch.from_numpy(frames[i][0] * 1000) for i in idx]) for idx in pairs], 1)[:, :, None]
    state = torch.stack([torch.stack([torch.from_numpy(frames[i][1]) for i in idx]) for idx in pairs], 1)
    clouds = torch.stack([torch.stack([torch.from_numpy(frames[i][2]) for i in idx]) for idx in pairs], 1)
    geometry = geometry_step(cfg).observation({"observation.pointcloud": clouds, "observation.state": state})["observation.geometry"]
    cloud_batch = {"observation.state": state, "observation.pointcloud": clouds, "observation.geometry": geometry,
                   "action": torch.zeros(args.batch, cfg.horizon, 4), "action_is_pad": torch.zeros(args.batch, cfg.horizon, dtype=torch.bool)}

    cold = DepthToPointCloudProcessorStep(depth_keys=(KEY,), calibration=calibration.to_dict(), depth_unit="mm")
    warm = DepthToPointCloudProcessorStep(depth_keys=(KEY,), calibration=calibration.to_dict(), depth_unit="mm", cache_size=10_000)
    warm.observation({KEY: depth})
    cloud_pre_ms = median_ms(lambda: pre(dict(cloud_batch)), args.repeats)
    cold_ms = median_ms(lambda: cold.observation({KEY: depth}), 1, warmup=0)
    warm_ms = median_ms(lambda: warm.observation({KEY: depth}), args.repeats)
    geo_ms = median_ms(lambda: geometry_step(cfg).observation({"observation.pointcloud": clouds, "observation.state": state}), 1, warmup=0)
    processed = pre(dict(cloud_batch))

    def train_step():
        policy.zero_grad()
        loss, _ = policy.forward(processed)
        loss.backward()

    train_ms = median_ms(train_step, args.repeats)
    base = train_ms + cloud_pre_ms
    print(f"per training item (batch {args.batch}, 2 frames per item), ms per item:")
    for name, extra in (("cloud dataset (stored cloud + geometry)", 0.0), ("depth, cache cold", cold_ms),
                        ("depth, cache warm", warm_ms), ("geometry from the cloud", geo_ms),
                        ("depth cold + geometry", cold_ms + geo_ms), ("depth warm + geometry", warm_ms + geo_ms)):
        total = base + extra
        print(f"  {name:40s} preprocess {(cloud_pre_ms + extra) / args.batch:7.3f}  "
              f"step {total / args.batch:7.3f}   ratio to cloud dataset: {total / base:.2f}x")
    print(f"  (one training step alone: {train_ms:.0f} ms per batch)")


if __name__ == "__main__":
    main()
