"""GeoDiff: a geometry-conditioned diffusion policy for LeRobot (see README.md).

Importing this package registers with LeRobot's draccus registries:
- the policy config ``geodiff`` (:class:`GeodiffConfig`),
- its custom processor steps (so checkpoints reload them),
- the point-cloud env configs (``metaworld_pc``).
"""

from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.processor_geodiff import GeometricFeaturesProcessorStep, make_geodiff_pre_post_processors

__all__ = ["GeodiffConfig", "GeometricFeaturesProcessorStep", "make_geodiff_pre_post_processors"]

# Env configs register themselves on import; keep this import last so the policy half of the
# package works even where an env's simulator is broken (the error surfaces at env creation).
from lerobot_geodiff import envs  # noqa: E402,F401
