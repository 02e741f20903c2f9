#!/usr/bin/env python
"""Generate Meta-World scripted demonstrations with point clouds as a LeRobotDataset v3.

Thin CLI over :mod:`lerobot_geodiff.data.metaworld_demos` (procedure, features, seeds, resume and
the ``meta/geodiff.json`` schema are documented there). Example (paper Table I: 10 kept of 50)::

    MUJOCO_GL=egl python datasets_scripts/make_metaworld_dataset.py \\
        --tasks pick-place-v3,push-v3 --episodes 10 --output data/mw --repo-id local/metaworld_pc

    # killed? continue without duplicates:
    ... --resume
    # upload with LeRobot's push_to_hub (dataset card included):
    ... --resume --push-to-hub --repo-id ORG/NAME

Then train with ``lerobot-train --policy.type=geodiff --dataset.repo_id=local/metaworld_pc
--dataset.root=data/mw --env.type=metaworld_pc --env.task=pick-place-v3,push-v3``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from lerobot_geodiff.features import GEOMETRY_OBS_MODES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", required=True, help="comma-separated Meta-World v3 tasks or difficulty groups (easy, medium, hard, very_hard), "
                        "e.g. pick-place-v3,push-v3")
    parser.add_argument("--episodes", type=int, default=10, help="demonstrations kept per task (N)")
    parser.add_argument("--candidate-factor", type=int, default=5, help="scripted rollouts per kept demo (paper: 5)")
    parser.add_argument("--output", required=True, help="dataset root directory")
    parser.add_argument("--repo-id", default="local/metaworld_pc", help="dataset id, ORG/NAME")
    parser.add_argument("--base-seed", type=int, default=0, help="candidate i of every task uses layout seed base+i")
    parser.add_argument("--max-steps", type=int, default=500, help="episode cap (Meta-World horizon 500)")
    parser.add_argument("--num-points", type=int, default=512, help="points per cloud (P)")
    parser.add_argument("--camera", default="corner2", help="comma-separated MuJoCo camera name(s)")
    parser.add_argument("--depth-size", type=int, default=128, help="depth image side, pixels")
    parser.add_argument("--geometry-obs", choices=GEOMETRY_OBS_MODES, default="cloud",
                        help="record the point cloud, the raw depth frames (LeRobot depth features + "
                        "meta/geodiff_calibration.json), or both")
    parser.add_argument("--image", action="store_true", help="also store an RGB observation.image")
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--sigma-s-horizon", type=int, default=15,
                        help="window of the extra windowed kappa median in meta/geodiff.json "
                        "(policy horizon - n_obs_steps + 1); 0 = none. sigma_s is the per-episode median")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue / extend an existing output")
    mode.add_argument("--overwrite", action="store_true", help="delete an existing output first")
    parser.add_argument("--keep-work-dir", action="store_true", help="keep <output>.geodiff-work after success")
    parser.add_argument("--push-to-hub", action="store_true", help="upload with LeRobotDataset.push_to_hub")
    parser.add_argument("--private", action="store_true", help="private Hub repo (with --push-to-hub)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from lerobot_geodiff.data import (
        DatasetGenerationError,
        DemoGenerationConfig,
        generate_metaworld_dataset,
        push_dataset_to_hub,
    )

    try:
        config = DemoGenerationConfig(
            tasks=args.tasks,
            output=args.output,
            repo_id=args.repo_id,
            episodes_per_task=args.episodes,
            candidate_factor=args.candidate_factor,
            base_seed=args.base_seed,
            max_steps=args.max_steps,
            num_points=args.num_points,
            camera_names=args.camera,
            depth_size=args.depth_size,
            geometry_obs=args.geometry_obs,
            with_image=args.image,
            image_size=args.image_size,
            sigma_s_horizon=args.sigma_s_horizon or None,
            resume=args.resume,
            overwrite=args.overwrite,
            keep_work_dir=args.keep_work_dir,
            show_progress=not args.no_progress,
        )
        report = generate_metaworld_dataset(config)
        print(report.table())
        if args.push_to_hub:
            push_dataset_to_hub(config.output, args.repo_id, private=args.private)
            print(f"pushed {config.output} to https://huggingface.co/datasets/{args.repo_id}")
    except (ValueError, DatasetGenerationError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Recorded episodes are saved atomically in the work directory; nothing finished is lost.
        print(f"interrupted: rerun the same command with --resume to continue ({args.output}).", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
