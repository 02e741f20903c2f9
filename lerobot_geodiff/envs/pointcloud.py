"""Depth image -> world-frame point cloud, for MuJoCo cameras.

GeoDiff conditions on a point cloud of the workspace obtained from RGB-D perception (paper Sec. III-A
and Fig. 1(a)). In simulation we get it the way a real depth camera would: render a metric depth
image, unproject every pixel with the camera intrinsics (vertical field of view) and extrinsics
(pose), crop to a workspace box, drop the table surface, and farthest-point sample a fixed number of
points. Nothing here reads simulator geometry (body positions, meshes), so the cloud shows only what
the camera sees, occlusions included.

Conventions
-----------
- MuJoCo cameras look along their local -z axis with +y up and +x to the right; ``data.cam_xmat``
  holds the camera-to-world rotation (columns are the camera axes in world coordinates) and
  ``data.cam_xpos`` its position. ``mujoco.Renderer`` returns images top row first.
- ``mujoco.Renderer`` in depth mode returns *planar* metric depth (distance along the optical axis,
  not along the pixel ray), which is what the pinhole unprojection below expects.
- Pixels are square, so the horizontal focal length equals the vertical one:
  ``f = (H / 2) / tan(fovy / 2)``.

Shapes are written like (H, W) for images and (N, 3) / (N, 6) for clouds (xyz, then optional rgb in
[0, 1]).

Two ways to the same cropped points (``DepthPointCloudRenderer(..., fast=...)``):

- reference (``fast=False``): render the whole scene's depth, unproject all H x W pixels, crop.
- fast (the default): the depth of the geoms welded to the world (``body_weldid == 0``: table,
  walls, shelves, the robot's base) is rendered once and kept until one of their poses, the
  camera's pose or their groups / colours change (Meta-World moves some of them at reset); every
  frame renders only the other geoms and takes the per-pixel minimum with the kept depth. The
  depth test keeps the nearest surface per pixel, so the minimum of the two passes is the
  one-pass depth bit for bit. Then only the pixels whose depth falls inside the crop box along
  their own ray (the box slab interval of each pixel, from the fixed camera pose) are unprojected
  and cropped exactly as in the reference. The cropped points are the reference's, in the same
  row-major order (``tests/test_pointcloud_fast.py`` asserts equality to 1e-9 m on Meta-World and
  Adroit tasks).

Fewer points than requested after cropping: the sampled indices are repeated (``np.resize``) until
the cloud has the requested size, so every observation has a fixed shape (P, C). Duplicated points
do not change a cloud's geometry (centroids of repeated points are biased toward the repeated ones,
which only happens for nearly empty crops). An empty crop returns an all-zero cloud and logs a
warning once per renderer instead of crashing; the zeros are finite, so nothing downstream sees NaN.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import fpsample
import mujoco
import numpy as np
from scipy.spatial import cKDTree

logger = logging.getLogger(__name__)

# Width of the hole rims kept in the surface cut (:func:`surface_cut_mask`), metres: the scale of a
# finger pad (Sawyer's are 3 x 0.6 cm in xy, ``gripper_model``), so a pad landing on a rim meets points.
RIM_WIDTH = 0.02

# Height of fpsample's KD-tree: its docs suggest 5-7 for clouds of a few thousand points, which is the
# size of a 128 x 128 crop of the Meta-World table.
_FPS_KDTREE_HEIGHT = 5


def pinhole_unproject(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Unproject a planar depth image with pinhole intrinsics into OpenCV camera-frame points.

    OpenCV convention: x right, y down, z forward (the optical axis); pixel (u, v) = (column, row)
    has its centre at integer coordinates, so ``x = (u - cx) * z / fx``, ``y = (v - cy) * z / fy``,
    ``z = depth[v, u]`` (librealsense's ``ppx, ppy`` are ``cx, cy`` in this convention).

    Args:
        depth: (H, W) depth along the optical axis, any length unit (the points share it).
        fx, fy: focal lengths in pixels; cx, cy: principal point in pixels.

    Returns:
        (H * W, 3) float64 points, row-major pixel order.
    """
    height, width = depth.shape
    cols = (np.arange(width) - cx) / fx
    rows = (np.arange(height) - cy) / fy
    depth64 = depth.astype(np.float64)
    x = depth64 * cols[None, :]
    y = depth64 * rows[:, None]
    return np.stack([x, y, depth64], axis=-1).reshape(-1, 3)


