"""The robot's own body in a MuJoCo scene: self-filtering its points out of the cloud, and its
contacts with the world.

Two jobs, both about what belongs to the robot:

- :meth:`RobotBody.point_mask` marks the cloud points that lie on the robot itself, from the
  robot's *own* geometry posed at its current joint state (``data.geom_xpos`` / ``geom_xmat`` of
  the geoms of the robot's bodies; on a real robot the same boxes come from the URDF through
  forward kinematics, as in a depth self-filter). A point is the robot's when it lies inside a
  robot geom's local bounding box (``model.geom_aabb``) grown by ``margin`` on every side. No
  object pose is read. The env returns this mask with the cloud (``pointcloud_robot_mask``) and
  the policy's obstacle field (:func:`lerobot_geodiff.geometry.obstacle_field`) drops these
  points.
- :class:`ContactMonitor` is an *evaluation metric* (it may read the simulator): the robot
  collides when one of its geoms touches any geom other than the task's manipulated object(s) and
  the surfaces they rest on; a carried object collides when it touches a fixture while the robot
  touches it (see :class:`ContactMonitor` for the exact rule). Contacts are read at every
  simulator substep (MuJoCo's control callback), not only after the env step's last one.

Shapes: points (P, 3) world-frame metres; masks (P,) bool.
"""

from __future__ import annotations

from collections.abc import Iterable

import mujoco
import numpy as np

# Growth of each robot geom's local bounding box for the self-filter (m). Depth points lie on the
# surface, within a few mm of the box faces; 1 cm keeps an obstacle 2 cm from a finger pad.
SELF_FILTER_MARGIN = 0.01


def body_subtree(model: mujoco.MjModel, root: int) -> np.ndarray:
    """(nbody,) bool: ``root`` and every body below it in the kinematic tree."""
    inside = np.zeros(model.nbody, dtype=bool)
    inside[root] = True
    # Bodies are stored parents-first (MuJoCo's depth-first order), so one pass suffices.
    for body in range(root + 1, model.nbody):
        inside[body] = inside[model.body_parentid[body]]
    return inside


def _body_id(model: mujoco.MjModel, name: str) -> int:
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if body < 0:
        raise ValueError(f"the model has no body {name!r}")
    return body


def body_label(model: mujoco.MjModel, body: int) -> str:
    """A readable name for a body (unnamed bodies: ``<parent>/#id``)."""
    name = model.body(body).name
    return name or f"{model.body(model.body_parentid[body]).name}/#{body}"


