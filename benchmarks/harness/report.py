"""Aggregates the cached evaluations into ``results.json``, ``results.md`` (tables laid out like
the paper's Tables II-IV and Figs. 4-5, with the paper's numbers beside ours) and the plots.

Aggregation: for a (variant, task), the episodes of every training seed are pooled (same
evaluation seeds per training seed), success is the pooled rate with a Wilson 95 % interval, and
the per-seed rates are listed too. "Overall" rows average the per-task rates (the Table II
convention) and give the Wilson interval of all pooled episodes. A convergence point at an
intermediate checkpoint pools the first ``convergence_episodes`` held-out episodes of each seed;
at the final checkpoint it is the same prefix of the final evaluation.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.harness import paper
from benchmarks.harness.jsonio import read_json
from benchmarks.harness.methods import ABLATION_METHODS, MAIN_METHODS, METHODS, PHYSICS_METHODS, REPO_ROOT, Method
from benchmarks.harness.profiles import Profile
from benchmarks.harness.provenance import git_info, machine_info
from benchmarks.harness.suites import SUITES, suite_for_task
from lerobot_geodiff.dataset_meta import write_json_atomic
from lerobot_geodiff.envs.metaworld_pc import OBSTACLE_BODY
from lerobot_geodiff.evaluation import expert_chunk_smoothness, summarize, wilson_interval

PROTOCOL = {
    "success": "lerobot-eval's success (any step reporting is_success before the episode ends), one episode per "
    "layout seed, same seeds for every method and training seed; rate with a Wilson score 95% interval.",
    "heldout": "layout seeds eval_seed .. eval_seed+eval_episodes-1, disjoint from the demos' candidate seed range "
    "(meta/geodiff.json seeds.candidate_seed_range).",
    "demo": "the kept demonstrations' own layout seeds (meta/geodiff.json tasks[task].kept_seeds, sorted, first "
    "demo_episodes).",
    "checkpoint": "final checkpoint for every table; intermediate checkpoints only for the convergence curves.",
    "smoothness": "S(tau) of eq. 8, max(0, 1 - kappa/sigma_s), kappa of eq. 7 on each executed chunk path (observed "
    "end-effector at the decision + after each executed step of the chunk, n_action_steps + 1 points), sigma_s = the "
    "dataset's meta/geodiff.json sigma_s; mean over chunks, then over episodes. The 'expert S' reference applies the "
    "same chunking (8 steps) to the demos' observed end-effector paths.",
    "collision_contact": "headline CR: an episode collides when, at any step, a robot geom (arm, hand, fingers) is in "
    "MuJoCo contact with a geom other than the task's manipulated object(s) (bodies with a joint) and the surface they "
    "rest on at reset (lerobot_geodiff.envs.robot_body.ContactMonitor; a metric, it reads the simulator); share of "
    "colliding episodes with a Wilson 95% interval, for every method.",
    "collision": "model CR (second column): an episode collides when, at any executed step of a chunk, GeoDiff's "
    "collision body (Meta-World: the hand, claws, pads and fingers as boxes in the hand frame, opened by the gripper "
    "channel; Adroit: the palm and five fingertips by forward kinematics of the observed joints, the policy's body; runner.criterion_dict) comes within epsilon (eq. 10, 5 mm) of the point-cloud SDF (1 cm spheres) "
    "of the decision-time cloud with the robot's own points (the env's self-filter) and the perceived or held target "
    "removed -- GeoDiff's own obstacle model (geometry.obstacle_mask), computed by the evaluator for every method; it "
    "sees only what the camera sees. 'colliding chunks' = share of decisions whose executed chunk collides; 'verdicts "
    "agree' = share of episodes where this verdict equals the contact one.",
    "collision_carried_object": "CR % carried object: an episode counts when, at any simulator substep, the "
    "manipulated object, while a robot geom touches it, touches a fixture other than a reset support (block into "
    "shelf) -- its own column, not a robot contact (ContactMonitor.object_hits).",
    "collision_obstacle": "CR % obstacle (profiles with eval_env_kwargs' obstacle, metaworld_pc --env.obstacle): an "
    "episode counts when anything (a robot geom or the manipulated object) touched the added obstacle at any simulator "
    "substep (evaluation's obstacle_contact_collided); 'other robot contact' = a robot contact of the headline "
    "criterion with anything but the obstacle, 'carried object, not the obstacle' likewise for the carried object "
    "(report.obstacle_columns); Wilson 95% intervals; per task and pooled over the tasks.",
    "time_per_decision": "wall ms from the raw observation to the env action (env/policy pre- and postprocessors, "
    "select_action) on steps that sample a new chunk; ms/step averages every step. Machine- and load-dependent.",
    "rollout": "lerobot_geodiff.evaluation.evaluate_checkpoint: lerobot-eval's rollout loop (make_env, make_policy, "
    "make_pre_post_processors, make_env_pre_post_processors, preprocess_observation, select_action) with batch 1 and "
    "set_seed(first seed); reproduces lerobot-eval --seed=S --eval.batch_size=1 episode for episode.",
}


def _pct(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{100 * x:.{digits}f}"


def _ci(ci: list[float] | None) -> str:
    return "" if not ci else f" [{100 * ci[0]:.0f}-{100 * ci[1]:.0f}]"


def _num(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _short_task(task: str) -> str:
    return task.removesuffix("-v3")


EXPERT_REFERENCE_FILE = "meta/expert_smoothness.json"  # a record (benchmarks.harness.records)


def _commits(records) -> str:
    """The commits a set of train / eval records were made at (records before provenance: unknown)."""
    names = sorted({str((r.get("git") or {}).get("commit") or "unknown")[:10] for r in records})
    return ", ".join(names) if names else "-"


def expert_reference(dataset, chunk_steps: int = 8) -> dict[str, Any] | None:
    """S of the demos' observed end-effector paths with the policies' chunking; cached in the
    dataset's ``meta/expert_smoothness.json`` (per chunk_steps and sigma_s), so a report rendered
    from records alone (no frames) still has it. None when neither frames nor cache are there."""
    from lerobot.datasets import LeRobotDataset

    path = dataset.root / EXPERT_REFERENCE_FILE
    key = f"chunk{chunk_steps}-sigma{dataset.sigma_s!r}"
    cache = read_json(path) or {}
    if key in cache:
        return cache[key]
    if not (dataset.root / "data").is_dir():
        return None
    ds = LeRobotDataset(dataset.repo_id, root=dataset.root)
    table = ds.hf_dataset.select_columns(["episode_index", "observation.state"]).with_format("numpy")[:]
    episodes = np.asarray(table["episode_index"]).reshape(-1)
    states = np.asarray(table["observation.state"], dtype=np.float64)[:, :3]
    paths = [states[episodes == e] for e in np.unique(episodes)]
    result = expert_chunk_smoothness(paths, chunk_steps, dataset.sigma_s)
    write_json_atomic(path, {**cache, key: result})
    return result


def candidate_spread(npz_paths: list[Path]) -> dict[str, Any] | None:
    """What best-of-N had to choose from on the recorded decisions (``*-selection.npz``, the first
    held-out episode of a run): per decision the spread of the N candidates' scored end-effector
    paths (positions (D, N, T, 3): the largest distance of a candidate from the candidates' mean,
    over steps), and the decisions whose candidates' collision verdicts differ (selection can
    avoid a predicted collision only there) or all collide. None without a recorded decision."""
    spreads, mixed, all_colliding = [], 0, 0
    for path in npz_paths:
        data = np.load(path)
        if "positions" not in data.files or data["positions"].ndim != 4 or data["positions"].shape[1] < 2:
            continue
        positions = data["positions"]
        spreads += list(np.linalg.norm(positions - positions.mean(axis=1, keepdims=True), axis=-1).max(axis=(1, 2)))
        if "collides" in data.files:
            collides = data["collides"].astype(bool)
            mixed += int((collides.any(axis=1) & ~collides.all(axis=1)).sum())
            all_colliding += int(collides.all(axis=1).sum())
    if not spreads:
        return None
    n = len(spreads)
    return {"decisions": n, "spread_cm_median": float(np.median(spreads) * 100),
            "spread_cm_p90": float(np.percentile(spreads, 90) * 100),
            "mixed_verdicts": mixed / n, "all_colliding": all_colliding / n}


def _touches_obstacle(pair: str) -> bool:
    return OBSTACLE_BODY in pair.split(">")


def _other_than_obstacle(episode: dict[str, Any], collided_key: str, bodies_key: str) -> bool:
    """The episode's contact of ``collided_key`` involved something other than the obstacle (a
    contact without body names cannot be attributed to it, so it counts)."""
    if not episode.get(collided_key):
        return False
    bodies = episode.get(bodies_key) or {}
    return not bodies or any(not _touches_obstacle(pair) for pair in bodies)


def obstacle_columns(episodes: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Success, the obstacle's contact rate and the other contacts of ``episodes`` (held-out, one
    variant, one task or pooled over tasks), each ``{count, n, rate, ci95}`` (Wilson); None when no
    episode was evaluated with an obstacle (``obstacle_contact_collided`` None: records without one)."""
    known = [e for e in episodes if e.get("obstacle_contact_collided") is not None]
    if not known:
        return None

    def share(flags: list[bool]) -> dict[str, Any]:
        k, n = int(sum(flags)), len(flags)
        return {"count": k, "n": n, "rate": k / n if n else None, "ci95": list(wilson_interval(k, n))}

    robot = [e for e in known if e.get("contact_collided") is not None]
    carried = [e for e in known if e.get("object_contact_collided") is not None]
    return {
        "success": share([bool(e["success"]) for e in known]),
        "obstacle": share([bool(e["obstacle_contact_collided"]) for e in known]),
        "robot_other": share([_other_than_obstacle(e, "contact_collided", "contact_bodies") for e in robot]),
        "object_other": share([_other_than_obstacle(e, "object_contact_collided", "object_contact_bodies") for e in carried]),
        "any_contact": share([bool(e.get("contact_collided")) or bool(e.get("object_contact_collided"))
                              or bool(e["obstacle_contact_collided"]) for e in known]),
    }


