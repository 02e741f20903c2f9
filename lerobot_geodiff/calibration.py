"""Depth-camera calibration as data: the JSON file that maps depth pixels to robot-base points.

One file serves training and deployment: ``--policy.calibration_path=...``, or
``<dataset root>/meta/geodiff_calibration.json`` (:data:`CALIBRATION_RELPATH`) found at policy
creation. The preprocessor step that uses it saves the file's content with the checkpoint
(``processor_geodiff.DepthToPointCloudProcessorStep``), so a rollout needs no separate copy.

Schema (version 1), a JSON object::

    {
      "version": 1,
      "convention": "opencv",
      "base_frame": "robot_base",
      "cameras": {
        "observation.images.front_depth": {
          "width": 640, "height": 480,
          "fx": 615.2, "fy": 615.4, "cx": 319.1, "cy": 241.7,
          "camera_to_base": [[r00, r01, r02, tx], [r10, r11, r12, ty], [r20, r21, r22, tz], [0, 0, 0, 1]]
        }
      }
    }

Fields:
    version: int, must be 1.
    convention: must be ``"opencv"``: camera axes x right, y down, z forward (the optical axis);
        pixel (u, v) = (column, row) has its centre at integer coordinates, so a pixel of depth z
        is the camera point ``((u - cx) z / fx, (v - cy) z / fy, z)``. This is the convention of
        OpenCV and of librealsense's ``rs.intrinsics`` (``fx, fy, ppx, ppy``), so RealSense
        intrinsics are copied as they are. MuJoCo cameras (-z forward, +y up) are converted by
        :func:`mujoco_camera_calibration`; :func:`mujoco_depth_calibration` writes the file of
        the simulators' depth datasets and depth env observations.
    base_frame: str, the name of the frame the points land in (documentation only). It must be the
        frame of the end-effector position GeoDiff reads (``observation.state`` or the URDF base);
        in the simulators it is MuJoCo's world frame.
    cameras: non-empty object, one entry per depth feature, keyed by the feature key exactly as in
        the dataset / robot observation (e.g. ``observation.images.front_depth``). Per camera:
        ``width``, ``height`` (int >= 1, pixels, the depth image size); ``fx``, ``fy`` (finite > 0,
        pixels); ``cx``, ``cy`` (finite, pixels); ``camera_to_base`` (4 x 4 finite homogeneous
        transform T with ``p_base = T @ [p_camera, 1]``; rigid: ``|R^T R - I| <= 1e-4``
        entry-wise, ``det R > 0``, last row ``[0, 0, 0, 1]`` within 1e-6; metres).

Every check failure raises :class:`CalibrationError` (a ``ValueError``) naming the file, the
camera and the field. :meth:`Calibration.check_depth_features` adds the checks against the data:
every depth feature has a camera entry, and its image size matches.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CALIBRATION_VERSION = 1
CALIBRATION_CONVENTION = "opencv"
CALIBRATION_RELPATH = Path("meta") / "geodiff_calibration.json"
# Entry-wise tolerance on R^T R - I: rotations printed with 5+ significant digits pass, any scale or
# shear a mistake would introduce (>= 0.01 %) does not.
RIGID_TOLERANCE = 1e-4
_CAMERA_FIELDS = ("width", "height", "fx", "fy", "cx", "cy", "camera_to_base")


class CalibrationError(ValueError):
    """A calibration file or dict that does not follow the schema of this module."""


@dataclass(frozen=True)
class CameraCalibration:
    """One depth camera: OpenCV pinhole intrinsics (pixels) and the camera -> base transform.

    Attributes:
        width, height: depth image size, pixels.
        fx, fy, cx, cy: pinhole intrinsics, pixels (module docstring for the pixel convention).
        camera_to_base: (4, 4) homogeneous transform as nested tuples, metres.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    camera_to_base: tuple[tuple[float, float, float, float], ...]

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) camera -> base rotation (columns: the camera axes in base coordinates)."""
        return np.asarray(self.camera_to_base, dtype=np.float64)[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """(3,) camera origin in the base frame, metres."""
        return np.asarray(self.camera_to_base, dtype=np.float64)[:3, 3]

    def to_dict(self) -> dict[str, Any]:
        return {
            "width": self.width, "height": self.height,
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "camera_to_base": [list(row) for row in self.camera_to_base],
        }


def _number(value: Any, where: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CalibrationError(f"{where} must be a number, got {value!r}.")
    if not math.isfinite(value):
        raise CalibrationError(f"{where} is not finite: {value!r}.")
    if positive and not value > 0:
        raise CalibrationError(f"{where} must be > 0, got {value!r}.")
    return float(value)


def _camera_from_dict(entry: Any, where: str) -> CameraCalibration:
    if not isinstance(entry, dict):
        raise CalibrationError(f"{where} must be an object with fields {list(_CAMERA_FIELDS)}, got {entry!r}.")
    missing = [name for name in _CAMERA_FIELDS if name not in entry]
    if missing:
        raise CalibrationError(f"{where} is missing field(s) {missing} (needs {list(_CAMERA_FIELDS)}).")
    size = {}
    for name in ("width", "height"):
        value = entry[name]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise CalibrationError(f"{where}.{name} must be an int >= 1 (pixels), got {value!r}.")
        size[name] = value
    intrinsics = {name: _number(entry[name], f"{where}.{name}", positive=name in ("fx", "fy"))
                  for name in ("fx", "fy", "cx", "cy")}
    matrix = entry["camera_to_base"]
    shape_ok = isinstance(matrix, list) and len(matrix) == 4 and all(isinstance(r, list) and len(r) == 4 for r in matrix)
    if not shape_ok:
        raise CalibrationError(f"{where}.camera_to_base must be a 4 x 4 list of lists, got {matrix!r}.")
    rows = tuple(tuple(_number(v, f"{where}.camera_to_base[{i}][{j}]") for j, v in enumerate(row))
                 for i, row in enumerate(matrix))
    transform = np.asarray(rows)
    if np.abs(transform[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        raise CalibrationError(f"{where}.camera_to_base: last row must be [0, 0, 0, 1], got {list(transform[3])}.")
    rotation = transform[:3, :3]
    deviation = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if deviation > RIGID_TOLERANCE or np.linalg.det(rotation) <= 0:
        raise CalibrationError(
            f"{where}.camera_to_base is not rigid: |R^T R - I| = {deviation:.2e} (tolerance {RIGID_TOLERANCE}), "
            f"det R = {np.linalg.det(rotation):.4f} (must be +1). Write the camera -> base pose as a rotation "
            "and a translation in metres, with no scale, shear or reflection."
        )
    return CameraCalibration(size["width"], size["height"], camera_to_base=rows, **intrinsics)


@dataclass(frozen=True)
class Calibration:
    """The content of a calibration file (module docstring for the schema).

    Attributes:
        cameras: depth feature key -> :class:`CameraCalibration`.
        base_frame: name of the frame the points are expressed in.
    """

    cameras: dict[str, CameraCalibration]
    base_frame: str = "robot_base"

    @classmethod
    def from_dict(cls, content: Any, source: str = "calibration") -> Calibration:
        """Validate ``content`` (a parsed JSON object); errors name ``source``."""
        if not isinstance(content, dict):
            raise CalibrationError(f"{source}: the top level must be a JSON object, got {type(content).__name__}.")
        version = content.get("version")
        if version != CALIBRATION_VERSION:
            raise CalibrationError(f"{source}: `version` must be {CALIBRATION_VERSION}, got {version!r}.")
        convention = content.get("convention")
        if convention != CALIBRATION_CONVENTION:
            raise CalibrationError(
                f"{source}: `convention` must be {CALIBRATION_CONVENTION!r} (x right, y down, z forward), "
                f"got {convention!r}; convert other camera conventions before writing the file."
            )
        base_frame = content.get("base_frame", "robot_base")
        if not isinstance(base_frame, str):
            raise CalibrationError(f"{source}: `base_frame` must be a string, got {base_frame!r}.")
        cameras = content.get("cameras")
        if not isinstance(cameras, dict) or not cameras:
            raise CalibrationError(f"{source}: `cameras` must be a non-empty object keyed by depth feature key.")
        parsed = {str(key): _camera_from_dict(entry, f"{source}: cameras[{key!r}]") for key, entry in cameras.items()}
        return cls(parsed, base_frame)

    @classmethod
    def read(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            content = json.loads(path.read_text())
        except FileNotFoundError as err:
            raise CalibrationError(f"Calibration file {path} does not exist.") from err
        except (OSError, json.JSONDecodeError) as err:
            raise CalibrationError(f"Calibration file {path} is not readable JSON: {err}") from err
        return cls.from_dict(content, str(path))

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": CALIBRATION_VERSION,
            "convention": CALIBRATION_CONVENTION,
            "base_frame": self.base_frame,
            "cameras": {key: camera.to_dict() for key, camera in self.cameras.items()},
        }

    def write(self, path: str | Path) -> Path:
        """Write the JSON file (parent folders created); returns its path. Floats round-trip exactly."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    def camera(self, key: str, source: str = "calibration") -> CameraCalibration:
        """The entry of depth feature ``key``; :class:`CalibrationError` naming the known ones if absent."""
        camera = self.cameras.get(key)
        if camera is None:
            raise CalibrationError(
                f"{source} has no camera {key!r}; it has {sorted(self.cameras)}. Add an entry keyed by the "
                "depth feature key."
            )
        return camera

    def check_depth_features(self, image_sizes: dict[str, tuple[int, int]], source: str = "calibration") -> None:
        """Raise :class:`CalibrationError` unless every depth key has a camera entry of its size.

        Args:
            image_sizes: depth feature key -> (H, W) of its frames.
        """
        for key, (height, width) in image_sizes.items():
            camera = self.camera(key, source)
            if (camera.height, camera.width) != (int(height), int(width)):
                raise CalibrationError(
                    f"{source}: camera {key!r} is calibrated for {camera.width} x {camera.height} (W x H) but its "
                    f"depth frames are {width} x {height}; intrinsics do not transfer across resolutions: "
                    "recalibrate at the recorded size."
                )


