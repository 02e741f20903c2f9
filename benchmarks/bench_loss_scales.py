"""Scale of each term of GeoDiff's training loss (eq. 12) and its share of the gradient.

For each ``physics_loss_units`` ("metres" = eqs. 15-17 as printed, "normalized" = in units of
sigma_s, d_max and the SDF point radius), trains the default GeodiffConfig in-process on a
dataset (batch 64, Adam, LeRobot's DiffusionConfig optimiser preset) and prints, at a few steps,
every term's value (lambda-weighted as trained) and the norm of its gradient on the U-Net output,
as a share of the sum of those norms: a term whose share is ~0 does not change the policy.

    python benchmarks/bench_loss_scales.py --dataset data/mw_pp [--steps 300] [--at 0,100,300]

Needs a dataset made by ``datasets_scripts/make_metaworld_dataset.py`` (it is made here, 10
pick-place demos, when ``--dataset`` does not exist).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch

TERMS = ("loss_recon", "loss_cont", "loss_goal", "loss_col")


def load(dataset_root: Path, units: str, lambdas: str | None = None):
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.utils.feature_utils import dataset_to_policy_features
    from lerobot.configs.types import FeatureType

    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
    from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

    meta = LeRobotDatasetMetadata("local/bench", root=dataset_root)
    extra = {}
    if lambdas:
        extra = dict(zip(("lambda_smooth", "lambda_goal", "lambda_collision"), map(float, lambdas.split(",")), strict=True))
    cfg = GeodiffConfig(device="cpu", physics_loss_units=units, **extra)
    features = dataset_to_policy_features(meta.features)
    cfg.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {k: f for k, f in features.items() if k not in cfg.output_features and k.startswith("observation.")
                          and f.type is not FeatureType.VISUAL}
    dataset = LeRobotDataset("local/bench", root=dataset_root, delta_timestamps=resolve_delta_timestamps(cfg, meta))
    policy = GeodiffPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    pre, _ = make_geodiff_pre_post_processors(cfg, meta.stats)
    return cfg, dataset, policy, pre


def measure(policy, pre, batch) -> dict[str, tuple[float, float]]:
    """term -> (lambda-weighted value, grad norm on the U-Net output)."""
    cfg = policy.config
    terms = policy.diffusion.loss_terms(pre(batch))
    weights = {"loss_recon": 1.0, "loss_cont": cfg.lambda_phys * cfg.lambda_smooth,
               "loss_goal": cfg.lambda_phys * cfg.lambda_goal, "loss_col": cfg.lambda_phys * cfg.lambda_collision}
    out = {}
    for name in TERMS:
        if name not in terms:
            continue
        weighted = weights[name] * terms[name]
        (grad,) = torch.autograd.grad(weighted, terms["pred"], retain_graph=True, allow_unused=True)
        out[name] = (float(weighted.detach()), 0.0 if grad is None else float(grad.norm()))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", default="data/mw_pp")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--at", default="0,100,300", help="steps at which to measure")
    parser.add_argument("--measure-batches", type=int, default=4)
    parser.add_argument("--units", default="metres,normalized")
    parser.add_argument("--lambdas", default=None, help="lambda_s,lambda_g,lambda_c (default: GeodiffConfig's)")
    args = parser.parse_args(argv)
    root = Path(args.dataset)
    if not root.exists():
        subprocess.run([sys.executable, "datasets_scripts/make_metaworld_dataset.py", "--tasks=pick-place-v3",
                        "--episodes_per_task=10", f"--output={root}", "--repo_id=local/bench"], check=True)
    at = sorted({int(s) for s in args.at.split(",")})
    torch.manual_seed(0)
    print(f"dataset {root}; batch 64; lambdas as in GeodiffConfig unless --lambdas")
    for units in args.units.split(","):
        cfg, dataset, policy, pre = load(root, units, args.lambdas)
        print(f"\n== physics_loss_units={units}  (sigma_s={cfg.sigma_s:.2e} m, d_max={cfg.d_max:.3f} m, "
              f"sdf radius={cfg.sdf_point_radius} m; lambda_phys={cfg.lambda_phys}, lambda_s={cfg.lambda_smooth}, "
              f"lambda_g={cfg.lambda_goal}, lambda_c={cfg.lambda_collision})")
        print(f"{'step':>5} " + " ".join(f"{t + ' value':>16} {'grad share':>10}" for t in TERMS))
        loader = torch.utils.data.DataLoader(dataset, batch_size=64, shuffle=True, num_workers=0, drop_last=True)
        optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
        step, iterator = 0, iter(loader)

        def next_batch():
            nonlocal iterator
            try:
                return next(iterator)
            except StopIteration:
                iterator = iter(loader)
                return next(iterator)

        while True:
            if step in at:
                torch.manual_seed(1234)
                sums = {t: [0.0, 0.0] for t in TERMS}
                for _ in range(args.measure_batches):
                    for name, (value, norm) in measure(policy, pre, next_batch()).items():
                        sums[name][0] += value / args.measure_batches
                        sums[name][1] += norm / args.measure_batches
                total = sum(v[1] for v in sums.values()) or 1.0
                print(f"{step:>5} " + " ".join(f"{sums[t][0]:>16.3e} {sums[t][1] / total:>10.1%}" for t in TERMS),
                      flush=True)
            if step >= at[-1]:
                break
            loss, _ = policy.forward(pre(next_batch()))
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
            optimizer.step()
            step += 1


if __name__ == "__main__":
    main()
