"""Point-cloud environments registered as LeRobot env types.

Importing this package registers ``--env.type=metaworld_pc``
(:class:`~lerobot_geodiff.envs.metaworld_pc.MetaworldPointCloudEnvConfig`) and ``--env.type=adroit_pc``
(:class:`~lerobot_geodiff.envs.adroit_pc.AdroitPointCloudEnvConfig`). A suite whose simulator
cannot be imported (a broken metaworld or gymnasium-robotics install) is skipped with a warning
and its error kept in :data:`IMPORT_ERRORS`, so the policy half of the plugin still imports.
"""

import importlib
import logging

logger = logging.getLogger(__name__)

_SUITES = {
    "metaworld_pc": ("lerobot_geodiff.envs.metaworld_pc", ("MetaworldPointCloudEnv", "MetaworldPointCloudEnvConfig")),
    "adroit_pc": ("lerobot_geodiff.envs.adroit_pc", ("AdroitPointCloudEnv", "AdroitPointCloudEnvConfig")),
}
# env type -> the exception its import raised.
IMPORT_ERRORS: dict[str, BaseException] = {}
__all__ = ["IMPORT_ERRORS"]

for _env_type, (_module_name, _names) in _SUITES.items():
    try:
        _module = importlib.import_module(_module_name)
    except Exception as _err:  # noqa: BLE001 - any simulator failure must not break the policy import
        IMPORT_ERRORS[_env_type] = _err
        logger.warning("lerobot_geodiff: env type %r is unavailable (%s: %s).", _env_type, type(_err).__name__, _err)
        continue
    for _name in _names:
        globals()[_name] = getattr(_module, _name)
        __all__.append(_name)

# LeRobot 0.7 builds envs through a simulator integration module found by its path.
from lerobot_geodiff.envs import integration as _integration  # noqa: E402

_integration.register()