def mujoco_pinhole_intrinsics(fovy_degrees: float, height: int, width: int) -> tuple[float, float, float, float]:
    """``(fx, fy, cx, cy)`` of a MuJoCo camera rendering (H, W) images, in the OpenCV pixel convention
    of :func:`pinhole_unproject`: square pixels ``fx = fy = (H / 2) / tan(fovy / 2)``, principal point
    at the image centre ``cx = W / 2 - 0.5``, ``cy = H / 2 - 0.5``."""
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_degrees) / 2.0)
    return float(focal), float(focal), width / 2.0 - 0.5, height / 2.0 - 0.5


# OpenCV camera axes (x right, y down, z forward) written in the MuJoCo camera frame (x right,
# y up, looking along -z): p_mujoco = OPENCV_TO_MUJOCO_CAMERA @ p_opencv.
OPENCV_TO_MUJOCO_CAMERA = np.diag([1.0, -1.0, -1.0])


def depth_to_camera_points(depth: np.ndarray, fovy_degrees: float) -> np.ndarray:
    """Unproject a planar metric depth image into MuJoCo camera-frame points.

    :func:`pinhole_unproject` with :func:`mujoco_pinhole_intrinsics`, axes flipped to MuJoCo's
    camera frame (the flips are exact, so the points equal the OpenCV ones up to sign bit for bit).

    Args:
        depth: (H, W) float depth along the optical axis, metres (``mujoco.Renderer`` depth output).
        fovy_degrees: vertical field of view of the camera (``model.cam_fovy``).

    Returns:
        (H * W, 3) float64 points in the MuJoCo camera frame (x right, y up, looking along -z), in
        row-major pixel order.
    """
    height, width = depth.shape
    points = pinhole_unproject(depth, *mujoco_pinhole_intrinsics(fovy_degrees, height, width))
    return points * np.diag(OPENCV_TO_MUJOCO_CAMERA)


def camera_to_world(points_camera: np.ndarray, cam_xpos: np.ndarray, cam_xmat: np.ndarray) -> np.ndarray:
    """Transform (N, 3) camera-frame points to the world frame.

    Args:
        points_camera: (N, 3) points in the camera frame.
        cam_xpos: (3,) camera position in the world (``data.cam_xpos[cam_id]``).
        cam_xmat: (9,) or (3, 3) camera-to-world rotation (``data.cam_xmat[cam_id]``), row-major.
    """
    rotation = np.asarray(cam_xmat, dtype=np.float64).reshape(3, 3)
    return points_camera @ rotation.T + np.asarray(cam_xpos, dtype=np.float64)


def workspace_mask(points_world: np.ndarray, low: Sequence[float], high: Sequence[float]) -> np.ndarray:
    """(N,) bool mask of points strictly inside the axis-aligned box ``low < p < high``.

    Non-finite points (which a depth image should not produce, but a broken camera could) are
    rejected too, so no NaN can reach the sampled cloud.
    """
    # Column by column: 10x faster than ``(points > low).all(axis=1)`` on (N, 3). Strict comparisons
    # are False for NaN and for +-inf against any box, so they also reject the non-finite points.
    inside = np.ones(len(points_world), dtype=bool)
    for axis in range(3):
        column = points_world[:, axis]
        inside &= (column > float(low[axis])) & (column < float(high[axis]))
    return inside


def farthest_point_sample(points: np.ndarray, num_points: int) -> np.ndarray:
    """Pick ``num_points`` rows of ``points`` by farthest-point sampling on their first 3 columns.

    Uses fpsample's bucket KD-line FPS ("QuickFPS"), started at index 0 so the same input always
    gives the same cloud. With fewer than ``num_points`` rows, every row is kept and the rows are
    repeated cyclically up to ``num_points``; with none, returns zeros (see the module docstring).

    Args:
        points: (N, C) array, C >= 3, xyz first.
        num_points: P, the number of rows to return.

    Returns:
        (P, C) float32 array.
    """
    num_available, channels = points.shape
    if num_available == 0:
        return np.zeros((num_points, channels), dtype=np.float32)
    if num_available <= num_points:
        indices = np.resize(np.arange(num_available), num_points)
    else:
        xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
        indices = fpsample.bucket_fps_kdline_sampling(xyz, num_points, h=_FPS_KDTREE_HEIGHT, start_idx=0)
    return points[indices].astype(np.float32)