def build_results(profile: Profile, output: Path, methods: list[Method], datasets: dict, records: dict,
                  items: list, inv) -> dict[str, Any]:
    evals: dict[tuple, dict] = {}
    selection_npz: dict[tuple, list[Path]] = {}
    for item in items:
        data = item.cached()
        if data is not None:
            evals[(item.variant, item.task, item.seed, item.step, item.split)] = data
            npz = item.selection_path
            if item.record_selection and item.final and item.split == "heldout" and npz.is_file():
                selection_npz.setdefault((item.variant, item.task), []).append(npz)

    results: dict[str, dict[str, Any]] = {}
    heldout_by_variant: dict[str, list[dict]] = {}  # held-out episodes on the obstacle tasks, for the pooled row
    for method in methods:
        per_task = {}
        for task in profile.tasks:
            if not profile.runs_on(method.key, task):
                continue
            seeds_present = [s for s in profile.seeds_for(task, method.key) if (method.train_key, task, s) in records]
            if not seeds_present:
                continue
            heldout_eps, demo_eps, per_seed = [], [], []
            conv: dict[int, list] = {}
            for seed in seeds_present:
                run, record = records[(method.train_key, task, seed)]
                steps = record["checkpoints"]
                final = steps[-1]
                h = evals.get((method.key, task, seed, final, "heldout"))
                d = evals.get((method.key, task, seed, final, "demo"))
                if h:
                    heldout_eps += h["episodes"]
                    conv.setdefault(final, []).extend(h["episodes"][: profile.convergence_episodes])
                if d:
                    demo_eps += d["episodes"]
                for step in steps[:-1]:
                    c = evals.get((method.key, task, seed, step, "heldout"))
                    if c:
                        conv.setdefault(step, []).extend(c["episodes"])
                per_seed.append({
                    "seed": seed,
                    "heldout_success_rate": h["summary"]["success_rate"] if h else None,
                    "demo_success_rate": d["summary"]["success_rate"] if d else None,
                    "train_steps": record["steps"],
                    "train_wall_s": record.get("wall_s"),
                    "train_cpu_s": record.get("cpu_s"),
                    "eval_wall_s": sum(e.get("job_wall_s", 0) for e in (h, d) if e),
                    "eval_cpu_s": sum(e.get("job_cpu_s", 0) for e in (h, d) if e),
                })
            frames = datasets[task].num_frames
            convergence = []
            for step in sorted(conv):
                s = summarize(conv[step])
                convergence.append({"step": step, "epochs": step * profile.batch_size / frames,
                                    "n_episodes": s["n_episodes"], "success_rate": s["success_rate"],
                                    "success_ci95": s["success_ci95"]})
            per_task[task] = {
                "heldout": summarize(heldout_eps) if heldout_eps else None,
                "demo": summarize(demo_eps) if demo_eps else None,
                "per_seed": per_seed,
                "convergence": convergence,
                "candidates": candidate_spread(selection_npz.get((method.key, task), [])),
            }
            if task in profile.obstacles:  # Table IV v2's columns (issue 45)
                per_task[task]["obstacle"] = obstacle_columns(heldout_eps)
                heldout_by_variant.setdefault(method.key, []).extend(heldout_eps)
        results[method.key] = per_task

    def overall_of(method_key: str, tasks: list[str]) -> dict[str, Any] | None:
        rows = [results[method_key][t] for t in tasks if t in results[method_key] and results[method_key][t]["heldout"]]
        if not rows:
            return None

        def mean_of(split, key):
            vals = [r[split][key] for r in rows if r.get(split) and r[split].get(key) is not None]
            return float(np.mean(vals)) if vals else None

        wins = sum(r["heldout"]["successes"] for r in rows)
        n = sum(r["heldout"]["n_episodes"] for r in rows)
        dwins = sum(r["demo"]["successes"] for r in rows if r["demo"])
        dn = sum(r["demo"]["n_episodes"] for r in rows if r["demo"])
        return {
            "tasks": len(rows),
            "heldout_success_rate": mean_of("heldout", "success_rate"),
            "heldout_pooled_ci95": list(wilson_interval(wins, n)),
            "demo_success_rate": mean_of("demo", "success_rate"),
            "demo_pooled_ci95": list(wilson_interval(dwins, dn)),
            "smoothness": mean_of("heldout", "smoothness"),
            "collision_rate": mean_of("heldout", "collision_rate"),
            "contact_collision_rate": mean_of("heldout", "contact_collision_rate"),
            "decision_ms_mean": mean_of("heldout", "decision_ms_mean"),
            "step_ms_mean": mean_of("heldout", "step_ms_mean"),
        }

    # Per benchmark suite (the paper's Table II columns), and over every task with results.
    suite_tasks: dict[str, list[str]] = {}
    for task in profile.tasks:
        if any(results[m.key].get(task, {}).get("heldout") for m in methods):
            suite_tasks.setdefault(suite_for_task(task).name, []).append(task)
    overall = {m.key: o for m in methods if (o := overall_of(m.key, list(profile.tasks)))}
    overall_by_suite = {
        suite: {m.key: o for m in methods if (o := overall_of(m.key, tasks))} for suite, tasks in suite_tasks.items()
    }

    runs = []
    for (key, task, seed), (run, record) in sorted(records.items()):
        final = run.checkpoint(record["steps"])
        runs.append({
            "method": key, "task": task, "seed": seed, "run_dir": str(run.run_dir), "train": record,
            "policy_config": read_json(final / "config.json"),
            "train_config": read_json(final / "train_config.json"),
        })

    evaluations = []
    for (variant, task, seed, step, split), data in sorted(evals.items()):
        evaluations.append({
            "variant": variant, "task": task, "seed": seed, "step": step, "split": split,
            "seeds": data["item"]["seeds"], "summary": data["summary"], "episodes": data["episodes"],
            "policy_overrides": data.get("policy_overrides"), "env": data["item"]["env_kwargs"],
            "criterion": data.get("criterion"), "sigma_s": data.get("sigma_s"),
            "wall_s": data.get("job_wall_s"), "cpu_s": data.get("job_cpu_s"), "load_avg": data.get("load_avg"),
            "git": data.get("git"),
        })

    # What the profile plans and what is here (a profile run in parts reports what it has so far).
    planned, missing = 0, []
    for method in methods:
        for task in profile.tasks:
            if not profile.runs_on(method.key, task):
                continue
            for seed in profile.seeds_for(task, method.key):
                planned += 1
                entry = records.get((method.train_key, task, seed))
                if entry is None:
                    missing.append({"method": method.key, "task": task, "seed": seed,
                                    "missing": "dataset" if task not in datasets else "training"})
                elif not evals.get((method.key, task, seed, entry[1]["checkpoints"][-1], "heldout")):
                    missing.append({"method": method.key, "task": task, "seed": seed, "missing": "evaluation"})
    coverage = {"planned": planned, "present": planned - len(missing), "missing": missing}

    datasets_out = {}
    for task, dataset in datasets.items():
        datasets_out[task] = {**dataset.summary(), "expert_chunk_smoothness": expert_reference(dataset)}

    eval_cpu = sum(e["cpu_s"] or 0 for e in evaluations)
    eval_wall = sum(e["wall_s"] or 0 for e in evaluations)
    train_cpu = sum((r["train"].get("cpu_s") or 0) for r in runs)
    train_wall = sum((r["train"].get("wall_s") or 0) for r in runs)
    return {
        "format_version": 1,
        "generated": _dt.datetime.now().isoformat(timespec="seconds"),
        "profile": profile.to_dict(),
        "label": profile.label,
        "machine": machine_info(),
        "git": git_info(),
        "protocol": PROTOCOL,
        "methods": {m.key: {"label": m.label, "config_file": str(m.config_path.relative_to(REPO_ROOT)),
                            "config": m.config(), "trained_as": m.trained_as, "eval_overrides": m.eval_overrides,
                            "needs_pixels": m.needs_pixels, "paper_key": m.paper_key} for m in methods},
        "datasets": datasets_out,
        "results": results,
        "coverage": coverage,
        "overall": overall,
        "overall_by_suite": overall_by_suite,
        "suite_tasks": suite_tasks,
        # Table IV v2 (profiles with an obstacle): each variant over every obstacle task's episodes.
        "obstacle_pooled": {key: columns for key, eps in heldout_by_variant.items() if (columns := obstacle_columns(eps))},
        "paper": {"table_ii": paper.TABLE_II, "table_iii": paper.TABLE_III, "table_iv": paper.TABLE_IV,
                  "figures": paper.FIGURE_NOTES},
        "runs": runs,
        "evaluations": evaluations,
        "cost": {
            "this_invocation": inv.cost,
            "all_runs": {"train_wall_s": train_wall, "train_cpu_s": train_cpu,
                         "eval_job_wall_s": eval_wall, "eval_job_cpu_s": eval_cpu},
        },
    }


