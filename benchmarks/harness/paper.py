"""The paper's reported numbers (``../shared/paper/geodiff.txt``), transcribed for the tables.

Only numbers printed in the text are here; Fig. 4 (convergence) and Fig. 5 (ablation bars) are
figures whose values the text gives only loosely (quoted in ``FIGURE_NOTES``).
"""

from __future__ import annotations

# Table II: overall success rate (%). The Meta-World column averages all 50 tasks.
TABLE_II = {
    "dp": {"Meta-World(50)": 55.4, "Adroit": 36.67, "DexArt": 47.0, "Avg.": 53.82},
    "dp3": {"Meta-World(50)": 72.5, "Adroit": 67.22, "DexArt": 63.5, "Avg.": 70.39},
    "geodiff": {"Meta-World(50)": 88.65, "Adroit": 70.78, "DexArt": 71.08, "Avg.": 86.48},
}

# Table III: task -> (category, {method: SR %}).
TABLE_III = {
    "pick-place-v3": ("Placement", {"dp": 12.3, "dp3": 63.0, "geodiff": 85.33}),
    "shelf-place-v3": ("Placement", {"dp": 5.0, "dp3": 43.33, "geodiff": 72.0}),
    "pick-out-of-hole-v3": ("Placement", {"dp": 11.0, "dp3": 31.67, "geodiff": 66.67}),
    "sweep-into-v3": ("Placement", {"dp": 10.0, "dp3": 25.0, "geodiff": 55.33}),
    "handle-pull-v3": ("Push&Pull", {"dp": 8.33, "dp3": 29.33, "geodiff": 36.0}),
    "push-wall-v3": ("Push&Pull", {"dp": 25.0, "dp3": 50.0, "geodiff": 60.67}),
    "stick-pull-v3": ("Push&Pull", {"dp": 45.0, "dp3": 66.0, "geodiff": 72.0}),
    "hand-insert-v3": ("Reaching", {"dp": 4.33, "dp3": 13.0, "geodiff": 40.0}),
    "soccer-v3": ("Reaching", {"dp": 12.33, "dp3": 27.67, "geodiff": 56.67}),
    "bin-picking-v3": ("Reaching", {"dp": 15.67, "dp3": 74.0, "geodiff": 80.0}),
    # Adroit rows (the paper's demos come from VRL3 agents; ours from an MPPI expert).
    "adroit-door": ("Dexterous Hand", {"dp": 45.0, "dp3": 70.0, "geodiff": 73.33}),
    "adroit-hammer": ("Dexterous Hand", {"dp": 42.33, "dp3": 85.67, "geodiff": 90.0}),
    "adroit-pen": ("Dexterous Hand", {"dp": 22.67, "dp3": 46.0, "geodiff": 49.0}),
}
# DP3's own paper (Ze et al. 2024, "3D Diffusion Policy", arXiv 2403.03954, Table XVIII), 10
# demonstrations: success % as (mean, std) over 3 seeds, each seed the mean of its 5 best of the
# evaluations (20 episodes every 200 epochs) -- an optimistic protocol, unlike our final-checkpoint
# one. "dp3" is DP3, "dp" the image Diffusion Policy of the same table. It differs from the DP3 and
# DP columns of the GeoDiff paper's Table III (TABLE_III above), so both are printed.
DP3_PAPER_TABLE_XVIII = {
    "pick-place-v3": {"dp3": (12, 4), "dp": (0, 0)},
    "shelf-place-v3": {"dp3": (17, 10), "dp": (11, 3)},
    "pick-out-of-hole-v3": {"dp3": (14, 9), "dp": (0, 0)},
    "sweep-into-v3": {"dp3": (15, 5), "dp": (10, 4)},
    "handle-pull-v3": {"dp3": (53, 11), "dp": (27, 22)},
    "push-wall-v3": {"dp3": (49, 8), "dp": (20, 3)},
    "stick-pull-v3": {"dp3": (27, 8), "dp": (11, 2)},
    "hand-insert-v3": {"dp3": (14, 4), "dp": (9, 2)},
    "soccer-v3": {"dp3": (18, 3), "dp": (14, 4)},
    "bin-picking-v3": {"dp3": (34, 30), "dp": (15, 4)},
}

# Table II column of each benchmark suite (benchmarks.harness.suites).
TABLE_II_COLUMN = {"metaworld": "Meta-World(50)", "adroit": "Adroit"}

# Table IV: S(tau) and collision rate CR (%), "w/o" physics-aware evaluation vs GeoDiff.
TABLE_IV = {
    "pick-out-of-hole-v3": {"S": (0.79, 0.97), "CR": (55.0, 20.0)},
    "hand-insert-v3": {"S": (0.76, 0.96), "CR": (78.0, 55.0)},
    "handle-pull-v3": {"S": (0.83, 0.98), "CR": (5.0, 5.0)},
    "shelf-place-v3": {"S": (0.87, 0.96), "CR": (32.0, 8.0)},
}

FIGURE_NOTES = {
    "fig4": "Pick-place, Adroit door and DexArt faucet: GeoDiff plateaus within 200-400 epochs, DP3 400-600, "
    "DP 1000-1200; on pick-place GeoDiff reaches 80%+ SR within 400 epochs while DP3 stays below 60% and DP "
    "below 30%.",
    "fig5": "Five Meta-World tasks; removing the cloud (proprio-only) or the clusters (w/o cluster) "
    "degrades Placement and Reaching most; on Push&Pull (handle-pull, stick-pull) the gain comes "
    "mainly from physics-aware evaluation.",
}


def table_iii_category(task: str) -> str:
    return TABLE_III.get(task, ("-", {}))[0]
