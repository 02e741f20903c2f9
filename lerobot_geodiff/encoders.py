"""The observation encoders of F = f(c_target, s_r, d, P, l) (eq. 2): the DP3-style point-cloud
encoder (P) and the hashed bag-of-words embedding of the task label (l).

Shapes: M clouds, P points, C per-point feature channels, E embedding dim.
"""

from __future__ import annotations

import re
import zlib

import torch
from torch import Tensor, nn

from lerobot_geodiff.geometry import host_reads_are_free

# Normalized cloud coordinates are clamped to this magnitude before the encoder's MLP. fp16-safe:
# the first Linear sums 3 terms |x * w| <= 3 * 1e3 * |w|, far below fp16's largest 65504 (the
# workspace is [-1, 1]).
POINT_COORD_LIMIT = 1e3
# Points per pass of the MLP without autograd: a chunk's 256-channel activations (4 MB) stay in
# cache, 2.6x faster on one thread than one pass over a batch's 65536 points (bench_speed.py).
POINT_CHUNK = 4096


def crop_to_spheres(points: Tensor, centres: Tensor, radius: float) -> Tensor:
    """(..., P, 3) points, (..., C, 3) centres -> (..., P, 3): the points farther than ``radius``
    from every centre set to NaN, which :class:`PointCloudEncoder` masks out of its max-pool (the
    cloud's P stays fixed). A non-finite centre holds no point."""
    squared = (points.unsqueeze(-2) - centres.unsqueeze(-3)).square().sum(dim=-1)  # (..., P, C); NaN compares False
    inside = (squared <= radius * radius).any(dim=-1, keepdim=True)  # (..., P, 1)
    return torch.where(inside, points, torch.full_like(points, float("nan")))


