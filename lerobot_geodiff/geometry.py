"""Geometric representation of the workspace (paper Sec. III-A) and its signed distance field.

Pipeline for one decision (all positions in the world frame, metres):

1. :func:`cluster_point_cloud` drops non-finite points and the robot's own points (the env's
   self-filter mask ``observation.pointcloud_robot_mask`` when given; otherwise the points within
   ``ee_exclusion_radius`` of the end-effector, so the gripper never merges with the object it
   touches), removes low horizontal support surfaces (:func:`support_plane_mask`: bin floors, the
   lower level around a raised table), then runs DBSCAN (Sec. III-D) and computes each cluster's
   centroid, eq. (1).
2. :func:`choose_target` picks c_target from geometry and the gripper opening only (never
   simulator state), in this order (the rule :func:`geometric_feature_vector` documents):
   while the gripper is closed, the part of a fixture within reach of the claws' axis and nearer
   to it than every compact cluster (the handle it grips or lifts); the compact cluster nearest
   the grasp point (:func:`select_target`); while closed, the grasp point (the held object); the
   part of a fixture nearest the grasp point (a handle on a box); the grasp-point /
   nearest-point fallback.
3. :func:`geometric_feature_vector` packs c_target, T_r, d = ||c_target - T_r|| (eq. 2) and a
   bounded set of K other centroids into a fixed-size float32 vector; the policy unpacks it with
   :func:`split_geometric_features`.
4. :class:`PointCloudSDF` turns obstacle points (:func:`obstacle_mask`) into the signed distance
   field D(.) used by the collision indicator (eq. 10) and the collision loss (eq. 17).

Feature-vector layout (``D = geometric_feature_dim(K) = 9 + 5K``), raw metres, float32::

    [0:3]            c_target        target centroid, eq. (1)
    [3:6]            T_r             end-effector translation
    [6]              d               ||c_target - T_r||, eq. (2)
    [7]              target_radius   max distance of a target point from c_target
    [8]              target_valid    1.0 if a cluster was selected, 0.0 on fallback
    [9 : 9+3K]       centroids       K other (non-target) centroids, nearest to T_r first
    [9+3K : 9+4K]    radii           their radii (same definition as target_radius)
    [9+4K : 9+5K]    mask            1.0 for a real cluster, 0.0 for padding

Padding slots are all zeros. The output never contains NaN/inf, whatever the input cloud.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import time

import numpy as np
import torch
from sklearn.cluster import DBSCAN

logger = logging.getLogger(__name__)

# Number of times each fallback reason occurred in this process (module-level, never reset by
# this module): "empty_cloud", "non_finite_points", "non_finite_ee", "no_cluster",
# "no_target_candidate" (logged, rate-limited) and "target_at_gripper" (counted only).
FALLBACK_COUNTS: collections.Counter[str] = collections.Counter()
# A warning per reason is logged at most once per this many seconds (the control loop runs at
# tens of Hz; an unthrottled warning would flood the log).
WARNING_INTERVAL_S = 30.0
_last_warning_time: dict[str, float] = {}

# Signed distance returned where there is no obstacle at all (empty / fully masked cloud): far
# larger than any workspace distance, so eq. (10) never flags and eq. (17) is exactly zero.
EMPTY_SDF_DISTANCE = 1e3

# Bumped when the target rule of a gripper with an opening (``GeometryParams.gripper_state_index``)
# changes what ``observation.geometry`` holds; in such datasets' generation signature (2: a closed
# gripper's fixture part is measured from the claws' axis and wins over a farther compact cluster;
# 3: ``hold_distance`` 5 -> 6 cm, and unclustered residue between the claws holds the fixture off too;
# 4: a compact piece of a fixture off its faces comes before the fixture's part, rule 4 of
# :func:`geometric_feature_vector`).
TARGET_RULE_VERSION = 4

# Offsets of the fixed part of the feature vector (see module docstring).
_TARGET = slice(0, 3)
_EE = slice(3, 6)
_DIST = 6
_TARGET_RADIUS = 7
_TARGET_VALID = 8
_FIXED_DIM = 9


def _record_fallback(reason: str, detail: str = "") -> None:
    """Count a fallback and log it, rate-limited per reason."""
    FALLBACK_COUNTS[reason] += 1
    now = time.monotonic()
    if now - _last_warning_time.get(reason, -np.inf) >= WARNING_INTERVAL_S:
        _last_warning_time[reason] = now
        logger.warning(
            "geometry fallback %r (%d so far)%s", reason, FALLBACK_COUNTS[reason], f": {detail}" if detail else ""
        )


@dataclasses.dataclass(frozen=True)
class GeometryParams:
    """Parameters of clustering (eq. 1) and target selection.

    Attributes:
        eps: DBSCAN neighbourhood radius (m). Two points closer than this are neighbours. It
            must clearly exceed the cloud's point spacing, or objects split into noise: the
            512-point farthest-point-sampled ``metaworld_pc`` clouds have a median
            nearest-neighbour distance of 1.3-1.9 cm. Of {0.02, 0.03, 0.04, 0.05} (and 0.06 on an
            earlier, sparser cloud), 0.05 gave the best target selection on scripted Meta-World
            episodes (``benchmarks/bench_geometry.py``); 0.02 found the object about half as often.
        min_samples: DBSCAN core-point threshold (points, the point itself included). A small
            Meta-World object gets only ~5-15 of the 512 points.
        ee_exclusion_radius: points within this distance (m) of the end-effector are removed
            before clustering so the gripper fingers do not merge with the object they touch.
            The open Meta-World fingertips reach ~6.7 cm from the reported hand position
            (5 cm sideways, 4.5 cm down); 0.06 left fingertip fragments that were then chosen
            as the target, 0.07 measured best.
        max_clusters: K, the number of non-target centroids stored in the feature vector.
        max_target_radius: clusters whose radius (max point distance from the centroid, m)
            exceeds this are fixtures (walls, shelves, machines) or the arm, never the target.
        arm_contact_margin: a cluster with a point within ``ee_exclusion_radius +
            arm_contact_margin`` of the end-effector *and* a point higher than
            ``ee_z + arm_height_margin`` continues the arm above the exclusion sphere: it is
            treated as the robot, not a target.
        arm_height_margin: see ``arm_contact_margin`` (m).
        target_region_low, target_region_high: (3,) world-frame box (m) that target
            centroids must lie in. The default is the table in front of the robot (x in
            +-0.65, y in [0.35, 0.95]) up to z = 0.30 m (table top at z = 0): wider than the hand's
            +-0.5 m in x because a pushed object leaves it (soccer's ball, pushed past x = -0.6 on a
            failed layout), and it drops high arm links and the table's 12 cm rim (y = 0.2,
            y = 0.98, x = -0.68) in clouds that show it, where the sparse sampling breaks it into
            small compact fragments.
        grasp_offset: (3,) offset from the end-effector position to the grasp point between the
            fingertips (m). Meta-World reports the hand body; its ``tcp_center`` is 4.5 cm
            below. Target candidates are ranked by distance to this point, and it is the fallback
            target when the gripper holds or touches the object (see
            :func:`geometric_feature_vector`).
        use_robot_mask: cluster without the points of the robot mask when one is given
            (``observation.pointcloud_robot_mask``), instead of the exclusion sphere and the arm
            heuristic (:func:`robot_cluster_flags`).
        support_plane_max_z: horizontal support surfaces (:func:`support_plane_mask`) whose height
            is at most this (m) are removed before clustering: the bin floors of bin-picking and
            the lower table level around pick-out-of-hole's raised one, on which a small object
            otherwise merges into one large cluster. Higher planes (a shelf board) stay. Negative:
            no removal.
        fixture_part_radius: a fixture's part is its points within this distance (m) of its
            point nearest the grasp point (or, with the gripper closed, the claws' axis): the
            target when no compact cluster qualifies (a handle protruding from its box) or the
            closed claws grip it (rules 1 and 5 of :func:`geometric_feature_vector`). 0 disables
            both rules.
        gripper_state_index: index of the gripper opening in ``observation.state`` (Meta-World's
            ``obs[3]``: 1 open, about 0.3 closed on nothing, 0.3-0.5 around a held object), or
            None when the state has none (joint-space Adroit).
        held_opening: the gripper counts as closed on something when its opening is below this
            (the state's own unit). Then a fixture within ``hold_distance`` of the claws' axis
            and nearer to it than every compact cluster and unclustered point is the target's
            (the gripped or lifted handle), and with no compact cluster left (the held object is
            masked with the hand or occluded by it) the target is the grasp point (rules 1 and 3
            of :func:`geometric_feature_vector`).
        hold_distance: see ``held_opening`` (m).
    """

    eps: float = 0.05
    min_samples: int = 3
    ee_exclusion_radius: float = 0.07
    max_clusters: int = 4
    max_target_radius: float = 0.08
    arm_contact_margin: float = 0.02
    arm_height_margin: float = 0.05
    target_region_low: tuple[float, float, float] = (-0.65, 0.35, -0.05)
    target_region_high: tuple[float, float, float] = (0.65, 0.95, 0.30)
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, -0.045)
    use_robot_mask: bool = True
    support_plane_max_z: float = 0.03
    fixture_part_radius: float = 0.04
    gripper_state_index: int | None = 3
    held_opening: float = 0.8
    hold_distance: float = 0.06

    def __post_init__(self) -> None:
        for name in ("grasp_offset", "target_region_low", "target_region_high"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.isfinite(value).all():
                raise ValueError(f"GeometryParams.{name} must be 3 finite numbers, got {getattr(self, name)!r}")
            # Stored as tuples of floats so the frozen dataclass stays hashable and comparable.
            object.__setattr__(self, name, tuple(float(v) for v in value))
        if not all(lo < hi for lo, hi in zip(self.target_region_low, self.target_region_high, strict=True)):
            raise ValueError(
                f"GeometryParams.target_region_low {self.target_region_low} must be below "
                f"target_region_high {self.target_region_high} on every axis"
            )
        positive = ("eps", "max_target_radius")
        for name in positive:
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"GeometryParams.{name} must be a finite number > 0, got {value!r}")
        non_negative = ("ee_exclusion_radius", "arm_contact_margin", "arm_height_margin", "fixture_part_radius",
                        "hold_distance")
        for name in non_negative:
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"GeometryParams.{name} must be a finite number >= 0, got {value!r}")
        for name in ("min_samples", "max_clusters"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"GeometryParams.{name} must be an int, got {value!r}")
        for name in ("support_plane_max_z", "held_opening"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not np.isfinite(value):
                raise ValueError(f"GeometryParams.{name} must be a finite number, got {value!r}")
        index = self.gripper_state_index
        if index is not None and (isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0):
            raise ValueError(f"GeometryParams.gripper_state_index must be None or an int >= 0, got {index!r}")
        if not isinstance(self.use_robot_mask, (bool, np.bool_)):
            raise ValueError(f"GeometryParams.use_robot_mask must be a bool, got {self.use_robot_mask!r}")
        if self.min_samples < 1:
            raise ValueError(f"GeometryParams.min_samples must be >= 1, got {self.min_samples}")
        if self.max_clusters < 0:
            raise ValueError(f"GeometryParams.max_clusters must be >= 0, got {self.max_clusters}")


@dataclasses.dataclass(frozen=True)
class Clusters:
    """DBSCAN clusters of one cloud (noise and excluded points dropped).

    Attributes:
        centroids: (N, 3) cluster centroids, eq. (1).
        counts: (N,) number of points per cluster.
        radii: (N,) max distance of a cluster point from its centroid.
        extents: (N, 3) half side lengths of each cluster's axis-aligned bounding box.
        mins: (N, 3) and maxs: (N, 3) bounding-box corners.
        labels: (P,) cluster index per input point, -1 for noise, excluded or non-finite points.
        noise: (P,) bool, the points DBSCAN left unclustered (finite, neither robot nor support
            plane): the residue of an object too small or too hidden to make a cluster.
        min_ee_distance: (N,) distance from the end-effector to the cluster's nearest point
            (inf when no end-effector was given).
        min_grasp_distance: (N,) the same from the grasp point ``ee + params.grasp_offset``.
    """

    centroids: np.ndarray
    counts: np.ndarray
    radii: np.ndarray
    extents: np.ndarray
    mins: np.ndarray
    maxs: np.ndarray
    labels: np.ndarray
    min_ee_distance: np.ndarray
    min_grasp_distance: np.ndarray
    noise: np.ndarray

    def __len__(self) -> int:
        return int(self.centroids.shape[0])


@dataclasses.dataclass(frozen=True)
class GeometricFeatures:
    """Result of :func:`geometric_feature_vector`.

    Attributes:
        vector: (D,) float32 feature vector, layout in the module docstring.
        clusters: the clusters it was built from.
        target_index: index into ``clusters`` of the target, -1 on fallback.
        fallback: True when the target is a fallback (``vector[8] == 0``).
        warnings: fallback reasons met while building it (keys of :data:`FALLBACK_COUNTS`).
    """

    vector: np.ndarray
    clusters: Clusters
    target_index: int
    fallback: bool
    warnings: tuple[str, ...]


def geometric_feature_dim(max_clusters: int) -> int:
    """Size D of the feature vector for K = ``max_clusters`` (``9 + 5K``, module docstring)."""
    if isinstance(max_clusters, bool) or not isinstance(max_clusters, (int, np.integer)) or max_clusters < 0:
        raise ValueError(f"max_clusters must be an int >= 0, got {max_clusters!r}")
    return _FIXED_DIM + 5 * int(max_clusters)


def _check_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (P, 3), got {tuple(points.shape)}")
    return points


def _check_ee(ee_position: np.ndarray | None) -> np.ndarray | None:
    if ee_position is None:
        return None
    ee = np.asarray(ee_position, dtype=np.float64)
    if ee.shape != (3,):
        raise ValueError(f"ee_position must have shape (3,), got {tuple(ee.shape)}")
    return ee


def _empty_clusters(noise: np.ndarray) -> Clusters:
    """No cluster; ``noise`` (P,) bool: the kept points, all unclustered."""
    return Clusters(
        centroids=np.zeros((0, 3)),
        counts=np.zeros((0,), dtype=np.int64),
        radii=np.zeros((0,)),
        extents=np.zeros((0, 3)),
        mins=np.zeros((0, 3)),
        maxs=np.zeros((0, 3)),
        labels=np.full(noise.shape, -1, dtype=np.int64),
        min_ee_distance=np.zeros((0,)),
        min_grasp_distance=np.zeros((0,)),
        noise=noise,
    )


# Support-plane detection (:func:`support_plane_mask`): z-histogram bins of this size (m); the
# points of a bin are split into xy-connected pieces (DBSCAN, the clustering eps); a piece with at
# least SUPPORT_PLANE_MIN_POINTS points spanning SUPPORT_PLANE_MIN_EXTENT (m) in both x and y is
# a horizontal surface, and the points within SUPPORT_PLANE_MARGIN (m) of its median height and
# inside its xy bounding box are removed. A small object (5-15 of 512 points) or a thin handle
# never makes such a piece.
SUPPORT_PLANE_BIN = 0.004
SUPPORT_PLANE_MIN_POINTS = 20
SUPPORT_PLANE_MIN_EXTENT = 0.10
SUPPORT_PLANE_MARGIN = 0.006


def support_plane_mask(points: np.ndarray, max_z: float, eps: float) -> np.ndarray:
    """(N,) bool: points on horizontal support surfaces at most ``max_z`` high (finite (N, 3)).

    Rule and numbers in the ``SUPPORT_PLANE_*`` constants above (``eps``: xy connectivity, m);
    ``max_z < 0`` or too few low points: nothing is removed.
    """
    removed = np.zeros(points.shape[0], dtype=bool)
    if max_z < 0 or points.shape[0] < SUPPORT_PLANE_MIN_POINTS:
        return removed
    z = points[:, 2]
    low = z <= max_z + SUPPORT_PLANE_BIN
    if low.sum() < SUPPORT_PLANE_MIN_POINTS:
        return removed
    edges = np.arange(z[low].min(), max_z + 2 * SUPPORT_PLANE_BIN, SUPPORT_PLANE_BIN)
    return _axis_plane_mask(points, 2, z[low], edges, SUPPORT_PLANE_MIN_POINTS, SUPPORT_PLANE_MIN_EXTENT,
                            SUPPORT_PLANE_MARGIN, eps, max_z)


def _axis_plane_mask(points: np.ndarray, axis: int, counted: np.ndarray, edges: np.ndarray, min_points: int,
                     min_extent: float, margin: float, eps: float, max_coordinate: float = np.inf) -> np.ndarray:
    """(N,) bool: points on planes normal to ``axis``: a histogram bin of ``counted`` (the
    ``axis`` coordinates binned by ``edges``) with at least ``min_points``, split into pieces
    connected within ``eps`` in the other two coordinates; a piece of at least ``min_points``
    spanning ``min_extent`` in both, whose median coordinate is at most ``max_coordinate``,
    removes the points within ``margin`` of that median inside its bounding box."""
    removed = np.zeros(points.shape[0], dtype=bool)
    other = [a for a in range(3) if a != axis]
    coordinate = points[:, axis]
    counts, edges = np.histogram(counted, bins=edges)
    for b in np.flatnonzero(counts >= min_points):
        in_bin = np.flatnonzero((coordinate >= edges[b]) & (coordinate < edges[b + 1]))
        pieces = DBSCAN(eps=eps, min_samples=1).fit_predict(points[in_bin][:, other])
        for piece in np.unique(pieces):
            members = in_bin[pieces == piece]
            span = points[members][:, other]
            lo, hi = span.min(axis=0), span.max(axis=0)
            height = float(np.median(coordinate[members]))
            if members.size < min_points or height > max_coordinate or ((hi - lo) < min_extent).any():
                continue
            inside = ((points[:, other] >= lo) & (points[:, other] <= hi)).all(axis=1)
            removed |= inside & (np.abs(coordinate - height) <= margin)
    return removed


# Faces of a fixture (:func:`fixture_face_mask`): planes normal to x, y or z found as support planes
# are (:func:`_axis_plane_mask`), with FIXTURE_FACE_MIN_POINTS points in a FIXTURE_FACE_BIN (m) slab
# spanning FIXTURE_FACE_MIN_EXTENT (m) in both other axes; FIXTURE_FACE_MARGIN (m) about the face is
# removed. Bin walls (6 cm tall) and box faces qualify; a 4 cm cube's face (2-4 of 512 points) does not.
FIXTURE_FACE_BIN = 0.006
FIXTURE_FACE_MIN_POINTS = 8
FIXTURE_FACE_MIN_EXTENT = 0.04
FIXTURE_FACE_MARGIN = 0.008
# A piece left off the faces is an object when this compact (m): bin-picking's cube measures 1-3 cm,
# handle-pull's 14 cm grip 5-8 cm (its target is the fixture's part, rule 5).
FIXTURE_PIECE_MAX_RADIUS = 0.045


def fixture_face_mask(points: np.ndarray, eps: float) -> np.ndarray:
    """(N,) bool: the points of one fixture's (finite (N, 3)) axis-aligned faces (constants above;
    ``eps``: in-plane connectivity, m)."""
    removed = np.zeros(points.shape[0], dtype=bool)
    if points.shape[0] < FIXTURE_FACE_MIN_POINTS:
        return removed
    for axis in range(3):
        coordinate = points[:, axis]
        edges = np.arange(coordinate.min(), coordinate.max() + 2 * FIXTURE_FACE_BIN, FIXTURE_FACE_BIN)
        removed |= _axis_plane_mask(points, axis, coordinate, edges, FIXTURE_FACE_MIN_POINTS,
                                    FIXTURE_FACE_MIN_EXTENT, FIXTURE_FACE_MARGIN, eps)
    return removed


def _check_robot_mask(robot_mask: np.ndarray | None, num_points: int) -> np.ndarray | None:
    if robot_mask is None:
        return None
    mask = np.asarray(robot_mask)
    if mask.shape != (num_points,):
        raise ValueError(f"robot_mask must have shape ({num_points},), got {tuple(mask.shape)}")
    return mask > 0.5


def cluster_point_cloud(
    points: np.ndarray,
    params: GeometryParams,
    ee_position: np.ndarray | None = None,
    robot_mask: np.ndarray | None = None,
) -> Clusters:
    """Segment a cloud into object instances with DBSCAN and compute centroids, eq. (1).

    Removed before clustering (label -1): non-finite points; the robot's points -- those of
    ``robot_mask`` when given, else those within ``params.ee_exclusion_radius`` of
    ``ee_position``; and low support surfaces (:func:`support_plane_mask` with
    ``params.support_plane_max_z``). Noise is dropped.

    Args:
        points: (P, 3) world-frame points (m).
        params: clustering parameters.
        ee_position: (3,) end-effector position, or None to skip the exclusion.
        robot_mask: (P,) 1/True where a point lies on the robot (the env's self-filter), or None.

    Returns:
        :class:`Clusters` (possibly empty). Raises ValueError only for wrong shapes.
    """
    points = _check_points(points)
    ee = _check_ee(ee_position)
    num_points = points.shape[0]
    mask = _check_robot_mask(robot_mask, num_points)
    keep = np.isfinite(points).all(axis=1)
    if mask is not None:
        keep &= ~mask
    elif ee is not None and np.isfinite(ee).all() and params.ee_exclusion_radius > 0:
        keep &= np.linalg.norm(points - ee, axis=1) > params.ee_exclusion_radius
    kept_index = np.flatnonzero(keep)
    kept_index = kept_index[~support_plane_mask(points[kept_index], params.support_plane_max_z, params.eps)]
    noise = np.zeros((num_points,), dtype=bool)
    if kept_index.size < params.min_samples:
        noise[kept_index] = True
        return _empty_clusters(noise)

    kept_points = points[kept_index]
    kept_labels = DBSCAN(eps=params.eps, min_samples=params.min_samples).fit_predict(kept_points)
    labels = np.full((num_points,), -1, dtype=np.int64)
    labels[kept_index] = kept_labels
    noise[kept_index[kept_labels < 0]] = True
    num_clusters = int(kept_labels.max()) + 1 if kept_labels.size else 0
    if num_clusters == 0:
        return _empty_clusters(noise)

    in_cluster = kept_labels >= 0
    cluster_points = kept_points[in_cluster]
    cluster_of_point = kept_labels[in_cluster]
    counts = np.bincount(cluster_of_point, minlength=num_clusters)
    sums = np.zeros((num_clusters, 3))
    np.add.at(sums, cluster_of_point, cluster_points)
    centroids = sums / counts[:, None]
    point_radius = np.linalg.norm(cluster_points - centroids[cluster_of_point], axis=1)
    radii = np.zeros(num_clusters)
    np.maximum.at(radii, cluster_of_point, point_radius)
    mins = np.full((num_clusters, 3), np.inf)
    maxs = np.full((num_clusters, 3), -np.inf)
    np.minimum.at(mins, cluster_of_point, cluster_points)
    np.maximum.at(maxs, cluster_of_point, cluster_points)
    min_ee_distance = np.full(num_clusters, np.inf)
    min_grasp_distance = np.full(num_clusters, np.inf)
    if ee is not None and np.isfinite(ee).all():
        np.minimum.at(min_ee_distance, cluster_of_point, np.linalg.norm(cluster_points - ee, axis=1))
        grasp_point = ee + np.asarray(params.grasp_offset)
        np.minimum.at(min_grasp_distance, cluster_of_point, np.linalg.norm(cluster_points - grasp_point, axis=1))
    return Clusters(
        centroids=centroids,
        counts=counts.astype(np.int64),
        radii=radii,
        extents=(maxs - mins) / 2,
        mins=mins,
        maxs=maxs,
        labels=labels,
        min_ee_distance=min_ee_distance,
        min_grasp_distance=min_grasp_distance,
        noise=noise,
    )


def robot_cluster_flags(clusters: Clusters, ee_position: np.ndarray | None, params: GeometryParams) -> np.ndarray:
    """(N,) bool: clusters that continue the arm above the end-effector exclusion sphere.

    A cluster is the robot when it touches the exclusion sphere (nearest point within
    ``ee_exclusion_radius + arm_contact_margin`` of the end-effector) and rises above the
    end-effector (top higher than ``ee_z + arm_height_margin``): the wrist and links start right
    where the sphere cuts them, whereas an object held in, or touched by, the gripper stays at or
    below the fingertips.
    """
    ee = _check_ee(ee_position)
    if ee is None or len(clusters) == 0 or not np.isfinite(ee).all():
        return np.zeros(len(clusters), dtype=bool)
    touches = clusters.min_ee_distance <= params.ee_exclusion_radius + params.arm_contact_margin
    rises = clusters.maxs[:, 2] > ee[2] + params.arm_height_margin
    return touches & rises


def target_candidate_flags(
    clusters: Clusters, ee_position: np.ndarray | None, params: GeometryParams, robot_masked: bool = False
) -> np.ndarray:
    """(N,) bool: clusters eligible as the target (compact, inside the target region, not the arm).

    ``robot_masked``: the robot's points were removed by its mask, so no cluster is the arm and
    :func:`robot_cluster_flags` is not applied.
    """
    if len(clusters) == 0:
        return np.zeros(0, dtype=bool)
    compact = clusters.radii <= params.max_target_radius
    in_region = (
        (clusters.centroids >= np.asarray(params.target_region_low))
        & (clusters.centroids <= np.asarray(params.target_region_high))
    ).all(axis=1)
    flags = compact & in_region
    return flags if robot_masked else flags & ~robot_cluster_flags(clusters, ee_position, params)


def select_target(
    clusters: Clusters, ee_position: np.ndarray | None, params: GeometryParams, robot_masked: bool = False
) -> int:
    """Index of the target cluster, or -1 when no cluster qualifies. Never reads simulator state.

    Heuristic (documented choice; the paper does not specify one):

    1. Candidates are compact (radius <= ``max_target_radius``) clusters with their centroid
       in the target region (``target_region_low/high``) that are not the arm
       (:func:`robot_cluster_flags`, skipped when ``robot_masked``). Walls, shelves, boxes and
       machine bodies are large; arm links are attached to the gripper and high; rim fragments lie
       outside the region.
    2. Among candidates, the one whose nearest point is closest to the grasp point
       (``ee + grasp_offset``, between the fingertips) wins: the manipulated object is small and
       the fingertips approach it.
    """
    flags = target_candidate_flags(clusters, ee_position, params, robot_masked)
    if not flags.any():
        return -1
    ee = _check_ee(ee_position)
    if ee is None or not np.isfinite(ee).all():
        # No gripper reference: prefer the lowest compact cluster (objects rest on the table).
        cost = clusters.centroids[:, 2].copy()
    else:
        cost = clusters.min_grasp_distance.copy()
    cost[~flags] = np.inf
    return int(np.argmin(cost))


@dataclasses.dataclass(frozen=True)
class TargetChoice:
    """What :func:`choose_target` picked.

    Attributes:
        position: (3,) c_target (m).
        radius: max distance of its points from ``position`` (0 for a point target).
        valid: True when the target is a cluster or a fixture part (feature ``target_valid``).
        cluster_index: index into the clusters of the chosen cluster (or of the fixture the part
            belongs to), -1 for a point target.
        kind: ``"cluster"``, ``"piece"``, ``"part"``, ``"held"`` (the grasp point, gripper closed on
            something), ``"at_gripper"`` (the grasp point, points inside the exclusion sphere),
            ``"nearest_point"`` or ``"end_effector"``.
    """

    position: np.ndarray
    radius: float
    valid: bool
    cluster_index: int
    kind: str


def segment_distance(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(P,) distance of each of ``points`` (P, 3) to the segment from ``start`` to ``end`` (3,) each."""
    axis = end - start
    length2 = float(axis @ axis)
    t = np.zeros(len(points)) if length2 == 0 else np.clip((points - start) @ axis / length2, 0.0, 1.0)
    return np.linalg.norm(points - (start + t[:, None] * axis), axis=1)


def _fixture_part(
    points: np.ndarray, clusters: Clusters, grasp_point: np.ndarray, params: GeometryParams, exclude: np.ndarray,
    claw_top: np.ndarray | None = None,
) -> tuple[int, np.ndarray, float, float] | None:
    """(cluster, part centroid, part radius, distance) of the nearest fixture part (rule in
    :func:`geometric_feature_vector`), or None. The distance is to the grasp point, or, given
    ``claw_top`` (the end-effector), to the claws' axis from it down to the grasp point."""
    if params.fixture_part_radius <= 0:
        return None
    low, high = np.asarray(params.target_region_low), np.asarray(params.target_region_high)
    best = None
    for index in np.flatnonzero((clusters.radii > params.max_target_radius) & ~exclude):
        members = points[clusters.labels == index]
        distances = segment_distance(members, grasp_point if claw_top is None else claw_top, grasp_point)
        nearest = members[int(np.argmin(distances))]
        if not ((nearest >= low).all() and (nearest <= high).all()):
            continue
        if best is None or distances.min() < best[3]:
            part = members[np.linalg.norm(members - nearest, axis=1) <= params.fixture_part_radius]
            centroid = part.mean(axis=0)
            best = (int(index), centroid, float(np.linalg.norm(part - centroid, axis=1).max()), float(distances.min()))
    return best


def _fixture_piece(
    points: np.ndarray, clusters: Clusters, grasp_point: np.ndarray, params: GeometryParams, exclude: np.ndarray,
) -> tuple[int, np.ndarray, float, float] | None:
    """(cluster, piece centroid, piece radius, distance) of the compact piece nearest the grasp
    point among the fixtures' points off their faces (:func:`fixture_face_mask`), clustered again
    with ``eps`` / ``min_samples``: an object inside a container (bin-picking's cube against its
    bin's wall), which DBSCAN merged with it. A piece counts when it is compact (radius <=
    ``FIXTURE_PIECE_MAX_RADIUS``), its centroid in the target region and inside the horizontal bounding
    box of its fixture's faces (enclosed); None when none does."""
    low, high = np.asarray(params.target_region_low), np.asarray(params.target_region_high)
    best = None
    for index in np.flatnonzero((clusters.radii > params.max_target_radius) & ~exclude):
        members = points[clusters.labels == index]
        faces = fixture_face_mask(members, params.eps)
        rest = members[~faces]
        if rest.shape[0] < params.min_samples or not faces.any():
            continue
        # Enclosed: inside the faces' horizontal bounding box (a container's walls all around it;
        # a handle protruding from its box's front lies outside).
        face_lo, face_hi = members[faces, :2].min(axis=0), members[faces, :2].max(axis=0)
        labels = DBSCAN(eps=params.eps, min_samples=params.min_samples).fit_predict(rest)
        for label in range(int(labels.max()) + 1):
            piece = rest[labels == label]
            centroid = piece.mean(axis=0)
            radius = float(np.linalg.norm(piece - centroid, axis=1).max())
            enclosed = ((centroid[:2] > face_lo) & (centroid[:2] < face_hi)).all()
            if radius > FIXTURE_PIECE_MAX_RADIUS or not enclosed or not ((centroid >= low) & (centroid <= high)).all():
                continue
            distance = float(np.linalg.norm(piece - grasp_point, axis=1).min())
            if best is None or distance < best[3]:
                best = (int(index), centroid, radius, distance)
    return best


def choose_target(
    points: np.ndarray,
    clusters: Clusters,
    ee: np.ndarray,
    params: GeometryParams,
    *,
    robot_masked: bool = False,
    gripper_opening: float | None = None,
) -> TargetChoice:
    """c_target of one cloud by the rule of :func:`geometric_feature_vector` (finite ``ee``)."""
    grasp_point = ee + np.asarray(params.grasp_offset)
    index = select_target(clusters, ee, params, robot_masked)
    exclude = np.zeros(len(clusters), dtype=bool) if robot_masked else robot_cluster_flags(clusters, ee, params)
    held = gripper_opening is not None and np.isfinite(gripper_opening) and gripper_opening < params.held_opening
    if held and len(clusters):
        claws = _fixture_part(points, clusters, grasp_point, params, exclude, claw_top=ee)
        compact = np.isin(clusters.labels, np.flatnonzero((clusters.radii <= params.max_target_radius) & ~exclude))
        # An object between the claws is nearer their axis than the fixture it touches: a compact
        # cluster, or the residue of one too small or hidden to cluster (unclustered points).
        between = compact | clusters.noise
        nearest = segment_distance(points[between], ee, grasp_point).min() if between.any() else np.inf
        if claws is not None and claws[3] <= params.hold_distance and claws[3] < nearest:
            return TargetChoice(claws[1], claws[2], True, claws[0], "part")
    if index >= 0:
        return TargetChoice(clusters.centroids[index].copy(), float(clusters.radii[index]), True, index, "cluster")
    if held:
        return TargetChoice(grasp_point, 0.0, False, -1, "held")
    piece = _fixture_piece(points, clusters, grasp_point, params, exclude) if len(clusters) else None
    if piece is not None:
        return TargetChoice(piece[1], piece[2], True, piece[0], "piece")
    part = _fixture_part(points, clusters, grasp_point, params, exclude) if len(clusters) else None
    if part is not None:
        return TargetChoice(part[1], part[2], True, part[0], "part")
    finite = points[np.isfinite(points).all(axis=1)]
    if finite.shape[0] == 0:
        return TargetChoice(ee.copy(), 0.0, False, -1, "end_effector")
    distances = np.linalg.norm(finite - ee, axis=1)
    if (distances <= params.ee_exclusion_radius).any():
        # Something is at the gripper: the object it holds or touches was removed with the
        # fingers, and sits between the fingertips.
        return TargetChoice(grasp_point, 0.0, False, -1, "at_gripper")
    return TargetChoice(finite[int(np.argmin(distances))].copy(), 0.0, False, -1, "nearest_point")


def geometric_feature_vector(
    points: np.ndarray,
    ee_position: np.ndarray,
    params: GeometryParams,
    *,
    robot_mask: np.ndarray | None = None,
    gripper_opening: float | None = None,
) -> GeometricFeatures:
    """Fixed-size geometric conditioning features of eq. (2) for one cloud.

    Layout in the module docstring. Target rule (:func:`choose_target`, first that applies):

    1. ``"part"``: the gripper is closed (``gripper_opening < params.held_opening``) and a
       fixture's nearest point lies within ``hold_distance`` of the claws' axis (the segment from
       the end-effector down to the grasp point ``ee + grasp_offset``), nearer to it than every
       compact cluster (the arm's excepted; inside the target region or not) and every
       unclustered point (``Clusters.noise``: the residue of a held object): that fixture's part
       (``fixture_part_radius`` about that point), the handle the closed claws grip or lift
       (handle-pull's expert lifts it 3.6-5.2 cm off the axis, p10-p90), target_valid = 1.
    2. ``"cluster"``: the compact cluster nearest the grasp point (:func:`select_target`),
       target_valid = 1.
    3. ``"held"``: the gripper is closed and no compact cluster is left: the grasp point (the
       held object, masked with the hand or hidden by it; target_valid = 0).
    4. ``"piece"``: the compact piece nearest the grasp point among the large clusters' points
       off their axis-aligned faces (:func:`fixture_face_mask`), clustered again (an object in a
       container, merged with its walls: bin-picking's cube), target_valid = 1.
    5. ``"part"``: the part of the nearest large cluster within ``fixture_part_radius`` of its
       point nearest the grasp point (a handle on its box), target_valid = 1.
    6. Fallbacks (target_radius = 0, target_valid = 0): the grasp point if some cloud point lies
       inside the exclusion sphere (the gripper is visible, an object it holds or touches sits
       between the fingertips), else the nearest finite point to the end-effector, else the
       end-effector itself.

    Per-task hit rates of this rule (within 3 cm of the true object, by phase) are printed by
    ``benchmarks/bench_geometry.py``. Never raised, counted in :data:`FALLBACK_COUNTS`, logged
    rate-limited: non-finite points are dropped ("non_finite_points"); empty cloud
    ("empty_cloud"), no DBSCAN cluster ("no_cluster") or no target cluster or part
    ("no_target_candidate"); the grasp-point cases of 3 and 5 are the normal state while holding
    an object: counted (and flagged in ``warnings``) as "target_at_gripper" but not logged; a
    non-finite ``ee_position`` is replaced by zeros (the state is then meaningless anyway, but the
    vector stays finite).

    Args:
        points: (P, 3) world-frame points (m).
        ee_position: (3,) end-effector translation T_r (m).
        params: geometry parameters (K = ``params.max_clusters``).
        robot_mask: (P,) 1 where a point lies on the robot (``observation.pointcloud_robot_mask``),
            or None: the exclusion sphere and :func:`robot_cluster_flags` stand in for it.
        gripper_opening: ``observation.state[params.gripper_state_index]``, or None (rules 1 and
            3 off).

    Raises:
        ValueError: only for wrong shapes.
    """
    points = _check_points(points)
    ee = _check_ee(ee_position)
    warnings: list[str] = []
    if not np.isfinite(ee).all():
        warnings.append("non_finite_ee")
        _record_fallback("non_finite_ee", "end-effector position replaced by zeros")
        ee = np.nan_to_num(ee, nan=0.0, posinf=0.0, neginf=0.0)
    finite = np.isfinite(points).all(axis=1)
    if points.shape[0] == 0:
        warnings.append("empty_cloud")
        _record_fallback("empty_cloud")
    elif not finite.all():
        warnings.append("non_finite_points")
        _record_fallback("non_finite_points", f"{int((~finite).sum())} of {points.shape[0]} dropped")

    if not params.use_robot_mask:
        robot_mask = None
    clusters = cluster_point_cloud(points, params, ee, robot_mask)
    choice = choose_target(
        points, clusters, ee, params, robot_masked=robot_mask is not None, gripper_opening=gripper_opening
    )
    target_index = choice.cluster_index if choice.kind == "cluster" else -1
    num_slots = params.max_clusters
    vector = np.zeros(geometric_feature_dim(num_slots), dtype=np.float64)
    target, target_radius, target_valid = choice.position, choice.radius, float(choice.valid)
    if not choice.valid and points.shape[0] > 0 and finite.any():
        reason = "no_cluster" if len(clusters) == 0 else "no_target_candidate"
        warnings.append(reason)
        if choice.kind in ("held", "at_gripper"):
            # The normal state while holding or pushing an object: counted, not logged.
            warnings.append("target_at_gripper")
            FALLBACK_COUNTS["target_at_gripper"] += 1
        else:
            _record_fallback(reason)

    vector[_TARGET] = target
    vector[_EE] = ee
    vector[_DIST] = np.linalg.norm(target - ee)
    vector[_TARGET_RADIUS] = target_radius
    vector[_TARGET_VALID] = target_valid

    # Other clusters, nearest to the end-effector first: the nearest ones matter for collisions.
    others = np.array([i for i in range(len(clusters)) if i != target_index], dtype=np.int64)
    if others.size and num_slots > 0:
        order = np.argsort(np.linalg.norm(clusters.centroids[others] - ee, axis=1), kind="stable")
        chosen = others[order[:num_slots]]
        n = chosen.size
        centroid_block = vector[_FIXED_DIM : _FIXED_DIM + 3 * num_slots].reshape(num_slots, 3)
        centroid_block[:n] = clusters.centroids[chosen]
        vector[_FIXED_DIM + 3 * num_slots : _FIXED_DIM + 3 * num_slots + n] = clusters.radii[chosen]
        vector[_FIXED_DIM + 4 * num_slots : _FIXED_DIM + 4 * num_slots + n] = 1.0

    return GeometricFeatures(
        vector=vector.astype(np.float32),
        clusters=clusters,
        target_index=target_index,
        fallback=target_valid == 0.0,
        warnings=tuple(warnings),
    )


def split_geometric_features(vector: torch.Tensor, max_clusters: int) -> dict[str, torch.Tensor]:
    """Named views into a (..., D) feature tensor (layout in the module docstring).

    Returns a dict with ``target`` (..., 3), ``ee_position`` (..., 3), ``distance`` (..., 1),
    ``target_radius`` (...,), ``target_valid`` (...,) (float 0/1), ``centroids`` (..., K, 3),
    ``radii`` (..., K) and ``mask`` (..., K) (bool; a comparison, hence a copy, not a view).
    """
    dim = geometric_feature_dim(max_clusters)
    if vector.shape[-1] != dim:
        raise ValueError(
            f"feature tensor last dim must be {dim} for max_clusters={max_clusters}, got shape {tuple(vector.shape)}"
        )
    k = int(max_clusters)
    lead = vector.shape[:-1]
    return {
        "target": vector[..., _TARGET],
        "ee_position": vector[..., _EE],
        "distance": vector[..., _DIST : _DIST + 1],
        "target_radius": vector[..., _TARGET_RADIUS],
        "target_valid": vector[..., _TARGET_VALID],
        "centroids": vector[..., _FIXED_DIM : _FIXED_DIM + 3 * k].reshape(*lead, k, 3),
        "radii": vector[..., _FIXED_DIM + 3 * k : _FIXED_DIM + 4 * k],
        "mask": vector[..., _FIXED_DIM + 4 * k : _FIXED_DIM + 5 * k] > 0.5,
    }


def geometric_features_batch(
    points: torch.Tensor,
    ee_position: torch.Tensor,
    params: GeometryParams,
    robot_mask: torch.Tensor | None = None,
    gripper_opening: torch.Tensor | None = None,
) -> torch.Tensor:
    """Batched :func:`geometric_feature_vector`: (B, P, 3), (B, 3) [, (B, P) robot mask, (B,)
    gripper opening] -> (B, D) float32.

    Loops over the batch on CPU with numpy (DBSCAN has no batched form); the result is put on
    ``points.device``.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, P, 3), got {tuple(points.shape)}")
    if ee_position.ndim != 2 or ee_position.shape[-1] != 3 or ee_position.shape[0] != points.shape[0]:
        raise ValueError(
            f"ee_position must have shape (B, 3) with B={points.shape[0]}, got {tuple(ee_position.shape)}"
        )
    points_np = points.detach().to("cpu", torch.float64).numpy()
    ee_np = ee_position.detach().to("cpu", torch.float64).numpy()
    batch = points_np.shape[0]
    if robot_mask is not None and tuple(robot_mask.shape) != tuple(points.shape[:2]):
        raise ValueError(f"robot_mask must have shape {tuple(points.shape[:2])}, got {tuple(robot_mask.shape)}")
    if gripper_opening is not None and tuple(gripper_opening.shape) != (batch,):
        raise ValueError(f"gripper_opening must have shape ({batch},), got {tuple(gripper_opening.shape)}")
    masks = None if robot_mask is None else robot_mask.detach().to("cpu", torch.float32).numpy()
    openings = None if gripper_opening is None else gripper_opening.detach().to("cpu", torch.float64).numpy()
    results = [
        geometric_feature_vector(
            points_np[b], ee_np[b], params,
            robot_mask=None if masks is None else masks[b],
            gripper_opening=None if openings is None else float(openings[b]),
        )
        for b in range(batch)
    ]
    dim = geometric_feature_dim(params.max_clusters)
    out = np.stack([r.vector for r in results]) if results else np.zeros((0, dim), dtype=np.float32)
    return torch.from_numpy(out).to(points.device)


def host_reads_are_free(device: torch.device) -> bool:
    """Whether reading a tensor's value on the host costs no device sync (the CPU): code that
    branches on a value does so only there, and takes a branch-free path elsewhere."""
    return device.type == "cpu"


class PointCloudSDF:
    """Signed distance field D(.) of a union of spheres (eqs. 10 and 17).

    Each obstacle point is a solid ball of radius ``radius``; D(q) = min_m ||q - p_m|| - r,
    positive outside, negative inside. With ``smoothing=0`` (default) the min is exact and D is
    differentiable almost everywhere (the gradient is the unit vector from the nearest point);
    with ``smoothing=tau > 0`` the min is replaced by the soft min -tau*logsumexp(-d/tau), which
    spreads the gradient over near-tied points but under-estimates the distance by at most
    tau*log(M). The same field serves scoring (eq. 10) and the loss (eq. 17).

    Obstacle-free fields (no point, or every point masked out) return
    :data:`EMPTY_SDF_DISTANCE` (+1e3 m) everywhere, with zero gradient.

    An optional ``floor_z`` adds the half-space z < floor_z as an obstacle (D = min(D, q_z -
    floor_z)); by default the table is *not* an obstacle (grasping touches it).

    Args:
        points: (M, 3) unbatched or (B, M, 3) batched obstacle points (m).
        radius: sphere radius r (m), >= 0.
        mask: optional (M,) / (B, M) bool, True = obstacle point (padding and excluded points
            False). Non-finite points are always ignored.
        smoothing: soft-min temperature tau (m); 0 = exact min.
        floor_z: optional table height treated as a solid half-space below it.

    Calling: unbatched fields take (..., 3) queries -> (...); batched fields take (B, ..., 3)
    queries -> (B, ...). Memory is O(B * Q * M) floats for Q queries per sample (64 x 16 x 512 is
    2 MB in float32).
    """

    def __init__(
        self,
        points: torch.Tensor,
        radius: float,
        mask: torch.Tensor | None = None,
        *,
        smoothing: float = 0.0,
        floor_z: float | None = None,
    ) -> None:
        points = torch.as_tensor(points)
        if not torch.is_floating_point(points):
            points = points.to(torch.get_default_dtype())
        if points.ndim == 2 and points.shape[-1] == 3:
            self.batched = False
            points = points.unsqueeze(0)
            if mask is not None:
                mask = torch.as_tensor(mask)
                if mask.shape != points.shape[1:2]:
                    raise ValueError(f"mask must have shape (M,) = {tuple(points.shape[1:2])}, got {tuple(mask.shape)}")
                mask = mask.unsqueeze(0)
        elif points.ndim == 3 and points.shape[-1] == 3:
            self.batched = True
            if mask is not None:
                mask = torch.as_tensor(mask)
                if mask.shape != points.shape[:2]:
                    raise ValueError(f"mask must have shape (B, M) = {tuple(points.shape[:2])}, got {tuple(mask.shape)}")
        else:
            raise ValueError(f"obstacle points must have shape (M, 3) or (B, M, 3), got {tuple(points.shape)}")
        if not (radius >= 0 and np.isfinite(radius)):
            raise ValueError(f"radius must be a finite number >= 0, got {radius!r}")
        if not (smoothing >= 0 and np.isfinite(smoothing)):
            raise ValueError(f"smoothing must be a finite number >= 0, got {smoothing!r}")
        valid = torch.isfinite(points).all(dim=-1)
        if mask is not None:
            valid = valid & mask.to(device=points.device, dtype=torch.bool)
        if points.shape[1] == 0:
            # One invalid placeholder keeps the min over M well defined for an empty set.
            points = points.new_zeros(points.shape[0], 1, 3)
            valid = valid.new_zeros(points.shape[0], 1)
        # Park invalid points at the origin; they are excluded through `valid` in __call__ (a
        # NaN point would otherwise poison the distances and their gradients).
        self.points = torch.where(valid.unsqueeze(-1), points, torch.zeros_like(points))
        self.valid = valid  # (B, M)
        self.has_obstacle = valid.any(dim=-1)  # (B,)
        self.radius = float(radius)
        self.smoothing = float(smoothing)
        self.floor_z = None if floor_z is None else float(floor_z)

    def __call__(self, queries: torch.Tensor) -> torch.Tensor:
        """Signed distances at ``queries``: (..., 3) -> (...) or (B, ..., 3) -> (B, ...)."""
        if queries.shape[-1] != 3:
            raise ValueError(f"queries must end in 3 coordinates, got shape {tuple(queries.shape)}")
        num_fields = self.points.shape[0]
        if self.batched:
            if queries.ndim < 2 or queries.shape[0] != num_fields:
                raise ValueError(f"batched SDF with B={num_fields} needs queries (B, ..., 3), got {tuple(queries.shape)}")
            out_shape = queries.shape[:-1]
            flat = queries.reshape(num_fields, -1, 3)
        else:
            out_shape = queries.shape[:-1]
            flat = queries.reshape(1, -1, 3)
        points = self.points.to(device=flat.device, dtype=flat.dtype)
        valid = self.valid.to(flat.device)
        # Exact pairwise distances (the matmul shortcut loses ~0.2 mm near zero in float32).
        distances = torch.cdist(flat, points, compute_mode="donot_use_mm_for_euclid_dist")  # (B, Q, M)
        # Masked points sit far away (finite, so soft-min gradients stay finite).
        far = 1e6
        distances = torch.where(valid.unsqueeze(1), distances, torch.full_like(distances, far))
        signed = self._clearance(distances)
        if self.floor_z is not None:
            signed = torch.minimum(signed, flat[..., 2] - self.floor_z)
        return signed.reshape(out_shape)

    def _clearance(self, distances: torch.Tensor) -> torch.Tensor:
        """(B, Q, M) distances to the obstacle points (masked ones far) -> (B, Q) signed clearance:
        the (soft) min minus the point radius; EMPTY_SDF_DISTANCE for a field with no obstacle."""
        if self.smoothing > 0:
            # Soft min; the weight of a masked point underflows to exactly 0.
            nearest = -self.smoothing * torch.logsumexp(-distances / self.smoothing, dim=-1)
        else:
            nearest = distances.min(dim=-1).values
        signed = nearest - self.radius
        has_obstacle = self.has_obstacle.to(distances.device).unsqueeze(1)
        return torch.where(has_obstacle, signed, torch.full_like(signed, EMPTY_SDF_DISTANCE))

    def _nearest_to_boxes(self, centres, halves, points, valid, far):
        """The obstacle points that can hold the minimum box distance of each box set: (B, Q, K, 3)
        boxes, (B, M, 3) points -> (B, Q, M', 3) points and (B, Q, M') validity.

        With the exact min (``smoothing`` 0) and more than :data:`BOX_DISTANCE_POINTS` points, only
        the M' = BOX_DISTANCE_POINTS points nearest each box set's centre c are kept, where that
        provably keeps the minimum: every box lies within R of c (R: the farthest box corner), so
        a point at d from c is between d - R and d + R from the body, and a dropped point (d >= the
        M'-th nearest, d_k) cannot beat the nearest one (d_0) when d_k >= d_0 + 2R. Otherwise (or
        with a soft min) all points are kept, as (B, 1, M, 3)."""
        num_points = points.shape[1]
        # Off the CPU all points are kept: the pruning's exactness check is a host read (a sync).
        if self.smoothing > 0 or num_points <= BOX_DISTANCE_POINTS or not host_reads_are_free(points.device):
            return points[:, None], valid[:, None]
        with torch.no_grad():
            centre = centres.mean(dim=-2)  # (B, Q, 3)
            reach = ((centres - centre[..., None, :]).norm(dim=-1) + halves.norm(dim=-1)).amax(dim=-1)  # (B, Q)
            to_centre = torch.cdist(centre, points, compute_mode="donot_use_mm_for_euclid_dist")  # (B, Q, M)
            to_centre = torch.where(valid[:, None, :], to_centre, torch.full_like(to_centre, far))
            near, index = to_centre.topk(BOX_DISTANCE_POINTS, dim=-1, largest=False, sorted=True)  # (B, Q, M')
            kept_all = (near[..., -1] >= near[..., 0] + 2 * reach) | (near[..., -1] >= far)
        if not bool(kept_all.all()):
            return points[:, None], valid[:, None]
        batch = torch.arange(points.shape[0], device=points.device)[:, None, None]
        return points[batch, index], valid[batch, index]

    def box_distance(self, centres: torch.Tensor, halves: torch.Tensor) -> torch.Tensor:
        """Signed clearance of a body made of axis-aligned boxes (eq. 10 / 17 over the whole body):
        (B, ..., K, 3) box centres and half sizes (broadcastable) -> (B, ...) (batched field) or
        (..., K, 3) -> (...) (unbatched).

        D = min over boxes k and obstacle points m of dist(p_m, box_k) - r, with dist the exact
        point-box distance (||max(|p - c| - h, 0)|| outside, max(|p - c| - h) <= 0 inside); the
        soft min of ``smoothing`` applies over boxes and points together. ``floor_z``: the lowest
        box face against the half-space. Memory O(B * Q * K * M' * 3) for Q box sets per field, M'
        the points that can hold the minimum (``_nearest_to_boxes``: 64 of 512 where provably exact).
        """
        if centres.shape[-1] != 3 or centres.ndim < 2:
            raise ValueError(f"box centres must have shape (..., K, 3), got {tuple(centres.shape)}")
        halves = halves.to(centres.dtype).expand(centres.shape)
        num_fields = self.points.shape[0]
        out_shape = centres.shape[:-2]
        if self.batched:
            if centres.ndim < 3 or centres.shape[0] != num_fields:
                raise ValueError(f"batched SDF with B={num_fields} needs boxes (B, ..., K, 3), got {tuple(centres.shape)}")
            lead = (num_fields, -1)
        else:
            lead = (1, -1)
        num_boxes = centres.shape[-2]
        flat_c = centres.reshape(*lead, num_boxes, 3)  # (B, Q, K, 3)
        flat_h = halves.reshape(*lead, num_boxes, 3)
        points = self.points.to(device=centres.device, dtype=centres.dtype)  # (B, M, 3)
        valid = self.valid.to(centres.device)
        far = 1e6
        points, valid = self._nearest_to_boxes(flat_c, flat_h, points, valid, far)  # (B, Q or 1, M', 3)
        excess = (points[:, :, None] - flat_c[:, :, :, None]).abs() - flat_h[:, :, :, None]  # (B, Q, K, M', 3)
        outside = torch.linalg.vector_norm(excess.clamp_min(0.0), dim=-1)
        inside = excess.amax(dim=-1).clamp_max(0.0)
        distances = outside + inside  # (B, Q, K, M')
        distances = torch.where(valid[:, :, None, :], distances, torch.full_like(distances, far))
        signed = self._clearance(distances.flatten(-2))  # min over boxes and points, (B, Q)
        if self.floor_z is not None:
            bottom = (flat_c[..., 2] - flat_h[..., 2]).amin(dim=-1)
            signed = torch.minimum(signed, bottom - self.floor_z)
        return signed.reshape(out_shape)


# Obstacle points a box-distance query keeps, nearest first, where that keeps the exact minimum
# (PointCloudSDF._nearest_to_boxes): 5 gripper boxes x 64 points instead of x 512.
BOX_DISTANCE_POINTS = 64

# The held or touched object (:func:`obstacle_mask`): the target is in the hand when c_target lies
# within IN_HAND_DISTANCE (m) of the grasp point. The object's visible residue is then the non-robot
# points out to its extent R about the grasp point: every point within IN_HAND_DISTANCE, and outward
# from there every point less than HELD_RADIAL_GAP (m) farther out than one already in, up to
# ``max_target_radius``. A carried puck leaves 1-4 rim points 2-3.5 cm out (its middle is masked
# with the pads); a wall 3 cm beside the fingers starts >= 2 cm beyond them, past the gap. A radial
# gap, not a chain of links: a fixture sampled sparser than the link (the clouds' median nearest
# neighbour is 1.3-1.9 cm) would break into free pieces.
IN_HAND_DISTANCE = 0.03
HELD_RADIAL_GAP = 0.015

# The target's support (:func:`target_support_mask`): the lowest non-robot level within
# SUPPORT_REACH (m) of the target's horizontal extent, when it lies >= SUPPORT_MIN_DROP (m) below
# c_target and no more than SUPPORT_GAP (m) below the target's extent (radius), and every point
# within SUPPORT_TOLERANCE (m) above it. SUPPORT_REACH is the open claws' half span about the hand
# (gripper_model: 0.05 m offset + 3 mm half thickness) rounded up: as far from the target as a
# grasp's fingertips go; SUPPORT_GAP keeps a wall reaching far below a held object an obstacle.
SUPPORT_REACH = 0.06
SUPPORT_TOLERANCE = 0.005
SUPPORT_MIN_DROP = 0.01
SUPPORT_GAP = 0.02


def target_support_mask(
    points: torch.Tensor, candidates: torch.Tensor, target_centroid: torch.Tensor, target_radius: torch.Tensor,
    target_margin: float, reach: float = SUPPORT_REACH, tolerance: float = SUPPORT_TOLERANCE,
    min_drop: float = SUPPORT_MIN_DROP, gap: float = SUPPORT_GAP,
) -> torch.Tensor:
    """(B, P) bool: the surface the target rests on (or is set down on) under it: of the
    ``candidates`` (B, P) bool (finite, not the robot's), those within ``target_radius + target_margin
    + reach`` of c_target (B, 3) horizontally and within ``tolerance`` above the lowest of them,
    where that level lies between ``min_drop`` below c_target and ``gap`` below its extent
    (c_target z - ``target_radius`` (B,)); none elsewhere.

    A grasp's fingertips reach that surface (a hole's floor around the object in it); the contact
    metric allows the same contacts (``ContactMonitor``'s supports). Walls above the level stay
    obstacles."""
    horizontal = torch.linalg.vector_norm(points[..., :2] - target_centroid.unsqueeze(1)[..., :2], dim=-1)
    near = candidates & (horizontal <= (target_radius + target_margin + reach).unsqueeze(1))
    height = points[..., 2]
    level = torch.where(near, height, torch.full_like(height, torch.inf)).amin(dim=1)  # (B,)
    below = (level <= target_centroid[:, 2] - min_drop) & (level >= target_centroid[:, 2] - target_radius - gap)
    return near & (height <= (level + tolerance).unsqueeze(1)) & below.unsqueeze(1)


def in_hand(target_centroid: torch.Tensor, grasp_point: torch.Tensor, distance: float = IN_HAND_DISTANCE) -> torch.Tensor:
    """(B,) bool: the target is held or touched, ||c_target - grasp point|| <= ``distance`` (B, 3) each.

    The held rule's target (:func:`choose_target`, kind "held") is the grasp point itself (0 m)."""
    return torch.linalg.vector_norm(target_centroid - grasp_point, dim=-1) <= distance


def phase_goal(
    target: torch.Tensor,
    target_valid: torch.Tensor,
    grasp_point: torch.Tensor,
    given_goal: torch.Tensor | None = None,
    *,
    distance: float = IN_HAND_DISTANCE,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The goal point of G (eq. 9) and L_goal (eq. 16) in the current phase: (B, 3) goal, (B,) active.

    - Reaching (c_target (B, 3) not within ``distance`` of the (B, 3) grasp point): c_target,
      active where ``target_valid`` (B,) (a cluster or fixture part, not a fallback point).
    - Holding or touching (c_target within ``distance``: :func:`in_hand`): the object is already in
      the hand, and eq. 9 would pull the chunk to where it is (the candidate that moves least won
      53 % of such decisions). The goal is ``given_goal`` (B, 3) where its row is finite (a place
      goal the policy is given; none is yet), else the term is off (active False, goal = c_target).

    Never the object already held. Eq. 9 names one c_target for every phase; this is the deviation.
    """
    holding = in_hand(target, grasp_point, distance)
    active = (target_valid > 0.5) & ~holding
    goal = target
    if given_goal is not None:
        if tuple(given_goal.shape) != tuple(target.shape):
            raise ValueError(f"given_goal must have shape {tuple(target.shape)}, got {tuple(given_goal.shape)}")
        given = torch.isfinite(given_goal).all(dim=-1) & holding
        goal = torch.where(given.unsqueeze(-1), given_goal.to(target.dtype), target)
        active = active | given
    return goal, active


def held_object_mask(
    points: torch.Tensor, candidates: torch.Tensor, grasp_point: torch.Tensor, radius: float,
    core: float = IN_HAND_DISTANCE, gap: float = HELD_RADIAL_GAP,
) -> torch.Tensor:
    """(B, P) bool: the points of the object in the hand (rule at :data:`IN_HAND_DISTANCE`):
    ``candidates`` (B, P) bool (finite, not the robot's) within the extent R of (B, 3)
    ``grasp_point``: R starts at ``core`` and grows to any candidate distance <= R + ``gap``,
    never beyond ``radius``."""
    distance = torch.linalg.vector_norm(points - grasp_point.unsqueeze(1), dim=-1)
    distance = torch.where(candidates & (distance <= radius), distance, torch.full_like(distance, torch.inf))
    extent = torch.full(distance.shape[:1], min(core, radius), dtype=distance.dtype, device=distance.device)
    while True:
        reach = torch.where(distance <= (extent + gap).unsqueeze(1), distance, torch.zeros_like(distance))
        grown = torch.maximum(extent, reach.amax(dim=1))
        if torch.equal(grown, extent):
            break
        extent = grown
    return distance <= extent.unsqueeze(1)


def obstacle_mask(
    points: torch.Tensor,
    target_centroid: torch.Tensor,
    target_radius: torch.Tensor,
    *,
    target_margin: float,
    robot_mask: torch.Tensor | None = None,
    ee_position: torch.Tensor | None = None,
    ee_radius: float = 0.0,
    grasp_offset: tuple[float, float, float] | torch.Tensor | None = None,
    held_radius: float | None = None,
    support_reach: float = SUPPORT_REACH,
) -> torch.Tensor:
    """(B, P) bool, True = obstacle point: the one obstacle model of selection (eq. 10), the
    collision loss (eq. 17) and the evaluator's model-based collision rate.

    Not obstacles:

    - non-finite points;
    - the robot's own points, ``robot_mask`` (B, P) (bool or 0/1): the env's self-filter from the
      robot's own geometry at its joint state (``envs.robot_body.RobotBody.point_mask``; datasets
      store it as ``observation.pointcloud_robot_mask``). Without a mask (a source that has none),
      the documented fallback is a ball of ``ee_radius`` about ``ee_position`` (B, 3): the
      gripper only, the arm stays an obstacle;
    - the target: points within ``target_radius + target_margin`` of ``target_centroid`` (B, 3),
      whichever rule of :func:`choose_target` chose it (the gripper must reach and touch it). This
      holds for the fallbacks too (``target_valid`` = 0, radius 0): a grasp-point target marks
      the object held or touched between the fingertips (it left the clusters with the gripper),
      which the candidates all start in; a nearest-point target is the point approached.
    - the target's support (:func:`target_support_mask`, ``support_reach > 0``): the lowest
      surface under it within the open gripper's reach, the floor a grasp's fingertips touch;
    - the held or touched object, whole: when c_target lies within :data:`IN_HAND_DISTANCE` (3 cm)
      of the grasp point ``ee_position + grasp_offset`` (default ``GeometryParams().grasp_offset``),
      the non-robot points within ``held_radius`` (default ``GeometryParams().max_target_radius``,
      8 cm, the largest target) of the grasp point out to the object's extent
      (:func:`held_object_mask`, radial-gap rule at :data:`IN_HAND_DISTANCE`). The residue of a
      carried puck (rim points 2-3.5 cm from the grasp point, the rest masked with the pads) is
      free; a wall 3 cm beside the fingers is not. Needs ``ee_position``; ``held_radius=0`` turns
      the rule off. A fixture radially continuous with the held object (no 1.5 cm gap) is freed
      with it, out to 8 cm.

    The table is not in the cloud (the env cuts it) and is not an obstacle here: grasps touch it.
    The rims of holes in it are in the cloud (``envs.pointcloud.surface_cut_mask``) and are.
    Pass ``floor_z`` to :class:`PointCloudSDF` to treat it as a half-space instead.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape (B, P, 3), got {tuple(points.shape)}")
    batch = points.shape[0]
    for name, value, shape in (
        ("target_centroid", target_centroid, (batch, 3)),
        ("target_radius", target_radius, (batch,)),
    ):
        if tuple(value.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
    scene = torch.isfinite(points).all(dim=-1)  # finite and, below, not the robot's
    if robot_mask is not None:
        if tuple(robot_mask.shape) != tuple(points.shape[:2]):
            raise ValueError(f"robot_mask must have shape {tuple(points.shape[:2])}, got {tuple(robot_mask.shape)}")
        scene = scene & ~(robot_mask.to(points.device) > 0.5)
    elif ee_position is not None and ee_radius > 0:
        if tuple(ee_position.shape) != (batch, 3):
            raise ValueError(f"ee_position must have shape {(batch, 3)}, got {tuple(ee_position.shape)}")
        near_gripper = torch.linalg.vector_norm(points - ee_position.unsqueeze(1), dim=-1) <= ee_radius
        scene = scene & ~near_gripper
    to_target = torch.linalg.vector_norm(points - target_centroid.unsqueeze(1), dim=-1)
    in_target = to_target <= (target_radius + target_margin).unsqueeze(1)
    obstacle = scene & ~in_target
    if support_reach > 0:
        obstacle = obstacle & ~target_support_mask(points, scene, target_centroid.to(points.dtype),
                                                   target_radius.to(points.dtype), target_margin, support_reach)
    if ee_position is not None:
        if tuple(ee_position.shape) != (batch, 3):
            raise ValueError(f"ee_position must have shape {(batch, 3)}, got {tuple(ee_position.shape)}")
        defaults = GeometryParams()
        radius = defaults.max_target_radius if held_radius is None else float(held_radius)
        offset = torch.as_tensor(defaults.grasp_offset if grasp_offset is None else grasp_offset,
                                 dtype=points.dtype, device=points.device)
        grasp_point = ee_position.to(points.dtype) + offset
        rows = in_hand(target_centroid.to(points.dtype), grasp_point)
        if radius > 0 and rows.any():
            index = rows.nonzero().squeeze(1)
            held = held_object_mask(points[index], obstacle[index], grasp_point[index], radius)
            obstacle = obstacle.clone()
            obstacle[index] = obstacle[index] & ~held
    return obstacle
