"""Meta-World v3 with depth point clouds, as the LeRobot env type ``metaworld_pc``.

GeoDiff is evaluated on Meta-World with point-cloud observations (paper Sec. IV, Fig. 3). This module
wraps any of the 50 Meta-World v3 MT1 tasks in a gymnasium env whose observation is a fixed-size
world-frame point cloud computed from a rendered depth image (see
:mod:`lerobot_geodiff.envs.pointcloud`), plus the end-effector state, and registers an
:class:`~lerobot.envs.configs.EnvConfig` subclass so that::

    lerobot-eval  --env.type=metaworld_pc --env.task=pick-place-v3 --policy.path=...
    lerobot-train --env.type=metaworld_pc --env.task=pick-place-v3,push-v3 --env_eval_freq=...

work unchanged.

Tasks
-----
``task`` follows LeRobot's own ``metaworld`` env: a Meta-World v3 name such as ``pick-place-v3``
(an optional ``metaworld-`` prefix is stripped), a difficulty group of lerobot's
``metaworld_config.json`` (``easy``, ``medium``, ``hard``, ``very_hard``), or a comma-separated list
of either; ``make_env`` returns ``{group: {task_id: vector_env}}`` exactly like LeRobot's
metaworld env (the envs come from :mod:`lerobot_geodiff.envs.integration`). The task text given to
the policy is lerobot's description for the task (``TASK_DESCRIPTIONS`` in
``lerobot/sim/integrations/metaworld_config.json``): ``lerobot-eval`` reads it with
``env.call("task_description")`` and puts it in ``observation["task"]``.

Observations (a gymnasium ``Dict``)
-----------------------------------
- ``pointcloud``: (P, 3) float32 world-frame xyz in metres (P = ``num_points``, default 512), or
  (P, 6) with rgb in [0, 1] appended when ``pointcloud_rgb`` is set. LeRobot's
  ``preprocess_observation`` passes it through as ``observation.pointcloud``.
- ``agent_pos``: (4,) float32, Meta-World ``obs[:4]``: end-effector xyz and gripper opening
  (-> ``observation.state``).
- ``pixels`` (only with ``use_pixels``): (H, W, 3) uint8 RGB from the first camera, e.g. 84 x 84, so
  LeRobot's image ``diffusion`` policy runs on the same env (-> ``observation.image``). Images (and
  ``render()`` frames for eval videos) are drawn without shadows, reflections and multisampling:
  with software EGL that is ~25 ms instead of ~200 ms a frame.

``info["is_success"]`` is Meta-World's ``info["success"]``; an episode terminates on success (like
LeRobot's metaworld env) and is truncated after ``episode_length`` steps (default 500, Meta-World's
``max_path_length``). Actions are (4,) in [-1, 1] (xyz end-effector delta scaled by 0.01 m, and the
gripper command); they are clipped to [-1, 1] before being applied.

Layouts and seeds
-----------------
Each task is one Meta-World MT1 environment whose object/goal layout is redrawn at every reset from
the env's seeded RNG (LeRobot's recipe: ``_freeze_rand_vec = False``, ``seeded_rand_vec = True``).
``reset(seed=s)`` reseeds that RNG, so a seed *is* a layout: the same seed always gives the same
initial object and goal positions; ``reset()`` without a seed continues the RNG and draws a new
layout. ``lerobot-eval --seed=S --eval.batch_size=B`` resets rollout batch ``k`` with seeds
``S + k*B ... S + (k+1)*B - 1``, so an evaluation with ``--seed=S --eval.n_episodes=N`` sees the
layouts of seeds ``S .. S+N-1``. The dataset generator (:mod:`lerobot_geodiff.data`) records the seed
of every demonstration in ``meta/geodiff.json``; evaluate on a disjoint seed range.

Point clouds
------------
Depth only, 128 x 128, from Meta-World's ``corner2`` camera, moved by default to
(0.75, 0.075, 0.7) as LeRobot's metaworld env (and DP3) do, which brings it closer to the table.
Sites (goal markers) are not rendered, and neither is the table's 12 cm rim ("RetainingWall",
moved to a hidden geom group; it would otherwise be about half of the cropped points and is static
furniture, like the table top). The crop box is x in (-0.7, 0.7), y in (0.21, 1.2) (the table's
front face, at y = 0.2, is left out: it took 55-140 of the 512 points), z in (-0.1, 0.8) m, and the
table surface, |z - table top| <= 5 mm, is cut (what lies below the top, the inside of
pick-out-of-hole's hole, stays, and so does the top's rim around it: the surface points within
``rim_width`` = 2 cm of a point below the top, 28 / 19 / 19 of the 512 on pick-out-of-hole /
hand-insert / sweep-into at reset, none on a plain table), before farthest-point sampling. The
table top is found from the first depth frame (the dominant horizontal plane, see
:func:`~lerobot_geodiff.envs.pointcloud.estimate_table_height`): z = 0 for most tasks, 5 cm for
hand-insert and sweep-into, 5.4 cm for pick-out-of-hole (tables with a hole); ``table_z`` fixes it. The robot arm is part of the cloud, as in the paper's
Fig. 3.

Object visibility from ``corner2``: the task object (Meta-World ``obs[4:7]``) has a cloud point
within 3 cm at reset on 44 of 50 tasks (measured before the surface cut kept what lies below the
table top; pick-out-of-hole's peg, inside its hole, is now visible too). Asserted by
``tests/test_metaworld_env.py`` (pick-place, push, reach, sweep-into, pick-out-of-hole); the per-task distances
are measured and printed by ``benchmarks/bench_metaworld_data.py``.

Obstacle (``obstacle``, issue 45)
--------------------------------
``obstacle="post"`` or ``"bar"`` (``--env.obstacle=post``) adds one static box that no demo ever
had, on the path the scripted expert (and so every demo) takes: a body ``geodiff_obstacle`` with
one geom (group 0: rendered by the depth camera, so it is in the cloud like any fixture, and not in
the robot mask, which is built from the robot's own geoms; it collides like Meta-World's fixtures,
contype = conaffinity = 1). The geom is added to Meta-World's XML through ``mujoco.MjSpec`` when
the simulator is built (a subclass of the task class whose ``_initialize_simulation`` compiles
the spec; Meta-World's reset and step are its own), and it is the model's last body and geom, so
every other id is unchanged. Its pose follows the layout: after every reset it is placed from
the object's position (``obs[4:7]``) and the goal (``_target_pos``) by the task's
:class:`ObstacleLayout` (the env reads the simulator to place it; the policy only sees it in the
cloud), so a seed fixes it. During the reset itself it is parked 2 m below the table.

- ``post``: a vertical box standing on the table top at the midpoint of the object -> goal segment
  (xy), taller than the carrying path (pick-place: 2 cm along the path, 4 cm across, 25 cm tall;
  policies touch it while grasping: table4_v2's pick-place uses the bar);
- ``bar``: a horizontal bar across that segment (30 cm long, 2 x 2 cm) at carrying height (the
  segment's height at that point; pick-place: 70 % of the way to the goal; shelf-place: the
  shelf's height, 14 cm in front of the goal, in front of the shelf).

The box's axes are (along the path, across it, up); ``obstacle_size`` overrides its half-extents
(m). Defaults are per task (:data:`OBSTACLE_LAYOUTS`: pick-place, shelf-place; any other task uses
the generic layout of the kind) and sized so that the expert's own path hits the box on >= 80 %
of layouts while a scripted detour around it succeeds: ``benchmarks/bench_obstacle.py``.

Distractors (``obstacle_ghost``, training data only): the same box rendered but never touched
(contype = conaffinity = 0: the expert's path passes through it, so the recorded actions are the
expert's own), placed with ``obstacle_placement="random"`` anywhere near the path (per reset, from
the layout seed: a point of the object -> goal segment at a fraction drawn in
:data:`RANDOM_PLACEMENT` ``fraction``, moved up to ``across`` metres sideways, the box turned by up
to ``yaw`` radians) and present at a reset with probability ``obstacle_prob`` (else it stays parked,
out of the cloud). A dataset recorded so (``make_metaworld_dataset.py --distractor=bar``) teaches
a policy's conditioning that an unknown box does not change the task; keeping clear of one is
left to selection and guidance.

Contacts: a step's ``info["obstacle_collision"]`` is True when any geom (the robot's or a
manipulated object's) touched the obstacle at any substep of the step (``obstacle_collision_bodies``:
"body>geodiff_obstacle" pairs), and ``info["metrics"]`` carries ``obstacle_contact_steps`` /
``obstacle_contact_collided`` (lerobot-eval's ``eval_info.json`` per episode; the evaluation's
``obstacle_contact_*`` columns). These contacts also count in ``robot_collision`` /
``object_collision`` (the obstacle is a fixture); the column isolates them. Without ``obstacle``
nothing changes: the same model, reset and clouds.

Compatibility
-------------
Building the simulator applies :func:`lerobot_geodiff.patches.apply_metaworld_patches` (metaworld
3.0.0's mocap-weld reset on MuJoCo >= 3.3.1; see that module).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import metaworld
import mujoco
import numpy as np
from lerobot.envs.configs import EnvConfig
from lerobot.sim.integrations.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS, TASK_POLICY_MAPPING  # noqa: F401 (re-exported: the scripted experts)

from lerobot_geodiff.envs.base import MujocoPointCloudEnv, PointCloudEnvConfig, TaskNames
from lerobot_geodiff.envs.robot_body import body_label
from lerobot_geodiff.patches import apply_metaworld_patches
from lerobot_geodiff.physics import METAWORLD_ACTION_SCALE  # noqa: F401 - SawyerXYZEnv.action_scale

logger = logging.getLogger(__name__)

ACTION_DIM = 4
AGENT_POS_DIM = 4
# Meta-World's goal position in its fully observable observation (39,).
GOAL_SLICE = slice(36, 39)
# Meta-World's own control rate (MujocoEnv metadata "render_fps"), also LeRobot's MetaworldEnv.fps.
METAWORLD_FPS = 80
# SawyerXYZEnv.max_path_length: every v3 task's horizon.
METAWORLD_MAX_PATH_LENGTH = 500
# LeRobot's MetaworldEnv (and DP3) move corner2 here: closer to the table than the xml default.
LEROBOT_CORNER2_POSITION = (0.75, 0.075, 0.7)
# Meta-World's MT1 benchmark seed used by LeRobot's MetaworldEnv; only fixes the first task's data.
MT1_BENCHMARK_SEED = 42
ALL_TASKS: tuple[str, ...] = tuple(sorted(TASK_DESCRIPTIONS))
# Meta-World's 12 cm rim around the table top (body "RetainingWall"). Its geoms are moved to this
# geom group, which the depth camera does not render (MuJoCo shows groups 0-2 by default) but the
# RGB images do.
TABLE_WALL_BODY = "RetainingWall"
HIDDEN_GEOM_GROUP = 5
# The Sawyer arm's root body: it and every body below it (links, wrist, hand, claws, pads) are the robot.
ROBOT_ROOT_BODY = "right_arm_base_link"
TABLE_BODY = "tablelink"

# ---------------------------------------------------------------------------------------------------
# the obstacle option (module docstring, "Obstacle")

OBSTACLE_BODY = "geodiff_obstacle"
OBSTACLE_KINDS = ("post", "bar")
OBSTACLE_RGBA = (0.85, 0.35, 0.1, 1.0)
# Where the obstacle waits while Meta-World resets (below the table; static bodies never touch).
OBSTACLE_PARKED = (0.0, 0.0, -2.0)
# Meta-World's table top (the surface of every task with a plain table).
TABLE_TOP_Z = 0.0
OBSTACLE_PLACEMENTS = ("path", "random")
# obstacle_placement="random" (distractors, module docstring): the ranges each reset draws from.
RANDOM_PLACEMENT = {"fraction": (0.2, 1.0), "across": 0.15, "yaw": np.pi / 4}


@dataclass(frozen=True)
class ObstacleLayout:
    """Where one task's obstacle goes, from the layout's object position ``o`` and goal ``g``.

    The anchor is ``o + fraction * (g + goal_offset - o)`` (xy; ``z`` below); the box's first axis
    points along the path: ``direction`` "segment" (the xy direction of ``g + goal_offset - o``) or
    "y" (Meta-World's +y, where the shelf-place expert carries). ``z``: "table" (the box stands
    on the table top: its centre is ``TABLE_TOP_Z + half_size[2]``), "segment" (the segment's
    height at the anchor) or "goal" (the goal's height). ``half_size``: (along, across, up), m.
    """

    half_size: tuple[float, float, float]
    z: str
    fraction: float = 0.5
    goal_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: str = "segment"

    def __post_init__(self):
        if self.z not in ("table", "segment", "goal") or self.direction not in ("segment", "y"):
            raise ValueError(f"ObstacleLayout: z must be table/segment/goal and direction segment/y, got {self}")
        if len(self.half_size) != 3 or not all(np.isfinite(v) and v > 0 for v in self.half_size):
            raise ValueError(f"ObstacleLayout: half_size must be 3 positive numbers (m), got {self.half_size}")

    def pose(self, obj: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), unit xy direction along the path (2,)) of the box for one layout."""
        obj, goal = np.asarray(obj, dtype=np.float64), np.asarray(goal, dtype=np.float64)
        target = goal + np.asarray(self.goal_offset, dtype=np.float64)
        centre = obj + self.fraction * (target - obj)
        delta = (target - obj)[:2]
        if self.direction == "y" or np.linalg.norm(delta) < 1e-6:
            along = np.array([0.0, 1.0])
        else:
            along = delta / np.linalg.norm(delta)
        if self.z == "table":
            centre[2] = TABLE_TOP_Z + self.half_size[2]
        elif self.z == "goal":
            centre[2] = goal[2]
        return centre, along


# The generic layout of each kind (any task), then the measured per-task defaults
# (benchmarks/bench_obstacle.py: the expert's path hits the box on >= 80 % of layouts, a scripted
# detour succeeds without touching it).
GENERIC_OBSTACLE_LAYOUTS = {
    "post": ObstacleLayout(half_size=(0.01, 0.02, 0.125), z="table"),
    "bar": ObstacleLayout(half_size=(0.01, 0.15, 0.01), z="segment"),
}
OBSTACLE_LAYOUTS: dict[tuple[str, str], ObstacleLayout] = {
    # The carried puck passes the segment's midpoint within 5 cm sideways and 6 cm in height
    # (25 layouts): a post 25 cm tall, or a 30 cm bar at the segment's height, is in the way. The
    # post is 2 cm along the path (4 cm across): the hand body reaches ~5.5 cm ahead of the hand
    # position, and a 4 cm post was touched at the grasp on 5 of 25 layouts.
    ("pick-place-v3", "post"): ObstacleLayout(half_size=(0.01, 0.02, 0.125), z="table"),
    # The bar sits 70 % of the way to the goal: at the midpoint the gripper base (5.4 cm ahead of the
    # hand position) touched it while the policies were still grasping the puck.
    ("pick-place-v3", "bar"): ObstacleLayout(half_size=(0.01, 0.15, 0.01), z="segment", fraction=0.7),
    # The expert lifts the block to the shelf's height (z 0.3) and carries it along +y into the
    # shelf, whose front is ~11 cm before the goal: the bar lies across that path 3 cm before it
    # (and >= 6 cm ahead of the hand's start, y 0.6).
    ("shelf-place-v3", "bar"): ObstacleLayout(half_size=(0.01, 0.15, 0.01), z="goal", fraction=1.0,
                                              goal_offset=(0.0, -0.14, 0.0), direction="y"),
}


def obstacle_layout(task: str, kind: str, half_size: tuple[float, float, float] | None = None) -> ObstacleLayout:
    """The task's layout of an obstacle kind (``OBSTACLE_LAYOUTS``, else the generic one), with
    ``half_size`` replacing its half-extents; ValueError on an unknown kind."""
    if kind not in OBSTACLE_KINDS:
        raise ValueError(f"Unknown obstacle kind {kind!r}: valid kinds are {', '.join(OBSTACLE_KINDS)} "
                         "(or none: obstacle=null).")
    layout = OBSTACLE_LAYOUTS.get((task, kind), GENERIC_OBSTACLE_LAYOUTS[kind])
    if half_size is not None:
        layout = dataclasses.replace(layout, half_size=tuple(float(v) for v in half_size))
    return layout


@functools.cache
def _with_obstacle(task_class: type, half_size: tuple[float, float, float], ghost: bool = False) -> type:
    """``task_class`` whose model has the obstacle body appended (through ``mujoco.MjSpec``); a
    ``ghost`` one is rendered and never collides."""

    def _initialize_simulation(self):
        spec = mujoco.MjSpec.from_file(self.fullpath)
        # The model's statistics as without the obstacle: MuJoCo scales the cameras' near / far
        # planes (hence the depth values) with stat.extent, which a body 2 m below would grow.
        stat = spec.compile().stat
        body = spec.worldbody.add_body(name=OBSTACLE_BODY, pos=list(OBSTACLE_PARKED))
        body.add_geom(name=OBSTACLE_BODY, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half_size),
                      rgba=list(OBSTACLE_RGBA), group=0, contype=int(not ghost), conaffinity=int(not ghost))
        model = spec.compile()
        for name in ("meaninertia", "meanmass", "meansize", "extent", "center"):
            setattr(model.stat, name, getattr(stat, name))
        # gymnasium's MujocoEnv._initialize_simulation does the same after from_xml_path.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    return type(task_class.__name__, (task_class,), {
        "_initialize_simulation": _initialize_simulation, "__module__": task_class.__module__,
        "__qualname__": f"{task_class.__qualname__}WithObstacle",
    })


