"""Calibrated depth frames -> the (P, 3) robot-base point cloud GeoDiff conditions on.

The recorded-data / live-camera counterpart of ``envs.pointcloud.DepthPointCloudRenderer`` (which
renders MuJoCo depth itself): the same pinhole unprojection (``pinhole_unproject``), workspace crop
(``workspace_mask``), table-height rule (``estimate_table_height``) and farthest-point sampling
(``farthest_point_sample``), with the camera given by a calibration file (``calibration``) instead
of the simulator. Per frame, in this order:

1. Unproject every camera's valid pixels (finite depth > 0; RealSense writes 0 where it has no
   depth) with its intrinsics, move them to the base frame with its ``camera_to_base`` transform,
   and concatenate the cameras in the order given (fusion).
2. Keep the points strictly inside the workspace box ``low < p < high`` (base frame, metres).
3. Support-plane removal (:func:`fit_support_plane`): fit the plane of the table and drop the
   points within ``margin`` of it, except the rims of holes in it (what lies below it inside the
   box, the inside of a hole, stays: the env's cut, ``envs.pointcloud.surface_cut_mask``).
4. Farthest-point sample P points (fewer points: repeated; none: zeros, see ``envs.pointcloud``).

With a MuJoCo camera's calibration (``calibration.mujoco_camera_calibration``) and metric depth,
steps 1-2 reproduce the env's unprojected, cropped points bit for bit, and step 3 cuts where the
env does up to the fit's float error (``tests/test_depth_cloud.py`` states the tolerances).

Support-plane rule (:func:`fit_support_plane`), ``SupportPlaneParams`` holds the numbers:
    seed: ``z0 = estimate_table_height`` (the env's rule: densest 2 mm z-bin among the points in
    the box's xy limits with z in ``search_range``; median z of that bin); no point there: no plane,
    nothing removed. Candidates: points in the box's xy limits with z in ``search_range`` widened
    by ``tolerance`` (every k-th, at most ``max_fit_points``). Inliers: candidates with ``|z - plane| < threshold``,
    starting from the horizontal plane z = z0 with threshold ``tolerance``. Then ``iterations``
    times: least-squares fit ``z = a x + b y + c`` on the inliers, residuals r, new threshold
    ``min(tolerance, max(min_threshold, 3 * 1.4826 * MAD(r)))`` (3 robust sigmas of the sensor
    noise, never wider than ``tolerance``). A fit tilted by more than ``max_tilt_degrees`` from
    horizontal, or with < 3 inliers, falls back to z = z0. Removal keeps points with
    ``|z - (a x + b y + c)| > margin``. Unlike the env (which estimates the table once per episode),
    the plane is fitted on every frame, so the step needs no state.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from lerobot_geodiff.calibration import Calibration, CameraCalibration
from lerobot_geodiff.envs.pointcloud import (
    RIM_WIDTH,
    camera_to_world,
    estimate_table_height,
    farthest_point_sample,
    pinhole_unproject,
    surface_cut_mask,
    workspace_mask,
)

logger = logging.getLogger(__name__)

DEPTH_UNITS = {"m": 1.0, "mm": 1e-3}  # LeRobot's DEPTH_METER_UNIT / DEPTH_MILLIMETER_UNIT -> metres


@dataclass(frozen=True)
class SupportPlaneParams:
    """Numbers of the support-plane rule (module docstring), metres / degrees.

    Attributes:
        margin: points within this distance of the plane are removed (the env's ``table_margin``),
            except the rims of holes in it (``rim_width``).
        rim_width: plane points within this xy distance of a point below the plane stay (the
            env's ``rim_width``, ``envs.pointcloud.surface_cut_mask``); 0: none.
        tolerance: widest inlier band about the plane.
        min_threshold: narrowest inlier band (noise-free depth: simulated tables are flat to ~1e-7 m).
        search_range: (z_min, z_max) where the seed looks for the table, base frame.
        iterations: least-squares refits.
        max_tilt_degrees: steepest plane still taken as the support (else horizontal fallback).
        max_fit_points: the fit uses every k-th candidate, k = ceil(candidates / max_fit_points).
    """

    margin: float = 0.005
    rim_width: float = RIM_WIDTH
    tolerance: float = 0.01
    min_threshold: float = 1e-4
    search_range: tuple[float, float] = (-0.02, 0.15)
    iterations: int = 3
    max_tilt_degrees: float = 15.0
    max_fit_points: int = 2048


def depth_to_metres(depth: np.ndarray, unit: str) -> np.ndarray:
    """(H, W) depth in ``unit`` ("m" or "mm", LeRobot's units; any dtype) -> float64 metres."""
    if unit not in DEPTH_UNITS:
        raise ValueError(f"depth unit must be one of {sorted(DEPTH_UNITS)}, got {unit!r}.")
    metres = np.asarray(depth, dtype=np.float64)
    return metres if unit == "m" else metres * DEPTH_UNITS[unit]


def camera_base_points(depth_m: np.ndarray, camera: CameraCalibration) -> np.ndarray:
    """(N, 3) base-frame points of the valid pixels (finite, > 0) of an (H, W) metric depth image,
    row-major pixel order."""
    if depth_m.shape != (camera.height, camera.width):
        raise ValueError(f"depth image is {depth_m.shape} but the camera is calibrated for {(camera.height, camera.width)}.")
    points = pinhole_unproject(depth_m, camera.fx, camera.fy, camera.cx, camera.cy)
    valid = np.isfinite(depth_m).reshape(-1) & (depth_m.reshape(-1) > 0)
    return camera_to_world(points[valid], camera.translation, camera.rotation)


def fused_base_points(depths_m: Mapping[str, np.ndarray], calibration: Calibration) -> np.ndarray:
    """Concatenated (N, 3) base-frame points of every camera in ``depths_m`` (key -> (H, W) metres),
    in the mapping's order."""
    return np.concatenate([camera_base_points(depth, calibration.cameras[key]) for key, depth in depths_m.items()])


def fit_support_plane(
    points: np.ndarray, low: Sequence[float], high: Sequence[float], params: SupportPlaneParams
) -> tuple[float, float, float] | None:
    """``(a, b, c)`` of the support plane ``z = a x + b y + c`` among (N, 3) base points (module
    docstring for the rule), or None when no point lies in the seed's search region."""
    z0 = estimate_table_height(points, low, high, params.search_range)
    if z0 is None:
        return None
    # The box's xy limits, z in the search range widened by the tolerance (non-finite points fail
    # every comparison); the first inlier band is |z - z0| < tolerance, later bands follow the fit.
    z_low, z_high = params.search_range
    near = workspace_mask(
        points, (low[0], low[1], z_low - params.tolerance), (high[0], high[1], z_high + params.tolerance)
    )
    candidates = points[near]
    candidates = candidates[:: max(1, -(-len(candidates) // params.max_fit_points))]
    plane = np.array([0.0, 0.0, z0])
    threshold = params.tolerance
    design = np.column_stack([candidates[:, 0], candidates[:, 1], np.ones(len(candidates))])
    for _ in range(params.iterations):
        inliers = np.abs(candidates[:, 2] - design @ plane) < threshold
        if inliers.sum() < 3:
            return (0.0, 0.0, z0)
        rows = design[inliers]
        try:
            fit = np.linalg.solve(rows.T @ rows, rows.T @ candidates[inliers, 2])  # normal equations, 3 x 3
        except np.linalg.LinAlgError:  # collinear inliers: no plane through them
            return (0.0, 0.0, z0)
        residuals = candidates[inliers, 2] - rows @ fit
        mad = float(np.median(np.abs(residuals - np.median(residuals))))
        threshold = min(params.tolerance, max(params.min_threshold, 3.0 * 1.4826 * mad))
        plane = fit
    if np.degrees(np.arctan(np.hypot(plane[0], plane[1]))) > params.max_tilt_degrees:
        return (0.0, 0.0, z0)
    return float(plane[0]), float(plane[1]), float(plane[2])


def off_plane_mask(points: np.ndarray, plane: tuple[float, float, float], margin: float) -> np.ndarray:
    """(N,) bool: ``|z - (a x + b y + c)| > margin`` for (N, 3) points."""
    a, b, c = plane
    return np.abs(points[:, 2] - (a * points[:, 0] + b * points[:, 1] + c)) > margin


def cropped_base_points(
    depths_m: Mapping[str, np.ndarray],
    calibration: Calibration,
    low: Sequence[float],
    high: Sequence[float],
    plane_params: SupportPlaneParams | None,
) -> np.ndarray:
    """Steps 1-3 of the module docstring: (N, 3) float64 fused points in the box, above the plane
    (``plane_params=None``: no plane removal)."""
    points = fused_base_points(depths_m, calibration)
    plane = None if plane_params is None else fit_support_plane(points, low, high, plane_params)
    keep = workspace_mask(points, low, high)
    if plane is not None:
        inside = np.flatnonzero(keep)
        a, b, c = plane
        kept = points[inside]
        height = kept[:, 2] - (a * kept[:, 0] + b * kept[:, 1] + c)
        keep[inside] = surface_cut_mask(height, kept[:, :2], plane_params.margin, plane_params.rim_width)
    return points[keep]


def depth_frames_to_cloud(
    depths_m: Mapping[str, np.ndarray],
    calibration: Calibration,
    num_points: int,
    low: Sequence[float],
    high: Sequence[float],
    plane_params: SupportPlaneParams | None,
) -> np.ndarray:
    """Steps 1-4 of the module docstring: the (P, 3) float32 base-frame cloud of one frame."""
    points = cropped_base_points(depths_m, calibration, low, high, plane_params)
    return farthest_point_sample(points, num_points)