class RobotBody:
    """The geoms of the robot's bodies (every body below ``root_bodies``), collision and visual.

    Args:
        model: the MuJoCo model.
        root_bodies: names of the robot's root bodies (Meta-World's Sawyer: ``right_arm_base_link``;
            Adroit: the forearm).
        margin: self-filter growth of each geom's bounding box (m).
    """

    def __init__(self, model: mujoco.MjModel, root_bodies: Iterable[str], margin: float = SELF_FILTER_MARGIN):
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
        self.model = model
        self.body_mask = np.zeros(model.nbody, dtype=bool)
        for name in root_bodies:
            self.body_mask |= body_subtree(model, _body_id(model, name))
        self.geom_ids = np.flatnonzero(self.body_mask[model.geom_bodyid])
        if self.geom_ids.size == 0:
            raise ValueError(f"the robot bodies under {list(root_bodies)} have no geoms")
        aabb = np.asarray(model.geom_aabb, dtype=np.float64)[self.geom_ids]  # (G, 6): centre, half size
        self._centre = aabb[:, :3]
        self._half = aabb[:, 3:] + margin
        self.margin = float(margin)

    def point_mask(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """(P,) bool, True where a point (P, >=3) lies on the robot (see the module docstring)."""
        xyz = np.asarray(points, dtype=np.float64)[:, :3]
        mask = np.zeros(xyz.shape[0], dtype=bool)
        if xyz.shape[0] == 0:
            return mask
        position = data.geom_xpos[self.geom_ids]  # (G, 3)
        rotation = data.geom_xmat[self.geom_ids].reshape(-1, 3, 3)  # (G, 3, 3) local -> world
        # Local coordinates of every point in every geom frame: R^T (p - x), (G, P, 3), as a batched
        # matmul (row vector (p - x) times R); einsum without BLAS was 3x slower on 22 x 512 points.
        local = np.matmul(xyz[None, :, :] - position[:, None, :], rotation)
        inside = (np.abs(local - self._centre[:, None, :]) <= self._half[:, None, :]).all(axis=-1)
        mask = inside.any(axis=0)
        return mask & np.isfinite(xyz).all(axis=1)


class ContactMonitor:
    """Robot-world and carried-object collisions from MuJoCo's contacts (a metric; it reads the simulator).

    At :meth:`reset` the *allowed* geoms are fixed: every geom of a manipulated body (a body that
    is not the robot and has a joint itself or below a jointed ancestor: the object, the handle,
    the ball, the stick and what it pulls), the *supports*: the geoms those bodies touch at reset
    (the surface each object rests on: the table top, the bin floor, the raised table of
    hand-insert) and every collision geom of ``table_body`` (all table slabs, not only the largest:
    a finger grazing a slab next to the main one is not a collision, pressing on the main one is
    not either). Contacts of the robot with itself are ignored.

    Substeps: :meth:`record` after each simulator substep collects its contacts;
    :meth:`watch_substeps` makes a gymnasium ``MujocoEnv`` (Meta-World, Adroit) step its
    ``frame_skip`` substeps one at a time and record after each (the same physics: ``mj_step`` with
    ``nstep=n`` is n single steps). Without it only the contacts after the env step count.
    (MuJoCo's ``mjcb_control`` would see every substep without touching the env, but a Python
    callback makes every later model compilation fail: "engine error: Python exception raised".)

    - :meth:`hits`: contacts between a robot geom and a non-allowed geom, as ``(robot body, other
      body)`` names, at any recorded substep since the last call, and now;
    - :meth:`object_hits`: contacts of a *carried* manipulated body (one a robot geom touches at
      that substep) with a geom that is neither the robot, nor manipulated, nor a support, as
      ``(object body, other body)``: a carried puck hitting the shelf or the bin wall.
    """

    def __init__(self, model: mujoco.MjModel, robot: RobotBody, table_body: str | None = None):
        self.model = model
        self.robot = robot
        self.robot_geom = np.zeros(model.ngeom, dtype=bool)
        self.robot_geom[robot.geom_ids] = True
        jointed = np.zeros(model.nbody, dtype=bool)
        for body in range(1, model.nbody):
            jointed[body] = model.body_jntnum[body] > 0 or jointed[model.body_parentid[body]]
        mocap = np.asarray(model.body_mocapid) >= 0
        self.manipulated_body = jointed & ~robot.body_mask & ~mocap
        self.manipulated_geom = self.manipulated_body[model.geom_bodyid]
        self.table_geoms = np.zeros(0, dtype=np.int64)
        if table_body is not None:
            table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, table_body)
            self.table_geoms = np.flatnonzero(
                (model.geom_bodyid == table) & ((model.geom_contype | model.geom_conaffinity) > 0)
            )
        self.allowed = np.zeros(model.ngeom, dtype=bool)
        self.support = np.zeros(model.ngeom, dtype=bool)
        self._robot_hits: set[tuple[int, int]] = set()
        self._object_hits: set[tuple[int, int]] = set()

    def reset(self, data: mujoco.MjData) -> None:
        model = self.model
        support = np.zeros(model.ngeom, dtype=bool)
        pairs = self._pairs(data)
        for a, b in np.concatenate([pairs, pairs[:, ::-1]]):
            if self.manipulated_geom[a] and not self.robot_geom[b] and not self.manipulated_geom[b]:
                support[b] = True
        support[self.table_geoms] = True
        self.support = support
        self.allowed = self.manipulated_geom | support
        self._robot_hits.clear()
        self._object_hits.clear()

    def watch_substeps(self, env) -> None:
        """Record every substep of ``env`` (a gymnasium ``MujocoEnv``: its
        ``_step_mujoco_simulation(ctrl, n_frames)`` is wrapped on the instance to run n single
        ``mj_step`` calls, recording after each)."""
        step_once = env._step_mujoco_simulation

        def stepped(ctrl, n_frames):
            for _ in range(int(n_frames)):
                step_once(ctrl, 1)
                self.record(env.data)

        env._step_mujoco_simulation = stepped

    @staticmethod
    def _pairs(data: mujoco.MjData) -> np.ndarray:
        """(ncon, 2) geom ids of the current contacts."""
        return np.asarray(data.contact.geom[: data.ncon], dtype=np.int64).reshape(-1, 2)

    def _current(self, data: mujoco.MjData) -> tuple[set[tuple[int, int]], set[tuple[int, int]]]:
        """(robot geom, other geom) and (carried object geom, fixture geom) pairs now."""
        pairs = self._pairs(data)
        if pairs.size == 0:
            return set(), set()
        both = np.concatenate([pairs, pairs[:, ::-1]])  # every contact in both orders
        first_robot = self.robot_geom[both[:, 0]]
        robot = {(int(a), int(b)) for a, b in both[first_robot & ~self.robot_geom[both[:, 1]] & ~self.allowed[both[:, 1]]]}
        held_bodies = {int(self.model.geom_bodyid[b]) for a, b in both[first_robot] if self.manipulated_geom[b]}
        objects = set()
        if held_bodies:
            carried = np.isin(self.model.geom_bodyid[both[:, 0]], list(held_bodies))
            fixture = ~self.robot_geom[both[:, 1]] & ~self.manipulated_geom[both[:, 1]] & ~self.support[both[:, 1]]
            objects = {(int(a), int(b)) for a, b in both[carried & fixture]}
        return robot, objects

    def record(self, data: mujoco.MjData) -> None:
        """Collect the contacts of ``data`` now (call after each simulator substep)."""
        robot, objects = self._current(data)
        self._robot_hits |= robot
        self._object_hits |= objects

    def _names(self, pairs: set[tuple[int, int]]) -> list[tuple[str, str]]:
        model = self.model
        return sorted({(body_label(model, model.geom_bodyid[a]), body_label(model, model.geom_bodyid[b])) for a, b in pairs})

    def hits(self, data: mujoco.MjData) -> list[tuple[str, str]]:
        """The robot's disallowed contacts since the last call (every substep) and now:
        [(robot body, other body), ...] (empty = none); clears the record."""
        robot, _ = self._current(data)
        out = self._names(self._robot_hits | robot)
        self._robot_hits.clear()
        return out

    def object_hits(self, data: mujoco.MjData) -> list[tuple[str, str]]:
        """Carried objects' contacts with fixtures since the last call (every substep) and now:
        [(object body, fixture body), ...]; clears the record."""
        _, objects = self._current(data)
        out = self._names(self._object_hits | objects)
        self._object_hits.clear()
        return out
