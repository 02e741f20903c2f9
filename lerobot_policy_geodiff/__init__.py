"""Entry module that LeRobot's plugin discovery imports by distribution name.

``lerobot.utils.import_utils.register_third_party_plugins`` imports ``lerobot_policy_geodiff``;
importing it registers the ``geodiff`` policy config, its processor steps and the point-cloud
env configs, all defined in :mod:`lerobot_geodiff`.
"""

import lerobot_geodiff  # noqa: F401  (import registers everything)
from lerobot_geodiff import *  # noqa: F401,F403