class PointCloudEncoder(nn.Module):
    """DP3-style encoder: per-point MLP (Linear, LayerNorm, ReLU), max-pool over points, projection.

    (..., P, 3) normalized xyz -> (..., out_dim). Max-pooling makes it invariant to point order.

    Non-finite points are masked, as ``geometry.cluster_point_cloud`` drops them: a point with a
    NaN or inf coordinate never enters the max-pool; finite coordinates are clamped to
    +-``POINT_COORD_LIMIT`` (normalized units) so no finite point overflows, in fp16 too. The
    per-point MLP ends in a ReLU, so features are >= 0 and 0 is the max-pool's neutral value:
    masking a point sets its features to 0, which leaves the max over the other points unchanged
    (all-finite clouds encode exactly as without the mask), and a cloud with no finite point (P = 0
    or all NaN/inf) pools to the zero vector, a fixed "empty cloud" embedding (the geometry's
    empty-cloud fallback).

    Without autograd the MLP runs on ``POINT_CHUNK`` points at a time. Training (autograd on and
    the MLP's weights trainable) runs the exact max-pool subset: only the points that win the
    max-pool on some channel carry gradient (about 100-120 of 512 on pick-place), so the MLP runs
    without autograd on all P points, the winners are taken (deduplicated per cloud) and only
    those are run again with autograd. Embedding, loss and
    gradients equal the plain encoder's to float rounding (``tests/test_encoders.py``). The subset
    size is the largest winner count of the batch on the CPU (one host read) and min(P, C)
    elsewhere (no host sync).
    """

    def __init__(self, hidden_dims: tuple[int, ...], out_dim: int):
        super().__init__()
        layers: list[nn.Module] = []
        in_dim = 3
        for width in hidden_dims:
            layers += [nn.Linear(in_dim, width), nn.LayerNorm(width), nn.ReLU()]
            in_dim = width
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim))
        # False: the plain max-pool in training too (the reference of the subset's tests and benchmark).
        self.max_pool_subset = True

    def encode(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """(..., P, 3) -> ((..., out_dim) embedding, (..., P) bool: the points that were pooled)."""
        valid = torch.isfinite(points).all(dim=-1)
        # On the CPU a host read is free and skips two passes over finite clouds; elsewhere mask always.
        all_valid = host_reads_are_free(points.device) and bool(valid.all())
        if not all_valid:
            points = torch.where(valid.unsqueeze(-1), points, torch.zeros_like(points))
        points = points.clamp(-POINT_COORD_LIMIT, POINT_COORD_LIMIT)
        lead, num_points = points.shape[:-2], points.shape[-2]
        if num_points == 0:
            pooled = points.new_zeros(lead + (self.projection[0].in_features,))
        else:
            flat_valid = None if all_valid else valid.reshape(-1, num_points)
            pooled = self._pool(points.reshape(-1, num_points, 3), flat_valid).reshape(lead + (-1,))
        return self.projection(pooled), valid

    def forward(self, points: Tensor) -> Tensor:
        return self.encode(points)[0]

    def _features(self, points: Tensor, valid: Tensor | None) -> Tensor:
        """(M, P, 3) -> (M, P, C) per-point features, masked points set to 0."""
        features = self.point_mlp(points)
        return features if valid is None else features.masked_fill(~valid.unsqueeze(-1), 0.0)

    def _pool(self, points: Tensor, valid: Tensor | None) -> Tensor:
        """(M, P, 3) finite points [, (M, P) mask] -> (M, C) max over the points."""
        params_train = any(p.requires_grad for p in self.point_mlp.parameters())
        needs_graph = torch.is_grad_enabled() and (params_train or points.requires_grad)
        if needs_graph and (points.requires_grad or not self.max_pool_subset):
            return self._features(points, valid).max(dim=-2).values
        with torch.no_grad():
            pooled, winners = self._chunked_max(points, valid)  # (M, C) each
        if not needs_graph:
            return pooled
        with torch.no_grad():
            is_winner = torch.zeros(points.shape[:2], dtype=points.dtype, device=points.device)
            is_winner.scatter_(1, winners, 1.0)
            if host_reads_are_free(points.device):
                size = int(is_winner.sum(dim=1).max())
            else:  # no host sync: every winner fits in min(P, C)
                size = min(winners.shape[1], points.shape[1])
            # Every winner, then non-winners: a non-winner is <= the max on every channel, so it changes nothing.
            subset = is_winner.topk(size, dim=1, sorted=False).indices  # (M, size)
        chosen = points.gather(1, subset.unsqueeze(-1).expand(-1, -1, 3))
        chosen_valid = None if valid is None else valid.gather(1, subset)
        return self._features(chosen, chosen_valid).max(dim=-2).values

    def _chunked_max(self, points: Tensor, valid: Tensor | None) -> tuple[Tensor, Tensor]:
        """Max-pool values and winning point indices, (M, C) each, with the MLP run on about
        ``POINT_CHUNK`` points at a time."""
        per_chunk = max(1, POINT_CHUNK // points.shape[1])
        values, indices = [], []
        for start in range(0, points.shape[0], per_chunk):
            rows = slice(start, start + per_chunk)
            pooled = self._features(points[rows], None if valid is None else valid[rows]).max(dim=-2)
            values.append(pooled.values)
            indices.append(pooled.indices)
        return torch.cat(values), torch.cat(indices)


class HashedTextEmbedding(nn.Module):
    """Bag-of-words embedding of the task / sub-goal text l (eq. 2), words hashed into buckets.

    Hashing (crc32, stable across processes) needs no vocabulary file and embeds unseen strings;
    a learned per-bucket vector is averaged over the words. (B,) texts -> (B, dim).
    """

    def __init__(self, num_buckets: int, dim: int):
        super().__init__()
        self.num_buckets = num_buckets
        self.embedding = nn.EmbeddingBag(num_buckets, dim, mode="mean")
        self._cache: dict[tuple[str, ...], tuple[Tensor, Tensor]] = {}

    def _bucket_ids(self, text: str) -> list[int]:
        words = re.findall(r"[a-z0-9]+", text.lower()) or [""]
        return [zlib.crc32(w.encode()) % self.num_buckets for w in words]

    def _inputs(self, texts: tuple[str, ...], device: torch.device) -> tuple[Tensor, Tensor]:
        """The EmbeddingBag's (flat ids, offsets) of a batch's texts, kept per device (one host copy per
        distinct batch of texts, not one per step)."""
        key = (str(device), *texts)
        if key not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            ids = [self._bucket_ids(t) for t in texts]
            # Normal tensors even when first made under lerobot-eval's inference mode: training saves them.
            with torch.inference_mode(False):
                flat = torch.tensor([i for row in ids for i in row], dtype=torch.long)
                offsets = torch.tensor([0] + [len(r) for r in ids[:-1]], dtype=torch.long).cumsum(0)
                self._cache[key] = (flat.to(device), offsets.to(device))
        return self._cache[key]

    def forward(self, texts: list[str]) -> Tensor:
        flat, offsets = self._inputs(tuple(texts), self.embedding.weight.device)
        return self.embedding(flat, offsets)