# ---------------------------------------------------------------------------------------------------
# task names


# Table III tasks whose goal (``obs[36:39]``) is drawn per layout and marked by nothing in the cloud
# (sites are not rendered): at reset it lies 10-35 cm from every non-robot cloud point, so a policy
# can place there only with ``goal_observable``. The others' goals are fixed (sweep-into,
# bin-picking) or sit at a fixture the cloud shows (shelf, hole, handle box, soccer net; 2-10 cm).
# Measured by ``benchmarks/bench_metaworld_data.py --goals``.
HIDDEN_GOAL_TASKS = frozenset({"pick-place-v3", "pick-out-of-hole-v3", "push-wall-v3", "stick-pull-v3"})


TASK_NAMES = TaskNames(
    suite="Meta-World", descriptions=TASK_DESCRIPTIONS, groups=DIFFICULTY_TO_TASKS, what="Meta-World task or difficulty group",
    valid=f"Valid tasks ({len(ALL_TASKS)}): {', '.join(ALL_TASKS)}; "
    f"or a difficulty group: {', '.join(DIFFICULTY_TO_TASKS)}; or a comma-separated list of these.",
    prefixes=("metaworld-",), case_sensitive=True,
)
# Parsed the way LeRobot's metaworld env does: ``"metaworld-pick-place-v3"`` / ``" pick-place-v3 "`` ->
# ``"pick-place-v3"`` (ValueError if unknown); ``"pick-place-v3,push-v3"`` ->
# ``{"pick-place-v3": ["pick-place-v3"], "push-v3": ["push-v3"]}``; ``"easy"`` -> ``{"easy": [... the easy tasks ...]}``.
# The task text is LeRobot's description of the task.
normalize_task_name = TASK_NAMES.normalize
resolve_task_groups = TASK_NAMES.resolve_groups
task_description = TASK_NAMES.description


