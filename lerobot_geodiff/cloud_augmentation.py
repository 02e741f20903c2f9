"""Distractor boxes drawn into training clouds (beyond the paper; issue 45).

A policy whose demos never showed an extra object is derailed by one: with a bar on pick-place's
path, ``table3_v2``'s GeoDiff reaches for a point between the puck and the bar, also when the bar
is kept out of F's cluster slots (``condition_on_other_clusters=false``); with the bar removed
from the clouds it encodes, it succeeds (docs/benchmarks.md, Table IV v2). Recording demos with a
box (``make_metaworld_dataset.py --distractor``) shows one box per demo on half of 10 demos. This
module instead draws a fresh box into the clouds the point encoder sees at every training step
(``GeodiffConfig.augment_distractor_prob``); the demo actions ignore it, as a ghost's would, and
the physics loss keeps reading the recorded cloud.

Per sample, with probability ``prob``:

- the box's centre lies on the way ahead: ``a + u (g - a) + jitter`` with ``a`` the end-effector,
  ``g`` the given goal (else c_target), ``u ~ U(0.2, 0.9)``, ``jitter ~ N(0, JITTER^2)`` per axis,
  its height at least ``HALF_SIZE_RANGE[0]`` above the lowest cloud point;
- half-extents ``U(HALF_SIZE_RANGE)`` per axis, a yaw ``U(-pi, pi)``;
- no box when it (grown by ``TARGET_CLEARANCE``) would hold c_target: the target stays visible;
- ``U(POINTS_RANGE)`` cloud points are replaced by points drawn uniformly on its surface (faces by
  area), in every observation step (fresh draws, the same box): only points that are not the
  robot's (``observation.pointcloud_robot_mask``) and lie farther than ``TARGET_CLEARANCE`` from
  c_target. The box on pick-place's path takes ~30 of 512 points in the env's clouds.

``kind="clutter"`` draws thin shapes and puts them where a demo's path runs, as clutter on a
table would be: two thirds are a bar or a post (one half-extent ``U(LONG_RANGE)`` along a random
local axis, the other two ``U(THIN_RANGE)``), one third a block (``U(BLOCK_RANGE)`` each); the way
starts at the end-effector or (half the samples) at c_target; no points on the bottom face, which
the cameras above the table never see; and the box takes ``CLUTTER_DENSITY`` points per m^2 of
its other faces (the env's clouds: a 30 x 2 x 2 cm bar takes ~30 of 512), within ``POINTS_RANGE``.

Randomness comes from torch's global RNG (the training loop seeds it). Shapes: B samples, S
observation steps, P points, M = ``POINTS_RANGE[1]``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

HALF_SIZE_RANGE = (0.01, 0.15)  # m, each half-extent
POINTS_RANGE = (8, 48)  # cloud points a box takes, inclusive (kind="clutter": the bounds of its density rule)
FRACTION_RANGE = (0.2, 0.9)  # where along end-effector -> goal the centre lies
JITTER = 0.05  # m, std of the centre's offset per axis
TARGET_CLEARANCE = 0.04  # m
KINDS = ("boxes", "clutter")
# kind="clutter" (module docstring): half-extents (m) and points per m^2 of the visible faces.
LONG_RANGE = (0.02, 0.15)
THIN_RANGE = (0.005, 0.03)
BLOCK_RANGE = (0.01, 0.05)
CLUTTER_DENSITY = 1600.0


def face_areas(half: Tensor, bottom: bool = True) -> Tensor:
    """(B, 3) half-extents -> (B, 6) areas of the faces -x +x -y +y -z +z (m^2); the bottom one
    (-z) 0 unless ``bottom``."""
    hx, hy, hz = half.unbind(-1)
    areas = 4 * torch.stack([hy * hz, hy * hz, hx * hz, hx * hz, hx * hy, hx * hy], dim=-1)
    if not bottom:
        areas[:, 4] = 0
    return areas


def box_surface_points(centre: Tensor, half: Tensor, yaw: Tensor, count: int, bottom: bool = True) -> Tensor:
    """(B, 3) centres, (B, 3) half-extents, (B,) yaw (rad) -> (B, count, 3) points drawn uniformly
    on each box's surface (a face by its area, then uniform on it; the bottom face only if
    ``bottom``)."""
    b = centre.shape[0]
    areas = face_areas(half, bottom)
    face = torch.multinomial(areas, count, replacement=True)  # (B, count)
    local = (torch.rand(b, count, 3, device=centre.device, dtype=centre.dtype) * 2 - 1) * half.unsqueeze(1)
    axis = face // 2
    sign = (face % 2).to(centre.dtype) * 2 - 1
    on_face = torch.nn.functional.one_hot(axis, 3).bool()
    local = torch.where(on_face, sign.unsqueeze(-1) * half.unsqueeze(1), local)
    cos, sin = yaw.cos().unsqueeze(-1), yaw.sin().unsqueeze(-1)
    x, y, z = local.unbind(-1)
    world = torch.stack([cos * x - sin * y, sin * x + cos * y, z], dim=-1)
    return world + centre.unsqueeze(1)


def box_holds(point: Tensor, centre: Tensor, half: Tensor, yaw: Tensor, margin: float) -> Tensor:
    """(B,) bool: (B, 3) ``point`` lies inside the box grown by ``margin`` on every side."""
    rel = point - centre
    cos, sin = yaw.cos(), yaw.sin()
    local = torch.stack([cos * rel[:, 0] + sin * rel[:, 1], -sin * rel[:, 0] + cos * rel[:, 1], rel[:, 2]], dim=-1)
    return (local.abs() <= half + margin).all(dim=-1)


def _uniform(low_high: tuple[float, float], *shape, like: Tensor) -> Tensor:
    low, high = low_high
    return low + (high - low) * torch.rand(*shape, device=like.device, dtype=like.dtype)


def _clutter_half_extents(b: int, like: Tensor) -> Tensor:
    """(B, 3) half-extents of kind="clutter": a bar / post (one long axis) or a block."""
    thin = torch.cat([_uniform(LONG_RANGE, b, 1, like=like), _uniform(THIN_RANGE, b, 2, like=like)], dim=-1)
    order = torch.rand(b, 3, device=like.device).argsort(dim=-1)  # the long axis at a random place
    thin = thin.gather(1, order)
    block = _uniform(BLOCK_RANGE, b, 3, like=like)
    return torch.where((torch.rand(b, 1, device=like.device) < 2 / 3), thin, block)


def insert_distractor_boxes(
    clouds: Tensor, ee: Tensor, anchor: Tensor, target: Tensor, prob: float, robot_mask: Tensor | None = None,
    kind: str = "boxes",
) -> Tensor:
    """(B, S, P, 3) clouds (m) -> a copy with a distractor box drawn into the clouds of a ``prob``
    share of the samples (module docstring; ``kind`` "boxes" or "clutter"). ``ee`` / ``anchor`` /
    ``target`` (B, 3): the end-effector, the point the way leads to (the given goal, else
    c_target) and c_target; ``robot_mask`` (B, P), 1 on the robot's points (the current step's;
    the robot moves little between two observations). The input is never written."""
    if clouds.ndim != 4 or clouds.shape[-1] != 3:
        raise ValueError(f"clouds must have shape (B, S, P, 3), got {tuple(clouds.shape)}")
    if not 0.0 <= prob <= 1.0:
        raise ValueError(f"prob must be in [0, 1], got {prob!r}")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    b, s, p, _ = clouds.shape
    device, dtype = clouds.device, clouds.dtype
    ee, anchor, target = (t.to(dtype) for t in (ee, anchor, target))
    low = HALF_SIZE_RANGE[0]
    clutter = kind == "clutter"
    half = _clutter_half_extents(b, clouds) if clutter else _uniform(HALF_SIZE_RANGE, b, 3, like=clouds)
    yaw = (torch.rand(b, device=device, dtype=dtype) * 2 - 1) * math.pi
    u = _uniform(FRACTION_RANGE, b, 1, like=clouds)
    start = torch.where(torch.rand(b, 1, device=device) < 0.5, target, ee) if clutter else ee
    centre = start + u * (anchor - start) + JITTER * torch.randn(b, 3, device=device, dtype=dtype)
    floor = torch.nan_to_num(clouds[..., 2], nan=torch.inf, posinf=torch.inf).amin(dim=(1, 2))
    centre[:, 2] = torch.maximum(centre[:, 2], torch.where(torch.isfinite(floor), floor, centre[:, 2]) + low)
    drawn = (torch.rand(b, device=device) < prob) & ~box_holds(target, centre, half, yaw, TARGET_CLEARANCE)
    if clutter:
        area = face_areas(half, bottom=False).sum(dim=-1)
        count = (CLUTTER_DENSITY * area).round().long().clamp(POINTS_RANGE[0], POINTS_RANGE[1])
    else:
        count = torch.randint(POINTS_RANGE[0], POINTS_RANGE[1] + 1, (b,), device=device)

    # The points a box may take: finite, not the robot's, away from the target; a random M of them.
    current = clouds[:, -1]
    free = torch.isfinite(current).all(dim=-1)
    free &= torch.linalg.vector_norm(current - target.unsqueeze(1), dim=-1) > TARGET_CLEARANCE
    if robot_mask is not None:
        free &= ~(robot_mask.to(device) > 0.5)
    m = POINTS_RANGE[1]
    score = torch.where(free, torch.rand(b, p, device=device), torch.full((b, p), -1.0, device=device))
    rank_score, index = score.topk(min(m, p), dim=-1)  # (B, M)
    take = drawn.unsqueeze(1) & (rank_score >= 0) & (torch.arange(index.shape[1], device=device) < count.unsqueeze(1))

    out = clouds.clone()
    points = box_surface_points(centre.repeat_interleave(s, 0), half.repeat_interleave(s, 0),
                                yaw.repeat_interleave(s, 0), index.shape[1], bottom=not clutter).view(b, s, -1, 3)
    gather = index.unsqueeze(1).unsqueeze(-1).expand(b, s, -1, 3)
    old = out.gather(2, gather)
    out.scatter_(2, gather, torch.where(take.unsqueeze(1).unsqueeze(-1), points, old))
    return out
