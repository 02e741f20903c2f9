"""Benchmark harness (benchmarks/run_benchmark.py) and the rollout metrics (lerobot_geodiff.evaluation).

The end-to-end test runs the real CLI on the ``tiny`` profile (Meta-World pick-place, 2 demos,
GeoDiff + LeRobot's image ``diffusion`` trained for 2 steps with lerobot-train, plus GeoDiff's
inference-time w/o-selection ablation, 1 episode of 20 steps per evaluation), checks every output
file, then reruns it and checks that nothing is retrained or re-evaluated. It also checks that the
harness's rollout reproduces lerobot-eval's rollout (``lerobot.scripts.lerobot_eval.eval_policy``)
episode for episode.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_geodiff import evaluation
from lerobot_geodiff.evaluation import CollisionCriterion, chunk_smoothness, summarize, wilson_interval

REPO_ROOT = Path(__file__).resolve().parents[1]
CLI = REPO_ROOT / "benchmarks" / "run_benchmark.py"
OUTPUT_FILES = ("results.json", "results.md", "plots/convergence.png", "plots/ablation.png", "plots/quality.png",
                "plots/candidates.png")

sys.path.insert(0, str(REPO_ROOT))


# ---------------------------------------------------------------------------------------------
# metrics (fast)


def test_wilson_interval_known_values():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 50)
    assert lo == 0.0 and hi == pytest.approx(0.0713, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_chunk_smoothness_eq_7_8():
    straight = np.linspace([0, 0, 0], [0.08, 0, 0], 9)
    s, k = chunk_smoothness(straight, sigma_s=1e-3)
    assert k == pytest.approx(0.0, abs=1e-12) and s == pytest.approx(1.0)
    zigzag = straight.copy()
    zigzag[1::2, 1] = 0.001  # second differences of norm 0.002 at every interior point
    s, k = chunk_smoothness(zigzag, sigma_s=0.004)
    # S = max(0, 1 - kappa / (2 sigma_s)) (physics.SMOOTHNESS_SCALE: a median expert chunk scores 0.5)
    assert k == pytest.approx(0.002) and s == pytest.approx(0.75)
    assert chunk_smoothness(straight[:2], 1e-3) is None


def test_collision_criterion_uses_obstacles_not_the_gripper():
    rng = np.random.default_rng(0)
    # A wall at x = 0.3 (a plate of points) and the end-effector at the origin, far from it.
    wall = np.c_[np.full(200, 0.3), rng.uniform(0.5, 0.8, 200), rng.uniform(0.0, 0.3, 200)]
    # The target: a small object elsewhere (with no compact object, the wall's nearest part would
    # be the target, geometry's fixture-part rule, and not an obstacle).
    wall = np.concatenate([wall, np.array([-0.2, 0.65, 0.02]) + rng.normal(scale=0.005, size=(10, 3))])
    ee = np.array([0.0, 0.65, 0.15])
    criterion = CollisionCriterion()
    towards = np.linspace(ee, [0.3, 0.65, 0.15], 9)[1:]
    away = np.linspace(ee, [-0.08, 0.65, 0.15], 9)[1:]
    hit, clearance_hit = criterion.check(wall, ee, towards)
    miss, clearance_miss = criterion.check(wall, ee, away)
    assert hit and clearance_hit < criterion.margin
    assert not miss and clearance_miss > 0.25  # the gripper's boxes reach ~0.1 m beyond the hand body
    # Points around the end-effector are the gripper, never obstacles.
    gripper = ee + rng.normal(scale=0.01, size=(30, 3))
    assert not criterion.check(gripper, ee, np.linspace(ee, ee + [0.02, 0, 0], 4))[0]


def test_adroit_criterion_checks_the_policys_fingertips_by_forward_kinematics():
    """Adroit's model-based rate checks the policy's body (palm and five fingertips by FK of the
    observed joints), not the palm point alone: a wall through the thumb tip, 7 cm from the palm."""
    from lerobot_geodiff.adroit_kinematics import COLLISION_SITES, AdroitForwardKinematics
    from lerobot_geodiff.data.adroit_dataset import adroit_geometry_params

    kinematics = AdroitForwardKinematics("door", sites=COLLISION_SITES)
    joints = kinematics.joint_targets(torch.zeros(kinematics.action_dim, dtype=torch.float64)).numpy()
    sites = kinematics.mujoco_site_positions(joints, normalized=False)  # (6, 3): palm, then fingertips
    palm, thumb = sites[0], sites[-1]
    normal = (thumb - palm) / np.linalg.norm(thumb - palm)
    across = np.cross(normal, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    up = np.cross(normal, across)
    grid = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 41), np.linspace(-0.2, 0.2, 41)), -1).reshape(-1, 2)
    target = palm + [0.2, 0.0, 0.0] + np.random.default_rng(0).normal(scale=0.005, size=(10, 3))  # elsewhere

    def cloud(offset):
        wall = thumb + offset * normal + grid[:, :1] * across + grid[:, 1:] * up  # 40 x 40 cm, 1 cm grid
        return np.concatenate([wall, target])

    params = adroit_geometry_params("table")
    fingers = CollisionCriterion(geometry_params=params, grasp_offset=(0.0, 0.0, 0.0), collision_body="fk_sites",
                                 kinematics_task="door")
    palm_only = CollisionCriterion(geometry_params=params, grasp_offset=(0.0, 0.0, 0.0), collision_body="grasp_points")
    for offset, collides in ((0.0, True), (0.05, False)):
        points = cloud(offset)
        mask = np.zeros(len(points))
        hit, clearance = fingers.check(points, palm, palm[None], mask, path_joints=joints[None])
        assert hit is collides and (clearance < 0 if collides else clearance > 0.02)
        assert palm_only.check(points, palm, palm[None], mask)[0] is False  # 7 cm from the palm
    with pytest.raises(ValueError, match="path_joints"):
        fingers.check(cloud(0.0), palm, palm[None], np.zeros(len(grid) + 10))
    with pytest.raises(ValueError, match="kinematics_task"):
        CollisionCriterion(collision_body="fk_sites")
    assert "kinematics_task" not in CollisionCriterion().to_dict()  # Meta-World criteria (and their keys) as before


def test_summarize_aggregates_episodes():
    eps = [
        {"success": True, "collided": False, "chunks_checked": 3, "colliding_chunks": 0, "smoothness": 0.5,
         "decision_ms": [10.0, 20.0], "step_ms": 5.0, "steps": 10},
        {"success": False, "collided": True, "chunks_checked": 2, "colliding_chunks": 1, "smoothness": 0.7,
         "decision_ms": [30.0], "step_ms": 7.0, "steps": 20},
    ]
    s = summarize(eps)
    assert s["success_rate"] == 0.5 and s["collision_rate"] == 0.5
    assert s["colliding_chunk_share"] == pytest.approx(0.2)
    assert s["smoothness"] == pytest.approx(0.6) and s["decision_ms_mean"] == pytest.approx(20.0)
    assert s["success_ci95"] == pytest.approx(list(wilson_interval(1, 2)))
    # Records made before the contact columns existed leave them empty, never 0.
    assert s["contact_collision_rate"] is None and s["object_contact_collision_rate"] is None
    assert s["verdict_agreement"] is None
    eps[0].update(contact_collided=False, object_contact_collided=True, object_contact_bodies={"puck>shelf": 3})
    eps[1].update(contact_collided=False, object_contact_collided=False, object_contact_bodies={})
    s = summarize(eps)
    assert s["contact_collision_rate"] == 0.0 and s["object_contact_collision_rate"] == 0.5
    assert s["verdict_agreement"] == 0.5  # episode 2: the model says collided, the simulator does not
    assert s["object_contact_bodies"] == {"puck>shelf": 3}
    # Selection shares per decision, pooled; none for a policy without selection.
    assert s["resampled_share"] is None and s["fallback_share"] is None
    eps[0]["selection"] = {"decisions": 3, "resampled": 1, "fallback": 0}
    eps[1]["selection"] = {"decisions": 1, "resampled": 1, "fallback": 1}
    s = summarize(eps)
    assert s["resampled_share"] == 0.5 and s["fallback_share"] == 0.25


def test_rollout_counts_robot_and_carried_object_contacts_apart():
    """The vector env's per-step info (arrays of one) -> a robot-contact count and a carried-object
    count, each with its "a>b" pairs."""
    from collections import Counter

    from lerobot_geodiff.evaluation import _count_contact

    robot, carried = Counter(), Counter()
    info = {"robot_collision": np.array([True]), "robot_collision_bodies": np.array(["leftpad>shelf;rightpad>shelf"]),
            "object_collision": np.array([False]), "object_collision_bodies": np.array([""])}
    assert _count_contact(info, "robot_collision", robot) == 1 and _count_contact(info, "object_collision", carried) == 0
    info = {"object_collision": np.array([True]), "object_collision_bodies": np.array(["objGeom>shelf"])}
    assert _count_contact(info, "object_collision", carried) == 1 and _count_contact(info, "robot_collision", robot) == 0
    assert robot == {"leftpad>shelf": 1, "rightpad>shelf": 1} and carried == {"objGeom>shelf": 1}


def test_method_configs_match_their_definitions():
    from benchmarks.harness.methods import METHODS
    from benchmarks.harness.profiles import PROFILES

    cfg = {k: m.config()["policy"] for k, m in METHODS.items()}
    assert cfg["dp3"]["type"] == "geodiff"
    assert (cfg["dp3"]["use_clusters"], cfg["dp3"]["use_physics_selection"], cfg["dp3"]["use_physics_loss"],
            cfg["dp3"]["use_task_label"], cfg["dp3"]["num_candidates"]) == (False, False, False, False, 1)
    assert cfg["dp"]["type"] == "diffusion" and cfg["dp"]["pretrained_backbone_weights"] is None
    assert cfg["proprio_only"]["use_pointcloud"] is False and cfg["wo_cluster"]["use_clusters"] is False
    assert cfg["wo_physics_loss"]["use_physics_loss"] is False
    assert METHODS["wo_physics_selection"].trained_as == "geodiff"
    # Same temporal structure and U-Net widths for every method.
    for key in ("n_obs_steps", "horizon", "n_action_steps", "down_dims", "num_inference_steps"):
        assert len({json.dumps(c[key]) for c in cfg.values()}) == 1, key
    smoke = PROFILES["smoke"]
    assert smoke.checkpoint_steps(smoke.train_steps(500)) == [150, 300]
    assert PROFILES["quick"].checkpoint_steps(PROFILES["quick"].train_steps(518)) == [1000, 2000]
    assert PROFILES["paper"].train_steps(518) == 4047  # ceil(1000 epochs * 518 frames / 128)
    assert PROFILES["paper"].wants_convergence("pick-place-v3", "geodiff")  # Fig. 4: pick-place only
    assert not PROFILES["paper"].wants_convergence("soccer-v3", "geodiff")


def test_table3_plans_its_seeds_per_task_and_per_method():
    """table3: seed 0 on every task, seed 1 too on pick-place and shelf-place, DP on those two with
    seed 0 only: 12 + 12 + 2 = 26 trainings."""
    from benchmarks.harness.profiles import get_profile

    table3 = get_profile("table3")
    assert table3.seeds_for("pick-place-v3", "geodiff") == (0, 1) and table3.seeds_for("soccer-v3", "dp3") == (0,)
    assert table3.seeds_for("shelf-place-v3", "dp") == (0,) and table3.seeds_for("shelf-place-v3") == (0, 1)
    assert not table3.runs_on("dp", "soccer-v3")
    runs = [(m, t, s) for m in table3.methods for t in table3.tasks if table3.runs_on(m, t) for s in table3.seeds_for(t, m)]
    assert len(runs) == 26 and table3.steps == 2000


def test_suites_name_tasks_and_dictate_policy_fields():
    from benchmarks.harness.suites import ADROIT, METAWORLD, check_tasks, suite_for_task

    assert suite_for_task("pick-place-v3") is METAWORLD and suite_for_task("adroit-hammer") is ADROIT
    assert ADROIT.env_task("adroit-pen") == "pen" and METAWORLD.env_task("soccer-v3") == "soccer-v3"
    assert ADROIT.dataset_root(Path("/d"), "adroit-door") == Path("/d/door")
    with pytest.raises(ValueError, match="adroit-door"):
        suite_for_task("door")
    with pytest.raises(ValueError, match="unknown Adroit task"):
        suite_for_task("adroit-relocate")
    with pytest.raises(ValueError, match="pick-plac-v3"):
        check_tasks(["pick-place-v3", "pick-plac-v3"])
    check_tasks(["pick-place-v3", "adroit-door"])

    # An Adroit dataset's meta: joint actions, its own clustering -> the geodiff fields to pass.
    from lerobot_geodiff.data.adroit_dataset import adroit_geometry_params
    import dataclasses

    meta = {"action_space": "joint", "kinematics": {"task": "door"}, "env": {"task": "door"},
            "geometry_params": json.loads(json.dumps(dataclasses.asdict(adroit_geometry_params("policy"))))}
    overrides = ADROIT.geodiff_overrides(meta)
    # (eps 0.05 / min_samples 3 / max_clusters 4 are also GeodiffConfig's defaults; the 10 cm palm
    # exclusion is Adroit's own, and its joint state has no gripper opening.)
    assert overrides == {"action_space": "joint", "kinematics_task": "door", "ee_exclusion_radius": 0.10,
                         "gripper_state_index": None}
    # The default "table" preset adds the Adroit table top as the target region (lists, as JSON has them).
    meta["geometry_params"] = json.loads(json.dumps(dataclasses.asdict(adroit_geometry_params())))
    assert ADROIT.geodiff_overrides(meta) == {**overrides, "max_target_radius": 0.15, "grasp_offset": [0.0, 0.0, 0.0],
                                              "target_region_low": [-0.45, -0.45, 0.0],
                                              "target_region_high": [0.45, 0.45, 0.45]}
    # Meta-World datasets use GeodiffConfig's defaults: nothing to pass, command lines unchanged.
    from lerobot_geodiff.geometry import GeometryParams

    default_meta = {"action_space": "ee_delta",
                    "geometry_params": json.loads(json.dumps(dataclasses.asdict(GeometryParams())))}
    assert METAWORLD.geodiff_overrides(default_meta) == {}
    cmd = ADROIT.dataset_command("adroit-door", Path("/d"), "local/x", demos=2, candidate_factor=1, max_steps=500,
                                 num_points=64, extra={"mppi.num_samples": 8, "require_success": False, "resume": False})
    assert "--tasks=door" in cmd and "--max_steps=200" in cmd and "--with_image=true" in cmd
    assert "--require_success=false" in cmd and "--mppi.num_samples=8" in cmd and "--resume=false" in cmd
    with pytest.raises(ValueError, match="num_points"):  # a profile field repeated in dataset_args
        ADROIT.dataset_command("adroit-door", Path("/d"), "local/x", demos=2, candidate_factor=1, max_steps=500,
                               num_points=64, extra={"num_points": 32})


# ---------------------------------------------------------------------------------------------
# end to end on the tiny profile


def _cli(output: Path, *extra: str, profile: str = "tiny") -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "OMP_WAIT_POLICY": "PASSIVE"}
    out = subprocess.run([sys.executable, str(CLI), "--profile", profile, "--output", str(output), *extra],
                         capture_output=True, text=True, env=env, timeout=900)
    assert out.returncode == 0, f"run_benchmark failed:\n{out.stdout[-4000:]}\n{out.stderr[-6000:]}"
    return json.loads((output / "last_invocation.json").read_text())


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    output = tmp_path_factory.mktemp("bench") / "tiny"
    first = _cli(output)
    return output, first


def test_tiny_profile_end_to_end_writes_every_output(tiny_run):
    output, first = tiny_run
    assert first["trained"] == 2 and first["train_cached"] == 0  # geodiff + dp; the ablation reuses geodiff
    assert first["evaluated"] == 9  # 3 variants x (held-out final, demo-layout final, intermediate checkpoint)
    for name in OUTPUT_FILES:
        path = output / name
        assert path.is_file() and path.stat().st_size > 0, name
        if name.endswith(".png"):
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    res = json.loads((output / "results.json").read_text())
    task = "pick-place-v3"
    for variant in ("geodiff", "dp", "wo_physics_selection"):
        r = res["results"][variant][task]
        assert r["heldout"]["n_episodes"] == 1 and r["demo"]["n_episodes"] == 1
        assert [c["step"] for c in r["convergence"]] == [1, 2]
        for key in ("success_rate", "success_ci95", "smoothness", "collision_rate", "decision_ms_mean"):
            assert key in r["heldout"]
    # Held-out layouts are outside the demos' seed range; demo layouts are the kept demos' seeds.
    dataset = res["datasets"][task]
    lo, hi = dataset["candidate_seed_range"]
    evals = {(e["variant"], e["split"], e["step"]): e for e in res["evaluations"]}
    assert all(not lo <= s < hi for s in evals[("geodiff", "heldout", 2)]["seeds"])
    assert set(evals[("geodiff", "demo", 2)]["seeds"]) <= set(dataset["kept_seeds"])
    # Same evaluation seeds for every method.
    assert len({tuple(evals[(v, "heldout", 2)]["seeds"]) for v in ("geodiff", "dp", "wo_physics_selection")}) == 1
    assert evals[("wo_physics_selection", "heldout", 2)]["policy_overrides"] == {"use_physics_selection": False}
    assert evals[("dp", "heldout", 2)]["env"]["use_pixels"] is True
    # Exact configs travel with the results.
    runs = {r["method"]: r for r in res["runs"]}
    assert runs["geodiff"]["policy_config"]["type"] == "geodiff"
    assert runs["dp"]["policy_config"]["crop_shape"] == [76, 76]
    assert runs["dp"]["policy_config"]["pretrained_backbone_weights"] is None
    assert runs["geodiff"]["policy_config"]["sigma_s"] == pytest.approx(dataset["sigma_s"])
    assert any("lerobot-train" in part for part in runs["geodiff"]["train"]["command"])
    # train_jobs=2: both runs trained at once, each on its share of the cores, each with its own CPU time.
    import datetime

    trains = [runs[m]["train"] for m in ("geodiff", "dp")]
    assert {(t["train_jobs"], t["threads"]) for t in trains} == {(2, max(1, len(os.sched_getaffinity(0)) // 2))}
    ends = [datetime.datetime.fromisoformat(t["finished"]).timestamp() for t in trains]  # whole seconds
    starts = [end - t["wall_s"] for end, t in zip(ends, trains, strict=True)]
    assert min(ends) - max(starts) > 2
    # Each run's own CPU time: together no more than the stage's (a shared counter would count one twice).
    assert all(t["cpu_s"] > 0 for t in trains) and sum(t["cpu_s"] for t in trains) <= first["cost"]["train"]["cpu_s"] + 0.5
    # Provenance: the commit every training run and evaluation was made at, named in results.md.
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True).stdout.strip()
    assert runs["geodiff"]["train"]["git"]["commit"] == head
    assert {e["git"]["commit"] for e in res["evaluations"]} == {head}
    # GeoDiff's candidates were recorded for the plot.
    selection = next(output.rglob("heldout-step2-selection.npz"))
    data = np.load(selection)
    assert data["positions"].ndim == 4 and data["positions"].shape[1] == 5
    assert data["gripper_opening"].shape == data["positions"].shape[:1]  # the evaluator's obstacle model needs it
    # What best-of-N had to choose from, on the recorded decisions; none for one candidate.
    candidates = res["results"]["geodiff"][task]["candidates"]
    assert candidates["decisions"] == data["positions"].shape[0] and candidates["spread_cm_median"] >= 0
    assert res["results"]["wo_physics_selection"][task]["candidates"] is None
    md = (output / "results.md").read_text()
    assert f"runs trained at {head[:10]}, evaluated at {head[:10]}" in md
    assert "Table II" in md and "Table III" in md and "Table IV" in md and "Fig. 5" in md and "Fig. 4" in md
    assert "| candidate spread cm | decisions with mixed verdicts % |" in md


def test_tiny_profile_rerun_uses_the_cache(tiny_run):
    output, _ = tiny_run
    records = sorted(output.rglob("train.json"))
    models = sorted(output.rglob("model.safetensors"))
    evals = sorted(p for p in output.glob("runs/**/eval/**/*.json"))
    before = {p: p.stat().st_mtime_ns for p in records + models + evals}
    second = _cli(output, "--stages", "data,train,eval,report")
    assert second["trained"] == 0 and second["train_cached"] == 2
    assert second["evaluated"] == 0 and second["eval_cached"] == 9
    assert second["datasets_generated"] == 0
    assert {p: p.stat().st_mtime_ns for p in before} == before


def test_reuse_runs_links_a_finished_run_of_the_same_key(tiny_run, tmp_path):
    """--reuse-runs: another output's finished run of the same key is linked, not trained; this
    output's evaluations of it are its own (the source's files are untouched)."""
    source, _ = tiny_run
    source_files = sorted(p for p in source.glob("runs/**/*") if p.is_file())
    before = {p: p.stat().st_mtime_ns for p in source_files}
    output = tmp_path / "other"
    inv = _cli(output, "--methods", "geodiff", "--reuse-runs", str(source), "--stages", "data,train,eval")
    assert inv["trained"] == 0 and inv["train_cached"] == 1 and inv["evaluated"] == 3
    (run_dir,) = output.glob("runs/pick-place-v3/geodiff/seed0-*")
    assert (run_dir / "train").is_symlink()
    assert (run_dir / "train").resolve() == (source / run_dir.relative_to(output) / "train").resolve()
    record = json.loads((run_dir / "train.json").read_text())
    from benchmarks.harness.paths import absolute_paths, resolve_path

    # Portable: the source named relative to this output ($OUTPUT/../...), its command's paths too.
    assert record["reused_from"].startswith("$OUTPUT/") and not absolute_paths(record)
    assert resolve_path(record["reused_from"], output.resolve()) == (source / run_dir.relative_to(output)).resolve()
    (out_dir,) = [a.split("=", 1)[1] for a in record["command"] if a.startswith("--output_dir=")]
    assert resolve_path(out_dir, output.resolve()) == (source / run_dir.relative_to(output) / "train").resolve()
    assert len(list((run_dir / "eval" / "geodiff").glob("*.json"))) == 3
    assert {p: p.stat().st_mtime_ns for p in source_files} == before


def test_rollout_reproduces_lerobot_eval(tiny_run):
    """evaluate_checkpoint == lerobot-eval's own rollout (eval_policy) on the same seed."""
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.envs.utils import close_envs
    from lerobot.scripts.lerobot_eval import eval_policy
    from lerobot.utils.random_utils import set_seed

    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnvConfig

    output, _ = tiny_run
    res = json.loads((output / "results.json").read_text())
    ours = next(e for e in res["evaluations"] if e["variant"] == "geodiff" and e["split"] == "heldout" and e["step"] == 2)
    checkpoint = next(r for r in res["runs"] if r["method"] == "geodiff")["run_dir"]
    checkpoint = next(Path(checkpoint).glob("train/checkpoints/000002/pretrained_model"))
    env_cfg = MetaworldPointCloudEnvConfig(**ours["env"])
    seed = ours["seeds"][0]

    set_seed(seed)
    envs = make_env(env_cfg, n_envs=1)
    try:
        env = next(iter(next(iter(envs.values())).values()))
        policy, pre, post, policy_cfg = evaluation.load_policy(checkpoint, env_cfg)
        env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
        with torch.no_grad():
            info = eval_policy(env, policy, env_pre, env_post, pre, post, n_episodes=1, start_seed=seed)
    finally:
        close_envs(envs)
    theirs = info["per_episode"][0]
    assert theirs["seed"] == seed
    assert theirs["success"] == ours["episodes"][0]["success"]
    assert theirs["sum_reward"] == pytest.approx(ours["episodes"][0]["sum_reward"], rel=1e-6, abs=1e-9)


