"""Point-cloud environments registered as LeRobot env types.

Importing this package registers ``--env.type=metaworld_pc``
(:class:`~lerobot_geodiff.envs.metaworld_pc.MetaworldPointCloudEnvConfig`).
"""

from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv, MetaworldPointCloudEnvConfig

__all__ = ["MetaworldPointCloudEnv", "MetaworldPointCloudEnvConfig"]

# Adroit Door / Hammer / Pen (``--env.type=adroit_pc``).
from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv, AdroitPointCloudEnvConfig  # noqa: E402

__all__ += ["AdroitPointCloudEnv", "AdroitPointCloudEnvConfig"]
