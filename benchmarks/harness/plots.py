"""PNG plots of a benchmark: convergence curves (Fig. 4), ablation bars (Fig. 5), smoothness and
collision bars (Table IV), one GeoDiff decision's N candidates over the point cloud, and (for the
README, ``benchmarks/plot_readme_figures.py``) Table III as bars and one decision's whole pipeline.

Every file is always written; a plot without data says so in the image.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.harness.methods import ABLATION_METHODS, MAIN_METHODS  # noqa: E402

COLORS = {
    "geodiff": "#1b9e77", "dp": "#d95f02", "dp3": "#7570b3", "proprio_only": "#e7298a", "wo_cluster": "#66a61e",
    "wo_physics_selection": "#e6ab02", "wo_physics_loss": "#a6761d",
    "geodiff_depth": "#666666",
}


def _empty(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10, color="gray")
    ax.set_xticks([])
    ax.set_yticks([])


def _caption(fig, res: dict[str, Any]) -> None:
    width_chars = int(fig.get_figwidth() * 17)
    text = textwrap.shorten(res["label"], width=2 * width_chars, placeholder=" ...")
    fig.text(0.01, 0.005, textwrap.fill(text, width_chars), fontsize=6, color="gray", ha="left", va="bottom")


def plot_convergence(res: dict[str, Any], path: Path) -> None:
    # Only the tasks the profile evaluates at intermediate checkpoints (all when it names none).
    tasks = [t for t in res["profile"]["tasks"] if t in (res["profile"].get("convergence_tasks") or res["profile"]["tasks"])]
    # A part run on other tasks (--tasks) has none: one empty panel says so.
    width = 4.5 * max(1, len(tasks)) + 2.6
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(width, 3.8), squeeze=False)
    if not tasks:
        _empty(axes[0][0], "no convergence task in this run")
    for ax, task in zip(axes[0][:len(tasks)], tasks, strict=True):
        drawn = False
        for method, per_task in res["results"].items():
            # Points without episodes (a profile with convergence_episodes=0) have no rate.
            conv = [c for c in per_task.get(task, {}).get("convergence") or [] if c.get("success_rate") is not None]
            if not conv:
                continue
            x = [c["epochs"] for c in conv]
            y = [100 * c["success_rate"] for c in conv]
            main = method in MAIN_METHODS
            ax.plot(x, y, marker="o", lw=2 if main else 1, ls="-" if main else "--", color=COLORS.get(method),
                    label=res["methods"][method]["label"])
            if main:
                lo = [100 * c["success_ci95"][0] for c in conv]
                hi = [100 * c["success_ci95"][1] for c in conv]
                ax.fill_between(x, lo, hi, color=COLORS.get(method), alpha=0.12)
            drawn = True
        ax.set_title(task.removesuffix("-v3"))
        if drawn:
            ax.set_xlabel("epochs (steps x batch / frames)")
            ax.set_ylabel("held-out success rate (%)")
            ax.set_ylim(-2, 102)
            ax.grid(alpha=0.3)
        else:
            _empty(ax, "no evaluations")
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="upper right", fontsize=7)
    fig.suptitle("Convergence (Fig. 4 layout), held-out success at saved checkpoints", fontsize=10)
    _caption(fig, res)
    fig.tight_layout(rect=(0, 0.06, 1 - 2.4 / width, 0.94))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _bar_x(task_index: int, method_index: int, num_methods: int) -> float:
    """Centre of method ``method_index``'s bar in the group of task ``task_index`` (groups 0.8 wide)."""
    width = 0.8 / max(1, num_methods)
    return task_index + (method_index - (num_methods - 1) / 2) * width


def _bars(ax, res, tasks, methods, value, ci=None, ylabel="", scale=100.0):
    width = 0.8 / max(1, len(methods))
    for i, method in enumerate(methods):
        xs, ys, errs = [], [], [[], []]
        for j, task in enumerate(tasks):
            r = res["results"].get(method, {}).get(task, {}).get("heldout")
            if not r or r.get(value) is None:
                continue
            xs.append(_bar_x(j, i, len(methods)))
            ys.append(scale * r[value])
            if ci:
                lo, hi = r[ci]
                errs[0].append(max(0.0, scale * (r[value] - lo)))
                errs[1].append(max(0.0, scale * (hi - r[value])))
        if xs:
            ax.bar(xs, ys, width=width, color=COLORS.get(method), label=res["methods"][method]["label"],
                   yerr=errs if ci else None, capsize=2, error_kw={"lw": 0.8})
    ax.set_xticks(range(len(tasks)))
    ax.set_xticklabels([t.removesuffix("-v3") for t in tasks], fontsize=8)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)


