"""Choosing the N demonstrations to keep out of 5N scripted rollouts (paper Sec. IV, Table I).

The paper generates 5N expert trajectories and keeps "the top N with the highest success scores".
Every successful scripted rollout has the same success score, and ranking the successes by
length or smoothness instead is biased: short, smooth demos come from easy layouts (object close to
the gripper's start, goal close to the object). Keeping the 10 shortest of 50 successful pick-place
demos narrowed the object's x range from +-0.096 m to +-0.06 m, and a policy trained on them mostly
solved only layouts close to a demo.

The rule used here keeps quality without shrinking the spread of initial layouts:

1. only successful rollouts are eligible;
2. greedy farthest-point selection (the classical 2-approximation of the k-center problem) in the
   layout space, each candidate described by its initial (object xyz, goal xyz) in metres: every
   pick is the eligible candidate farthest from the ones already kept, so the kept set covers the
   successful layouts as evenly as N points can;
3. near-ties are broken by quality: among candidates whose distance to the kept set is within
   ``tie_tolerance`` (relative) of the farthest one, the best by (length, kappa) -- shorter first,
   then smoother (eq. 7) -- is taken. The first pick is the best candidate overall.

:func:`coverage_report` records, per layout dimension, the range of all successes and of the kept
set (and, for comparison, of the N shortest successes), plus the k-center radius: the largest
distance from any successful layout to its nearest kept one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

LAYOUT_NAMES = ("object_x", "object_y", "object_z", "goal_x", "goal_y", "goal_z")

SELECTION_RULE = (
    "successes only; greedy farthest-point (k-center) selection in initial (object xyz, goal xyz) "
    "space, metres; near-ties (distance within tie_tolerance of the farthest) broken by shorter "
    "length, then lower kappa (eq. 7); first pick = shortest, smoothest success"
)


def _quality_order(quality_keys: np.ndarray) -> np.ndarray:
    """Rank of each candidate by lexicographic (key_0, key_1, ...), 0 = best. (M, K) -> (M,)."""
    # np.lexsort sorts by the last key first: reverse so key_0 is primary.
    order = np.lexsort(quality_keys.T[::-1])
    ranks = np.empty(len(order), dtype=np.int64)
    ranks[order] = np.arange(len(order))
    return ranks


def greedy_coverage_selection(
    layouts: np.ndarray,
    quality_keys: np.ndarray,
    num_select: int,
    tie_tolerance: float = 0.1,
) -> list[int]:
    """Indices of ``num_select`` rows of ``layouts`` covering them, ties broken by quality.

    Args:
        layouts: (M, D) layout vectors of the eligible candidates (metres).
        quality_keys: (M, K) lower-is-better keys compared lexicographically, e.g. (length, kappa).
        num_select: N; all M indices are returned (in selection order) when M <= N.
        tie_tolerance: relative slack defining a near-tie of distances, in [0, 1).

    Returns:
        Indices in selection order.
    """
    layouts = np.asarray(layouts, dtype=np.float64)
    quality_keys = np.asarray(quality_keys, dtype=np.float64).reshape(len(layouts), -1)
    if not 0.0 <= tie_tolerance < 1.0:
        raise ValueError(f"tie_tolerance must be in [0, 1), got {tie_tolerance}")
    num_candidates = len(layouts)
    if num_candidates == 0 or num_select <= 0:
        return []
    ranks = _quality_order(quality_keys)
    selected = [int(np.argmin(ranks))]
    distance_to_kept = np.linalg.norm(layouts - layouts[selected[0]], axis=1)
    while len(selected) < min(num_select, num_candidates):
        distance_to_kept[selected] = -np.inf
        farthest = distance_to_kept.max()
        near_ties = np.flatnonzero(distance_to_kept >= (1.0 - tie_tolerance) * farthest)
        choice = int(near_ties[np.argmin(ranks[near_ties])])
        selected.append(choice)
        distance_to_kept = np.minimum(distance_to_kept, np.linalg.norm(layouts - layouts[choice], axis=1))
    return selected


def _ranges(layouts: np.ndarray, names: Sequence[str]) -> dict[str, list[float]]:
    if len(layouts) == 0:
        return {name: [] for name in names}
    return {
        name: [round(float(low), 5), round(float(high), 5)]
        for name, low, high in zip(names, layouts.min(axis=0), layouts.max(axis=0), strict=True)
    }


def k_center_radius(pool: np.ndarray, kept: np.ndarray) -> float:
    """Largest distance from a row of ``pool`` (M, D) to its nearest row of ``kept`` (N, D)."""
    if len(pool) == 0 or len(kept) == 0:
        return float("nan")
    distances = np.linalg.norm(pool[:, None, :] - kept[None, :, :], axis=-1)
    return float(distances.min(axis=1).max())


def coverage_report(
    layouts: np.ndarray,
    selected: Sequence[int],
    lengths: np.ndarray,
    names: Sequence[str] = LAYOUT_NAMES,
) -> dict:
    """Ranges of the successful layouts vs. the kept ones (and vs. the N shortest, for contrast).

    Args:
        layouts: (M, D) layouts of all successful candidates.
        selected: indices of the kept ones.
        lengths: (M,) episode lengths (to build the "N shortest" baseline).
    """
    layouts = np.asarray(layouts, dtype=np.float64)
    selected = list(selected)
    shortest = list(np.argsort(np.asarray(lengths), kind="stable")[: len(selected)])
    return {
        "dims": list(names),
        "successes_range": _ranges(layouts, names),
        "kept_range": _ranges(layouts[selected], names),
        "shortest_n_range": _ranges(layouts[shortest], names),
        "kept_k_center_radius_m": round(k_center_radius(layouts, layouts[selected]), 5),
        "shortest_n_k_center_radius_m": round(k_center_radius(layouts, layouts[shortest]), 5),
    }
