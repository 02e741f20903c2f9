"""Policy speed figures on the CPU (prints a table; not a timed test).

- Training step (forward + backward + Adam step), batch 64, horizon 16, n_obs_steps 2, the same
  U-Net widths for every row: LeRobot ``diffusion`` (state + 29-d environment_state, i.e. the
  U-Net alone), the point-cloud encoder alone, GeoDiff without and with the physics loss.
  Target: GeoDiff within 1.2x of (DP + encoder).
- ``select_action`` latency of one decision (a fresh action chunk: clustering, N candidates in one
  DDIM-10 pass, scoring) for N = 1 and N = 5, interleaved decision by decision so that machine
  load hits them alike; one batched pass, no
  resampling (each resample, eq. 11's fallback when every candidate collides, adds one more).
  Target: N=5 under 1.5x of N=1.

- With ``--checkpoint``: a trained GeoDiff checkpoint rolled out on Meta-World layouts no demo used
  (``--task``, ``--seeds``) once per ``--inference-steps`` value (DDIM 10 / 4 / 2 on the same
  weights, issue 25 item 4): ms per decision (a fresh chunk: preprocessor with clustering,
  N candidates, selection; median and mean over all decisions), decisions per episode and success.
  Target: <= 60 ms per decision on one thread with success within noise of DDIM 10.

    python benchmarks/bench_policy.py [--threads 2] [--batch 64] [--points 512] [--repeats 10] [--skip-train]
    python benchmarks/bench_policy.py --threads 1 --checkpoint DIR/pretrained_model --task pick-place-v3 \
        [--seeds 100000:100005] [--inference-steps 10,4,2]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.geometry import GeometryParams, geometric_feature_dim, geometric_feature_vector
from lerobot_geodiff.encoders import PointCloudEncoder
from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

GEOMETRY_DIM = geometric_feature_dim(GeometryParams().max_clusters)


def scene_cloud(rng: np.random.Generator, num_points: int) -> np.ndarray:
    """Object blob + wall + arm-like column, metres, like a cropped Meta-World cloud."""
    n = num_points // 3
    obj = np.array([0.0, 0.65, 0.02]) + rng.normal(scale=0.01, size=(n, 3))
    wall = np.c_[rng.uniform(0.15, 0.2, n), rng.uniform(0.5, 0.8, n), rng.uniform(0, 0.2, n)]
    arm = np.c_[rng.normal(0.0, 0.02, num_points - 2 * n), rng.normal(0.55, 0.02, num_points - 2 * n),
                rng.uniform(0.25, 0.6, num_points - 2 * n)]
    return np.concatenate([obj, wall, arm]).astype(np.float32)


def time_it(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def geodiff_config(num_points: int, **overrides) -> GeodiffConfig:
    cfg = GeodiffConfig(pointcloud_num_points=num_points, sigma_s=0.005, d_max=0.6, device="cpu", **overrides)
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (num_points, 3)),
        "observation.geometry": PolicyFeature(FeatureType.STATE, (GEOMETRY_DIM,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    return cfg


def stats(num_points: int) -> dict:
    return {
        "observation.state": {"min": torch.tensor([-0.5, 0.4, 0.0, -1.0]), "max": torch.tensor([0.5, 1.0, 0.5, 1.0])},
        "observation.pointcloud": {"min": torch.tensor([-0.5, 0.4, 0.0]).expand(num_points, 3),
                                   "max": torch.tensor([0.5, 1.0, 0.5]).expand(num_points, 3)},
        "action": {"min": -torch.ones(4), "max": torch.ones(4)},
    }


def training_batch(rng, batch: int, num_points: int) -> dict:
    cloud = scene_cloud(rng, num_points)
    ee = np.array([0.0, 0.6, 0.2], np.float32)
    geo = geometric_feature_vector(cloud, ee, GeometryParams()).vector
    return {
        "observation.pointcloud": torch.from_numpy(cloud).expand(batch, 2, num_points, 3).contiguous(),
        "observation.geometry": torch.from_numpy(geo).expand(batch, 2, GEOMETRY_DIM).contiguous(),
        "observation.state": torch.rand(batch, 2, 4) * 2 - 1,
        "observation.environment_state": torch.rand(batch, 2, GEOMETRY_DIM),
        "action": torch.rand(batch, 16, 4) * 2 - 1,
        "action_is_pad": torch.zeros(batch, 16, dtype=torch.bool),
        "task": ["pick and place the puck"] * batch,
    }


def train_step_fn(policy, batch):
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-4)

    def step():
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--points", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--skip-train", action="store_true", help="only the decision latencies")
    parser.add_argument("--checkpoint", help="a GeoDiff pretrained_model directory: time its rollouts instead")
    parser.add_argument("--task", default="pick-place-v3", help="Meta-World task of --checkpoint's rollouts")
    parser.add_argument("--seeds", default="100000:100005", help="layouts START:STOP of --checkpoint's rollouts")
    parser.add_argument("--inference-steps", default="10,4,2", help="DDIM step counts of --checkpoint's rollouts")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.checkpoint:
        start, stop = (int(v) for v in args.seeds.split(":"))
        checkpoint_decisions(args.checkpoint, args.task, range(start, stop),
                             [int(k) for k in args.inference_steps.split(",")], args.threads)
        return
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    batch = training_batch(rng, args.batch, args.points)
    rows = []

    t_full = t_dp = t_enc = None
    if not args.skip_train:
        dp_cfg = DiffusionConfig(horizon=16, n_action_steps=8, down_dims=(64, 128, 256), device="cpu",
                                 pretrained_backbone_weights=None)
        dp_cfg.input_features = {
            "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (GEOMETRY_DIM,)),
        }
        dp_cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
        dp = DiffusionPolicy(dp_cfg)
        dp_batch = {k: batch[k] for k in ("observation.state", "observation.environment_state", "action", "action_is_pad")}
        t_dp = time_it(train_step_fn(dp, dp_batch), args.repeats)
        rows.append(("train step: LeRobot diffusion (U-Net only)", t_dp))

        defaults = GeodiffConfig()
        encoder = PointCloudEncoder(defaults.pointcloud_encoder_dims, defaults.pointcloud_feature_dim)
        enc_opt = torch.optim.Adam(encoder.parameters())
        clouds = batch["observation.pointcloud"][:, -defaults.pointcloud_obs_steps :]

        def encoder_step():
            loss = encoder(clouds).square().mean()
            enc_opt.zero_grad()
            loss.backward()
            enc_opt.step()

        t_enc = time_it(encoder_step, args.repeats)
        rows.append((f"train step: point-cloud encoder alone {defaults.pointcloud_encoder_dims}", t_enc))
        for label, overrides in (("GeoDiff, no physics loss", dict(use_physics_loss=False)), ("GeoDiff (full)", {})):
            policy = GeodiffPolicy(geodiff_config(args.points, **overrides), dataset_stats=stats(args.points))
            t = time_it(train_step_fn(policy, batch), args.repeats)
            rows.append((f"train step: {label}", t))
        t_full = rows[-1][1]

    deciders = {}
    for n in (1, 5):
        # No resampling: this untrained policy's candidates all collide with the scene, so with
        # max_resamples=2 every N = 5 decision would run three batched passes instead of one (the
        # --checkpoint mode times trained decisions with the configured resample rule).
        cfg = geodiff_config(args.points, num_candidates=n, max_resamples=0)
        policy = GeodiffPolicy(cfg, dataset_stats=stats(args.points))
        policy.eval()
        pre, _ = make_geodiff_pre_post_processors(cfg, stats(args.points))
        observation = {
            "observation.pointcloud": torch.from_numpy(scene_cloud(rng, args.points)).unsqueeze(0),
            "observation.state": torch.tensor([[0.0, 0.6, 0.2, 0.5]]),
            "task": ["pick and place the puck"],
        }
        def decide(policy=policy, pre=pre, observation=observation):
            policy.reset()  # empty action queue -> a full decision every call
            policy.select_action(pre(observation))

        deciders[n] = decide
    samples = {key: [] for key in deciders}
    for decide in deciders.values():
        decide(), decide()  # warm-up
    for _ in range(args.repeats):
        for key, decide in deciders.items():
            start = time.perf_counter()
            decide()
            samples[key].append(time.perf_counter() - start)
    latencies = {key: float(np.median(values)) for key, values in samples.items()}
    for n, seconds in latencies.items():
        rows.append((f"select_action decision, N={n}", seconds))

    print(f"# bench_policy: {platform.processor() or platform.machine()}, torch threads {args.threads}, "
          f"batch {args.batch}, {args.points} points, U-Net down_dims (64, 128, 256)")
    print(f"{'what':52s} {'ms':>9s}")
    for what, seconds in rows:
        print(f"{what:52s} {seconds * 1e3:9.1f}")
    if t_full is not None:
        print(f"GeoDiff train step / (DP + encoder): {t_full / (t_dp + t_enc):.2f} (target <= 1.2)")
    print(f"select_action N=5 / N=1: {latencies[5] / latencies[1]:.2f} (target <= 1.5)")


def checkpoint_decisions(checkpoint: str, task: str, seeds, inference_steps: list[int], threads: int) -> None:
    """Roll ``checkpoint`` out on ``seeds`` once per DDIM step count and print its decision cost."""
    import json
    from pathlib import Path

    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnvConfig
    from lerobot_geodiff.evaluation import evaluate_checkpoint

    config = json.loads((Path(checkpoint) / "config.json").read_text())
    goal = "observation.goal" in config["input_features"]
    env_cfg = MetaworldPointCloudEnvConfig(task=task, goal_observable=goal, video=False)
    print(f"# bench_policy --checkpoint {checkpoint}: {platform.processor() or platform.machine()}, torch threads "
          f"{threads}, {task} layouts {seeds.start}..{seeds.stop - 1}, N = {config['num_candidates']}, horizon "
          f"{config['horizon']} / {config['n_action_steps']} executed, prediction {config['prediction_type']}")
    print(f"{'DDIM steps':>10s} {'ms/decision median':>19s} {'mean':>7s} {'decisions/episode':>18s} {'success':>8s}")
    for steps in inference_steps:
        result = evaluate_checkpoint(checkpoint, env_cfg, seeds, sigma_s=config["sigma_s"],
                                     policy_overrides={"num_inference_steps": steps})
        episodes = result["episodes"]
        ms = np.concatenate([e["decision_ms"] for e in episodes])
        print(f"{steps:10d} {np.median(ms):19.1f} {ms.mean():7.1f} {np.mean([e['decisions'] for e in episodes]):18.1f} "
              f"{sum(e['success'] for e in episodes):4d}/{len(episodes)}", flush=True)


if __name__ == "__main__":
    main()
