"""GeoDiff: a geometry-conditioned diffusion policy for LeRobot (see README.md).

Importing this package registers with LeRobot's draccus registries:
- the policy config ``geodiff`` (:class:`GeodiffConfig`),
- its custom processor steps (so checkpoints reload them),
- the point-cloud env configs (``metaworld_pc``, ``adroit_pc``).

It also applies :mod:`lerobot_geodiff.lerobot_compat` (output-preserving LeRobot speed-ups and
checkpoint-path checks).
"""

from lerobot_geodiff.lerobot_compat import patch_dataset_reader_column_queries, patch_pretrained_config_checks

# Output-preserving speed-up of LeRobot's dataset reads (10x for point-cloud datasets).
patch_dataset_reader_column_queries()
# Named errors for a missing --policy.path or an unreadable config.json (valid ones load as before).
patch_pretrained_config_checks()

from lerobot_geodiff.configuration_geodiff import GeodiffConfig  # noqa: E402
from lerobot_geodiff.processor_geodiff import (  # noqa: E402
    GeometricFeaturesProcessorStep,
    make_geodiff_pre_post_processors,
)

__all__ = ["GeodiffConfig", "GeometricFeaturesProcessorStep", "make_geodiff_pre_post_processors"]

# Env configs register themselves on import; keep this import last so the policy half of the
# package works even where an env's simulator is broken (the error surfaces at env creation).
from lerobot_geodiff import envs  # noqa: E402,F401
