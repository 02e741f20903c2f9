"""PNG plots of a benchmark: convergence curves (Fig. 4), ablation bars (Fig. 5), smoothness and
collision bars (Table IV) and one GeoDiff decision's N candidates over the point cloud.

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


def _bars(ax, res, tasks, methods, value, ci=None, ylabel="", scale=100.0):
    width = 0.8 / max(1, len(methods))
    for i, method in enumerate(methods):
        xs, ys, errs = [], [], [[], []]
        for j, task in enumerate(tasks):
            r = res["results"].get(method, {}).get(task, {}).get("heldout")
            if not r or r.get(value) is None:
                continue
            xs.append(j + (i - (len(methods) - 1) / 2) * width)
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
            expert = res["datasets"].get(task, {}).get("expert_chunk_smoothness", {}).get("smoothness")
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


def plot_candidates(res: dict[str, Any], items: list, path: Path) -> None:
    from lerobot_geodiff.evaluation import CollisionCriterion
    from lerobot_geodiff.geometry import GeometryParams

    source = None
    for item in items:
        npz = item.out.with_name(item.out.stem + "-selection.npz")
        if item.record_selection and npz.is_file():
            source = (item, npz)
            break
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
    cloud, ee = data["cloud"][k], data["ee"][k]
    kwargs = dict(item.criterion)
    kwargs["geometry_params"] = GeometryParams(**kwargs["geometry_params"])
    robot_mask = data["robot_mask"][k] if "robot_mask" in data else None
    # The evaluator's obstacle model at that decision (records written before the opening was kept: None).
    opening = float(data["gripper_opening"][k]) if "gripper_opening" in data else None
    field = CollisionCriterion(**kwargs).obstacle_field(cloud, ee, robot_mask, opening)
    obstacle = field["obstacle_mask"]
    robot = (robot_mask > 0.5) if robot_mask is not None else np.zeros_like(obstacle)
    other = ~obstacle & ~robot
    candidates, chosen = data["positions"][k], int(data["chosen"][k])
    collides, score = data["collides"][k], data["score"][k]
    executed = data["executed"][k]
    executed = executed[np.isfinite(executed).all(-1)]
    for ax, (i, j, names) in zip(axes, [(0, 1, ("x (m)", "y (m)")), (1, 2, ("y (m)", "z (m)"))], strict=True):
        ax.scatter(cloud[obstacle, i], cloud[obstacle, j], s=4, c="0.55", label="obstacle points")
        ax.scatter(cloud[robot, i], cloud[robot, j], s=4, c="#9ecae1", label="robot points (removed)")
        ax.scatter(cloud[other, i], cloud[other, j], s=6, c="#fdae6b", label="target (removed)")
        if field["target_valid"]:
            ax.scatter([field["target"][i]], [field["target"][j]], marker="*", s=160, c="red", label="c_target")
        labelled = set()
        for n in range(candidates.shape[0]):
            if n == chosen:
                continue
            path_n = np.concatenate([ee[None], candidates[n]])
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
    axes[1].legend(fontsize=7, loc="best")
    n = candidates.shape[0]
    fig.suptitle(
        f"GeoDiff, {item.task.removesuffix('-v3')} (training seed {item.seed}, layout seed {item.seeds[0]}), decision at "
        f"step {int(data['step'][k])}: N={n} candidates, J = {np.array2string(score, precision=2)}, "
        f"{int(collides.sum())} colliding; top (x-y) and side (y-z) views", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(path, dpi=120)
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
