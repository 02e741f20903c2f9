"""The robot's self-filter (cloud points on its own geoms) and the contact-based collision metric."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from lerobot_geodiff.envs.robot_body import ContactMonitor, RobotBody, body_subtree

# A robot (base -> link -> finger) above a table, a free object resting on the table, and a wall.
MJCF = """
<mujoco>
  <worldbody>
    <body name="table"><geom name="table_top" type="box" size="0.5 0.5 0.02" pos="0 0 -0.02"/></body>
    <body name="robot_base" pos="0 0 0.3">
      <joint name="slide_x" type="slide" axis="1 0 0"/>
      <geom name="base" type="box" size="0.02 0.02 0.05"/>
      <body name="finger" pos="0 0 -0.1">
        <geom name="finger" type="box" size="0.01 0.01 0.04"/>
      </body>
    </body>
    <body name="object" pos="0.2 0 0.03">
      <freejoint/>
      <geom name="object" type="box" size="0.03 0.03 0.03"/>
    </body>
    <body name="wall" pos="-0.2 0 0.1"><geom name="wall" type="box" size="0.01 0.3 0.1"/></body>
  </worldbody>
</mujoco>
"""


@pytest.fixture
def scene():
    model = mujoco.MjModel.from_xml_string(MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def test_body_subtree_follows_the_kinematic_tree(scene):
    model, _ = scene
    inside = body_subtree(model, model.body("robot_base").id)
    names = {model.body(i).name for i in np.flatnonzero(inside)}
    assert names == {"robot_base", "finger"}


def test_point_mask_marks_the_robot_geoms_only(scene):
    model, data = scene
    robot = RobotBody(model, ["robot_base"], margin=0.01)
    points = np.array(
        [
            [0.0, 0.0, 0.3],  # inside the base
            [0.0, 0.0, 0.155],  # 5 mm below the finger's tip (z = 0.16): within the 1 cm margin
            [0.03, 0.0, 0.2],  # 3 cm beside the finger (x half size 1 cm): an obstacle, not the robot
            [0.2, 0.0, 0.03],  # the object
            [np.nan, 0.0, 0.3],  # non-finite
        ]
    )
    assert robot.point_mask(data, points).tolist() == [True, True, False, False, False]
    # The mask follows the joint state: slide the robot 3.5 cm along x, onto the third point.
    data.qpos[0] = 0.035
    mujoco.mj_forward(model, data)
    assert robot.point_mask(data, points).tolist() == [False, False, True, False, False]
    with pytest.raises(ValueError, match="no body"):
        RobotBody(model, ["no_such_body"])


def _settle_with_robot_at(model, data, x: float, z: float) -> None:
    model.body("robot_base").pos[2] = z
    data.qpos[0] = x
    mujoco.mj_forward(model, data)


def test_contacts_count_the_wall_not_the_object_or_its_support(scene):
    model, data = scene
    monitor = ContactMonitor(model, RobotBody(model, ["robot_base"]), table_body="table")
    monitor.reset(data)
    allowed = {model.geom(g).name for g in np.flatnonzero(monitor.allowed)}
    assert allowed == {"object", "table_top"}
    assert monitor.hits(data) == []
    # The finger (x half size 1 cm) pressed 5 mm into the wall's face at x = -0.19.
    _settle_with_robot_at(model, data, x=-0.185, z=0.3)
    assert ("finger", "wall") in monitor.hits(data)
    # Touching the object (its top at z = 0.06) or the table is allowed.
    _settle_with_robot_at(model, data, x=0.2, z=0.195)
    assert monitor.hits(data) == []
    _settle_with_robot_at(model, data, x=0.0, z=0.139)
    assert monitor.hits(data) == []


def test_metaworld_env_masks_the_gripper_not_the_object():
    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv

    env = MetaworldPointCloudEnv("pick-place-v3", num_points=256)
    try:
        observation, _ = env.reset(seed=0)
        cloud, mask = observation["pointcloud"], observation["pointcloud_robot_mask"] > 0.5
        hand = observation["agent_pos"][:3]
        near_object = np.linalg.norm(cloud - env.object_position(), axis=1) < 0.025
        near_hand = np.linalg.norm(cloud - hand, axis=1) < 0.08
        assert near_object.sum() >= 3 and not mask[near_object].any()
        assert near_hand.sum() >= 3 and mask[near_hand].all()
        _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
        assert info["robot_collision"] is False and info["robot_collision_bodies"] == ""
    finally:
        env.close()


def test_adroit_env_masks_the_hand_and_reports_contacts():
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv

    env = AdroitPointCloudEnv("door", num_points=256)
    try:
        observation, _ = env.reset(seed=0)
        cloud, mask = observation["pointcloud"], observation["pointcloud_robot_mask"] > 0.5
        from lerobot_geodiff.envs.adroit_pc import distance_to_geoms

        on_handle = distance_to_geoms(cloud, env.model, env.data, env.object_geom_ids()) < 0.005
        assert on_handle.sum() >= 3 and not mask[on_handle].any()
        assert 0 < mask.sum() < len(mask)  # the hand is part of the cloud, not all of it
        palm = observation["agent_pos"][:3]
        assert np.linalg.norm(cloud[mask] - palm, axis=1).max() < 0.6  # hand and forearm only
        _, _, _, _, info = env.step(np.zeros(env.action_dim, dtype=np.float32))
        assert isinstance(info["robot_collision"], bool) and isinstance(info["robot_collision_bodies"], str)
    finally:
        env.close()


# Two table slabs (the main top and a side slab), a robot finger on a slide joint, an object that
# rests on the main slab, a wall.
SLABS_MJCF = """
<mujoco>
  <option gravity="0 0 0"/>
  <worldbody>
    <body name="table">
      <geom name="top" type="box" size="0.5 0.5 0.02" pos="0 0 -0.02"/>
      <geom name="side_slab" type="box" size="0.05 0.5 0.05" pos="0.55 0 0.0"/>
    </body>
    <body name="robot_base" pos="0 0 0.3">
      <joint name="slide_x" type="slide" axis="1 0 0"/>
      <joint name="slide_z" type="slide" axis="0 0 1"/>
      <geom name="finger" type="box" size="0.01 0.01 0.04"/>
    </body>
    <body name="object" pos="0.2 0 0.03">
      <freejoint/>
      <geom name="object" type="box" size="0.03 0.03 0.03"/>
    </body>
    <body name="wall" pos="-0.2 0 0.1"><geom name="wall" type="box" size="0.01 0.3 0.1"/></body>
  </worldbody>
