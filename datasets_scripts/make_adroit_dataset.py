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

Demos a policy can imitate (issue 44; each off by default, flags of ``AdroitSettings``;
``docs/benchmarks.md`` "Adroit demos a policy can imitate")::

    ... --action_repeat=2            # each action held 2 env steps (then evaluate with --env.action_repeat=2)
    ... --mppi.gap_cost=0.3          # MPPI cost on the commanded-target / joint gap
    ... --dart_noise=0.05            # DART: executed = action + N(0, 0.05^2), label = the clean action
    ... --require_noise_robust=0.05  # keep successes whose open-loop replay with 0.05 noise succeeds
                                     # 3 of 5 times (--noise_robust_successes / --noise_robust_replays)

Then train with ``lerobot-train --policy.type=geodiff --dataset.repo_id=local/adroit_pc_door
--dataset.root=data/adroit/door --env.type=adroit_pc --env.task=door``.

Exit status (:func:`lerobot_geodiff.data.cli.run_generator`): 0 done, 2 bad settings or a refused
output (the problem on stderr), 130 interrupted.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> int:
    from lerobot_geodiff.data import adroit_dataset
    from lerobot_geodiff.data.cli import run_generator

    return run_generator(adroit_dataset.AdroitDatasetsConfig, adroit_dataset.generate_adroit_dataset, argv,
                         task_configs=lambda config: config.task_configs)


if __name__ == "__main__":
    sys.exit(main())
