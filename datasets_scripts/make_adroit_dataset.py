#!/usr/bin/env python
"""Generate Adroit (Door / Hammer / Pen) MPPI expert demonstrations with point clouds as LeRobotDataset v3.

Thin CLI over :mod:`lerobot_geodiff.data.adroit_dataset` (expert, selection, features, seeds, resume
and the ``meta/geodiff.json`` schema are documented there and in
:mod:`lerobot_geodiff.data.adroit_expert`). The tasks' action sizes differ, so each task is its own
dataset: ``<output>/<task>``, repo id ``--repo-id`` with ``{task}`` replaced. Paper Table I: 10 kept
of 50 per task::

    MUJOCO_GL=egl python datasets_scripts/make_adroit_dataset.py \\
        --tasks door,hammer,pen --episodes 10 --output data/adroit --repo-id local/adroit_pc_{task}

    # killed? continue without redoing finished candidates:
    ... --resume
    # upload with LeRobot's push_to_hub (dataset card included), one repo per task:
    ... --resume --push-to-hub --repo-id ORG/adroit_pc_{task}

Then train with ``lerobot-train --policy.type=geodiff --dataset.repo_id=local/adroit_pc_door
--dataset.root=data/adroit/door --env.type=adroit_pc --env.task=door``.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from lerobot_geodiff.features import GEOMETRY_OBS_MODES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", required=True, help="comma-separated Adroit tasks: door, hammer, pen (or all)")
    parser.add_argument("--episodes", type=int, default=10, help="demonstrations kept per task (N)")
    parser.add_argument("--candidate-factor", type=int, default=5, help="expert candidates per kept demo (paper: 5)")
    parser.add_argument("--output", required=True, help="parent directory; task T is written to OUTPUT/T")
    parser.add_argument("--repo-id", default="local/adroit_pc_{task}", help="dataset id ORG/NAME, '{task}' replaced")
    parser.add_argument("--base-seed", type=int, default=0, help="candidate i of every task uses layout seed base+i")
    parser.add_argument("--max-steps", type=int, default=200, help="episode cap (gymnasium-robotics: 200)")
    parser.add_argument("--expert-retries", type=int, default=2, help="reseeded planner retries of a failed candidate")
    parser.add_argument("--allow-failures", action="store_true",
                        help="fill up to N with the best failed candidates instead of keeping successes only")
    parser.add_argument("--no-head-strike-check", action="store_true",
                        help="hammer: accept successes whose nail travel is not credited to the hammer head")
    # MPPI (defaults: lerobot_geodiff.data.adroit_expert.MPPIConfig)
    parser.add_argument("--horizon", type=int, default=16, help="MPPI horizon, control steps")
    parser.add_argument("--samples", type=int, default=32, help="MPPI rollouts per control step")
    parser.add_argument("--sigma", type=float, default=0.25, help="MPPI knot noise std (normalized action units)")
    parser.add_argument("--knots", type=int, default=4, help="noise knots over the horizon")
    parser.add_argument("--filter-alpha", type=float, default=0.5, help="in-loop low-pass weight of a new action")
    parser.add_argument("--threads", type=int, default=0, help="mujoco.rollout threads (0 = calling thread)")
    # observations
    parser.add_argument("--num-points", type=int, default=512, help="points per cloud (P)")
    parser.add_argument("--camera", default="fixed", help="comma-separated MuJoCo camera name(s)")
    parser.add_argument("--depth-size", type=int, default=128, help="depth image side, pixels")
    parser.add_argument("--geometry-obs", choices=GEOMETRY_OBS_MODES, default="cloud",
                        help="record the point cloud, the raw depth frames (LeRobot depth features + "
                        "meta/geodiff_calibration.json), or both")
    parser.add_argument("--image", action="store_true", help="also store an RGB observation.image")
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--geometry-preset", choices=("policy", "table"), default="policy",
                        help="GeometryParams of observation.geometry (see adroit_dataset.adroit_geometry_params)")
    parser.add_argument("--sigma-s-horizon", type=int, default=15,
                        help="window of the sigma_s median (policy horizon - n_obs_steps + 1); 0 = whole episodes")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue an interrupted run / skip finished tasks")
    mode.add_argument("--overwrite", action="store_true", help="delete an existing output first")
    parser.add_argument("--keep-work-dir", action="store_true", help="keep OUTPUT/T.geodiff-work after success")
    parser.add_argument("--push-to-hub", action="store_true", help="upload each task with LeRobotDataset.push_to_hub")
    parser.add_argument("--private", action="store_true", help="private Hub repos (with --push-to-hub)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from lerobot_geodiff.data.adroit_dataset import AdroitDemoConfig, generate_adroit_dataset, push_adroit_dataset_to_hub
    from lerobot_geodiff.data.adroit_expert import MPPIConfig
    from lerobot_geodiff.data.generator import DatasetGenerationError
    from lerobot_geodiff.envs.adroit_pc import resolve_task_groups

    try:
        tasks = [task for names in resolve_task_groups(args.tasks).values() for task in names]
        if len(tasks) > 1 and "{task}" not in args.repo_id:
            raise ValueError(f"--repo-id {args.repo_id!r} needs a '{{task}}' placeholder for several tasks")
        mppi = MPPIConfig(
            horizon=args.horizon,
            num_samples=args.samples,
            noise_sigma=args.sigma,
            num_knots=args.knots,
            filter_alpha=args.filter_alpha,
            nthread=args.threads or None,
        )
        configs = [
            AdroitDemoConfig(
                task=task,
                output=Path(args.output) / task,
                repo_id=args.repo_id,
                episodes_per_task=args.episodes,
                candidate_factor=args.candidate_factor,
                base_seed=args.base_seed,
                max_steps=args.max_steps,
                expert_retries=args.expert_retries,
                mppi=mppi,
                num_points=args.num_points,
                camera_names=args.camera,
                depth_size=args.depth_size,
                geometry_obs=args.geometry_obs,
                with_image=args.image,
                image_size=args.image_size,
                geometry_preset=args.geometry_preset,
                sigma_s_horizon=args.sigma_s_horizon or None,
                require_success=not args.allow_failures,
                require_head_strike=not args.no_head_strike_check,
                resume=args.resume,
                overwrite=args.overwrite,
                keep_work_dir=args.keep_work_dir,
                show_progress=not args.no_progress,
            )
            for task in tasks
        ]
        for config in configs:
            report = generate_adroit_dataset(config)
            print(report.table())
            if args.push_to_hub:
                push_adroit_dataset_to_hub(config.output, config.repo_id, private=args.private)
                print(f"pushed {config.output} to https://huggingface.co/datasets/{config.repo_id}")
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
