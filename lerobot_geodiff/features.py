"""The feature keys GeoDiff's envs, datasets and policy share (one definition each).

LeRobot's ``preprocess_observation`` turns an env observation ``pointcloud`` into
``observation.pointcloud`` (any non-image key ``k`` becomes ``observation.k``); the generators
record the same keys, and the policy reads them.
"""

OBS_POINTCLOUD = "observation.pointcloud"
# (B, [S,] P) 0/1: 1 where a cloud point lies on the robot itself, from the env's self-filter (its
# own geoms at its joint state, envs/robot_body.py); datasets store it per frame. Not obstacles
# (geometry.obstacle_mask).
OBS_POINTCLOUD_ROBOT_MASK = "observation.pointcloud_robot_mask"
# The geometric feature vector of eq. 2 (geometry.geometric_feature_vector).
OBS_GEOMETRY = "observation.geometry"
# The task's goal position (3,), world frame, metres: an opt-in input where the camera cannot see
# the goal (``--env.goal_observable=true``; Meta-World's fully observable ``obs[36:39]``).
OBS_GOAL = "observation.goal"
# The task object's true position from the simulator (labels and d_max only; never a policy input).
LABEL_TARGET_POSITION = "label.target_position"


def camera_list(camera_names: str) -> list[str]:
    """``"a, b"`` -> ``["a", "b"]``: the envs' and generators' comma-separated MuJoCo camera names."""
    return [name.strip() for name in camera_names.split(",") if name.strip()]


def depth_feature_key(camera_name: str) -> str:
    """The depth-map feature of a MuJoCo camera, ``observation.images.<camera>_depth`` (the key
    LeRobot gives a depth camera ``<camera>_depth``); the env observation is the same key without
    the ``observation.`` prefix, which ``preprocess_observation`` adds."""
    return f"observation.images.{camera_name}_depth"


# Ways a point-cloud env shows the scene geometry and a generator records it: the (P, 3) cloud,
# the raw depth frames (LeRobot depth features + the calibration file), or both.
GEOMETRY_OBS_MODES = ("cloud", "depth", "both")


def check_geometry_obs(mode: str) -> str:
    """``mode`` if it is one of :data:`GEOMETRY_OBS_MODES`, else ValueError naming them."""
    if mode not in GEOMETRY_OBS_MODES:
        raise ValueError(f"`geometry_obs` must be one of {list(GEOMETRY_OBS_MODES)}, got {mode!r}.")
    return mode