def plot_ablation(res: dict[str, Any], path: Path) -> None:
    tasks = list(res["profile"]["tasks"])
    methods = [m for m in ABLATION_METHODS if m in res["results"] and res["results"][m]]
    fig, ax = plt.subplots(figsize=(max(5.0, 2.2 * len(tasks) + 2), 3.8))
    if methods:
        _bars(ax, res, tasks, methods, "success_rate", "success_ci95", "held-out success rate (%)")
        ax.set_ylim(0, 105)
        ax.legend(fontsize=7, ncol=2)
    else:
        _empty(ax, "no ablation evaluations")
    ax.set_title("Ablations (Fig. 5 layout), Wilson 95% intervals", fontsize=10)
    _caption(fig, res)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_quality(res: dict[str, Any], path: Path) -> None:
    tasks = list(res["profile"]["tasks"])
    methods = [m for m in res["results"] if res["results"][m]]
    fig, axes = plt.subplots(1, 2, figsize=(max(8.0, 4.5 * len(tasks) + 3), 3.8))
    if methods:
        _bars(axes[0], res, tasks, methods, "smoothness", None, "S(tau), eq. 8 (executed chunks)", scale=1.0)
        for j, task in enumerate(tasks):
            expert = (res["datasets"].get(task, {}).get("expert_chunk_smoothness") or {}).get("smoothness")
            if expert is not None:
                axes[0].hlines(expert, j - 0.45, j + 0.45, colors="k", linestyles=":",
                               label="expert demos" if j == 0 else None)
        axes[0].set_ylim(0, 1.05)
        axes[0].legend(fontsize=7)
        _bars(axes[1], res, tasks, methods, "collision_rate", "collision_ci95", "collision rate (% episodes)")
        axes[1].set_ylim(0, 105)
        axes[1].legend(fontsize=7, ncol=2)
    else:
        for ax in axes:
            _empty(ax, "no evaluations")
    fig.suptitle("Trajectory quality (Table IV layout): smoothness and collisions, every method", fontsize=10)
    _caption(fig, res)
    fig.tight_layout(rect=(0, 0.06, 1, 0.94))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _pick_decision(data: dict[str, np.ndarray]) -> int:
    """A decision worth showing: candidates disagree on collisions, else the widest spread."""
    positions = data["positions"]  # (D, N, T, 3)
    spread = np.linalg.norm(positions[:, :, -1] - positions[:, :, -1].mean(axis=1, keepdims=True), axis=-1).mean(-1)
    mixed = data["collides"].any(1) & ~data["collides"].all(1)
    if mixed.any():
        spread = np.where(mixed, spread + 1.0, spread)
    return int(np.argmax(spread))


def decision_field(criterion: dict[str, Any], data: dict[str, np.ndarray], k: int) -> dict[str, Any]:
    """The evaluator's obstacle model at recorded decision ``k`` (``CollisionCriterion.obstacle_field``
    of an evaluation record's ``criterion``): obstacle mask, SDF and the c_target the policy's features
    name. Records written before the gripper opening was kept: the held rule is off (None)."""
    from lerobot_geodiff.evaluation import CollisionCriterion
    from lerobot_geodiff.geometry import GeometryParams

    kwargs = dict(criterion)
    kwargs["geometry_params"] = GeometryParams(**kwargs["geometry_params"])
    robot_mask = data["robot_mask"][k] if "robot_mask" in data else None
    opening = float(data["gripper_opening"][k]) if "gripper_opening" in data else None
    return CollisionCriterion(**kwargs).obstacle_field(data["cloud"][k], data["ee"][k], robot_mask, opening)