# ---------------------------------------------------------------------------------------------
# Markdown


def _cell(results, method, task, split="heldout", with_ci=True) -> str:
    r = results.get(method, {}).get(task, {}).get(split)
    if not r:
        return "-"
    return _pct(r["success_rate"], 0) + (_ci(r["success_ci95"]) if with_ci else "")


def _table_iii_comparison(res: dict[str, Any], tasks: list[str], label: dict[str, str]) -> list[str]:
    """GeoDiff vs DP3-style per task with both papers' figures, the mean over tasks, and the tasks
    where GeoDiff loses (its held-out SR below DP3-style's; "clearly" when the intervals are apart)."""
    results = res["results"]
    if not ({"geodiff", "dp3"} <= set(results)) or not any(t in paper.DP3_PAPER_TABLE_XVIII for t in tasks):
        return []
    both = [t for t in tasks if (results["geodiff"].get(t) or {}).get("heldout") and (results["dp3"].get(t) or {}).get("heldout")]
    if not both:
        return []
    lines = [
        "## GeoDiff vs DP3: ours beside both papers", "",
        "Ours: held-out success % [Wilson 95 %], pooled over training seeds (n episodes). GeoDiff paper: its "
        "Table III. DP3 paper: Ze et al. 2024, Table XVIII, 10 demos, mean +- std over 3 seeds of each seed's 5 best "
        "evaluations (optimistic; ours is the final checkpoint).", "",
        "| Task | seeds | GeoDiff (ours) | DP3-style (ours) | GeoDiff paper | DP3 in GeoDiff paper | DP3 paper (own) | "
        "DP (ours) | DP in GeoDiff paper | DP in DP3 paper |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    losses, clear_losses = [], []
    for t in both:
        g, d = results["geodiff"][t]["heldout"], results["dp3"][t]["heldout"]
        p3 = paper.TABLE_III.get(t, ("", {}))[1]
        own = paper.DP3_PAPER_TABLE_XVIII.get(t, {})
        seeds = sorted({s["seed"] for s in results["geodiff"][t]["per_seed"]})
        dp_cell = _cell(results, "dp", t) if "dp" in results and t in results["dp"] else "-"
        fmt_own = lambda key: f"{own[key][0]} +- {own[key][1]}" if key in own else "-"  # noqa: E731
        lines.append(
            f"| {_short_task(t)} | {','.join(map(str, seeds))} | {_cell(results, 'geodiff', t)} ({g['n_episodes']}) | "
            f"{_cell(results, 'dp3', t)} ({d['n_episodes']}) | {p3.get('geodiff', '-')} | {p3.get('dp3', '-')} | "
            f"{fmt_own('dp3')} | {dp_cell} | {p3.get('dp', '-')} | {fmt_own('dp')} |"
        )
        if g["success_rate"] < d["success_rate"]:
            losses.append(t)
            if g["success_ci95"][1] < d["success_ci95"][0]:
                clear_losses.append(t)
    for key in ("geodiff", "dp3"):
        rows = [results[key][t]["heldout"] for t in both]
        wins, n = sum(r["successes"] for r in rows), sum(r["n_episodes"] for r in rows)
        mean = float(np.mean([r["success_rate"] for r in rows]))
        lines.append("")
        lines.append(f"Mean over the {len(both)} tasks, {label[key]}: {_pct(mean)} (pooled episodes "
                     f"{wins}/{n}{_ci(list(wilson_interval(wins, n)))})")
    paper_g = [paper.TABLE_III[t][1]["geodiff"] for t in both if t in paper.TABLE_III]
    paper_d = [paper.TABLE_III[t][1]["dp3"] for t in both if t in paper.TABLE_III]
    own_d = [paper.DP3_PAPER_TABLE_XVIII[t]["dp3"][0] for t in both if t in paper.DP3_PAPER_TABLE_XVIII]
    lines += ["", f"Papers over the same tasks: GeoDiff paper {np.mean(paper_g):.1f} (its DP3 {np.mean(paper_d):.1f}); "
              f"DP3 paper {np.mean(own_d):.1f}.", ""]
    lines.append("GeoDiff loses (held-out SR below DP3-style's) on: "
                 + (", ".join(_short_task(t) for t in losses) if losses else "none")
                 + "; with the intervals apart on: " + (", ".join(_short_task(t) for t in clear_losses) if clear_losses else "none")
                 + ".")
    lines.append("")
    return lines


def _table_ii(res: dict[str, Any], tasks: list[str], label: dict[str, str]) -> list[str]:
    """Table II layout: per suite, each method's mean over the suite's tasks it has results on; a method with
    results on fewer of them (a profile's ``method_tasks``) says on how many, so its mean is not read as the
    suite's."""
    by_suite = res.get("overall_by_suite") or {"metaworld": res["overall"]}  # older results.json: no suites
    suite_tasks = res.get("suite_tasks") or {"metaworld": tasks}
    suites = [s for s in by_suite if by_suite[s]]
    head = "| Method | " + " | ".join(
        f"{SUITES[s].label} held-out SR | {SUITES[s].label} demo-layout SR | paper: {paper.TABLE_II_COLUMN[s]}"
        for s in suites) + " |"
    lines = ["## Overall success rate (Table II layout)", "", head, "|---" * (1 + 3 * len(suites)) + "|"]
    for m in MAIN_METHODS:
        if not any(m in by_suite[s] for s in suites):
            continue
        cells = []
        for s in suites:
            o = by_suite[s].get(m)
            n_tasks = len(suite_tasks[s])
            fewer = f" ({o['tasks']} of {n_tasks} tasks)" if o and o.get("tasks", n_tasks) < n_tasks else ""
            cells += [f"{_pct(o['heldout_success_rate'])}{_ci(o['heldout_pooled_ci95'])}{fewer}" if o else "-",
                      f"{_pct(o['demo_success_rate'])}{_ci(o['demo_pooled_ci95'])}" if o else "-",
                      str(paper.TABLE_II[m][paper.TABLE_II_COLUMN[s]])]
        lines.append(f"| {label[m]} | " + " | ".join(cells) + " |")
    notes = [f"{SUITES[s].label}: mean over {len(suite_tasks[s])} task(s) "
             f"({', '.join(_short_task(t) for t in suite_tasks[s])})" for s in suites]
    return lines + ["", "Ours: " + "; ".join(notes) + ". The paper averages all 50 Meta-World tasks and the 3 Adroit "
                    "tasks.", ""]


def _share(col: dict[str, Any] | None) -> str:
    """``{count, n, rate, ci95}`` -> "40 [22-61]"."""
    return "-" if not col or col.get("rate") is None else f"{_pct(col['rate'], 0)}{_ci(col['ci95'])}"


def _obstacle_table(res: dict[str, Any], tasks: list[str], obstacles: dict[str, str], present: list[str],
                    label: dict[str, str]) -> list[str]:
    """Table IV v2 (issue 45): per task with its obstacle and pooled over those tasks, each variant's
    success, obstacle contacts and other contacts with Wilson intervals, beside the model's verdict and
    the candidates' spread."""
    results = res["results"]
    lines = ["## On layouts with an obstacle no demo had (Table IV v2 layout)", "",
             "Evaluated with " + ", ".join(f"{_short_task(t)}: `--env.obstacle={k}`" for t, k in obstacles.items())
             + " (held-out layouts only; no demo went around it; the distractor-trained variants' demos had a "
             "ghost box, never touched, in half their clouds).", "",
             "| Task | Variant | n | held-out SR | CR % obstacle | CR % other robot contact | CR % carried object, not the obstacle "
             "| CR % model | candidate spread cm (median / p90) | decisions with mixed verdicts % | ms/decision |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in [t for t in tasks if t in obstacles]:
        first = True
        for m in present:
            row = results.get(m, {}).get(t) or {}
            h, o = row.get("heldout"), row.get("obstacle")
            if not h or not o:
                continue
            cand = row.get("candidates") or {}
            spread = (f"{_num(cand.get('spread_cm_median'))} / {_num(cand.get('spread_cm_p90'))}"
                      if cand.get("spread_cm_median") is not None else "-")
            lines.append(
                f"| {f'{_short_task(t)} ({obstacles[t]})' if first else ''} | {label[m]} | {o['success']['n']} | "
                f"{_share(o['success'])} | {_share(o['obstacle'])} | {_share(o['robot_other'])} | {_share(o['object_other'])} | "
                f"{_pct(h.get('collision_rate'), 0)} | {spread} | {_pct(cand.get('mixed_verdicts'), 0)} | "
                f"{_num(h.get('decision_ms_mean'), 0)} |")
            first = False
    pooled = res.get("obstacle_pooled") or {}
    first = True
    for m in present:
        o = pooled.get(m)
        if not o:
            continue
        lines.append(f"| {'all, pooled' if first else ''} | {label[m]} | {o['success']['n']} | {_share(o['success'])} | "
                     f"{_share(o['obstacle'])} | {_share(o['robot_other'])} | {_share(o['object_other'])} | | | | |")
        first = False
    lines += ["", "CR % obstacle = episodes where anything touched the added obstacle; other robot contact = a robot "
              "contact of the headline criterion with anything else (the shelf, the table's fixtures); carried object, "
              "not the obstacle = the object in the gripper against another fixture. Wilson 95 % intervals in brackets; "
              "'all, pooled' pools every obstacle task's episodes. Candidate spread = median (p90) over the first "
              "held-out episode's decisions of the N candidates' largest distance from their mean path ('-': one "
              "candidate, no selection).", ""]
    touched: dict[str, dict[str, int]] = {}
    for m in present:
        for t in obstacles:
            h = results.get(m, {}).get(t, {}).get("heldout") or {}
            for name, count in (h.get("obstacle_contact_bodies") or {}).items():
                touched.setdefault(t, {}).setdefault(name, 0)
                touched[t][name] += count
    if touched:
        lines += ["What touched the obstacle (body > obstacle: contact steps, all variants pooled):", ""]
        for t, counts in touched.items():
            top = sorted(counts.items(), key=lambda kv: -kv[1])[:6]
            lines.append(f"- {_short_task(t)}: " + ", ".join(f"{k} ({v})" for k, v in top))
        lines.append("")
    return lines


def render_markdown(res: dict[str, Any]) -> str:
    prof = res["profile"]
    results = res["results"]
    tasks = [t for t in prof["tasks"] if any(t in results.get(m, {}) for m in results)]
    present = [m for m in res["methods"]]
    label = {k: v["label"] for k, v in res["methods"].items()}
    mach = res["machine"]
    lines = [
        f"# GeoDiff benchmark: profile `{prof['name']}`",
        "",
        f"> {res['label']}",
        "",
        f"Generated {res['generated']} on {mach.get('cpu_model', mach['processor'])} ({mach['cpu_count']} cores"
        + (f", {mach['cuda']}" if mach.get("cuda") else "") + f"), torch {mach['torch']}, lerobot {mach.get('lerobot')}, "
        f"report at commit {str(res['git'].get('commit'))[:10]}; runs trained at {_commits(r['train'] for r in res['runs'])}, "
        f"evaluated at {_commits(res['evaluations'])}. Success rates in %, Wilson 95% interval in brackets; "
        f"held-out layouts = seeds {prof['eval_seed']}..{prof['eval_seed'] + prof['eval_episodes'] - 1} "
        f"({prof['eval_episodes']} per training seed), demo layouts = the demos' own seeds "
        f"({prof['demo_episodes']} per training seed); training seeds {list(prof['train_seeds'])}; final checkpoint; "
        f"episodes of at most {prof['episode_length']} steps. Metric definitions: `results.json` -> `protocol`.",
        "",
    ]
    coverage = res.get("coverage")
    if coverage and coverage["missing"]:
        by_method: dict[str, list[str]] = {}
        for m in coverage["missing"]:
            by_method.setdefault(m["method"], []).append(f"{_short_task(m['task'])} seed {m['seed']} ({m['missing']})")
        lines += [f"**Partial: {coverage['present']} of the profile's {coverage['planned']} (method, task, training seed) "
                  "held-out evaluations are here**; every mean below is over what is here. Not yet run: "
                  + "; ".join(f"{label.get(k, k)}: {', '.join(v)}" for k, v in by_method.items()) + ".", ""]

    lines += _table_ii(res, tasks, label)

    # Table III
    main = [m for m in MAIN_METHODS if m in results]
    head = "| Category | Task | " + " | ".join(f"{label[m]} held-out | {label[m]} demo | {label[m]} paper" for m in main) + " |"
    lines += ["## Per-task success rate (Table III layout)", "", head, "|" + "---|" * (2 + 3 * len(main))]
    for t in tasks:
        cells = []
        for m in main:
            p = paper.TABLE_III.get(t, ("", {}))[1].get(m)
            cells += [_cell(results, m, t), _cell(results, m, t, "demo", with_ci=False), "-" if p is None else str(p)]
        lines.append(f"| {paper.table_iii_category(t)} | {_short_task(t)} | " + " | ".join(cells) + " |")
    lines.append("")
    lines += _table_iii_comparison(res, tasks, label)

    # Table IV v2: on layouts with an obstacle no demo had (its own layout, every variant)
    obstacles = {t: kw["obstacle"] for t, kw in (prof.get("eval_env_kwargs") or {}).items() if kw.get("obstacle")}
    if obstacles:
        lines += _obstacle_table(res, tasks, obstacles, present, label)

    # Table IV
    physics = [m for m in PHYSICS_METHODS if m in results]
    if len(physics) > 1 and not obstacles:
        lines += ["## The physics half: selection, loss and guidance on and off (Table IV layout)", "",
                  "| Task | Method | held-out SR | S | CR % contact | CR % model | verdicts agree % | CR % carried object "
                  "| candidate spread cm | decisions with mixed verdicts % | ms/decision | paper S (w/o / ours) "
                  "| paper CR % (w/o / ours) | expert-demo S |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for t in tasks:
            p = paper.TABLE_IV.get(t)
            ps = f"{p['S'][0]} / {p['S'][1]}" if p else "-"
            pc = f"{p['CR'][0]} / {p['CR'][1]}" if p else "-"
            expert = (res["datasets"].get(t, {}).get("expert_chunk_smoothness") or {}).get("smoothness")
            for i, m in enumerate(physics):
                h = results.get(m, {}).get(t, {}).get("heldout")
                if not h:
                    continue
                first = i == 0
                cand = results.get(m, {}).get(t, {}).get("candidates") or {}
                lines.append(
                    f"| {_short_task(t) if first else ''} | {label[m]} | {_cell(results, m, t)} | {_num(h['smoothness'])} | "
                    f"{_pct(h.get('contact_collision_rate'), 0)}{_ci(h.get('contact_collision_ci95')) if h.get('contact_collision_rate') is not None else ''} | "
                    f"{_pct(h['collision_rate'], 0)}{_ci(h['collision_ci95'])} | {_pct(h.get('verdict_agreement'), 0)} | "
                    f"{_pct(h.get('object_contact_collision_rate'), 0)} | {_num(cand.get('spread_cm_median'))} | "
                    f"{_pct(cand.get('mixed_verdicts'), 0)} | {_num(h['decision_ms_mean'], 0)} | "
                    f"{ps if first else ''} | {pc if first else ''} | {_num(expert) if first else ''} |")
        lines += ["", "w/o physics selection = GeoDiff's checkpoint with use_physics_selection=false (N = 1); "
                  "w/o physics loss = trained with use_physics_loss=false, selection on; + guidance = GeoDiff's checkpoint "
                  "with guidance_scale > 0. Paper 'w/o' is without physics-aware evaluation. Verdicts agree = episodes whose "
                  "model-based verdict (eq. 10 on the cloud) equals the contact one; CR % carried object = episodes where the "
                  "object in the gripper touched a fixture (not a robot contact; '-' in records made before the column). "
                  "Candidate spread = median over the recorded episode's decisions of the N candidates' largest distance "
                  "from their mean path; mixed verdicts = its decisions where some candidates collide and some do not, the "
                  "only ones where best-of-N can avoid a predicted collision ('-': one candidate).", ""]
        for key, title in (("contact_bodies", "What the robot hit (robot body > other body"),
                           ("object_contact_bodies", "What the carried object hit (object > fixture")):
            bodies = {}
            for m in physics:
                for t in tasks:
                    h = results.get(m, {}).get(t, {}).get("heldout") or {}
                    for name, count in (h.get(key) or {}).items():
                        bodies.setdefault(t, {}).setdefault(name, 0)
                        bodies[t][name] += count
            if bodies:
                lines += [f"{title}: colliding steps, all variants pooled):", ""]
                for t, counts in bodies.items():
                    top = sorted(counts.items(), key=lambda kv: -kv[1])[:6]
                    lines.append(f"- {_short_task(t)}: " + ", ".join(f"{k} ({v})" for k, v in top))
                lines.append("")

    # Fig. 5
    abl = [m for m in ABLATION_METHODS if m in results]
    if abl:
        lines += ["## Ablations, held-out success rate (Fig. 5)", "",
                  "| Task | " + " | ".join(label[m] for m in abl) + " |", "|---" * (len(abl) + 1) + "|"]
        for t in tasks:
            lines.append(f"| {_short_task(t)} | " + " | ".join(_cell(results, m, t) for m in abl) + " |")
        lines.append("")

    # All metrics
    lines += ["## Every method: success, smoothness, collisions, time per decision", "",
              "| Method | Task | held-out SR | demo SR | S | CR % contact | CR % model | colliding chunks % "
              "| decisions resampled / all colliding % | ms/decision (mean / median) | ms/step | steps/episode |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in present:
        for t in tasks:
            h = results.get(m, {}).get(t, {}).get("heldout")
            if not h:
                continue
            lines.append(
                f"| {label[m]} | {_short_task(t)} | {_cell(results, m, t)} | {_cell(results, m, t, 'demo', False)} | "
                f"{_num(h['smoothness'])} | {_pct(h.get('contact_collision_rate'), 0)} | {_pct(h['collision_rate'], 0)} | "
                f"{_pct(h['colliding_chunk_share'])} | "
                f"{_pct(h.get('resampled_share'), 0)} / {_pct(h.get('fallback_share'), 0)} | "
                f"{_num(h['decision_ms_mean'], 0)} / {_num(h['decision_ms_median'], 0)} | {_num(h['step_ms_mean'], 0)} | "
                f"{_num(h['mean_steps'], 0)} |")
    lines.append("")

    # Fig. 4
    lines += ["## Convergence: held-out success rate at checkpoints (Fig. 4)", "",
              "| Method | Task | " + "step (epochs): SR % [CI] ... |", "|---|---|---|"]
    for m in present:
        for t in tasks:
            conv = results.get(m, {}).get(t, {}).get("convergence") or []
            if conv:
                pts = ", ".join(f"{c['step']} ({c['epochs']:.0f}): {_pct(c['success_rate'], 0)}{_ci(c['success_ci95'])}"
                                for c in conv)
                lines.append(f"| {label[m]} | {_short_task(t)} | {pts} |")
    lines += ["", f"Paper (Fig. 4): {paper.FIGURE_NOTES['fig4']}", ""]

    # Training cost
    lines += ["## Training runs", "", "| Method | Task | seed | steps | epochs | wall s | CPU s | runs in parallel x threads |",
              "|---|---|---|---|---|---|---|---|"]
    for r in res["runs"]:
        frames = res["datasets"].get(r["task"], {}).get("frames") or 1
        tr = r["train"]
        # Records from before train_jobs existed: one run at a time, torch's default threads.
        parallel = f"{tr.get('train_jobs', 1)} x {tr.get('threads') or 'default'}"
        lines.append(f"| {label.get(r['method'], r['method'])} | {_short_task(r['task'])} | {r['seed']} | {tr['steps']} | "
                     f"{tr['steps'] * prof['batch_size'] / frames:.0f} | {_num(tr.get('wall_s'), 0)} | {_num(tr.get('cpu_s'), 0)} | "
                     f"{parallel} |")
    cost = res["cost"]["all_runs"]
    lines += ["", f"All cached runs: training {cost['train_wall_s'] / 60:.1f} min wall ({cost['train_cpu_s'] / 60:.1f} CPU-min), "
              f"evaluation jobs {cost['eval_job_wall_s'] / 60:.1f} min wall ({cost['eval_job_cpu_s'] / 60:.1f} CPU-min; "
              f"jobs run {prof['eval_jobs']} in parallel).", ""]
    lines += ["## Datasets", "", "| Task | demos | frames | sigma_s (m) | kept seeds | expert success |",
              "|---|---|---|---|---|---|"]
    for t, d in res["datasets"].items():
        lines.append(f"| {_short_task(t)} | {d['episodes']} | {d['frames']} | {d['sigma_s']:.2e} | {d['kept_seeds']} | "
                     f"{_pct(d.get('expert_success_rate'), 0)} |")
    lines.append("")
    return "\n".join(lines)


def write_report(profile, output: Path, methods, datasets, records, items, inv, log: Callable[[str], None]) -> list[str]:
    from benchmarks.harness import plots

    res = build_results(profile, output, methods, datasets, records, items, inv)
    files = []
    json_path = output / "results.json"
    json_path.write_text(json.dumps(res, indent=1, default=str))
    files.append(str(json_path))
    md_path = output / "results.md"
    md_path.write_text(render_markdown(res))
    files.append(str(md_path))
    files += plots.make_plots(res, items, output / "plots")
    log(f"[report] wrote {', '.join(Path(f).name for f in files)} in {output}")
    return files


__all__ = ["build_results", "render_markdown", "write_report", "METHODS"]
