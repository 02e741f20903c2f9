"""GeoDiff: a geometry-conditioned diffusion policy for LeRobot (see README.md).

Importing this package registers with LeRobot's draccus registries:
- the policy config ``geodiff`` (:class:`GeodiffConfig`),
- its custom processor steps (so checkpoints reload them),
- the point-cloud env configs (``metaworld_pc``, ``adroit_pc``).

It also applies three patches of :mod:`lerobot_geodiff.patches`: the checkpoint-path check (named
errors for a missing ``--policy.path`` or an unreadable config.json; valid ones load as before),
the checkpoint validation of ``lerobot-eval`` (a GeoDiff checkpoint is admitted on the
features its preprocessor derives) and the model card (a pushed GeoDiff checkpoint's README.md
holds its config, dataset, training length and evaluation: :mod:`lerobot_geodiff.model_card`). The other patches there are applied where they are needed (a
GeoDiff policy's dataset reads, the ``metaworld_pc`` simulator); with
``GEODIFF_PATCH_DATASET_READS=1`` the frame cache is applied at import, for any policy's training
(the benchmark's LeRobot ``diffusion`` baseline).
"""

import os

from lerobot_geodiff.patches import (
    patch_checkpoint_validation,
    patch_dataset_reads,
    patch_model_card,
    patch_pretrained_config_checks,
)

patch_pretrained_config_checks()
patch_checkpoint_validation()
patch_model_card()
if os.environ.get("GEODIFF_PATCH_DATASET_READS") == "1":
    patch_dataset_reads()

from lerobot_geodiff.configuration_geodiff import GeodiffConfig  # noqa: E402
from lerobot_geodiff.processor_geodiff import (  # noqa: E402
    GeometricFeaturesProcessorStep,
    make_geodiff_pre_post_processors,
)

__all__ = ["GeodiffConfig", "GeometricFeaturesProcessorStep", "make_geodiff_pre_post_processors"]

# Env configs register themselves on import; keep this import last and guarded so the policy half
# of the package works even where an env's simulator is broken (lerobot_geodiff.envs.IMPORT_ERRORS
# says which, and --env.type=metaworld_pc / adroit_pc is then unknown to LeRobot).
from lerobot_geodiff import envs  # noqa: E402,F401