# ---------------------------------------------------------------------------------------------------
# the gymnasium env


class MetaworldPointCloudEnv(MujocoPointCloudEnv):
    """One Meta-World v3 MT1 task with depth point-cloud observations (see the module docstring).

    The shared half (spaces, renderers, robot mask, contacts, step info, render / close) is
    :class:`~lerobot_geodiff.envs.base.MujocoPointCloudEnv`; this class adds the Meta-World
    simulator, its raw-observation fast path for the demo generator and the corner2 camera.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_FPS}
    ROBOT_ROOT_BODY = ROBOT_ROOT_BODY
    TABLE_BODY = TABLE_BODY
    FAST_RGB = True

    DEFAULTS = {
        "camera_names": ("corner2",),
        "workspace_low": (-0.7, 0.21, -0.1),
        "workspace_high": (0.7, 1.2, 0.8),
        "episode_length": METAWORLD_MAX_PATH_LENGTH,
    }

    def __init__(self, task: str, *, lerobot_corner2_pose: bool = True, hide_table_walls: bool = True,
                 obstacle: str | None = None, obstacle_size: tuple[float, float, float] | None = None,
                 obstacle_ghost: bool = False, obstacle_placement: str = "path", obstacle_prob: float = 1.0,
                 **kwargs):
        """``task`` (module docstring), Meta-World's camera options, the obstacle (``obstacle``:
        None, "post" or "bar"; ``obstacle_size``: its half-extents, m, None = the task's default;
        module docstring, "Obstacle"), the distractor options (``obstacle_ghost``,
        ``obstacle_placement`` "path" or "random", ``obstacle_prob``: module docstring,
        "Distractors") and the shared keyword arguments of
        :class:`~lerobot_geodiff.envs.base.MujocoPointCloudEnv` (defaults: ``DEFAULTS``)."""
        self.task = normalize_task_name(task)
        self.task_description = TASK_DESCRIPTIONS[self.task]
        if obstacle is None and (obstacle_size is not None or obstacle_ghost or obstacle_placement != "path"
                                 or obstacle_prob != 1.0):
            raise ValueError("obstacle_size / obstacle_ghost / obstacle_placement / obstacle_prob need an obstacle "
                             "kind (obstacle='post' or 'bar').")
        if obstacle_placement not in OBSTACLE_PLACEMENTS:
            raise ValueError(f"obstacle_placement must be one of {OBSTACLE_PLACEMENTS}, got {obstacle_placement!r}")
        if not 0.0 <= obstacle_prob <= 1.0:
            raise ValueError(f"obstacle_prob must be in [0, 1], got {obstacle_prob!r}")
        self.obstacle = obstacle
        self.obstacle_ghost, self.obstacle_placement, self.obstacle_prob = bool(obstacle_ghost), obstacle_placement, obstacle_prob
        self._obstacle_rng = np.random.default_rng()
        self.obstacle_layout = None if obstacle is None else obstacle_layout(self.task, obstacle, obstacle_size)
        super().__init__(action_dim=ACTION_DIM, state_dim=AGENT_POS_DIM, **{**self.DEFAULTS, **kwargs})
        self.lerobot_corner2_pose = lerobot_corner2_pose
        self.hide_table_walls = hide_table_walls
        self._scene_option.geomgroup[HIDDEN_GEOM_GROUP] = 1  # images keep the table walls
        self._obstacle_pose: dict[str, Any] | None = None

    # -- simulator -------------------------------------------------------------------------------

    def _build_simulator(self):
        apply_metaworld_patches()
        benchmark = metaworld.MT1(self.task, seed=MT1_BENCHMARK_SEED)
        task_class = benchmark.train_classes[self.task]
        if self.obstacle_layout is not None:
            task_class = _with_obstacle(task_class, tuple(self.obstacle_layout.half_size), self.obstacle_ghost)
        env = task_class()
        env.set_task(benchmark.train_tasks[0])
        # set_task freezes the layout; unfreeze and draw it from the seeded RNG so reset(seed=s) picks it.
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        # Meta-World raises if stepped past max_path_length; only ever extend it.
        env.max_path_length = max(env.max_path_length, self._max_episode_steps)
        # MT1's tasks are fully observable: obs[36:39] is the goal (the scripted experts read it; the
        # policies see obs[:4] only, plus obs[36:39] with goal_observable).
        if self.goal_observable and env._partially_observable:
            raise ValueError(f"{self.task}: Meta-World reports no goal (partially observable env).")
        if self.lerobot_corner2_pose:
            env.model.cam_pos[env.model.camera("corner2").id] = LEROBOT_CORNER2_POSITION
        if self.hide_table_walls:
            wall_body = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, TABLE_WALL_BODY)
            # Only the visual group changes: collisions (contype/conaffinity) are untouched.
            env.model.geom_group[env.model.geom_bodyid == wall_body] = HIDDEN_GEOM_GROUP
        return env

    # The underlying Meta-World ``SawyerXYZEnv`` (built on first use).
    unwrapped_metaworld = MujocoPointCloudEnv.simulator

    def object_position(self) -> np.ndarray:
        """(3,) true position of the task's main object, from the simulator (Meta-World ``obs[4:7]``).

        For diagnostics and labels only: policies must not see it.
        """
        return self.raw_observation[4:7].astype(np.float64).copy()

    def goal_position(self) -> np.ndarray:
        """(3,) the task's goal position from the simulator (``SawyerXYZEnv._target_pos``)."""
        self._ensure_env()
        return np.asarray(self._env._target_pos, dtype=np.float64).copy()

    # -- the obstacle (module docstring, "Obstacle"; evaluation and scripted references only) --------

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        super()._ensure_env()
        if self.obstacle_layout is None:
            return
        model = self._env.model
        self._obstacle_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, OBSTACLE_BODY)
        self._obstacle_geom = np.zeros(model.ngeom, dtype=bool)
        self._obstacle_geom[model.geom_bodyid == self._obstacle_body] = True
        self._obstacle_hits: set[tuple[int, int]] = set()
        self._obstacle_contact_steps = 0
        # The contact monitor records every substep (ContactMonitor.watch_substeps calls its
        # ``record``); the obstacle's contacts are collected at the same substeps.
        record = self._contacts.record

        def record_with_obstacle(data: mujoco.MjData) -> None:
            record(data)
            self._obstacle_hits |= self._obstacle_pairs(data)

        self._contacts.record = record_with_obstacle

    def _obstacle_pairs(self, data: mujoco.MjData) -> set[tuple[int, int]]:
        """(other geom, obstacle geom) of the current contacts with the obstacle."""
        pairs = np.asarray(data.contact.geom[: data.ncon], dtype=np.int64).reshape(-1, 2)
        if pairs.size == 0:
            return set()
        both = np.concatenate([pairs, pairs[:, ::-1]])
        return {(int(a), int(b)) for a, b in both[self._obstacle_geom[both[:, 1]] & ~self._obstacle_geom[both[:, 0]]]}

    def obstacle_contacts(self) -> list[tuple[str, str]]:
        """What touched the obstacle since the last call (every substep) and now:
        [(body, obstacle body), ...]; clears the record. A metric, not a policy input."""
        self._ensure_env()
        if self.obstacle_layout is None:
            return []
        model = self._env.model
        pairs = self._obstacle_hits | self._obstacle_pairs(self._env.data)
        self._obstacle_hits.clear()
        return sorted({(body_label(model, model.geom_bodyid[a]), body_label(model, model.geom_bodyid[b])) for a, b in pairs})

    def _place_obstacle(self, position: np.ndarray, along: np.ndarray | None = None) -> None:
        """Move the obstacle body (its centre to ``position``, its first axis along the xy unit
        vector ``along``) and recompute the derived state (``mj_forward``)."""
        model, data = self._env.model, self._env.data
        model.body_pos[self._obstacle_body] = position
        yaw = 0.0 if along is None else float(np.arctan2(along[1], along[0]))
        model.body_quat[self._obstacle_body] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        mujoco.mj_forward(model, data)

    def obstacle_pose(self) -> dict[str, Any] | None:
        """The obstacle of the current layout: kind, ``centre`` (3,), ``along`` / ``across`` (the
        box's horizontal axes, unit (3,)), ``half_size`` (along, across, up) (3,), m; None without
        an obstacle. For diagnostics and scripted references only: policies must not see it."""
        if self._obstacle_pose is None:
            return None
        return {key: value.copy() if isinstance(value, np.ndarray) else value for key, value in self._obstacle_pose.items()}

    # -- observations ----------------------------------------------------------------------------

    def _postprocess_image(self, image: np.ndarray, camera_name: str) -> np.ndarray:
        if camera_name == "corner2":
            # corner2's orientation renders upside down; LeRobot's metaworld env flips it the same way.
            image = np.ascontiguousarray(np.flip(image, (0, 1)))
        return image

    def agent_pos(self) -> np.ndarray:
        """(4,) float32 Meta-World ``obs[:4]``: end-effector xyz and gripper opening."""
        return np.asarray(self.raw_observation[:AGENT_POS_DIM], dtype=np.float32)

    def observed_goal(self) -> np.ndarray:
        """(3,) float32 goal position of Meta-World's fully observable observation, ``obs[36:39]``
        (``goal_observable``; the depth camera never shows the goal: sites are not rendered)."""
        if not self.goal_observable:
            return super().observed_goal()
        return np.asarray(self.raw_observation[GOAL_SLICE], dtype=np.float32)

    # -- gym API -----------------------------------------------------------------------------------

    def simulate_reset(self, seed: int | None = None) -> np.ndarray:
        """Reset the simulator only (no rendering) and return the raw (39,) Meta-World observation.

        Same layout and state as :meth:`reset` with the same seed; used to roll out many candidate
        demonstrations cheaply before rendering the chosen ones.
        """
        self._ensure_env()
        gym.Env.reset(self, seed=seed)
        if seed is not None:
            self._env.seed(int(seed))
        if self.obstacle_layout is not None:
            self._place_obstacle(np.asarray(OBSTACLE_PARKED))  # out of the way of Meta-World's reset
        raw_obs, _ = self._env.reset()
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        self._obstacle_pose = None
        if seed is not None:
            self._obstacle_rng = np.random.default_rng([int(seed), 45])  # its own stream: the layout's is Meta-World's
        if self.obstacle_layout is not None and self._obstacle_rng.random() < self.obstacle_prob:
            # Placed from the layout (simulator state: the object and the goal), then mj_forward, so
            # the first cloud and the contact monitor's reset see it.
            centre, along = self._obstacle_placement_pose()
            self._place_obstacle(centre, along)
            self._obstacle_pose = {
                "kind": self.obstacle, "ghost": self.obstacle_ghost, "centre": centre, "along": np.array([along[0], along[1], 0.0]),
                "across": np.array([-along[1], along[0], 0.0]),
                "half_size": np.asarray(self.obstacle_layout.half_size, dtype=np.float64),
            }
        self._reset_info = self._after_reset()
        return self._raw_obs

    def _obstacle_placement_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), unit xy along (2,)) of this reset's obstacle: the layout's on the path, or
        with ``obstacle_placement="random"`` a draw from :data:`RANDOM_PLACEMENT` (module docstring)."""
        obj, goal = self._raw_obs[4:7], np.asarray(self._env._target_pos, dtype=np.float64)
        if self.obstacle_placement == "path":
            return self.obstacle_layout.pose(obj, goal)
        rng, ranges = self._obstacle_rng, RANDOM_PLACEMENT
        layout = dataclasses.replace(self.obstacle_layout, fraction=float(rng.uniform(*ranges["fraction"])))
        centre, along = layout.pose(obj, goal)
        across = np.array([-along[1], along[0]])
        centre[:2] += rng.uniform(-ranges["across"], ranges["across"]) * across
        yaw = rng.uniform(-ranges["yaw"], ranges["yaw"])
        along = np.array([np.cos(yaw) * along[0] - np.sin(yaw) * along[1], np.sin(yaw) * along[0] + np.cos(yaw) * along[1]])
        return centre, along

    def simulate_step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:meth:`step` without rendering: (raw (39,) obs, reward, terminated, truncated, info)."""
        self._ensure_env()
        raw_obs, reward, _, _, metaworld_info = self._env.step(self._check_action(action))
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        terminated, truncated, info = self._step_info(metaworld_info, self._env.curr_path_length)
        return self._raw_obs, float(reward), terminated, truncated, info

    def _after_reset(self) -> dict[str, Any]:
        info = super()._after_reset()
        if self.obstacle_layout is not None:
            self._obstacle_hits.clear()
            self._obstacle_contact_steps = 0
        return info

    def _step_info(self, sim_info: dict[str, Any], elapsed_steps: int) -> tuple[bool, bool, dict[str, Any]]:
        terminated, truncated, info = super()._step_info(sim_info, elapsed_steps)
        if self.obstacle_layout is not None:
            # Evaluation metric (simulator contacts), never a policy input: its own column.
            hits = self.obstacle_contacts()
            self._obstacle_contact_steps += bool(hits)
            info["obstacle_collision"] = bool(hits)
            info["obstacle_collision_bodies"] = ";".join(f"{a}>{b}" for a, b in hits)
            info["metrics"].update({"obstacle_contact_steps": float(self._obstacle_contact_steps),
                                    "obstacle_contact_collided": float(self._obstacle_contact_steps > 0)})
        return terminated, truncated, info

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new layout; ``seed`` (if given) fixes it (see "Layouts and seeds")."""
        self.simulate_reset(seed)
        return self.observation(), self._reset_info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply a (4,) action (clipped to [-1, 1]); the observation is rendered after the step."""
        _, reward, terminated, truncated, info = self.simulate_step(action)
        return self.observation(), reward, terminated, truncated, info


