#!/usr/bin/env python
"""Generate Adroit (Door / Hammer / Pen) MPPI expert demonstrations with point clouds as LeRobotDataset v3.

Thin CLI over :mod:`lerobot_geodiff.data.adroit_dataset` (expert, selection, features, seeds, resume
and the ``meta/geodiff.json`` schema are documented there and in
:mod:`lerobot_geodiff.data.adroit_expert`). The flags are the fields of
:class:`~lerobot_geodiff.data.adroit_dataset.AdroitDatasetsConfig` (its Adroit settings, the
shared :class:`~lerobot_geodiff.data.generator.DemoConfig` fields and the nested
``--mppi.*`` :class:`~lerobot_geodiff.data.adroit_expert.MPPIConfig`), parsed with draccus like
LeRobot's own scripts (:mod:`lerobot_geodiff.data.cli`): ``--help`` lists them. The tasks' action
sizes differ, so each task is its own dataset: ``<output>/<task>``, repo id ``--repo_id`` with
``{task}`` replaced. Paper Table I: 10 kept of 50 per task::

    MUJOCO_GL=egl python datasets_scripts/make_adroit_dataset.py \\
        --tasks=door,hammer,pen --episodes_per_task=10 --output=data/adroit --repo_id='local/adroit_pc_{task}'

    # killed? continue without redoing finished candidates:
    ... --resume=true
    # upload with LeRobot's push_to_hub (dataset card included), one repo per task:
    ... --resume=true --push_to_hub=true --repo_id='ORG/adroit_pc_{task}'

Then train with ``lerobot-train --policy.type=geodiff --dataset.repo_id=local/adroit_pc_door
--dataset.root=data/adroit/door --env.type=adroit_pc --env.task=door``.

Exit status: 0 done, 2 bad settings or a refused output (the problem on stderr), 130 interrupted.
"""

from __future__ import annotations

import logging
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from lerobot_geodiff.data.adroit_dataset import AdroitDatasetsConfig, generate_adroit_dataset
    from lerobot_geodiff.data.cli import parse_config
    from lerobot_geodiff.data.generator import DatasetGenerationError

    output = None
    try:
        config = parse_config(AdroitDatasetsConfig, argv)
        output = config.output
        for task_config in config.task_configs:
            report = generate_adroit_dataset(task_config)
            print(report.table())
            if task_config.push_to_hub:
                print(f"pushed {task_config.output} to https://huggingface.co/datasets/{task_config.repo_id}")
    except (ValueError, DatasetGenerationError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Recorded episodes are saved atomically in the work directory; nothing finished is lost.
        print(f"interrupted: rerun the same command with --resume=true to continue ({output}).", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