def _draw_decision(ax, data: dict[str, np.ndarray], k: int, field: dict[str, Any], dims: tuple[int, int],
                   names: tuple[str, str], numbered: bool = False) -> None:
    """One 2-D view (coordinates ``dims``) of decision ``k``: obstacle, robot and target points, c_target,
    the N candidates from the end-effector (colliding ones dashed red), the chosen one thick green and
    the executed path dotted; ``numbered`` writes each candidate's index at its end."""
    i, j = dims
    cloud, ee = data["cloud"][k], data["ee"][k]
    robot_mask = data["robot_mask"][k] if "robot_mask" in data else None
    obstacle = field["obstacle_mask"]
    robot = (robot_mask > 0.5) if robot_mask is not None else np.zeros_like(obstacle)
    other = ~obstacle & ~robot
    candidates, chosen = data["positions"][k], int(data["chosen"][k])
    collides, score = data["collides"][k], data["score"][k]
    executed = data["executed"][k]
    executed = executed[np.isfinite(executed).all(-1)]
    ax.scatter(cloud[obstacle, i], cloud[obstacle, j], s=4, c="0.55", label="obstacle points")
    ax.scatter(cloud[robot, i], cloud[robot, j], s=4, c="#9ecae1", label="robot points (removed)")
    ax.scatter(cloud[other, i], cloud[other, j], s=6, c="#fdae6b", label="target (removed)")
    if field["target_valid"]:
        ax.scatter([field["target"][i]], [field["target"][j]], marker="*", s=160, c="red", label="c_target")
    labelled = set()
    for n in range(candidates.shape[0]):
        path_n = np.concatenate([ee[None], candidates[n]])
        if numbered:
            ax.annotate(str(n), (path_n[-1, i], path_n[-1, j]), fontsize=8, xytext=(3, 3), textcoords="offset points")
        if n == chosen:
            continue
        kind = "colliding candidate" if collides[n] else "candidate"
        ax.plot(path_n[:, i], path_n[:, j], lw=1.2, ls="--" if collides[n] else "-",
                color="#d62728" if collides[n] else "#636363", label=None if kind in labelled else kind)
        labelled.add(kind)
    best = np.concatenate([ee[None], candidates[chosen]])
    ax.plot(best[:, i], best[:, j], lw=3, color="#1b9e77", label=f"chosen (J={score[chosen]:.2f})")
    if len(executed) > 1:
        ax.plot(executed[:, i], executed[:, j], lw=1.2, ls=":", marker=".", color="black", label="executed")
    ax.scatter([ee[i]], [ee[j]], marker="o", s=40, c="black", zorder=5)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.2)


def plot_candidates(res: dict[str, Any], items: list, path: Path) -> None:
    # GeoDiff's own evaluation where there is one (a profile may record other variants' candidates too).
    recorded = [(item, item.selection_path) for item in items if item.record_selection and item.selection_path.is_file()]
    source = next((r for r in recorded if r[0].variant == "geodiff"), recorded[0] if recorded else None)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8))
    if source is None:
        for ax in axes:
            _empty(ax, "no GeoDiff selection recorded\n(the geodiff method was not evaluated)")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return
    item, npz = source
    data = dict(np.load(npz))
    k = _pick_decision(data)
    field = decision_field(item.criterion, data, k)
    for ax, (dims, names) in zip(axes, [((0, 1), ("x (m)", "y (m)")), ((1, 2), ("y (m)", "z (m)"))], strict=True):
        _draw_decision(ax, data, k, field, dims, names)
    axes[1].legend(fontsize=7, loc="best")
    score, collides = data["score"][k], data["collides"][k]
    fig.suptitle(
        f"GeoDiff, {item.task.removesuffix('-v3')} (training seed {item.seed}, layout seed {item.seeds[0]}), decision at "
        f"step {int(data['step'][k])}: N={score.shape[0]} candidates, J = {np.array2string(score, precision=2)}, "
        f"{int(collides.sum())} colliding; top (x-y) and side (y-z) views", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=120)
    plt.close(fig)


CLUSTER_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#17becf")