def test_report_only_runs_beside_a_running_part_and_names_what_is_missing(tiny_run, tmp_path):
    """A profile run in parts: --stages report takes no lock, skips tasks with no data yet and says
    which (method, task, seed) evaluations are missing; any other stage refuses a locked output."""
    import fcntl
    import shutil

    output = tmp_path / "tiny"
    shutil.copytree(tiny_run[0], output)
    with open(output / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a part still running in this output
        _cli(output, "--tasks", "pick-place-v3,shelf-place-v3", "--stages", "report")
        env = {**os.environ, "HF_HUB_OFFLINE": "1"}
        busy = subprocess.run([sys.executable, str(CLI), "--profile", "tiny", "--output", str(output), "--stages",
                               "eval,report"], capture_output=True, text=True, env=env, timeout=600)
        assert busy.returncode != 0 and "another benchmark is running" in busy.stdout + busy.stderr
    res = json.loads((output / "results.json").read_text())
    assert res["coverage"]["planned"] == 6 and res["coverage"]["present"] == 3  # 3 variants x 2 tasks, 1 seed
    assert {(m["method"], m["task"], m["missing"]) for m in res["coverage"]["missing"]} == {
        (v, "shelf-place-v3", "dataset") for v in ("geodiff", "dp", "wo_physics_selection")}
    assert res["suite_tasks"] == {"metaworld": ["pick-place-v3"]}  # means only over tasks with results
    md = (output / "results.md").read_text()
    assert "**Partial: 3 of the profile's 6 (method, task, training seed) held-out evaluations are here**" in md
    assert "shelf-place seed 0 (dataset)" in md


def test_a_run_trained_from_another_checkout_is_found_by_its_settings(tiny_run, tmp_path):
    """Run keys leave the checkout's path out; a run keyed by the earlier layout (which hashed the
    absolute --config_path) is reused when every other setting matches, and only then; a GeoDiff
    run trained with an earlier obstacle model (its key has none) is not."""
    import shutil

    from benchmarks.harness.methods import get_methods
    from benchmarks.harness.profiles import get_profile
    from benchmarks.harness.runner import (
        LEGACY_TRACKER_FLAG, OBSTACLE_MODEL_VERSION, TRACKER_FLAG, dataset_dir, dataset_name, load_dataset_info,
        plan_train_run, stable_hash,
    )

    output = tmp_path / "tiny"
    shutil.copytree(tiny_run[0], output)
    profile, method = get_profile("tiny"), get_methods(("geodiff",))[0]
    name = dataset_name(profile, "pick-place-v3", method.recording_for("pick-place-v3"))
    dataset = load_dataset_info("pick-place-v3", name, dataset_dir(output, "pick-place-v3", name))
    run = plan_train_run(profile, method, dataset, 0, output)
    assert run.record() is not None and "config_path" not in run.key  # the tiny run itself

    # Re-key it as the earlier layout would have from a checkout at /elsewhere.
    record = json.loads(run.record_path.read_text())
    other = "/elsewhere/configs/policy/geodiff.json"
    args = [a for a in record["command"][1:] if not a.startswith(("--dataset.root=", "--output_dir="))]
    args = [f"--config_path={other}" if a.startswith("--config_path=") else a for a in args]
    args = [LEGACY_TRACKER_FLAG if a == TRACKER_FLAG else a for a in args]  # keys spell LeRobot 0.6's flag
    settings = {"version": 2, "config": method.config(), "dataset": dataset.meta.get("generation_signature")}
    # Trained with the previous obstacle model (eq. 17's held object was an obstacle): not reused.
    stale = stable_hash({**settings, "args": args})
    record["key"] = stale
    record["command"] = [f"--config_path={other}" if a.startswith("--config_path=") else a for a in record["command"]]
    run.run_dir.rename(run.run_dir.with_name(f"seed0-{stale}"))
    (run.run_dir.with_name(f"seed0-{stale}") / "train.json").write_text(json.dumps(record))
    assert plan_train_run(profile, method, dataset, 0, output).record() is None
    run.run_dir.with_name(f"seed0-{stale}").rename(run.run_dir)

    legacy = stable_hash({**settings, "args": args, "obstacle_model": OBSTACLE_MODEL_VERSION})
    record["key"] = legacy
    moved = run.run_dir.with_name(f"seed0-{legacy}")
    run.run_dir.rename(moved)
    (moved / "train.json").write_text(json.dumps(record))
    found = plan_train_run(profile, method, dataset, 0, output)
    assert found.run_dir == moved and found.key == legacy and found.record() is not None

    # Keyed by the earlier layout from this checkout, its record made portable since (config path
    # relative to the repository root): found by this checkout's absolute path.
    here = [f"--config_path={method.config_path}" if a.startswith("--config_path=") else a for a in args]
    portable_key = stable_hash({**settings, "args": here, "obstacle_model": OBSTACLE_MODEL_VERSION})
    rel = method.config_path.relative_to(REPO_ROOT)
    portable_record = {**record, "key": portable_key, "command": [
        f"--config_path={rel}" if a.startswith("--config_path=") else a for a in record["command"]]}
    (moved / "train.json").write_text(json.dumps(portable_record))
    here_dir = moved.rename(moved.with_name(f"seed0-{portable_key}"))
    found = plan_train_run(profile, method, dataset, 0, output)
    assert found.run_dir == here_dir and found.key == portable_key and found.record() is not None
    moved = here_dir.rename(moved)
    (moved / "train.json").write_text(json.dumps(record))

    # Keyed from other settings (one more training step), it is another run.
    assert "--steps=2" in args
    longer = stable_hash({**settings, "args": [a.replace("--steps=2", "--steps=3") for a in args],
                          "obstacle_model": OBSTACLE_MODEL_VERSION})
    record["key"] = longer
    (moved / "train.json").write_text(json.dumps(record))
    moved.rename(moved.with_name(f"seed0-{longer}"))
    again = plan_train_run(profile, method, dataset, 0, output)
    assert again.run_dir.name == f"seed0-{run.key}" and again.record() is None


def test_records_the_harness_writes_hold_no_absolute_path(tiny_run, tmp_path):
    """train.json, every evaluation's JSON and the exported records (lerobot-train's
    train_config.json included) name paths relative to the output ($OUTPUT/...) or the checkout,
    never this machine's absolute ones; they resolve to the output's own files."""
    from benchmarks.harness.paths import absolute_paths, resolve_path
    from benchmarks.harness.records import copy_records

    output = tiny_run[0]
    written = sorted(output.glob("runs/*/*/*/train.json")) + sorted(output.glob("runs/*/*/*/eval/*/*.json"))
    assert len(written) == 2 + 9
    records = tmp_path / "records"
    copy_records(output, records)
    exported = sorted(records.rglob("*.json"))
    assert [p for p in exported if p.name == "train_config.json"]
    for path in written + exported:
        text = path.read_text()
        assert str(REPO_ROOT) not in text and str(output.parent) not in text, path
        assert not absolute_paths(json.loads(text)), path
    for path in sorted(output.glob("runs/*/*/*/train.json")):
        command = json.loads(path.read_text())["command"]
        (out_dir,) = [a.split("=", 1)[1] for a in command if a.startswith("--output_dir=")]
        assert out_dir.startswith("$OUTPUT/runs/") and resolve_path(out_dir, output) == path.parent / "train"
        (config,) = [a.split("=", 1)[1] for a in command if a.startswith("--config_path=")]
        assert config.startswith("configs/policy/") and resolve_path(config, output).is_file()
    for path in sorted(output.glob("runs/*/*/*/eval/*/*.json")):
        checkpoint = json.loads(path.read_text())["item"]["checkpoint"]
        assert checkpoint.startswith("$OUTPUT/runs/") and (resolve_path(checkpoint, output) / "config.json").is_file()


def test_records_of_the_earlier_form_import_portable_and_match_the_portable_ones(tmp_path):
    """Records exported by an earlier harness on another machine (absolute paths of its output and
    checkout) are copied in portable form and are the same records as their portable copies; a
    record that differs beyond its paths is still refused."""
    from benchmarks.harness.paths import absolute_paths
    from benchmarks.harness.records import copy_records, make_portable

    run = "runs/pick-place-v3/geodiff/seed0-abc"
    old_output, checkout = "/elsewhere/results/part2", "/elsewhere/checkout"
    old = {"key": "abc", "steps": 2, "checkpoints": [], "command": [
        f"{checkout}/.venv/bin/lerobot-train", f"--config_path={checkout}/configs/policy/geodiff.json",
        f"--dataset.root={old_output}/datasets/pick-place-v3-n2", "--steps=2", f"--output_dir={old_output}/{run}/train"]}
    evaluation = {"key": "e1", "item": {"checkpoint": f"{old_output}/{run}/train/checkpoints/000002/pretrained_model",
                                        "seeds": [7]}, "pretrained_path": f"{old_output}/{run}/train/checkpoints/000002/pretrained_model"}
    src = tmp_path / "old"
    (src / run / "eval" / "geodiff").mkdir(parents=True)
    (src / run / "train.json").write_text(json.dumps(old, indent=2))
    (src / run / "eval" / "geodiff" / "heldout-step2.json").write_text(json.dumps(evaluation, indent=1))

    dest = tmp_path / "new"
    assert len(copy_records(src, dest)) == 2
    new = json.loads((dest / run / "train.json").read_text())
    assert new["command"] == [".venv/bin/lerobot-train", "--config_path=configs/policy/geodiff.json",
                              "--dataset.root=$OUTPUT/datasets/pick-place-v3-n2", "--steps=2",
                              f"--output_dir=$OUTPUT/{run}/train"]
    assert {k: v for k, v in new.items() if k != "command"} == {k: v for k, v in old.items() if k != "command"}
    moved = json.loads((dest / run / "eval" / "geodiff" / "heldout-step2.json").read_text())
    assert moved["item"]["checkpoint"] == moved["pretrained_path"] == f"$OUTPUT/{run}/train/checkpoints/000002/pretrained_model"
    assert (dest / run / "train.json").read_text().startswith('{\n  "key"')  # its own layout (indent 2)
    assert copy_records(src, dest) == [] and copy_records(dest, src) == []  # the same records, either form

    assert make_portable(src) == [Path(run) / "eval/geodiff/heldout-step2.json", Path(run) / "train.json"]
    assert all(not absolute_paths(json.loads(p.read_text())) for p in src.rglob("*.json"))
    assert [p.read_bytes() for p in sorted(src.rglob("*.json"))] == [p.read_bytes() for p in sorted(dest.rglob("*.json"))]

    (src / run / "train.json").write_text(json.dumps({**old, "steps": 3}, indent=2))
    with pytest.raises(ValueError, match="train.json differs"):
        copy_records(src, dest)


@pytest.mark.parametrize("study", sorted(p.relative_to(REPO_ROOT / "benchmarks/results").as_posix()
                                         for p in (REPO_ROOT / "benchmarks/results").rglob("records") if p.is_dir()))
def test_committed_records_hold_no_absolute_path(study):
    """No JSON value of a committed record (train.json, evaluations, final configs, dataset meta)
    is an absolute path, nor names this checkout; their paths are $OUTPUT/... or repo-relative."""
    from benchmarks.harness.paths import absolute_paths

    root = REPO_ROOT / "benchmarks/results" / study
    files = sorted(root.rglob("*.json"))
    assert any(p.name == "train.json" for p in files)
    for path in files:
        text = path.read_text()
        assert str(REPO_ROOT) not in text, path
        assert not absolute_paths(json.loads(text)), path
    md = root.parent / "results.md"
    assert not md.is_file() or str(REPO_ROOT) not in md.read_text()


def test_records_alone_render_the_same_report_and_never_overwrite(tiny_run, tmp_path):
    """A part run on another machine: its records (no weights, no frames) exported, imported into
    an empty output and rendered give the same results; a record that differs is refused."""
    import shutil

    output = tiny_run[0]
    records = tmp_path / "records"
    # A dataset being generated beside the report (assembled in its work directory) is not a record.
    dataset = next(p for p in (output / "datasets").iterdir() if (p / "meta" / "info.json").is_file())
    assembling = dataset.with_name(dataset.name + ".geodiff-work") / "assemble" / "meta"
    assembling.mkdir(parents=True)
    (assembling / "info.json").write_text("{}")
    try:
        _cli(output, "--stages", "report", "--export-records", str(records))
    finally:
        shutil.rmtree(assembling.parents[1])
    files = sorted(p.relative_to(records) for p in records.rglob("*") if p.is_file())
    assert not [p for p in files if ".geodiff-work" in str(p)]
    assert not [p for p in files if p.suffix in (".safetensors", ".parquet", ".png", ".mp4", ".log")]
    assert {p.relative_to(output) for p in output.glob("runs/**/eval/*/*.json")} <= set(files)
    assert len([p for p in files if p.name == "train.json"]) == 2
    assert sum(p.stat().st_size for p in records.rglob("*") if p.is_file()) < 2_000_000

    fresh = tmp_path / "fresh"
    _cli(fresh, "--stages", "report", "--import-records", str(records))
    assert not list(fresh.rglob("model.safetensors"))
    ours, theirs = (json.loads((o / "results.json").read_text()) for o in (output, fresh))
    assert theirs["results"] == ours["results"] and theirs["coverage"] == ours["coverage"]
    task = "pick-place-v3"
    expert = ours["datasets"][task]["expert_chunk_smoothness"]
    assert expert is not None and theirs["datasets"][task]["expert_chunk_smoothness"] == expert
    assert (fresh / "plots" / "candidates.png").is_file()

    # Re-importing is a no-op.
    again = subprocess.run([sys.executable, str(CLI), "--profile", "tiny", "--output", str(fresh), "--stages", "report",
                            "--import-records", str(records)], capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "imported 0 record file(s)" in again.stdout
    # The data stage generates the frames of a records-only dataset again (the same demos, checked)
    # and keeps the imported meta files.
    metas = sorted(p.relative_to(output) for n in ("info", "geodiff") for p in output.glob(f"datasets/*/meta/{n}.json"))
    assert len(metas) == 4  # the cloud recording (DP) and the goal recording (GeoDiff: pick-place's goal is hidden)
    _cli(fresh, "--stages", "data")
    assert list(fresh.glob("datasets/*/data/*/*.parquet"))
    for rel in metas:
        assert (fresh / rel).read_bytes() == (output / rel).read_bytes(), rel
    # Rerunning the whole part there trains and evaluates nothing: every evaluation is in the records.
    rerun = _cli(fresh)
    assert (rerun["trained"], rerun["train_cached"], rerun["evaluated"], rerun["eval_cached"]) == (0, 2, 0, 9)
    assert not list(fresh.rglob("model.safetensors"))

    # A record changed on one side is an error naming it.
    train_json = next(fresh.rglob("train.json"))
    train_json.write_text(json.dumps({**json.loads(train_json.read_text()), "resumed": True}))
    clash = subprocess.run([sys.executable, str(CLI), "--profile", "tiny", "--output", str(fresh), "--stages", "report",
                            "--export-records", str(records)], capture_output=True, text=True, timeout=600)
    assert clash.returncode == 2 and str(train_json.relative_to(fresh)) in clash.stderr


def test_tiny_adroit_profile_end_to_end(tmp_path):
    """Adroit door through the same harness: MPPI demos, GeoDiff on joint actions (FK), LeRobot DP."""
    output = tmp_path / "tiny-adroit"
    first = _cli(output, profile="tiny-adroit")
    assert first["trained"] == 2 and first["evaluated"] == 9
    for name in OUTPUT_FILES:
        assert (output / name).is_file(), name
    res = json.loads((output / "results.json").read_text())
    task = "adroit-door"
    assert res["datasets"][task]["suite"] == "adroit" and res["datasets"][task]["env_type"] == "adroit_pc"
    runs = {r["method"]: r for r in res["runs"]}
    geodiff = runs["geodiff"]["policy_config"]
    assert geodiff["action_space"] == "joint" and geodiff["kinematics_task"] == "door"
    assert geodiff["cluster_eps"] == pytest.approx(0.05) and geodiff["ee_exclusion_radius"] == pytest.approx(0.10)
    for variant in ("geodiff", "dp", "wo_physics_selection"):
        assert res["results"][variant][task]["heldout"]["n_episodes"] == 1
    evals = [e for e in res["evaluations"] if e["task"] == task]
    assert {e["env"]["task"] for e in evals} == {"door"} and all(e["env"]["episode_length"] == 20 for e in evals)
    assert set(res["overall_by_suite"]) == {"adroit"}
    md = (output / "results.md").read_text()
    assert "| Dexterous Hand | adroit-door |" in md and "73.33" in md and "paper: Adroit" in md
    selection = np.load(next(output.rglob("heldout-step2-selection.npz")))
    assert selection["positions"].shape[1] == 5  # N candidates mapped to palm positions by FK
    # The model-based rate checks the policy's own body: palm and fingertips by FK of the observed joints.
    criteria = [json.loads(p.read_text())["criterion"] for p in output.rglob("heldout-step*.json")]
    assert criteria and all(c["collision_body"] == "fk_sites" and c["kinematics_task"] == "door" for c in criteria)
    # The same checkpoint through LeRobot 0.7's lerobot-eval on adroit_pc (checkpoint validation,
    # the env integration, a video drawn from the env's frame).
    checkpoint = Path(runs["geodiff"]["run_dir"]) / "train" / "checkpoints" / "last" / "pretrained_model"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={checkpoint}",
                          "--policy.device=cpu", "--env.type=adroit_pc", "--env.task=door", "--env.num_points=64",
                          "--env.episode_length=5", "--eval.n_episodes=1", "--eval.batch_size=1", "--seed=100000",
                          f"--output_dir={tmp_path / 'lerobot_eval'}"], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    info = json.loads((tmp_path / "lerobot_eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and list((tmp_path / "lerobot_eval" / "videos").rglob("*.mp4"))


def test_run_logged_measures_its_own_child_and_kill_children_stops_it(tmp_path):
    """run_logged's CPU time is its child's alone (a busy neighbour does not count), and
    kill_children (an interrupted side-by-side training) ends a running child at once."""
    import threading
    import time

    from benchmarks.harness.processes import kill_children, run_logged

    busy = [sys.executable, "-c", "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.6: pass"]
    results = {}
    neighbour = threading.Thread(target=lambda: results.setdefault("busy", run_logged(busy, tmp_path / "busy.log")))
    neighbour.start()
    idle = run_logged([sys.executable, "-c", "import time; time.sleep(2.5)"], tmp_path / "idle.log")
    neighbour.join()
    assert idle["rc"] == 0 and idle["cpu_s"] < 0.4 and results["busy"]["cpu_s"] >= 0.6

    sleeper = threading.Thread(target=lambda: results.setdefault("killed", run_logged(
        [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "sleep.log")))
    t0 = time.perf_counter()
    sleeper.start()
    time.sleep(0.5)
    kill_children()
    sleeper.join(timeout=10)
    assert not sleeper.is_alive() and results["killed"]["rc"] == -9 and time.perf_counter() - t0 < 10


def test_a_part_without_convergence_tasks_still_draws_the_convergence_plot(tmp_path):
    """A part run with --tasks on a task outside the profile's convergence tasks: the plot says
    so (an empty figure), the report does not fail."""
    from benchmarks.harness import plots

    res = {"profile": {"tasks": ["soccer-v3"], "convergence_tasks": ["pick-place-v3"]}, "label": "table3 part",
           "results": {"geodiff": {"soccer-v3": {"convergence": []}}}, "methods": {"geodiff": {"label": "GeoDiff"}}}
    plots.plot_convergence(res, tmp_path / "convergence.png")
    assert (tmp_path / "convergence.png").stat().st_size > 0


def test_table_iii_comparison_prints_both_papers_the_mean_and_where_geodiff_loses():
    from benchmarks.harness.report import _table_iii_comparison
    from lerobot_geodiff.evaluation import summarize

    def row(wins, n=20, seeds=(0,)):
        episodes = [{"success": i < wins, "collided": False, "steps": 500} for i in range(n)]
        return {"heldout": summarize(episodes), "per_seed": [{"seed": s} for s in seeds]}

    res = {"results": {
        "geodiff": {"pick-place-v3": row(10, 40, (0, 1)), "soccer-v3": row(2)},
        "dp3": {"pick-place-v3": row(4, 40, (0, 1)), "soccer-v3": row(14)},
    }}
    lines = _table_iii_comparison(res, ["pick-place-v3", "soccer-v3"], {"geodiff": "GeoDiff", "dp3": "DP3-style"})
    text = "\n".join(lines)
    pick = next(line for line in lines if line.startswith("| pick-place |"))
    # ours (pooled over seeds 0,1), the GeoDiff paper's 85.33 / 63.0 and DP3's own 12 +- 4
    assert "| 0,1 | 25 [" in pick and "(40) | 10 [" in pick and "| 85.33 | 63.0 | 12 +- 4 |" in pick
    assert "Mean over the 2 tasks, GeoDiff: 17.5 (pooled episodes 12/60" in text
    assert "Mean over the 2 tasks, DP3-style: 40.0 (pooled episodes 18/60" in text
    assert "GeoDiff loses (held-out SR below DP3-style's) on: soccer; with the intervals apart on: soccer." in text


def test_table_ii_says_when_a_method_has_fewer_of_the_suites_tasks():
    """Table3's DP runs on 2 of the 10 tasks: its mean is over those 2, and its cell says so."""
    from benchmarks.harness.report import _table_ii

    def overall(rate, tasks):
        return {"tasks": tasks, "heldout_success_rate": rate, "heldout_pooled_ci95": [0.0, 0.13],
                "demo_success_rate": 0.0, "demo_pooled_ci95": [0.0, 0.28]}

    tasks = [f"task{i}-v3" for i in range(10)]
    res = {"overall_by_suite": {"metaworld": {"geodiff": overall(0.185, 10), "dp": overall(0.025, 2)}},
           "suite_tasks": {"metaworld": tasks}}
    lines = _table_ii(res, tasks, {"geodiff": "GeoDiff", "dp": "DP (image)"})
    dp = next(line for line in lines if line.startswith("| DP (image) |"))
    geodiff = next(line for line in lines if line.startswith("| GeoDiff |"))
    assert dp.startswith("| DP (image) | 2.5 [0-13] (2 of 10 tasks) | 0.0 [0-28] |")
    assert geodiff.startswith("| GeoDiff | 18.5 [0-13] | 0.0 [0-28] |")
    assert any(line.startswith("Ours: Meta-World: mean over 10 task(s)") for line in lines)


def test_depth_profile_trains_geodiff_on_the_depth_recording(tmp_path):
    """``depth``: the quick profile's sizes; geodiff_depth trains on the same demos recorded with
    --geometry_obs=depth (no RGB) and is evaluated on env depth frames + cloud (geometry_obs=both)."""
    from benchmarks.harness.methods import METHODS
    from benchmarks.harness.profiles import PROFILES
    from benchmarks.harness.runner import DatasetInfo, dataset_name, plan_evals, plan_train_run
    from benchmarks.harness.suites import METAWORLD

    depth, quick = PROFILES["depth"], PROFILES["quick"]
    sizes = ("steps", "batch_size", "train_seeds", "eval_episodes", "demo_episodes", "convergence_episodes",
             "episode_length", "demos", "candidate_factor", "eval_seed")
    assert [getattr(depth, k) for k in sizes] == [getattr(quick, k) for k in sizes]
    assert depth.methods == ("geodiff", "geodiff_depth") and METHODS["geodiff_depth"].config_file == "geodiff.json"
    assert dataset_name(depth, "pick-place-v3", "depth") == dataset_name(depth, "pick-place-v3") + "-depth"
    kwargs = dict(demos=10, candidate_factor=5, max_steps=500, num_points=512, extra={})
    cmd = METAWORLD.dataset_command("pick-place-v3", Path("/d"), "local/x", geometry_obs="depth", **kwargs)
    assert "--geometry_obs=depth" in cmd and "--with_image=true" not in cmd
    assert "--with_image=true" in METAWORLD.dataset_command("pick-place-v3", Path("/d"), "local/x", **kwargs)

    meta = {"num_points": 512, "sigma_s": 0.002, "tasks": {"pick-place-v3": {"kept_seeds": [0, 3]}},
            "seeds": {"candidate_seed_range": [0, 50]}, "env": {"camera_names": "corner2"},
            "generation_signature": {"geometry_obs": "depth"}}
    dataset = DatasetInfo("pick-place-v3", "x-depth", tmp_path, "local/x", meta, {"total_frames": 518, "total_episodes": 10})
    run = plan_train_run(depth, METHODS["geodiff_depth"], dataset, 0, tmp_path)
    assert f"--dataset.root={tmp_path}" in run.command
    record = {"checkpoints": [1000, 2000]}
    items = plan_evals(depth, METHODS["geodiff_depth"], run, record, dataset)
    assert len(items) == 3 and {item.env_kwargs["geometry_obs"] for item in items} == {"both"}
    assert all("geometry_obs" not in item.env_kwargs for item in plan_evals(depth, METHODS["geodiff"], run, record, dataset))


def test_recipe_levers_train_with_their_one_change_ema_and_goal_recordings(tmp_path):
    """``recipe``: each lever is the geodiff_prerecipe command plus its own change (a --policy field,
    --ema.type or the goal recording); an EMA run's evaluations roll out pretrained_model_ema and its
    record says so; a goal method trains on the -goal recording and is evaluated with goal_observable."""
    from benchmarks.harness.methods import METHODS, Method
    from benchmarks.harness.profiles import PROFILES
    from benchmarks.harness.runner import DatasetInfo, dataset_name, plan_evals, plan_train_run, split_recording
    from benchmarks.harness.suites import METAWORLD

    recipe = PROFILES["recipe"]
    meta = {"num_points": 512, "sigma_s": 0.002, "tasks": {"pick-place-v3": {"kept_seeds": [0, 3]}},
            "seeds": {"candidate_seed_range": [0, 50]}, "env": {"camera_names": "corner2"}}
    info = {"total_frames": 518, "total_episodes": 10}
    dataset = DatasetInfo("pick-place-v3", "x", tmp_path, "local/x", meta, info)
    base = plan_train_run(recipe, METHODS["geodiff_prerecipe"], dataset, 0, tmp_path).command
    for key, extra in (("geodiff_sample", ["--policy.prediction_type=sample"]), ("geodiff_ema", ["--ema.type=warmup"]),
                       ("geodiff_warmup500", ["--policy.scheduler_warmup_steps=500"])):
        command = plan_train_run(recipe, METHODS[key], dataset, 0, tmp_path).command
        changed = sorted(set(command) - set(base) - {a for a in command if a.startswith("--output_dir=")})
        assert changed == extra, key
    assert "--policy.scheduler_warmup_steps=30" not in plan_train_run(
        recipe, METHODS["geodiff_warmup500"], dataset, 0, tmp_path).command  # the method's value wins
    ema_run = plan_train_run(recipe, METHODS["geodiff_ema"], dataset, 0, tmp_path)
    items = plan_evals(recipe, METHODS["geodiff_ema"], ema_run, {"checkpoints": [1000, 2000]}, dataset)
    assert {item.checkpoint.name for item in items} == {"pretrained_model_ema"}
    assert plan_train_run(recipe, METHODS["geodiff"], dataset, 0, tmp_path).checkpoint(2000).name == "pretrained_model"

    # The final recipe names its own warm-up (the profile's 30 serves configs that set none) and reads
    # the goal where the cloud does not show it; the goal-blind variant never does.
    final = plan_train_run(recipe, METHODS["geodiff"], dataset, 0, tmp_path).command
    assert not any(a.startswith("--policy.scheduler_warmup_steps=") for a in final)
    assert "--policy.scheduler_warmup_steps=30" in base
    no_label = plan_train_run(recipe, METHODS["geodiff_no_task_label"], dataset, 0, tmp_path).command
    assert sorted(set(no_label) - set(final) - {a for a in no_label if a.startswith("--output_dir=")}) == [
        "--policy.use_task_label=false"]
    assert recipe.seeds_for("hand-insert-v3", "geodiff") == (0, 1)
    assert recipe.seeds_for("hand-insert-v3", "geodiff_no_task_label") == (0,)
    assert recipe.seeds_for("hand-insert-v3", "geodiff_eq16") == (0,)  # a per-task restriction
    assert recipe.seeds_for("pick-place-v3", "geodiff_eq16") == (0, 1)
    assert (recipe.seeds_for("hand-insert-v3", "dp3"), recipe.seeds_for("pick-place-v3", "dp3")) == ((0, 1), (0,))
    assert not recipe.runs_on("geodiff_no_task_label", "pick-place-v3")
    assert [METHODS["geodiff"].recording_for(t) for t in ("pick-place-v3", "shelf-place-v3")] == ["cloud-goal", "cloud"]
    assert METHODS["geodiff_goal_blind"].recording_for("pick-place-v3") == "cloud"
    with pytest.raises(ValueError, match="goal_observable"):
        Method("x", "x", "geodiff.json", goal_observable="always")

    goal = METHODS["geodiff_goal"]
    assert goal.recording_for("shelf-place-v3") == "cloud-goal" and split_recording("cloud-goal") == ("cloud", True)
    assert dataset_name(recipe, "pick-place-v3", goal.recording_for("pick-place-v3")) == (
        dataset_name(recipe, "pick-place-v3") + "-cloud-goal")
    kwargs = dict(demos=10, candidate_factor=5, max_steps=500, num_points=512, extra={})
    assert "--goal_observable=true" in METAWORLD.dataset_command("pick-place-v3", Path("/d"), "local/x",
                                                                 goal_observable=True, **kwargs)
    goal_meta = {**meta, "env": {**meta["env"], "goal_observable": True}}
    goal_dataset = DatasetInfo("pick-place-v3", "x-cloud-goal", tmp_path, "local/x", goal_meta, info)
    run = plan_train_run(recipe, goal, goal_dataset, 0, tmp_path)
    assert all(item.env_kwargs["goal_observable"] for item in plan_evals(recipe, goal, run, {"checkpoints": [2000]},
                                                                            goal_dataset))
    assert "goal_observable" not in plan_evals(recipe, METHODS["geodiff"], run, {"checkpoints": [2000]}, dataset)[0].env_kwargs


@pytest.mark.parametrize("study, least", [("recipe", 10), ("table4", 4), ("spread", 2), ("spread_long", 1),
                                         ("table4_t3", 1), ("table3_v2", 4)])
def test_committed_records_are_found_by_todays_methods(tmp_path, study, least):
    """Every committed run of a closed study (``recipe``: target rule 1; ``table4``, ``spread`` and
    ``spread_long``: rule 2; ``table4_t3``: rule 3; ``table3_v2``, in parts over sessions: today's) is planned again under its method name with its recorded key (configs, overrides,
    recordings and the pinned rule unchanged), so its records keep rendering and are never retrained.
    (``table4``'s records also hold its 20-episode part at rule 1, which 8620493's harness renders.)"""
    from benchmarks.harness.methods import METHODS
    from benchmarks.harness.profiles import PROFILES
    from benchmarks.harness.runner import dataset_name, load_dataset_info, plan_train_run

    profile, root = PROFILES[study], Path(__file__).resolve().parents[1] / f"benchmarks/results/{study}/records"
    planned = 0
    for path in sorted(root.glob("runs/*/*/seed*-*/train.json")):
        record = json.loads(path.read_text())
        method, task = METHODS[record["method"]], record["task"]
        name = dataset_name(profile, task, method.recording_for(task))
        dataset = load_dataset_info(task, name, root / "datasets" / name)
        assert dataset is not None, name
        if f"--dataset.repo_id={dataset.repo_id}" not in record["command"]:
            continue  # trained on other demos (table4's rule-1 part)
        assert plan_train_run(profile, method, dataset, record["seed"], tmp_path).key == record["key"], path
        planned += 1
    assert planned >= least


def test_demos_of_another_target_rule_never_share_a_dataset_name(tmp_path):
    """Meta-World demos recorded under today's target rule (geometry.TARGET_RULE_VERSION) are named
    apart from those of the closed studies (recipe and table3: rule 1, names as recorded; table4:
    rule 2, -t2; table4_t3: rule 3, -t3); recording a study's demos again under its names is refused; Adroit (no gripper
    opening) keeps its names."""
    from benchmarks.harness.profiles import PROFILES
    from benchmarks.harness.runner import BenchmarkError, dataset_name, ensure_dataset
    from lerobot_geodiff.geometry import TARGET_RULE_VERSION

    recipe, table4, adroit = PROFILES["recipe"], PROFILES["table4"], PROFILES["adroit"]
    assert dataset_name(recipe, "shelf-place-v3") == "shelf-place-v3-n10-c5-p512-m500"
    results = Path(__file__).resolve().parents[1] / "benchmarks/results"
    assert (results / "table3/records/datasets" / dataset_name(PROFILES["table3"], "soccer-v3")).is_dir()  # as recorded
    assert dataset_name(table4, "shelf-place-v3") == "shelf-place-v3-n10-c5-p512-m500-t2"
    assert (results / "table4/records/datasets" / dataset_name(table4, "shelf-place-v3")).is_dir()
    assert TARGET_RULE_VERSION > 3
    assert dataset_name(PROFILES["table4_t3"], "shelf-place-v3") == "shelf-place-v3-n10-c5-p512-m500-t3"
    today = PROFILES["table3_v2"]
    assert dataset_name(today, "shelf-place-v3") == f"shelf-place-v3-n10-c5-p512-m500-t{TARGET_RULE_VERSION}"
    assert dataset_name(today, "pick-place-v3", "cloud-goal").endswith(f"-t{TARGET_RULE_VERSION}-cloud-goal")
    assert dataset_name(adroit, "adroit-door") == dataset_name(recipe.replace(dataset_args=adroit.dataset_args), "adroit-door")
    assert "-t" not in dataset_name(adroit, "adroit-door").removeprefix("adroit-door")
    with pytest.raises(BenchmarkError, match="target rule 1, this checkout has"):
        ensure_dataset(recipe, "shelf-place-v3", tmp_path, print)
    assert not (tmp_path / "datasets").exists()


def test_table4_and_adroit_train_like_the_recipe(tmp_path):
    """``table4``'s GeoDiff runs are trained with ``recipe``'s command on the same demos, but with
    today's obstacle model: the recipe's closed study (obstacle model 3) keys its runs apart, and
    refuses to train a missing one rather than train today's model under its key; ``adroit``
    trains with the recipe's command on its own tasks and evaluates Adroit's 200-step episodes."""
    from benchmarks.harness.methods import METHODS
    from benchmarks.harness.profiles import PROFILES
    from benchmarks.harness.runner import OBSTACLE_MODEL_VERSION, BenchmarkError, DatasetInfo, plan_train_run, train_runs

    recipe, table4, adroit = PROFILES["recipe"], PROFILES["table4"], PROFILES["adroit"]
    meta = {"num_points": 512, "sigma_s": 0.002, "tasks": {"shelf-place-v3": {"kept_seeds": [0, 3]}},
            "seeds": {"candidate_seed_range": [0, 50]}, "env": {"camera_names": "corner2"}}
    dataset = DatasetInfo("shelf-place-v3", "x", tmp_path, "local/x", meta, {"total_frames": 893, "total_episodes": 10})
    runs = [plan_train_run(p, METHODS["geodiff"], dataset, 0, tmp_path / p.name) for p in (recipe, table4)]
    assert runs[0].command[:-1] == runs[1].command[:-1]
    assert recipe.obstacle_model == 3 < OBSTACLE_MODEL_VERSION and table4.obstacle_model is adroit.obstacle_model is None
    assert runs[0].key != runs[1].key and runs[1].stale is None and "obstacle model 3" in runs[0].stale
    with pytest.raises(BenchmarkError, match="not trained here"):
        train_runs([("x", runs[0])], recipe, print)
    dp3 = plan_train_run(recipe, METHODS["dp3"], dataset, 0, tmp_path / "recipe")  # no obstacles in its loss
    assert dp3.stale is None and dp3.key == plan_train_run(table4, METHODS["dp3"], dataset, 0, tmp_path).key
    assert table4.seeds_for("shelf-place-v3", "geodiff") == (0,) and table4.eval_episodes == 50
    assert adroit.tasks == ("adroit-door", "adroit-hammer", "adroit-pen") and adroit.episode_length == 200
    assert adroit.seeds_for("adroit-door", "dp3") == (0, 1) and adroit.seeds_for("adroit-pen", "geodiff") == (0,)
    assert (adroit.steps, adroit.batch_size, adroit.checkpoints) == (recipe.steps, recipe.batch_size, recipe.checkpoints)


def test_candidate_spread_reads_what_best_of_n_had_to_choose_from(tmp_path):
    """Two recorded decisions of N = 3 candidates: one with candidates 0 / +2 / -2 cm apart in x at
    the last step (spread 2 cm from their mean) and verdicts mixed, one collapsed (spread 0) whose
    candidates all collide; a one-candidate record (w/o selection) is not a spread."""
    from benchmarks.harness.report import candidate_spread

    positions = np.zeros((2, 3, 4, 3), dtype=np.float32)
    positions[0, 1, -1, 0], positions[0, 2, -1, 0] = 0.02, -0.02
    collides = np.array([[True, False, False], [True, True, True]])
    path = tmp_path / "heldout-step2-selection.npz"
    np.savez(path, positions=positions, collides=collides)
    single = tmp_path / "single-selection.npz"
    np.savez(single, positions=np.zeros((5, 1, 4, 3), np.float32), collides=np.zeros((5, 1), bool))
    out = candidate_spread([path, single])
    assert out["decisions"] == 2
    assert out["spread_cm_median"] == pytest.approx(1.0, abs=1e-5)  # median of 2 cm and 0 cm
    assert out["mixed_verdicts"] == 0.5 and out["all_colliding"] == 0.5
    assert candidate_spread([single]) is None and candidate_spread([]) is None


def _crafted_dataset(tmp_path: Path, task: str, frames: int, goal: bool = False):
    from benchmarks.harness.runner import DatasetInfo

    meta = {"num_points": 512, "sigma_s": 0.002, "tasks": {task: {"kept_seeds": [0, 3]}},
            "seeds": {"candidate_seed_range": [0, 50]}, "env": {"camera_names": "corner2", **({"goal_observable": True} if goal else {})}}
    return DatasetInfo(task, f"{task}-x", tmp_path / task, f"local/{task}", meta, {"total_frames": frames, "total_episodes": 10})


def test_table4_v2_reuses_table3_v2s_runs_and_evaluates_them_with_the_obstacle(tmp_path, monkeypatch):
    """``table4_v2`` (issue 45): GeoDiff's and DP3-style's runs are planned with table3_v2's command and
    key (so ``--reuse-runs`` links them); only the epsilon recipe trains. Every evaluation carries the
    task's obstacle (post / bar) in its env, key and file name, apart from table3_v2's plain ones on the
    same run; the variant guiding a lone candidate is skipped while the model cannot."""
    from benchmarks.harness.methods import METHODS, OBSTACLE_METHODS, get_methods, trained_methods
    from benchmarks.harness.profiles import PROFILES, Profile
    from benchmarks.harness.runner import plan_evals, plan_train_run, unsupported_guidance
    from benchmarks.harness.suites import env_config

    v3, v4 = PROFILES["table3_v2"], PROFILES["table4_v2"]
    assert v4.methods == OBSTACLE_METHODS and v4.tasks == ("pick-place-v3", "shelf-place-v3")
    assert [m.key for m in trained_methods(get_methods(v4.methods))] == [
        "geodiff", "dp3", "geodiff_epsilon", "geodiff_distractor", "dp3_distractor", "geodiff_boxaug", "geodiff_clutteraug",
        "geodiff_crop"]
    assert all(v4.seeds_for(t, m) == (0,) for t in v4.tasks for m in v4.methods)
    assert (v4.eval_episodes, v4.demo_episodes, v4.eval_seed) == (25, 0, v3.eval_seed)
    assert v4.obstacles == {"pick-place-v3": "bar", "shelf-place-v3": "bar"} and v3.obstacles == {}
    datasets = {"pick-place-v3": _crafted_dataset(tmp_path, "pick-place-v3", 518, goal=True),
                "shelf-place-v3": _crafted_dataset(tmp_path, "shelf-place-v3", 893)}
    for task, dataset in datasets.items():
        for key in ("geodiff", "dp3"):
            a, b = (plan_train_run(p, METHODS[key], dataset, 0, tmp_path) for p in (v3, v4))
            assert (a.key, a.command, a.run_dir) == (b.key, b.command, b.run_dir), (task, key)
        if task == "pick-place-v3":  # the encoder crop trains once, in table3_v2 (no bar there), and is linked
            crop = [plan_train_run(p, METHODS["geodiff_crop"], dataset, 0, tmp_path) for p in (v3, v4)]
            assert crop[0].key == crop[1].key != plan_train_run(v3, METHODS["geodiff"], dataset, 0, tmp_path).key
            assert "--policy.encoder_crop_radius=0.08" in crop[0].command
            assert v3.seeds_for(task, "geodiff_crop") == (0,) and not v3.runs_on("geodiff_crop", "shelf-place-v3")
        epsilon = plan_train_run(v4, METHODS["geodiff_epsilon"], dataset, 0, tmp_path)
        assert "--policy.prediction_type=epsilon" in epsilon.command
        assert epsilon.key != plan_train_run(v4, METHODS["geodiff"], dataset, 0, tmp_path).key

        run = plan_train_run(v4, METHODS["geodiff"], dataset, 0, tmp_path)
        record = {"checkpoints": [run.steps], "steps": run.steps}
        plain = plan_evals(v3, METHODS["geodiff"], run, record, dataset)
        kind = v4.obstacles[task]
        for key in ("geodiff", "geodiff_guided_final", "wo_physics_selection", "dp3"):
            items = plan_evals(v4, METHODS[key], run, record, dataset)
            assert [(i.split, i.seeds) for i in items] == [("heldout", list(range(100_000, 100_025)))]
            assert items[0].env_kwargs == {**plain[0].env_kwargs, "obstacle": kind}
            assert items[0].out.name == f"heldout-step{run.steps}-obstacle-{kind}.json"
            # the spread column: every variant that selects records its first episode's candidates
            assert items[0].record_selection == (key in ("geodiff", "geodiff_guided_final"))
        obstacle = plan_evals(v4, METHODS["geodiff"], run, record, dataset)[0]
        assert env_config(obstacle.env_type, obstacle.env_kwargs).obstacle == kind  # evaluate_job's --env.obstacle
        assert obstacle.key != plain[0].key and obstacle.out.parent == plain[0].out.parent != obstacle.out
        assert "obstacle" not in plain[0].env_kwargs and plain[0].out.name == f"heldout-step{run.steps}.json"
    assert "goal_observable" in plan_evals(v4, METHODS["dp3"], run, record, datasets["pick-place-v3"])[0].env_kwargs

    with pytest.raises(ValueError, match="fix"):
        Profile(name="x", label="x", tasks=("pick-place-v3",), steps=1, eval_env_kwargs={"pick-place-v3": {"task": "reach-v3"}})
    # The distractor-trained pair: the same demos recorded with the box (goal given on both tasks).
    from benchmarks.harness.runner import dataset_name, parse_recording
    from benchmarks.harness.suites import suite_for_task

    for key in ("geodiff_distractor", "distractor_ring_guided", "dp3_distractor"):
        assert METHODS[key].recording_for("shelf-place-v3") == "cloud-goal-dbar"
    assert parse_recording("cloud-goal-dbar") == ("cloud", True, "bar") and parse_recording("cloud") == ("cloud", False, None)
    with pytest.raises(ValueError, match="unknown recording"):
        parse_recording("cloud-dbar-extra")
    assert dataset_name(v4, "pick-place-v3", "cloud-goal-dbar").endswith("-t4-cloud-goal-dbar")
    command = suite_for_task("pick-place-v3").dataset_command(
        "pick-place-v3", tmp_path, "local/x", demos=10, candidate_factor=5, max_steps=500, num_points=512,
        extra={"distractor": "bar"}, goal_observable=True)
    assert "--distractor=bar" in command and "--goal_observable=true" in command
    pick_place_only = ("geodiff_ring", "slotfree", "slotfree_ring", "slotfree_ring_guided", "slotfree_wo_selection",
                       "slotfree_guided_only")
    assert v4.method_tasks == {key: ("pick-place-v3",) for key in pick_place_only}
    assert not any(v4.runs_on(key, "shelf-place-v3") for key in pick_place_only)
    # The slot-free variants evaluate geodiff's weights with the slots out of F.
    assert all(METHODS[key].train_key == "geodiff" and METHODS[key].eval_overrides["condition_on_other_clusters"] is False
               for key in pick_place_only[1:])
    guided_alone = get_methods(["guided_final_wo_selection"])
    assert guided_alone[0].guides_without_selection and not any(
        m.guides_without_selection
        for m in get_methods([k for k in OBSTACLE_METHODS
                             if k != "guided_final_wo_selection" and not k.endswith("_guided_only")]))
    import lerobot_geodiff.modeling_geodiff as modeling

    monkeypatch.delattr(modeling, "GUIDES_WITHOUT_SELECTION", raising=False)
    assert "guided_final_wo_selection not evaluated" in unsupported_guidance(guided_alone)
    assert unsupported_guidance(get_methods(["geodiff_guided_final", "wo_physics_selection"])) is None
    monkeypatch.setattr(modeling, "GUIDES_WITHOUT_SELECTION", True, raising=False)
    assert unsupported_guidance(guided_alone) is None


def test_report_renders_the_obstacle_columns_with_wilson_intervals(tmp_path):
    """Crafted table4_v2 records: per task and pooled, success, CR % obstacle, the robot's other
    contacts (an episode that touched only the obstacle is not one) and the carried object's, with
    Wilson intervals, beside the candidates' spread; the plain Table IV section is left out, and a
    profile without an obstacle renders none of it."""
    from benchmarks.harness.methods import get_methods
    from benchmarks.harness.profiles import PROFILES
    from benchmarks.harness.report import build_results, obstacle_columns, render_markdown
    from benchmarks.harness.runner import Invocation, plan_evals, plan_train_run

    profile = PROFILES["table4_v2"].replace(methods=("geodiff_guided_final", "geodiff", "wo_physics_selection"))
    methods = get_methods(profile.methods)
    datasets = {"pick-place-v3": _crafted_dataset(tmp_path, "pick-place-v3", 518),
                "shelf-place-v3": _crafted_dataset(tmp_path, "shelf-place-v3", 893)}

    def episodes(task: str, variant: str) -> list[dict]:
        # pick-place: 10 of 25 succeed; 8 touch the obstacle (the robot: 5 of them only it, 3 the
        # table fixture too); 2 more a robot contact elsewhere; 1 carried object against the obstacle.
        out = []
        for i in range(25):
            robot = {"right_hand>geodiff_obstacle": 4} if i < 8 else {}
            if 5 <= i < 8 or 8 <= i < 10:
                robot["rightpad>table"] = 2
            carried = {"objGeom>geodiff_obstacle": 1} if i == 24 else {}
            touched = {**({"right_hand>geodiff_obstacle": 4} if i < 8 else {}), **carried}
            if task == "shelf-place-v3":  # everything touches the bar; none succeeds
                robot, touched = {"right_hand>geodiff_obstacle": 1}, {"right_hand>geodiff_obstacle": 1}
            out.append({"success": task == "pick-place-v3" and i < 10, "collided": False, "chunks_checked": 1,
                        "steps": 500, "decision_ms": [100.0], "step_ms": 20.0,
                        "contact_collided": bool(robot), "contact_bodies": robot,
                        "object_contact_collided": bool(carried), "object_contact_bodies": carried,
                        "obstacle_contact_collided": bool(touched), "obstacle_contact_bodies": touched})
        return out

    records, items = {}, []
    for task, dataset in datasets.items():
        run = plan_train_run(profile, methods[1], dataset, 0, tmp_path)
        record = {"checkpoints": [run.steps], "steps": run.steps, "key": run.key}
        records[("geodiff", task, 0)] = (run, record)
        for method in methods:
            for item in plan_evals(profile, method, run, record, dataset):
                eps = episodes(task, method.key)
                item.out.parent.mkdir(parents=True, exist_ok=True)
                item.out.write_text(json.dumps({"key": item.key, "item": {"seeds": item.seeds, "env_kwargs": item.env_kwargs},
                                                "episodes": eps, "summary": summarize(eps)}))
                if item.record_selection:  # two decisions of 5 candidates, 2 cm and 0 cm apart
                    positions = np.zeros((2, 5, 4, 3), np.float32)
                    positions[0, 1, -1, 0], positions[0, 2, -1, 0] = 0.02, -0.02
                    np.savez(item.selection_path, positions=positions, collides=np.zeros((2, 5), bool))
                items.append(item)
    res = build_results(profile, tmp_path, methods, datasets, records, items, Invocation())
    cols = res["results"]["geodiff"]["pick-place-v3"]["obstacle"]
    assert {k: (v["count"], v["n"]) for k, v in cols.items()} == {
        "success": (10, 25), "obstacle": (9, 25), "robot_other": (5, 25), "object_other": (0, 25), "any_contact": (11, 25)}
    assert cols["obstacle"]["ci95"] == pytest.approx(list(wilson_interval(9, 25)))
    pooled = res["obstacle_pooled"]["wo_physics_selection"]
    assert (pooled["success"]["count"], pooled["success"]["n"], pooled["obstacle"]["count"]) == (10, 50, 34)
    md = render_markdown(res)
    assert "## On layouts with an obstacle no demo had (Table IV v2 layout)" in md and "CR % obstacle" in md
    assert "pick-place: `--env.obstacle=bar`, shelf-place: `--env.obstacle=bar`" in md
    lo, hi = (round(100 * x) for x in wilson_interval(9, 25))
    row = next(line for line in md.splitlines() if line.startswith("| pick-place (bar) | GeoDiff + guidance, last step too |"))
    assert "| 25 | 40 [" in row and f"| 36 [{lo}-{hi}] | 20 [" in row and "| 0 [0-13] |" in row and "| 1.00 / " in row
    alone = next(line for line in md.splitlines() if line.startswith("|  | w/o physics selection |"))
    assert "| - | - |" in alone  # one candidate: no spread
    assert next(line for line in md.splitlines() if line.startswith("| all, pooled |")).startswith(
        "| all, pooled | GeoDiff + guidance, last step too | 50 | 20 [")
    assert "right_hand>geodiff_obstacle" in md and "Table IV layout)" not in md

    res["profile"]["eval_env_kwargs"] = {}
    assert "Table IV v2 layout" not in render_markdown(res) and "Table IV layout)" in render_markdown(res)
    assert obstacle_columns([{"success": True, "obstacle_contact_collided": None}]) is None


def test_fig4_v2_plans_the_convergence_curve_every_hundred_epochs(tmp_path):
    """``fig4_v2`` (issue 43 item 2): pick-place to 1000 epochs (8094 steps on 518 frames at batch 64),
    ten checkpoints ~100 epochs apart, 20 held-out layouts at each and the 10 demo layouts at the final."""
    from benchmarks.harness.methods import METHODS
    from benchmarks.harness.profiles import PROFILES
    from benchmarks.harness.runner import plan_evals, plan_train_run

    profile, v3 = PROFILES["fig4_v2"], PROFILES["table3_v2"]
    dataset = _crafted_dataset(tmp_path, "pick-place-v3", 518, goal=True)
    dataset.meta["tasks"]["pick-place-v3"]["kept_seeds"] = list(range(10))
    for key in ("geodiff", "dp3"):
        run = plan_train_run(profile, METHODS[key], dataset, 0, tmp_path)
        assert run.steps == 8094 and run.key != plan_train_run(v3, METHODS[key], dataset, 0, tmp_path).key
        steps = profile.checkpoint_steps(run.steps)
        assert steps == [810 * k for k in range(1, 10)] + [8094]
        items = plan_evals(profile, METHODS[key], run, {"checkpoints": steps, "steps": run.steps}, dataset)
        held = {i.step: i.seeds for i in items if i.split == "heldout"}
        assert sorted(held) == steps and all(seeds == list(range(100_000, 100_020)) for seeds in held.values())
        assert [(i.step, len(i.seeds)) for i in items if i.split == "demo"] == [(8094, 10)]