def off_table_mask(points_world: np.ndarray, table_z: float, margin: float) -> np.ndarray:
    """(N,) bool: points more than ``margin`` above or below the table top ``table_z``.

    The table surface is cut; what lies below it inside the crop box stays: the inside of a hole or
    a sunken bin (pick-out-of-hole's peg sits 3 cm below its raised table top).
    """
    return np.abs(points_world[:, 2] - table_z) > margin


def surface_cut_mask(height: np.ndarray, xy: np.ndarray, margin: float, rim_width: float) -> np.ndarray:
    """(N,) bool, True = kept: the support-surface cut with the rims of its holes kept.

    Kept: points more than ``margin`` above or below the surface (``height``: (N,) z minus the
    surface's z at the point), and the rim: surface points within ``rim_width`` (xy distance) of a
    point more than ``margin`` below the surface, i.e. the raised top around a hole or a sunken bin
    (pick-out-of-hole, hand-insert), which fingers can hit. ``rim_width <= 0``, or nothing below
    the surface (a plain table): exactly the cut of :func:`off_table_mask`. Pass the points inside
    the crop box only (what lies below the box's table elsewhere is no hole).

    Args:
        height: (N,) height above the support surface, metres.
        xy: (N, 2) horizontal position, metres.
    """
    keep = np.abs(height) > margin
    below = height < -margin
    surface = np.flatnonzero(~keep)
    if rim_width <= 0 or not below.any() or surface.size == 0:
        return keep
    distance, _ = cKDTree(xy[below]).query(xy[surface], k=1, distance_upper_bound=rim_width)
    keep[surface[np.isfinite(distance)]] = True
    return keep