def mujoco_camera_calibration(model, data, camera: str | int, height: int, width: int) -> CameraCalibration:
    """The calibration of a MuJoCo camera rendering (H, W) depth images, in the file's convention.

    Intrinsics: ``envs.pointcloud.mujoco_pinhole_intrinsics`` (from ``model.cam_fovy``). Extrinsic:
    ``data.cam_xpos`` / ``data.cam_xmat`` (camera -> world; valid after ``mj_forward``/``mj_step``)
    with the MuJoCo camera axes (x right, y up, -z forward) turned into OpenCV's (x right, y down,
    z forward): ``R_opencv = R_mujoco @ diag(1, -1, -1)``. The base frame is MuJoCo's world frame.
    """
    import mujoco

    from lerobot_geodiff.envs.pointcloud import OPENCV_TO_MUJOCO_CAMERA, mujoco_pinhole_intrinsics

    camera_id = camera if isinstance(camera, int) else mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if camera_id < 0 or camera_id >= model.ncam:
        raise ValueError(f"Unknown camera {camera!r}; this model has {[model.camera(i).name for i in range(model.ncam)]}.")
    # One file holds one pose per camera: only a camera welded to the world has one.
    if model.cam_mode[camera_id] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED or model.body_weldid[model.cam_bodyid[camera_id]] != 0:
        raise ValueError(
            f"Camera {camera!r} moves (mode {int(model.cam_mode[camera_id])}, or its body is not welded to the "
            "world): a calibration file holds one static camera_to_base pose per camera."
        )
    fx, fy, cx, cy = mujoco_pinhole_intrinsics(float(model.cam_fovy[camera_id]), height, width)
    transform = np.eye(4)
    transform[:3, :3] = np.asarray(data.cam_xmat[camera_id], dtype=np.float64).reshape(3, 3) @ OPENCV_TO_MUJOCO_CAMERA
    transform[:3, 3] = data.cam_xpos[camera_id]
    rows = tuple(tuple(float(v) for v in row) for row in transform)
    return CameraCalibration(int(width), int(height), fx, fy, cx, cy, rows)


def mujoco_depth_calibration(model, data, camera_names, height: int, width: int) -> Calibration:
    """The calibration file of MuJoCo cameras rendering (H, W) depth: one entry per camera,
    keyed by its depth feature (``features.depth_feature_key``), base frame = MuJoCo's world.

    The one writer of the simulators' calibration: the envs' ``depth_calibration`` (live frames)
    and the generators' ``meta/geodiff_calibration.json`` (recorded frames) both call it.
    ``data`` must be after ``mj_forward``/``mj_step`` (a reset env). Cameras must be static
    (:func:`mujoco_camera_calibration` refuses a moving one).
    """
    from lerobot_geodiff.features import depth_feature_key

    cameras = {depth_feature_key(name): mujoco_camera_calibration(model, data, name, height, width) for name in camera_names}
    return Calibration(cameras, base_frame="mujoco_world")