def plot_decision_pipeline(data: dict[str, np.ndarray], k: int, record: dict[str, Any], path: Path,
                           title: str) -> None:
    """GeoDiff's pipeline on recorded decision ``k`` of a ``*-selection.npz``, in five stages: the
    cloud with the robot's self-filter mask; the DBSCAN clusters of eq. 1 (``geometry.cluster_point_cloud``);
    c_target (``geometry.choose_target``, the rule of the policy's features); the N candidates of one
    batched DDIM pass (side view about the hand, the candidates and the target); their J (eqs. 6-11) and
    the chosen one. Stages 1-3 are 3-D with the scene's true proportions.

    The cloud, robot mask, end-effector, candidates, J, collision flags and choice are the policy's,
    as recorded; the clusters and c_target are computed again from the recorded cloud. A c_target
    that differs from the evaluator's (``decision_field``, > 1 mm) is refused (ValueError).
    ``record`` is the evaluation's JSON record (its ``criterion``)."""
    from lerobot_geodiff.geometry import GeometryParams, choose_target, cluster_point_cloud

    params = GeometryParams(**record["criterion"]["geometry_params"])
    cloud, ee = data["cloud"][k].astype(np.float64), data["ee"][k]
    robot = data["robot_mask"][k] > 0.5
    opening = float(data["gripper_opening"][k]) if "gripper_opening" in data else None
    clusters = cluster_point_cloud(cloud, params, ee, robot)
    target = choose_target(cloud, clusters, ee, params, robot_masked=True, gripper_opening=opening)
    field = decision_field(record["criterion"], data, k)
    if np.linalg.norm(field["target"] - target.position) > 1e-3:
        raise ValueError(f"decision {k}: c_target {target.position} is not the evaluator's {field['target']}")
    chosen, score, collides = int(data["chosen"][k]), data["score"][k], data["collides"][k]

    fig = plt.figure(figsize=(13, 8.4))
    low, high = cloud.min(0) - 0.02, cloud.max(0) + 0.02

    def axes_3d(index: int, heading: str):
        ax = fig.add_subplot(2, 3, index, projection="3d")  # x right, y away, z up (m)
        ax.view_init(24, -62)
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_zlim(low[2], high[2])
        ax.set_box_aspect(high - low)
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.set_zticklabels([])
        ax.set_title(heading, fontsize=11, loc="left")
        return ax

    removed = clusters.labels < 0
    ax = axes_3d(1, f"1  point cloud: {cloud.shape[0]} points")
    ax.scatter(*cloud[robot].T, s=3, c="#9ecae1", label="robot (self-filter mask)")
    ax.scatter(*cloud[~robot].T, s=3, c="0.3", label="scene")
    ax.legend(fontsize=7, loc="upper left")
    ax = axes_3d(2, f"2  DBSCAN clusters (eq. 1): {len(clusters)}")
    ax.scatter(*cloud[removed].T, s=1, c="0.85", label="robot, support plane, noise")
    for c in range(len(clusters)):
        ax.scatter(*cloud[clusters.labels == c].T, s=8, c=CLUSTER_COLORS[c % len(CLUSTER_COLORS)])
        ax.scatter(*clusters.centroids[c], marker="x", s=50, c="k", label="centroid c_i" if c == 0 else None)
    ax.legend(fontsize=7, loc="upper left")
    ax = axes_3d(3, f"3  c_target ({target.kind} rule)")
    ax.scatter(*cloud[removed].T, s=1, c="0.85")
    for c in range(len(clusters)):
        colour = CLUSTER_COLORS[c % len(CLUSTER_COLORS)] if c == target.cluster_index else "0.6"
        ax.scatter(*cloud[clusters.labels == c].T, s=8, c=colour)
    ax.scatter(*target.position, marker="*", s=220, c="red", label="c_target")
    ax.scatter(*ee, s=30, c="k", label="end-effector")
    ax.plot(*np.stack([ee, target.position]).T, c="k", ls=":",
            label=f"d = {100 * np.linalg.norm(ee - target.position):.1f} cm")
    ax.legend(fontsize=7, loc="upper left")

    ax = fig.add_subplot(2, 3, (4, 5))
    _draw_decision(ax, data, k, field, (1, 2), ("y (m)", "z (m)"), numbered=True)
    shown = np.concatenate([data["positions"][k].reshape(-1, 3), ee[None], target.position[None]])
    ax.set_xlim(shown[:, 1].min() - 0.03, shown[:, 1].max() + 0.03)
    ax.set_ylim(shown[:, 2].min() - 0.015, shown[:, 2].max() + 0.01)
    ax.legend(fontsize=7, loc="upper left", ncol=2)
    ax.set_title(f"4  N = {score.shape[0]} candidates from one batched DDIM pass (side view)", fontsize=11, loc="left")
    ax = fig.add_subplot(2, 3, 6)
    colours = ["#1b9e77" if n == chosen else "#d62728" if collides[n] else "#636363" for n in range(score.shape[0])]
    ax.bar(range(score.shape[0]), score, color=colours)
    for n in np.flatnonzero(collides):
        ax.text(n, 0.01, "collides:\nJ = 0", ha="center", va="bottom", fontsize=7, color="#d62728")
    ax.set_xticks(range(score.shape[0]))
    ax.set_xlabel("candidate")
    ax.set_ylabel("J = alpha S + beta G (as the policy scored)")
    ax.set_ylim(0, 1)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(f"5  selection (eqs. 6-11): candidate {chosen}", fontsize=11, loc="left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_table_iii(res: dict[str, Any], path: Path) -> None:
    """Table III as bars: held-out success of each method of ``res`` with its Wilson 95 % interval,
    per task and, for a method evaluated on every task, the mean over tasks (interval of the pooled
    episodes); a white-filled marker is the GeoDiff paper's figure for the same method and task (its mean
    over the same tasks). A method evaluated on fewer tasks has bars and markers on those only."""
    from benchmarks.harness.paper import TABLE_III

    tasks = list(res["profile"]["tasks"])
    methods = [m for m in MAIN_METHODS if res["results"].get(m)]
    fig, ax = plt.subplots(figsize=(max(8.0, 0.9 * len(tasks) + 4), 3.9))
    _bars(ax, res, tasks, methods, "success_rate", "success_ci95", "held-out success rate (%)")
    width = 0.8 / max(1, len(methods))
    for i, method in enumerate(methods):
        paper_key = res["methods"][method].get("paper_key") or method
        done = [t for t, task in enumerate(tasks) if res["results"][method].get(task, {}).get("heldout")]
        xs = [_bar_x(t, i, len(methods)) for t in done if paper_key in TABLE_III.get(tasks[t], ("", {}))[1]]
        ys = [TABLE_III[tasks[t]][1][paper_key] for t in done if paper_key in TABLE_III.get(tasks[t], ("", {}))[1]]
        overall = res.get("overall", {}).get(method) or {}
        if overall.get("tasks") == len(tasks) and len(xs) == len(tasks):
            x = _bar_x(len(tasks), i, len(methods))
            mean, (lo, hi) = overall["heldout_success_rate"], overall["heldout_pooled_ci95"]
            ax.bar([x], [100 * mean], width=width, color=COLORS.get(method),
                   yerr=[[100 * (mean - lo)], [100 * (hi - mean)]], capsize=2, error_kw={"lw": 0.8})
            xs.append(x)
            ys.append(float(np.mean(ys)))
        # white-filled: a circle inside its own method's bar stays visible
        ax.scatter(xs, ys, marker="o", s=24, facecolors="white", edgecolors=COLORS.get(method), linewidths=1.4,
                   label=f"{res['methods'][method]['label']}, GeoDiff paper" if xs else None, zorder=4)
    ax.set_xticks(range(len(tasks) + 1))
    ax.set_xticklabels([t.removesuffix("-v3") for t in tasks] + [f"mean ({len(tasks)} tasks)"], fontsize=8)
    ax.axvline(len(tasks) - 0.5, color="0.7", lw=0.8)
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, ncol=2, loc="upper left")
    ax.set_title("Table III tasks at CPU scale: held-out success, Wilson 95 % intervals; circles: the paper",
                 fontsize=10)
    _caption(fig, res)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_plots(res: dict[str, Any], items: list, plot_dir: Path) -> list[str]:
    plot_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for name, fn in (("convergence.png", lambda p: plot_convergence(res, p)),
                     ("ablation.png", lambda p: plot_ablation(res, p)),
                     ("quality.png", lambda p: plot_quality(res, p)),
                     ("candidates.png", lambda p: plot_candidates(res, items, p))):
        path = plot_dir / name
        fn(path)
        out.append(str(path))
    return out