def ray_box_depth_interval(
    directions: np.ndarray, origin: np.ndarray, low: np.ndarray, high: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per ray, the parameter interval ``(t_in, t_out)`` where ``origin + t * direction`` is inside
    the box ``low..high`` (slab test; ``t_in >= 0``, empty where ``t_in >= t_out``).

    With directions scaled to unit planar depth (camera-frame z component -1), t is the planar depth
    the renderer reports, so a pixel's point lies in the box only if ``t_in < depth < t_out``.

    Args:
        directions: (N, 3) world-frame ray directions.
        origin: (3,) ray origin (the camera position).
        low, high: (3,) box corners.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        t_low = (np.asarray(low, dtype=np.float64) - origin) / directions
        t_high = (np.asarray(high, dtype=np.float64) - origin) / directions
    # An axis-parallel ray (0 component) gives +-inf when its origin is inside that slab and NaN on a
    # slab boundary; fmax/fmin ignore the NaN, the infinities leave the other axes to decide.
    t_in = np.fmax.reduce(np.fmin(t_low, t_high), axis=1)
    t_out = np.fmin.reduce(np.fmax(t_low, t_high), axis=1)
    return np.maximum(t_in, 0.0), t_out


def estimate_table_height(
    points_world: np.ndarray,
    low: Sequence[float],
    high: Sequence[float],
    search_range: tuple[float, float] = (-0.02, 0.15),
    bin_size: float = 0.002,
) -> float | None:
    """Height of the dominant horizontal plane among the low points inside the crop's xy box.

    The table top is by far the largest horizontal surface a tabletop camera sees (thousands of
    pixels at 128 x 128), so the most populated ``bin_size`` z-bin within ``search_range`` is the
    table; the median z of the points in that bin refines it. Returns None without any point.

    Args:
        points_world: (N, 3) unprojected points (uncropped).
        low, high: (3,) crop box; only its x and y limits are used.
    """
    xy_inside = workspace_mask(
        points_world,
        (low[0], low[1], search_range[0]),
        (high[0], high[1], search_range[1]),
    )
    z = points_world[xy_inside, 2]
    if z.size == 0:
        return None
    edges = np.arange(search_range[0], search_range[1] + bin_size, bin_size)
    counts, edges = np.histogram(z, bins=edges)
    peak = int(np.argmax(counts))
    in_peak = z[(z >= edges[peak]) & (z < edges[peak + 1])]
    return float(np.median(in_peak))


@dataclass
class PointCloudCameraSpec:
    """What a :class:`DepthPointCloudRenderer` renders and how it crops.

    Attributes:
        camera_names: MuJoCo camera names; clouds of several cameras are merged before sampling.
        height, width: depth image resolution in pixels (per camera).
        workspace_low, workspace_high: (3,) world-frame crop box, metres.
        table_z: z of the table top, metres; points with |z - table_z| <= table_margin are removed
            (:func:`off_table_mask`; what lies below the top, inside a hole, stays).
            ``None``: estimated once from the first depth frame (:func:`estimate_table_height`),
            because Meta-World's table top is at z = 0 for most tasks but raised to 5 cm
            (hand-insert, sweep-into) or 5.4 cm (pick-out-of-hole) where the table has a hole.
        table_margin: half-width of the table-surface cut, metres.
        rim_width: surface points within this xy distance of a point below the surface (a hole's
            rim) stay in the cloud (:func:`surface_cut_mask`), metres; 0 cuts the whole surface.
        num_points: P, points per cloud after farthest-point sampling.
        use_rgb: also render colour and append rgb in [0, 1] to each point, giving (P, 6).
    """

    camera_names: tuple[str, ...] = ("corner2",)
    height: int = 128
    width: int = 128
    workspace_low: tuple[float, float, float] = (-0.7, 0.2, -0.1)
    workspace_high: tuple[float, float, float] = (0.7, 1.2, 0.8)
    table_z: float | None = None
    table_margin: float = 0.005
    rim_width: float = RIM_WIDTH
    num_points: int = 512
    use_rgb: bool = False

    @property
    def channels(self) -> int:
        return 6 if self.use_rgb else 3


class DepthPointCloudRenderer:
    """Renders depth from MuJoCo cameras and turns it into a fixed-size world-frame point cloud.

    One ``mujoco.Renderer`` (one GL context) is created per instance and reused for every frame and
    camera: creating a context costs far more than rendering a 128 x 128 depth image.

    Sites (Meta-World's goal markers, end-effector markers) are hidden through the scene options,
    so they never show up in the depth image.

    Args:
        model: the MuJoCo model.
        spec: cameras, resolution, crop.
        fast: the fast path of the module docstring (same cropped points); False renders and
            unprojects every pixel of the whole scene each frame (the reference).
    """

    # Slack of the fast path's pixel prefilter, metres of planar depth: it keeps every pixel whose
    # point the exact crop could keep despite rounding in the slab intervals.
    _PREFILTER_SLACK = 1e-6

    def __init__(self, model: mujoco.MjModel, spec: PointCloudCameraSpec, fast: bool = True):
        self.model = model
        self.spec = spec
        self.fast = fast
        self.camera_ids = []
        for name in spec.camera_names:
            camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if camera_id < 0:
                known = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"Unknown camera {name!r}; this model has cameras {known}.")
            self.camera_ids.append(camera_id)
        self._renderer = mujoco.Renderer(model, height=spec.height, width=spec.width)
        self._scene_option = mujoco.MjvOption()
        # Sites are visual markers only (goal positions, end-effector dots): a depth camera on a real
        # robot would not see them.
        self._scene_option.sitegroup[:] = 0
        self._warned_empty = False
        self.last_depth: dict[int, np.ndarray] = {}
        self.table_z: float | None = spec.table_z
        # Geoms welded to the world body: their pose changes only when the model is edited.
        self._static_geoms = np.flatnonzero(model.body_weldid[model.geom_bodyid] == 0)
        self._is_static_geom = np.zeros(model.ngeom, dtype=bool)
        self._is_static_geom[self._static_geoms] = True
        self._static_depth: dict[int, tuple[bytes, np.ndarray]] = {}
        self._pixel_rays: dict[int, tuple[bytes, np.ndarray, np.ndarray]] = {}
        self._prefilter: dict[int, tuple[bytes, np.ndarray, np.ndarray]] = {}

    # -- depth -------------------------------------------------------------------------------------

    def _render_depth(self, data: mujoco.MjData, camera_id: int, keep_static: bool | None) -> np.ndarray:
        """(H, W) float32 planar depth; ``keep_static`` True / False renders only the static / the
        other scene geoms (the rest are set to ``mjGEOM_NONE``, which MuJoCo does not draw), None all."""
        renderer = self._renderer
        renderer.enable_depth_rendering()
        renderer.update_scene(data, camera=camera_id, scene_option=self._scene_option)
        if keep_static is not None:
            scene = renderer.scene
            for index in range(scene.ngeom):
                geom = scene.geoms[index]
                static = geom.objtype == mujoco.mjtObj.mjOBJ_GEOM and self._is_static_geom[geom.objid]
                if static != keep_static:
                    geom.type = mujoco.mjtGeom.mjGEOM_NONE
        depth = renderer.render()
        renderer.disable_depth_rendering()
        return depth

    def _static_key(self, data: mujoco.MjData, camera_id: int) -> bytes:
        """What the static geoms' depth depends on: their poses and visual fields, the camera pose."""
        model, static = self.model, self._static_geoms
        parts = (
            data.geom_xpos[static], data.geom_xmat[static], model.geom_size[static], model.geom_rgba[static],
            model.geom_group[static], model.geom_dataid[static], model.geom_type[static], model.geom_matid[static],
            data.cam_xpos[camera_id], data.cam_xmat[camera_id], model.cam_fovy[camera_id : camera_id + 1],
            np.asarray(self._scene_option.geomgroup),
        )
        return b"".join(np.ascontiguousarray(part).tobytes() for part in parts)

    def depth(self, data: mujoco.MjData, camera_id: int) -> np.ndarray:
        """(H, W) float32 planar metric depth of one camera (the fast path's two passes, or one),
        top row first, as the cloud sees it; also kept in ``last_depth[camera_id]`` until the next
        frame."""
        if not self.fast:
            depth = self._render_depth(data, camera_id, None)
        else:
            key = self._static_key(data, camera_id)
            cached = self._static_depth.get(camera_id)
            if cached is None or cached[0] != key:
                cached = (key, self._render_depth(data, camera_id, True).copy())
                self._static_depth[camera_id] = cached
            depth = np.minimum(cached[1], self._render_depth(data, camera_id, False))
        self.last_depth[camera_id] = depth
        return depth

    depth_frame = depth  # the name the env's depth observation uses

    # -- unprojection ------------------------------------------------------------------------------

    def _camera_pose_key(self, data: mujoco.MjData, camera_id: int) -> bytes:
        return data.cam_xpos[camera_id].tobytes() + data.cam_xmat[camera_id].tobytes() + self.model.cam_fovy[camera_id].tobytes()

    def _rays(self, data: mujoco.MjData, camera_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Per pixel (row-major): the world point at unit planar depth minus the camera position
        (:func:`depth_to_camera_points` of an all-ones depth, rotated), and the camera position."""
        key = self._camera_pose_key(data, camera_id)
        cached = self._pixel_rays.get(camera_id)
        if cached is None or cached[0] != key:
            ones = np.ones((self.spec.height, self.spec.width), dtype=np.float32)
            unit = depth_to_camera_points(ones, float(self.model.cam_fovy[camera_id]))
            rotation = np.asarray(data.cam_xmat[camera_id], dtype=np.float64).reshape(3, 3)
            cached = (key, unit @ rotation.T, np.array(data.cam_xpos[camera_id], dtype=np.float64))
            self._pixel_rays[camera_id] = cached
        return cached[1], cached[2]

    def _depth_window(self, data: mujoco.MjData, camera_id: int, low: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H * W,) planar-depth window of each pixel's ray through the crop box, with slack."""
        key = self._camera_pose_key(data, camera_id) + low.tobytes()
        cached = self._prefilter.get(camera_id)
        if cached is None or cached[0] != key:
            directions, origin = self._rays(data, camera_id)
            t_in, t_out = ray_box_depth_interval(directions, origin, low, np.asarray(self.spec.workspace_high))
            cached = (key, t_in - self._PREFILTER_SLACK, t_out + self._PREFILTER_SLACK)
            self._prefilter[camera_id] = cached
        return cached[1], cached[2]

    def world_points(self, data: mujoco.MjData, camera_id: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Unprojected (H * W, 3) world points of one camera, and (H * W, 3) rgb in [0, 1] or None
        (every pixel, the reference path's unprojection)."""
        depth = self.depth(data, camera_id)
        points_camera = depth_to_camera_points(depth, float(self.model.cam_fovy[camera_id]))
        points_world = camera_to_world(points_camera, data.cam_xpos[camera_id], data.cam_xmat[camera_id])
        return points_world, self._colors(data, camera_id)

    def _colors(self, data: mujoco.MjData, camera_id: int) -> np.ndarray | None:
        if not self.spec.use_rgb:
            return None
        renderer = self._renderer
        renderer.update_scene(data, camera=camera_id, scene_option=self._scene_option)
        return renderer.render().reshape(-1, 3).astype(np.float64) / 255.0

    def _cropped_fast(self, data: mujoco.MjData, camera_id: int, low: np.ndarray) -> np.ndarray:
        """One camera's cropped (N, C) points: only the pixels the prefilter keeps are unprojected,
        with the reference's arithmetic (pinhole unprojection, then ``camera_to_world``)."""
        depth = self.depth(data, camera_id).reshape(-1)
        window_low, window_high = self._depth_window(data, camera_id, low)
        pixels = np.flatnonzero((depth > window_low) & (depth < window_high))
        height, width = self.spec.height, self.spec.width
        fx, fy, cx, cy = mujoco_pinhole_intrinsics(float(self.model.cam_fovy[camera_id]), height, width)
        z = depth[pixels].astype(np.float64)
        rows, cols = np.divmod(pixels, width)
        # pinhole_unproject on the kept pixels, then the OpenCV -> MuJoCo axis flip.
        points_camera = np.stack([z * ((cols - cx) / fx), z * ((rows - cy) / fy), z], axis=-1)
        points_camera *= np.diag(OPENCV_TO_MUJOCO_CAMERA)
        points = camera_to_world(points_camera, data.cam_xpos[camera_id], data.cam_xmat[camera_id])
        mask = self.crop_mask(points, low)
        points = points[mask]
        colors = self._colors(data, camera_id)
        if colors is not None:
            points = np.concatenate([points, colors[pixels[mask]]], axis=1)
        return points

    # -- crop --------------------------------------------------------------------------------------

    def crop_low(self) -> np.ndarray:
        """(3,) lower corner of the crop box (the workspace box's; the fast path's pixel prefilter
        keeps every pixel whose ray depth falls inside that box)."""
        return np.array(self.spec.workspace_low, dtype=np.float64)

    def crop_mask(self, points_world: np.ndarray, low: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the box ``low``..``workspace_high`` and off the table surface, the
        rims of its holes kept (:func:`surface_cut_mask`); needs ``table_z``."""
        inside = np.flatnonzero(workspace_mask(points_world, low, self.spec.workspace_high))
        kept = points_world[inside]
        mask = np.zeros(len(points_world), dtype=bool)
        mask[inside] = surface_cut_mask(kept[:, 2] - self.table_z, kept[:, :2], self.spec.table_margin,
                                        self.spec.rim_width)
        return mask

    def _estimate_table(self, data: mujoco.MjData) -> None:
        # The table is static: estimate its height once, from every pixel, and reuse it.
        all_points = np.concatenate([self.world_points(data, camera_id)[0] for camera_id in self.camera_ids], axis=0)
        estimate = estimate_table_height(all_points, self.spec.workspace_low, self.spec.workspace_high)
        self.table_z = 0.0 if estimate is None else estimate

    def cropped_points(self, data: mujoco.MjData) -> np.ndarray:
        """All cameras' points inside the workspace box and off the table surface: (N, C), float64."""
        if self.table_z is None:
            self._estimate_table(data)
        low = self.crop_low()
        if self.fast:
            return np.concatenate([self._cropped_fast(data, camera_id, low) for camera_id in self.camera_ids], axis=0)
        kept = []
        for camera_id in self.camera_ids:
            points_world, colors = self.world_points(data, camera_id)
            mask = self.crop_mask(points_world, low)
            points = points_world[mask]
            if colors is not None:
                points = np.concatenate([points, colors[mask]], axis=1)
            kept.append(points)
        return np.concatenate(kept, axis=0)

    def __call__(self, data: mujoco.MjData) -> np.ndarray:
        """The (P, C) float32 point cloud of the current simulator state (C = 3, or 6 with rgb)."""
        points = self.cropped_points(data)
        if len(points) == 0 and not self._warned_empty:
            logger.warning(
                "Point cloud crop is empty (cameras %s, box %s..%s); returning zeros.",
                self.spec.camera_names,
                self.spec.workspace_low,
                self.spec.workspace_high,
            )
            self._warned_empty = True
        return farthest_point_sample(points, self.spec.num_points)

    def close(self) -> None:
        self._renderer.close()
