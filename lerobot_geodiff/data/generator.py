"""The suite-neutral demo generator: work directory, resume, recording, assembly, meta/geodiff.json.

Both generators (:mod:`.metaworld_demos`, :mod:`.adroit_dataset`) follow one procedure per task:
collect ``candidate_factor * N`` expert candidates from layout seeds ``base_seed + i`` (simulator
only), keep N of them (:mod:`.selection`), record the kept ones with observations in the env
``lerobot-eval`` evaluates on, then write one LeRobotDataset v3 and its ``meta/geodiff.json``
(:mod:`lerobot_geodiff.dataset_meta`). :class:`DemoGenerator` owns everything but the
suite's hooks:

- :meth:`~DemoGenerator._make_env`, :meth:`~DemoGenerator._collect_candidates` (the rollouts and
  the selection) and :meth:`~DemoGenerator._record_episode` (one kept episode's frames);
- :meth:`~DemoGenerator._features`, :meth:`~DemoGenerator._task_meta`,
  :meth:`~DemoGenerator._episode_meta` (episode meta) and :meth:`~DemoGenerator._physics_kwargs`
  (how positions are rebuilt for sigma_s / d_max: physics meta);
- class constants (``FPS``, ``ROBOT_TYPE``, ``ENV_TYPE``, ``ACTION_SPACE``, ``ACTION_SCALE``,
  ``SELECTION_RULE``).

Crash safety and ``--resume=true``
----------------------------------
LeRobot's writer keeps one parquet file open across episodes and buffers episode metadata until
``finalize()``, so a recording killed mid-way loses or corrupts every episode of the open file
(and ``aggregate_datasets`` cannot merge per-episode datasets with 2-D features such as the
(P, 3) cloud). Work therefore happens in a sibling directory ``<output>.geodiff-work/``:

- ``progress.json`` (replaced atomically) holds, per task, the candidates' outcomes, the selection
  and the recorded episodes, so a resumed run never re-rolls, re-selects or re-records;
- every kept episode's frames are saved to ``episodes/<task>/seed-<seed>.npz`` through a temporary
  file and an atomic rename: an episode file exists complete or not at all;
- when every task is recorded, the LeRobotDataset is assembled in ``assemble/`` with LeRobot's
  writer (to extend an existing output, a copy of it is reopened with ``LeRobotDataset.resume``),
  ``meta/geodiff.json`` is written there, and the directory is renamed to ``<output>`` (the
  previous output is moved aside first and restored on the next start if a kill hit between the
  two renames). The work directory is then removed.

A rerun with ``resume=True`` skips recorded episodes, selected tasks and tasks already in the
output; an existing output or work directory without ``resume``/``overwrite`` is an error and
nothing is deleted; ``overwrite`` deletes both (only if the output looks like a LeRobot dataset).

Depth datasets
--------------
``geometry_obs`` picks what a frame holds of the scene (the env renders the same depth either way):

- ``"cloud"`` (default): ``observation.pointcloud`` (P, 3) and ``observation.pointcloud_robot_mask``;
- ``"depth"``: per camera ``observation.images.<camera>_depth`` (:func:`depth_features`: LeRobot's
  depth feature, float32 metres stored as lossless 32-bit TIFF, read back bit for bit), no cloud,
  no robot mask; ``observation.geometry`` comes from the cloud of GeoDiff's own depth step
  (:func:`depth_cloud_step`: the env's calibration, P, crop box and table margin) on the frames as
  LeRobotDataset returns them, so a policy with those settings can use the stored features;
- ``"both"``: the cloud, its mask and the depth frames (a policy trained from the depth drops the
  stored geometry and mask, which belong to the env's cloud, and recomputes them).

Depth datasets carry ``meta/geodiff_calibration.json`` (``calibration.CALIBRATION_RELPATH``), written
by ``calibration.mujoco_depth_calibration`` from the env's cameras (one file per dataset: every task
must see the same cameras), and ``meta/geodiff.json["depth_cloud"]`` = ``{"geometry_obs",
"calibration": <relative path>, "geometry_from_depth_step": <the depth step's config, "depth" only>}``,
which policy creation checks against its own depth step (``dataset_config.check_stored_geometry_source``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from tqdm.auto import tqdm

from lerobot_geodiff.dataset_meta import (
    GEODIFF_META_FORMAT_VERSION,
    GEODIFF_META_RELPATH,
    GeodiffMeta,
    read_geodiff_meta,
    write_geodiff_meta,
    write_json_atomic,
)
from lerobot_geodiff.geometry import TARGET_RULE_VERSION, GeometryParams
from lerobot_geodiff.features import (
    LABEL_TARGET_POSITION,
    OBS_GEOMETRY,
    OBS_GOAL,
    OBS_POINTCLOUD,
    OBS_POINTCLOUD_ROBOT_MASK,
    camera_list,
    check_geometry_obs,
    depth_feature_key,
)

WORK_SUFFIX = ".geodiff-work"
SEED_NOTE = (
    "same range for every task; evaluate on layout seeds outside candidate_seed_range "
    "(lerobot-eval --seed=S uses S..S+n_episodes-1; its default S=1000)"
)


class DatasetGenerationError(RuntimeError):
    """A problem with the requested generation (bad output path, existing output, settings)."""


def directory_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def load_geodiff_meta(root: str | Path) -> dict:
    """The dataset's validated ``meta/geodiff.json`` (:func:`lerobot_geodiff.dataset_meta.read_geodiff_meta`).

    Raises:
        FileNotFoundError: with a clear message when the dataset has none.
        GeodiffMetaError: invalid JSON or a field against the schema (file and field named).
    """
    return read_geodiff_meta(root)


# ---------------------------------------------------------------------------------------------------
# configuration


@dataclass(kw_only=True)
class DemoConfig:
    """The settings every generator shares (each suite adds its own and its defaults).

    The dataset CLIs (``datasets_scripts/make_*_dataset.py``) parse the suite's config class
    itself with draccus (:func:`lerobot_geodiff.data.cli.parse_config`), so every field is a flag
    of the same name (``--num_points=256``, ``--with_image=true``, nested dataclasses as
    ``--geometry_params.eps=0.04``); a new field is a new flag. Every field therefore has a type
    draccus can decode, and all checks live in ``__post_init__`` (ValueError naming the field).

    Attributes:
        output: dataset root directory (``LeRobotDataset(repo_id, root=output)``).
        repo_id: dataset id (``ORG/NAME``), used for the Hub push and in the dataset's metadata.
        episodes_per_task: N, demonstrations kept per task (>= 1).
        candidate_factor: candidates per kept demo (paper: 5, i.e. 5N candidates; >= 1).
        base_seed: first layout seed; candidate i uses ``base_seed + i``.
        max_steps: episode cap (>= 2); an episode ends at its first success.
        num_points, camera_names, depth_size: point-cloud settings of the env (``camera_names``
            comma-separated).
        geometry_obs: what the dataset holds of the scene geometry (module docstring "Depth
            datasets"): ``"cloud"`` (``observation.pointcloud`` + robot mask), ``"depth"`` (the raw
            depth frames as LeRobot depth features + ``meta/geodiff_calibration.json``, no cloud)
            or ``"both"``.
        with_image: also store an RGB ``observation.image`` of ``image_size`` x ``image_size``.
        goal_observable: also store the task's goal position ``observation.goal`` (3,) as the env
            reports it with ``--env.goal_observable=true`` (suites with an unseen goal only).
        geometry_params: GeometryParams for ``observation.geometry`` (None: the suite's default).
        tie_tolerance: relative distance slack of a near-tie in the coverage selection.
        sigma_s_horizon: window length (>= 1) of the windowed kappa median stored (diagnostics
            only) as ``physics["sigma_s_window"]``; ``sigma_s`` is the per-episode median
            (:func:`lerobot_geodiff.physics.physics_stats_from_paths`). None (``null`` on the
            command line): no windowed median.
        resume / overwrite: see the module docstring; at most one of them.
        keep_work_dir: keep ``<output>.geodiff-work`` (episode files, progress) after success.
        show_progress: tqdm progress bars (false: none).
        push_to_hub: after generating, upload with LeRobot's ``LeRobotDataset.push_to_hub``
            (dataset card included); ``repo_id`` must then be ``ORG/NAME`` (checked up front).
        private: the Hub repo is private (only with ``push_to_hub``).
    """

    output: Path
    repo_id: str = "local/geodiff_demos"
    episodes_per_task: int = 10
    candidate_factor: int = 5
    base_seed: int = 0
    max_steps: int = 200
    num_points: int = 512
    camera_names: str = ""
    depth_size: int = 128
    geometry_obs: str = "cloud"
    with_image: bool = False
    image_size: int = 84
    goal_observable: bool = False
    geometry_params: GeometryParams | None = None
    tie_tolerance: float = 0.1
    sigma_s_horizon: int | None = 15
    resume: bool = False
    overwrite: bool = False
    keep_work_dir: bool = False
    show_progress: bool = True
    push_to_hub: bool = False
    private: bool = False

    # Settings that change what a recorded episode contains: a resumed run must use the same ones.
    RESUME_SENSITIVE: ClassVar[tuple[str, ...]] = (
        "episodes_per_task", "candidate_factor", "base_seed", "max_steps", "num_points", "camera_names",
        "depth_size", "geometry_obs", "with_image", "image_size", "tie_tolerance", "goal_observable",
    )

    def _check_common(self) -> None:
        self.output = Path(self.output).expanduser().absolute()
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.candidate_factor < 1:
            raise ValueError(f"candidate_factor must be >= 1, got {self.candidate_factor}")
        if self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2, got {self.max_steps}")
        if self.sigma_s_horizon is not None and self.sigma_s_horizon < 1:
            raise ValueError(
                f"sigma_s_horizon must be >= 1, or None (null on the command line) for no windowed median; "
                f"got {self.sigma_s_horizon}"
            )
        if self.resume and self.overwrite:
            raise ValueError("Pass either resume or overwrite, not both.")
        if self.push_to_hub:
            check_hub_repo_id(self.repo_id)
        if self.private and not self.push_to_hub:
            raise ValueError("private=true only applies to a Hub upload: pass push_to_hub=true too, or drop private.")
        if self.geometry_params is not None and not isinstance(self.geometry_params, GeometryParams):
            raise ValueError(f"geometry_params must be a GeometryParams or None, got {type(self.geometry_params).__name__}")
        check_geometry_obs(self.geometry_obs)

    @property
    def num_candidates(self) -> int:
        return self.episodes_per_task * self.candidate_factor

    @property
    def work_dir(self) -> Path:
        return self.output.with_name(self.output.name + WORK_SUFFIX)

    def env_kwargs(self) -> dict[str, Any]:
        """Kwargs of the point-cloud env episodes are recorded in."""
        return {
            "num_points": self.num_points,
            "camera_names": self.camera_names,
            "depth_height": self.depth_size,
            "depth_width": self.depth_size,
            "geometry_obs": self.geometry_obs,
            "use_pixels": self.with_image,
            "image_height": self.image_size,
            "image_width": self.image_size,
            "episode_length": self.max_steps,
            "terminate_on_success": True,
            # Only when on: the meta of datasets recorded before the option stays the same.
            **({"goal_observable": True} if self.goal_observable else {}),
        }

    def resume_signature(self) -> dict[str, Any]:
        values = {name: getattr(self, name) for name in self.RESUME_SENSITIVE}
        if values.get("geometry_obs") == "cloud":
            del values["geometry_obs"]  # the signature of cloud datasets written before the option
        if not values.get("goal_observable"):
            del values["goal_observable"]  # likewise
        values["geometry_params"] = dataclasses.asdict(self.geometry_params)
        if self.geometry_params.gripper_state_index is not None:
            values["target_rule"] = TARGET_RULE_VERSION  # absent: the rule before versioning (1)
        return json.loads(json.dumps(values))


def depth_features(config: DemoConfig) -> dict[str, dict]:
    """LeRobot depth features of the env's cameras (``geometry_obs`` "depth" / "both"), ``{}`` else.

    ``observation.images.<camera>_depth``: dtype "image", (H, W, 1), ``info.is_depth_map`` (what
    ``hw_to_dataset_features`` gives a depth camera); frames are float32 metres, which LeRobot
    writes as lossless 32-bit float TIFF (``depth_unit`` "m", inferred from the dtype) and
    returns exactly, times 1000 in its default ``depth_output_unit`` "mm".
    """
    if config.geometry_obs == "cloud":
        return {}
    return {
        depth_feature_key(name): {
            "dtype": "image", "shape": (config.depth_size, config.depth_size, 1),
            "names": ["height", "width", "channels"], "info": {"is_depth_map": True},
        }
        for name in camera_list(config.camera_names)
    }


def observation_features(config: DemoConfig, state_dim: int, state_names: list[str] | None) -> dict[str, dict]:
    """The LeRobot feature spec of the recorded observations (both suites)."""
    from lerobot_geodiff.geometry import geometric_feature_dim

    features = {}
    if config.geometry_obs != "depth":
        features[OBS_POINTCLOUD] = {"dtype": "float32", "shape": (config.num_points, 3), "names": None}
        # 1.0 where the cloud point lies on the robot (its own geoms' poses; RobotBody.point_mask).
        features[OBS_POINTCLOUD_ROBOT_MASK] = {"dtype": "float32", "shape": (config.num_points,), "names": None}
    features.update(depth_features(config))
    features["observation.state"] = {"dtype": "float32", "shape": (state_dim,), "names": state_names}
    features[OBS_GEOMETRY] = {
        "dtype": "float32",
        "shape": (geometric_feature_dim(config.geometry_params.max_clusters),),
        "names": None,
    }
    if config.goal_observable:
        features[OBS_GOAL] = {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]}
    if config.with_image:
        features["observation.image"] = {
            "dtype": "image",
            "shape": (config.image_size, config.image_size, 3),
            "names": ["height", "width", "channels"],
        }
    return features


def outcome_features() -> dict[str, dict]:
    """``next.reward`` / ``next.success`` / ``next.done`` (both suites)."""
    return {
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }


def depth_cloud_step(env):
    """The GeoDiff preprocessor step that turns this env's recorded depth frames into the cloud:
    its calibration (``env.depth_calibration()``), the env's P, crop box and table margin, frames
    in millimetres (what LeRobotDataset returns by default). A policy with these settings
    (``GeodiffConfig`` defaults on Meta-World) computes the clouds the stored geometry came from."""
    from lerobot_geodiff.depth_cloud import SupportPlaneParams
    from lerobot_geodiff.processor_geodiff import DepthToPointCloudProcessorStep

    spec = env.cloud_spec
    calibration = env.depth_calibration()
    return DepthToPointCloudProcessorStep(
        depth_keys=tuple(calibration.cameras), calibration=calibration.to_dict(), depth_unit="mm",
        num_points=spec.num_points, workspace_low=spec.workspace_low, workspace_high=spec.workspace_high,
        support_plane=dataclasses.asdict(SupportPlaneParams(margin=spec.table_margin, rim_width=spec.rim_width)),
    )


def depth_step_signature(step_config: dict[str, Any]) -> dict[str, Any]:
    """What of a depth step's ``get_config()`` fixes the cloud (not its cache), JSON values."""
    return json.loads(json.dumps({k: v for k, v in step_config.items() if k != "cache_size"}))


def append_observation(columns: dict[str, list], observation: dict[str, np.ndarray], geometry_params,
                       depth_step=None) -> None:
    """Append one env observation to the recorded columns (cloud + mask and/or depth frames,
    state, geometry, image).

    ``observation.geometry`` is computed from the cloud a policy trained on this dataset sees:
    the env's cloud when the dataset stores it; for depth-only datasets (``depth_step`` given,
    :func:`depth_cloud_step`), the depth step's cloud of the frames as LeRobotDataset returns
    them (float32 metres x 1000, bit for bit).
    """
    from lerobot_geodiff.geometry import geometric_feature_vector

    if OBS_POINTCLOUD in columns:
        cloud = observation["pointcloud"]
        columns[OBS_POINTCLOUD].append(cloud)
        columns[OBS_POINTCLOUD_ROBOT_MASK].append(observation["pointcloud_robot_mask"])
    depth_keys = [key for key in columns if key.startswith("observation.images.") and key.endswith("_depth")]
    for key in depth_keys:
        frame = observation[key.removeprefix("observation.")]
        if frame.dtype != np.float32:
            raise TypeError(f"{key}: depth frames are recorded as float32 (metres), got {frame.dtype}.")
        columns[key].append(frame)
    if OBS_POINTCLOUD not in columns:
        if depth_step is None:
            raise ValueError("A depth-only dataset needs the depth step (depth_cloud_step) for observation.geometry.")
        # LeRobotDataset: float32 metres * MM_PER_METRE in float32 (torch), the same product here.
        frames = {key: observation[key.removeprefix("observation.")][..., 0] * np.float32(1000.0) for key in depth_keys}
        cloud = depth_step.frame_cloud(frames)
    state = observation["agent_pos"]
    columns["observation.state"].append(state)
    index = geometry_params.gripper_state_index
    opening = None if index is None else float(state[index])
    # The env's self-filter mask belongs to the env's cloud; a depth-step cloud has none (nor at
    # inference), so its geometry is computed without one.
    robot_mask = observation["pointcloud_robot_mask"] if OBS_POINTCLOUD in columns else None
    columns[OBS_GEOMETRY].append(
        geometric_feature_vector(
            cloud[:, :3], state[:3], geometry_params, robot_mask=robot_mask, gripper_opening=opening,
        ).vector
    )
    if OBS_GOAL in columns:
        columns[OBS_GOAL].append(observation["goal"])
    if "observation.image" in columns:
        columns["observation.image"].append(observation["pixels"])


def append_outcome(columns: dict[str, list], reward: float, success: bool, done: bool) -> None:
    columns["next.reward"].append(np.array([reward], dtype=np.float32))
    columns["next.success"].append(np.array([success], dtype=bool))
    columns["next.done"].append(np.array([done], dtype=bool))


# ---------------------------------------------------------------------------------------------------
# reports


@dataclass
class TaskReport:
    task: str
    candidates: int = 0
    successes: int = 0
    kept: int = 0
    frames: int = 0
    bytes_estimate: int = 0
    candidate_rollout_s: float = 0.0
    candidate_steps: int = 0
    record_s: float = 0.0
    skipped: bool = False

    @property
    def expert_success_rate(self) -> float:
        return self.successes / self.candidates if self.candidates else float("nan")

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.record_s if self.record_s > 0 else float("nan")


@dataclass
class GenerationReport:
    output: Path
    tasks: list[TaskReport] = field(default_factory=list)
    total_frames: int = 0
    bytes_on_disk: int = 0
    wall_s: float = 0.0

    def table(self) -> str:
        """Per-task summary: episodes generated, kept, expert success rate, frames, bytes, frames/s."""
        header = (
            f"{'task':<26} {'generated':>9} {'success':>8} {'kept':>5} {'frames':>7} "
            f"{'MB':>7} {'rec fr/s':>8} {'cand st/s':>9}"
        )
        lines = [header, "-" * len(header)]
        for r in self.tasks:
            note = "  (already in output)" if r.skipped else ""
            cand_rate = r.candidate_steps / r.candidate_rollout_s if r.candidate_rollout_s > 0 else float("nan")
            lines.append(
                f"{r.task:<26} {r.candidates:>9} {100 * r.expert_success_rate:>7.0f}% {r.kept:>5} {r.frames:>7} "
                f"{r.bytes_estimate / 1e6:>7.2f} {r.frames_per_s:>8.1f} {cand_rate:>9.0f}{note}"
            )
        per_frame = self.bytes_on_disk / self.total_frames if self.total_frames else float("nan")
        lines.append("-" * len(header))
        lines.append(
            f"dataset {self.output}: {self.total_frames} frames, {self.bytes_on_disk / 1e6:.2f} MB "
            f"({per_frame:.0f} B/frame), wall {self.wall_s:.1f} s"
        )
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# the generator


class DemoGenerator:
    """Runs a :class:`DemoConfig` (module docstring); subclasses provide the suite's hooks."""

    ENV_CLASS: ClassVar[type]
    FPS: ClassVar[int]
    ROBOT_TYPE: ClassVar[str]
    ENV_TYPE: ClassVar[str]
    ACTION_SPACE: ClassVar[str]
    ACTION_SCALE: ClassVar[float | None] = None
    SELECTION_RULE: ClassVar[str]
    HUB_TAGS: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: DemoConfig):
        self.config = config
        self.work = config.work_dir
        self.progress_path = self.work / "progress.json"
        self.episodes_dir = self.work / "episodes"
        self.assemble_dir = self.work / "assemble"
        self.previous_dir = self.work / "previous-output"

    # -- suite hooks -----------------------------------------------------------------------------

    def _make_env(self, task: str):
        # Depth frames in metres: float32 metres are what LeRobot stores losslessly (32-bit TIFF).
        return self.ENV_CLASS(task, **self.config.env_kwargs(), depth_unit="m")

    def _depth_step(self, env):
        """:func:`depth_cloud_step` of ``env`` for depth-only datasets (None otherwise); the env
        must be reset (its camera poses)."""
        return depth_cloud_step(env) if self.config.geometry_obs == "depth" else None

    def _collect_candidates(self, task: str, env, task_progress: dict) -> None:
        """Roll out the candidates and select: fills task_progress's ``candidates`` (records with
        ``seed``, ``success``, ``length``), ``kept_seeds``, ``selection_order``, ``coverage`` and
        ``candidate_rollout_s``."""
        raise NotImplementedError

    def _record_episode(self, task: str, env, candidate: dict) -> tuple[int, float]:
        """Record one kept candidate's frames with :meth:`_save_episode`; (frames, seconds)."""
        raise NotImplementedError

    def _after_recording(self, task: str, env, task_progress: dict) -> None:
        """Anything the task meta needs from the env once its episodes are recorded."""

    def _candidate_steps(self, task_progress: dict) -> int:
        return int(sum(c["length"] for c in task_progress["candidates"]))

    def _features(self, task: str) -> dict[str, dict]:
        raise NotImplementedError

    def _task_meta(self, task: str, task_progress: dict) -> dict:
        raise NotImplementedError

    def _episode_meta(self, task: str, candidate: dict) -> dict:
        """The suite's keys of one ``episodes`` entry (after episode_index / task / seed / length)."""
        return {}

    def _physics_kwargs(self, task: str) -> dict[str, Any]:
        """Keyword arguments of :func:`~lerobot_geodiff.physics.physics_stats_from_dataset` that
        rebuild the suite's end-effector paths from its actions."""
        raise NotImplementedError

    def _suite_meta(self, tasks: list[str]) -> dict[str, Any]:
        """The suite's own top-level meta keys (``GeodiffMeta.extra``)."""
        return {}

    def _env_meta(self, tasks: list[str]) -> dict[str, Any]:
        return {"type": self.ENV_TYPE, **self.config.env_kwargs()}

    def _selection_meta(self) -> dict[str, Any]:
        config = self.config
        return {"rule": self.SELECTION_RULE, "candidate_factor": config.candidate_factor,
                "tie_tolerance": config.tie_tolerance, "max_steps": config.max_steps}

    def _seeds_meta(self) -> dict[str, Any]:
        config = self.config
        return {"base_seed": config.base_seed,
                "candidate_seed_range": [config.base_seed, config.base_seed + config.num_candidates],
                "note": SEED_NOTE}

    def _empty_dataset_message(self, progress: dict, tasks: list[str]) -> str:
        return "No successful expert rollout to write: the dataset would be empty."

    def _hub_tags(self) -> list[str]:
        """The suite's Hub tags (after ``lerobot``, ``geodiff``) of a ``push_to_hub`` upload."""
        return list(self.HUB_TAGS)

    # -- directory state -------------------------------------------------------------------------

    def _prepare_directories(self) -> dict:
        """Check the output path, apply resume/overwrite, and return the progress record."""
        config, output, work = self.config, self.config.output, self.work
        if output.exists() and not output.is_dir():
            raise DatasetGenerationError(f"Output {output} exists and is not a directory.")
        if output.parent.exists() and not output.parent.is_dir():
            raise DatasetGenerationError(f"Output parent {output.parent} is not a directory.")
        # A kill between "move old output aside" and "move new output in" left the old one aside.
        if not output.exists() and self.previous_dir.exists():
            os.replace(self.previous_dir, output)
        existing = [p for p in (output, work) if p.exists()]
        if existing and not (config.resume or config.overwrite):
            raise DatasetGenerationError(
                f"{' and '.join(map(str, existing))} already exist(s). Pass --resume=true to continue or "
                "extend it, or --overwrite=true to delete and regenerate it. Nothing was deleted."
            )
        if config.overwrite:
            if output.exists() and any(output.iterdir()) and not (output / "meta" / "info.json").is_file():
                raise DatasetGenerationError(
                    f"--overwrite=true refused: {output} is not empty and is not a LeRobot dataset "
                    "(no meta/info.json). Remove it yourself or choose another --output."
                )
            for path in existing:
                shutil.rmtree(path)
        if config.resume and output.exists() and any(output.iterdir()):
            if not (output / GEODIFF_META_RELPATH).is_file():
                raise DatasetGenerationError(
                    f"--resume=true: {output} exists but has no {GEODIFF_META_RELPATH}; it was not "
                    "written by this generator. Use --overwrite=true or another --output."
                )
        try:
            self.episodes_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DatasetGenerationError(f"Cannot create the working directory {work}: {err}") from err
        if self.assemble_dir.exists():
            shutil.rmtree(self.assemble_dir)  # unfinished assembly of a killed run
        for partial in self.episodes_dir.rglob("*.tmp.npz"):
            partial.unlink()  # unfinished episode file of a killed run

        progress = {"format_version": GEODIFF_META_FORMAT_VERSION, "signature": config.resume_signature(), "tasks": {}}
        if self.progress_path.is_file():
            progress = json.loads(self.progress_path.read_text())
        signature_sources = [progress.get("signature")]
        if (output / GEODIFF_META_RELPATH).is_file():
            signature_sources.append(load_geodiff_meta(output).get("generation_signature"))
        for recorded in signature_sources:
            if recorded is not None and recorded != config.resume_signature():
                differing = {
                    k: (recorded.get(k), v) for k, v in config.resume_signature().items() if recorded.get(k) != v
                }
                raise DatasetGenerationError(
                    f"--resume=true with settings that differ from the existing run (existing, requested): "
                    f"{differing}. Use the original settings, or --overwrite=true."
                )
        write_json_atomic(self.progress_path, progress)
        return progress

    def _tasks_in_output(self) -> dict:
        if (self.config.output / GEODIFF_META_RELPATH).is_file():
            return load_geodiff_meta(self.config.output).get("tasks", {})
        return {}

    def _episode_path(self, task: str, seed: int) -> Path:
        return self.episodes_dir / task / f"seed-{seed:06d}.npz"

    def _save_episode(self, task: str, seed: int, columns: dict[str, list]) -> None:
        path = self._episode_path(task, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.stem + ".tmp.npz")
        np.savez(partial, **{key: np.stack(values) for key, values in columns.items()})
        os.replace(partial, path)  # atomic: an episode file is complete or absent

    # -- per task --------------------------------------------------------------------------------

    def _run_task(self, task: str, progress: dict, report: TaskReport) -> None:
        config = self.config
        self._progress = progress  # what a hook saves with write_json_atomic(self.progress_path, ...)
        task_progress = progress["tasks"].setdefault(task, {})
        env = self._make_env(task)
        try:
            if "kept_seeds" not in task_progress:
                self._collect_candidates(task, env, task_progress)
                write_json_atomic(self.progress_path, progress)
            candidates = {c["seed"]: c for c in task_progress["candidates"]}
            recorded = task_progress.setdefault("recorded", {})
            kept = task_progress["kept_seeds"]
            pending = [seed for seed in kept if not self._episode_path(task, seed).is_file()]
            bar = tqdm(total=len(kept), initial=len(kept) - len(pending), desc=f"{task}: recording", unit="ep",
                       leave=False, disable=not config.show_progress)
            for seed in pending:
                frames, seconds = self._record_episode(task, env, candidates[seed])
                recorded[str(seed)] = {"frames": frames, "seconds": seconds}
                write_json_atomic(self.progress_path, progress)
                bar.update()
            bar.close()
            self._after_recording(task, env, task_progress)
            if config.geometry_obs != "cloud":
                if env._raw_obs is None:
                    env.reset(seed=config.base_seed)
                task_progress["calibration"] = env.depth_calibration().to_dict()
                if config.geometry_obs == "depth":
                    task_progress["depth_step"] = depth_step_signature(depth_cloud_step(env).get_config())
            write_json_atomic(self.progress_path, progress)
        finally:
            env.close()
        report.candidates = len(candidates)
        report.successes = sum(c["success"] for c in candidates.values())
        report.candidate_rollout_s = task_progress["candidate_rollout_s"]
        report.candidate_steps = self._candidate_steps(task_progress)
        report.kept = len(kept)
        report.frames = sum(r["frames"] for r in recorded.values())
        report.record_s = sum(r["seconds"] for r in recorded.values())

    # -- aggregation -----------------------------------------------------------------------------

    def _assemble(self, progress: dict, new_tasks: list[str]) -> None:
        """Write the LeRobotDataset (existing output + new episodes) and swap it in atomically."""
        from lerobot.datasets import LeRobotDataset

        from lerobot_geodiff.physics import physics_stats_from_dataset

        config, output = self.config, self.config.output
        previous_meta = load_geodiff_meta(output) if (output / GEODIFF_META_RELPATH).is_file() else None
        if previous_meta is None and not any(progress["tasks"][task]["kept_seeds"] for task in new_tasks):
            raise DatasetGenerationError(self._empty_dataset_message(progress, new_tasks))
        features = self._features(new_tasks[0])
        if previous_meta is not None:
            # Extend a copy: the original stays intact until the final rename.
            shutil.copytree(output, self.assemble_dir)
            dataset = LeRobotDataset.resume(config.repo_id, root=self.assemble_dir)
        else:
            dataset = LeRobotDataset.create(
                repo_id=config.repo_id, fps=self.FPS, features=features, root=self.assemble_dir,
                robot_type=self.ROBOT_TYPE, use_videos=False,
            )
        episodes_meta = list(previous_meta["episodes"]) if previous_meta else []
        tasks_meta = dict(previous_meta["tasks"]) if previous_meta else {}
        total = sum(len(progress["tasks"][task]["kept_seeds"]) for task in new_tasks)
        bar = tqdm(total=total, desc="writing LeRobotDataset", unit="ep", leave=False, disable=not config.show_progress)
        for task in new_tasks:
            task_progress = progress["tasks"][task]
            candidates = {c["seed"]: c for c in task_progress["candidates"]}
            description = self._task_description(task)
            for seed in task_progress["kept_seeds"]:
                with np.load(self._episode_path(task, seed)) as episode:
                    columns = {key: episode[key] for key in features}
                for t in range(len(columns["action"])):
                    dataset.add_frame({**{key: columns[key][t] for key in features}, "task": description})
                dataset.save_episode()
                candidate = candidates[seed]
                episodes_meta.append({"episode_index": len(episodes_meta), "task": task, "seed": seed,
                                      "length": candidate["length"], **self._episode_meta(task, candidate)})
                bar.update()
            tasks_meta[task] = self._task_meta(task, task_progress)
        bar.close()
        dataset.finalize()
        depth_meta = self._write_calibration(progress, new_tasks)

        dataset = LeRobotDataset(config.repo_id, root=self.assemble_dir)
        if len(episodes_meta) != dataset.meta.total_episodes:
            raise RuntimeError(
                f"episode bookkeeping out of sync: {len(episodes_meta)} recorded vs "
                f"{dataset.meta.total_episodes} in the dataset"
            )
        physics = physics_stats_from_dataset(
            dataset, horizon=config.sigma_s_horizon, target_key=LABEL_TARGET_POSITION,
            **self._physics_kwargs(new_tasks[0]),
        )
        total_frames = dataset.meta.total_frames
        bytes_on_disk = directory_bytes(self.assemble_dir)
        bytes_per_frame = bytes_on_disk / total_frames if total_frames else 0.0
        for task_meta in tasks_meta.values():
            task_meta["bytes_estimate"] = int(round(task_meta["frames"] * bytes_per_frame))
        meta = GeodiffMeta(
            generator=type(self).__module__,
            generation_signature=config.resume_signature(),
            env=self._env_meta(new_tasks),
            num_points=config.num_points,
            camera=config.camera_names,
            fps=self.FPS,
            action_space=self.ACTION_SPACE,
            action_scale=self.ACTION_SCALE,
            physics=physics,
            geometry_params=dataclasses.asdict(config.geometry_params),
            selection=self._selection_meta(),
            seeds=self._seeds_meta(),
            tasks=tasks_meta,
            episodes=episodes_meta,
            dataset={"total_episodes": dataset.meta.total_episodes, "total_frames": total_frames,
                     "bytes_on_disk": bytes_on_disk, "bytes_per_frame": bytes_per_frame},
            extra={**self._suite_meta(new_tasks), **depth_meta},
        )
        write_geodiff_meta(self.assemble_dir, meta)
        # Swap in: old output aside, new one in, old one deleted (recovered at start if killed between).
        if output.exists():
            os.replace(output, self.previous_dir)
        output.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.assemble_dir, output)
        if self.previous_dir.exists():
            shutil.rmtree(self.previous_dir)

    def _task_description(self, task: str) -> str:
        raise NotImplementedError

    def _write_calibration(self, progress: dict, new_tasks: list[str]) -> dict[str, Any]:
        """Depth datasets: write ``meta/geodiff_calibration.json`` into the assembly (one file for
        every task: their cameras must agree, and agree with an extended output's file) and return
        the ``depth_cloud`` meta entry; cloud datasets: ``{}``."""
        from lerobot_geodiff.calibration import CALIBRATION_RELPATH, Calibration

        if self.config.geometry_obs == "cloud":
            return {}
        path = self.assemble_dir / CALIBRATION_RELPATH
        found = {task: progress["tasks"][task]["calibration"] for task in new_tasks}
        if path.is_file():
            found["existing output"] = Calibration.read(path).to_dict()
        first_source, first = next(iter(found.items()))
        for source, calibration in found.items():
            if calibration != first:
                raise DatasetGenerationError(
                    f"The depth cameras of {source!r} and {first_source!r} differ; one dataset holds one "
                    "calibration file. Generate the tasks into separate datasets."
                )
        Calibration.from_dict(first, "generated calibration").write(path)
        meta: dict[str, Any] = {"geometry_obs": self.config.geometry_obs, "calibration": str(CALIBRATION_RELPATH)}
        if self.config.geometry_obs == "depth":
            meta["geometry_from_depth_step"] = progress["tasks"][new_tasks[0]]["depth_step"]
        return {"depth_cloud": meta}

    # -- entry point -----------------------------------------------------------------------------

    def run(self) -> GenerationReport:
        """Generate (or resume) the dataset, then upload it when ``config.push_to_hub``."""
        started = time.perf_counter()
        config = self.config
        progress = self._prepare_directories()
        already_in_output = self._tasks_in_output()
        report = GenerationReport(output=config.output)
        new_tasks = []
        for task in tqdm(config.tasks, desc="tasks", unit="task", disable=not config.show_progress):
            task_report = TaskReport(task=task)
            report.tasks.append(task_report)
            if task in already_in_output:
                done = already_in_output[task]
                task_report.skipped = True
                task_report.candidates, task_report.successes = done["candidates"], done["successes"]
                task_report.kept, task_report.frames = done["kept"], done["frames"]
                task_report.bytes_estimate, task_report.record_s = done["bytes_estimate"], done["record_s"]
                task_report.candidate_rollout_s = done["candidate_rollout_s"]
                continue
            self._run_task(task, progress, task_report)
            new_tasks.append(task)
        if new_tasks:
            self._assemble(progress, new_tasks)
            if not config.keep_work_dir:
                shutil.rmtree(self.work)
        elif self.work.exists() and not config.keep_work_dir:
            shutil.rmtree(self.work)
        meta = load_geodiff_meta(config.output)
        for task_report in report.tasks:
            task_report.bytes_estimate = meta["tasks"][task_report.task]["bytes_estimate"]
        report.total_frames = meta["dataset"]["total_frames"]
        report.bytes_on_disk = directory_bytes(config.output)
        report.wall_s = time.perf_counter() - started
        if config.push_to_hub:
            push_to_hub(config.output, config.repo_id, self._hub_tags(), private=config.private)
        return report


def check_hub_repo_id(repo_id: str) -> None:
    """ValueError unless ``repo_id`` looks like ``ORG/NAME`` (what the Hub accepts)."""
    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise ValueError(f"repo_id must look like ORG/NAME to push to the Hub, got {repo_id!r}")


def push_to_hub(root: str | Path, repo_id: str, tags: list[str], private: bool = False) -> None:
    """Upload a generated dataset with LeRobot's own ``LeRobotDataset.push_to_hub`` (card included)."""
    from lerobot.datasets import LeRobotDataset

    check_hub_repo_id(repo_id)
    LeRobotDataset(repo_id, root=root).push_to_hub(tags=["lerobot", "geodiff", *tags], private=private)
