"""The feature keys GeoDiff's envs, datasets and policy share (one definition each).

LeRobot's ``preprocess_observation`` turns an env observation ``pointcloud`` into
``observation.pointcloud`` (any non-image key ``k`` becomes ``observation.k``); the generators
record the same keys, and the policy reads them.
"""

OBS_POINTCLOUD = "observation.pointcloud"
# 1.0 where a cloud point lies on the robot itself (the env's self-filter, envs/robot_body.py).
OBS_POINTCLOUD_ROBOT_MASK = "observation.pointcloud_robot_mask"
# The geometric feature vector of eq. 2 (geometry.geometric_feature_vector).
OBS_GEOMETRY = "observation.geometry"
# The task object's true position from the simulator (labels and d_max only; never a policy input).
LABEL_TARGET_POSITION = "label.target_position"
