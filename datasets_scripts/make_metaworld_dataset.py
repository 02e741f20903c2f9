#!/usr/bin/env python
"""Generate Meta-World scripted demonstrations with point clouds as a LeRobotDataset v3.

Thin CLI over :mod:`lerobot_geodiff.data.metaworld_demos` (procedure, features, seeds, resume and
the ``meta/geodiff.json`` schema are documented there). The flags are the fields of
:class:`~lerobot_geodiff.data.metaworld_demos.DemoGenerationConfig` (and of its base
:class:`~lerobot_geodiff.data.generator.DemoConfig`), parsed with draccus like LeRobot's own
scripts (:mod:`lerobot_geodiff.data.cli`): ``--help`` lists them. Example (paper Table I: 10 kept
of 50)::

    MUJOCO_GL=egl python datasets_scripts/make_metaworld_dataset.py \\
        --tasks=pick-place-v3,push-v3 --episodes_per_task=10 --output=data/mw --repo_id=local/metaworld_pc

    # killed? continue without duplicates:
    ... --resume=true
    # upload with LeRobot's push_to_hub (dataset card included):
    ... --resume=true --push_to_hub=true --repo_id=ORG/NAME

Then train with ``lerobot-train --policy.type=geodiff --dataset.repo_id=local/metaworld_pc
--dataset.root=data/mw --env.type=metaworld_pc --env.task=pick-place-v3,push-v3``.

Exit status (:func:`lerobot_geodiff.data.cli.run_generator`): 0 done, 2 bad settings or a refused
output (the problem on stderr), 130 interrupted.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> int:
    import lerobot_geodiff.data as data
    from lerobot_geodiff.data.cli import run_generator

    return run_generator(data.DemoGenerationConfig, data.generate_metaworld_dataset, argv)


if __name__ == "__main__":
    sys.exit(main())