# ---------------------------------------------------------------------------------------------------
# the LeRobot env config


@EnvConfig.register_subclass("metaworld_pc")
@dataclass
class MetaworldPointCloudEnvConfig(PointCloudEnvConfig):
    """``--env.type=metaworld_pc``: Meta-World v3 with depth point clouds (see the module docstring).

    The shared fields are :class:`~lerobot_geodiff.envs.base.PointCloudEnvConfig`'s; Meta-World adds:

    Attributes:
        task: task name(s), e.g. ``pick-place-v3``, ``pick-place-v3,push-v3`` or ``easy``.
        fps: Meta-World's control rate (80 Hz), used for videos and datasets.
        episode_length: Meta-World's horizon is 500.
        table_z: table-top height, metres; None estimates it from the first depth frame.
        lerobot_corner2_pose: move ``corner2`` to (0.75, 0.075, 0.7) like LeRobot's metaworld env.
        hide_table_walls: keep the table's 12 cm rim out of the point cloud (it stays in images).
        obstacle: None (default), "post" or "bar": a static obstacle no demo had, on the expert's
            path, placed per layout (module docstring, "Obstacle"); its contacts are counted in
            their own column (``obstacle_contact_*``).
        obstacle_size: the obstacle's half-extents (along the path, across it, up), m; None: the
            task's default (``OBSTACLE_LAYOUTS``).
    """

    task: str = "pick-place-v3"
    fps: int = METAWORLD_FPS
    episode_length: int = METAWORLD_MAX_PATH_LENGTH
    camera_names: str = "corner2"
    workspace_low: tuple[float, float, float] = (-0.7, 0.21, -0.1)
    workspace_high: tuple[float, float, float] = (0.7, 1.2, 0.8)
    table_z: float | None = None
    lerobot_corner2_pose: bool = True
    hide_table_walls: bool = True
    obstacle: str | None = None
    obstacle_size: tuple[float, float, float] | None = None

    env_class = MetaworldPointCloudEnv
    resolve_task_groups = staticmethod(resolve_task_groups)
    control_mode = "delta"  # end-effector xyz deltas and the gripper command
    robot_type = "sawyer"

    def __post_init__(self):
        resolve_task_groups(self.task)  # fail at config time on an unknown task name
        if self.obstacle is not None:
            obstacle_layout("", self.obstacle, self.obstacle_size)  # an unknown kind or a bad size
        elif self.obstacle_size is not None:
            raise ValueError("--env.obstacle_size needs --env.obstacle (post or bar).")
        self._set_features(ACTION_DIM, AGENT_POS_DIM)