</mujoco>
"""


def _slab_scene():
    model = mujoco.MjModel.from_xml_string(SLABS_MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    monitor = ContactMonitor(model, RobotBody(model, ["robot_base"]), table_body="table")
    monitor.reset(data)
    return model, data, monitor


def _place_finger(model, data, x: float, z: float) -> None:
    data.qpos[0], data.qpos[1] = x, z - 0.3
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)


def test_every_table_slab_is_support_not_only_the_largest():
    model, data, monitor = _slab_scene()
    assert {model.geom(g).name for g in np.flatnonzero(monitor.allowed)} == {"object", "top", "side_slab"}
    # The finger (half size 1 cm x 1 cm x 4 cm) grazing the side slab's top (z = 0.05): allowed.
    _place_finger(model, data, x=0.55, z=0.089)
    assert monitor.hits(data) == []


def test_a_contact_inside_the_step_is_counted_after_it_ends():
    model, data, monitor = _slab_scene()
    _place_finger(model, data, x=-0.185, z=0.15)  # 5 mm into the wall
    mujoco.mj_step(model, data)
    monitor.record(data)  # a substep sees the contact ...
    _place_finger(model, data, x=0.0, z=0.15)  # ... and the hand is clear when the step ends
    assert "robot_base" not in {model.body(model.geom_bodyid[g]).name for g in data.contact.geom[: data.ncon].ravel()}
    assert monitor.hits(data) == [("robot_base", "wall")]
    assert monitor.hits(data) == []  # read once: the record is cleared


def test_watch_substeps_records_each_of_an_env_steps_substeps():
    model, data, monitor = _slab_scene()

    class Env:  # a gymnasium MujocoEnv's stepping, as Meta-World and Adroit call it
        def __init__(self):
            self.model, self.data, self.calls = model, data, []

        def _step_mujoco_simulation(self, ctrl, n_frames):
            self.calls.append(n_frames)
            for _ in range(n_frames):
                # The finger sweeps through the wall in the 2nd of 5 substeps only.
                self.data.qpos[0] = -0.185 if len(self.calls) == 2 else 0.0
                self.data.qpos[1] = -0.15
                mujoco.mj_step(self.model, self.data)

    env = Env()
    monitor.watch_substeps(env)
    env._step_mujoco_simulation(None, 5)
    assert env.calls == [1, 1, 1, 1, 1]
    _place_finger(model, data, x=0.0, z=0.15)
    assert monitor.hits(data) == [("robot_base", "wall")]


def test_a_carried_object_hitting_a_fixture_has_its_own_column():
    model, data, monitor = _slab_scene()
    # Carry the object 2 mm into the wall (x face -0.19), the finger 1 mm into the object.
    data.qpos[2:5] = (-0.162, 0.0, 0.15)
    _place_finger(model, data, x=-0.123, z=0.15)
    assert monitor.object_hits(data) == [("object", "wall")]
    assert monitor.hits(data) == []  # the robot itself touches only the object
    # Resting on the table and touched by the finger: the table is its support, not a fixture.
    data.qpos[2:5] = (0.2, 0.0, 0.029)
    _place_finger(model, data, x=0.2, z=0.098)
    assert monitor.object_hits(data) == []
