"""Adroit MPPI expert and dataset generation: tiny real run round trip, the keep-only-successes rule
(with an injected fake expert), resume after a kill, existing-output errors, the CLI, and the Hub
push at the huggingface_hub boundary (no network).

Budgets are tiny (MPPI horizon 4-8, 4-8 samples, episodes of 5-15 steps, 128-point clouds from
64 x 64 depth); the one full-budget run is the Door expert's success (~15 s), which must not be
skipped: it is the only check that the MPPI expert solves a task.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

import lerobot_geodiff  # noqa: F401
from lerobot.datasets import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics
from lerobot_geodiff.data import adroit_dataset
from lerobot_geodiff.data.adroit_dataset import (
    AdroitDemoConfig,
    generate_adroit_dataset,
    push_adroit_dataset_to_hub,
    select_demos,
)
from lerobot_geodiff.data.adroit_expert import (
    DoorCost,
    ExpertEpisode,
    MPPIConfig,
    MPPIPlanner,
    low_pass,
    replay_open_loop,
    replay_robustness,
    run_expert_episode,
)
from lerobot_geodiff.data.generator import DatasetGenerationError, load_geodiff_meta
from lerobot_geodiff.envs.adroit_pc import TASKS, AdroitPointCloudEnv
from lerobot_geodiff.geometry import geometric_feature_dim, geometric_feature_vector

SCRIPT = Path(__file__).resolve().parents[1] / "datasets_scripts" / "make_adroit_dataset.py"
TINY_MPPI = MPPIConfig(horizon=4, num_samples=4, num_knots=2)


def tiny_config(output: Path, **overrides) -> AdroitDemoConfig:
    kwargs = dict(
        task="door",
        output=output,
        repo_id="local/adroit_tiny_{task}",
        episodes_per_task=2,
        candidate_factor=2,
        max_steps=8,
        expert_retries=0,
        mppi=TINY_MPPI,
        num_points=128,
        depth_size=64,
        require_success=False,
        show_progress=False,
    )
    kwargs.update(overrides)
    return AdroitDemoConfig(**kwargs)


def fake_expert(successful_seeds: set[int], steps: int = 5, calls: list | None = None):
    """An expert that holds the hand still for ``steps`` steps (real states, so frames render) and
    claims success on ``successful_seeds`` only."""

    def expert(env: AdroitPointCloudEnv, seed: int, attempt: int) -> ExpertEpisode:
        if calls is not None:
            calls.append((seed, attempt))
        env.reset(seed=seed)
        hold = np.clip((env.data.qpos[: env.action_dim] - env.unwrapped_adroit.act_mean) / env.unwrapped_adroit.act_rng, -1, 1)
        states, actions = [], []
        for _ in range(steps):
            states.append(env.get_physics_state())
            actions.append(hold.astype(np.float32))
            env.unwrapped_adroit.step(hold)
        success = seed in successful_seeds
        successes = np.zeros(steps, dtype=bool)
        successes[-1] = success
        return ExpertEpisode(
            task=env.task, seed=seed, actions=np.stack(actions), states=np.stack(states), successes=successes,
            progress=np.linspace(0, 1 if success else 0.5, steps), success=success,
            first_success_step=steps - 1 if success else -1, wall_time_s=0.0, expert_seed=seed,
            extra={"rewards": np.zeros(steps, dtype=np.float32)},
        )

    return expert


# ------------------------------------------------------------------------------------------ expert


def test_mppi_makes_measurable_progress_on_door_with_a_tiny_budget():
    env = AdroitPointCloudEnv("door", num_points=64, depth_height=32, depth_width=32)
    try:
        env.reset(seed=0)
        cost = DoorCost(env.model)
        start = cost.measure(env.data)
        planner = MPPIPlanner(env, MPPIConfig(horizon=8, num_samples=8, num_knots=3), seed=0)
        planner.reset()
        # The plan starts from the hold action: its servo targets are the current joint positions.
        np.testing.assert_allclose(
            env.unwrapped_adroit.act_mean + planner.plan[0] * env.unwrapped_adroit.act_rng, env.data.qpos[:28], atol=1e-9
        )
        for _ in range(20):
            action, info = planner.act()
            assert action.shape == (28,) and np.isfinite(action).all() and np.abs(action).max() <= 1
            env.unwrapped_adroit.step(action)
        planner.close()
        end = cost.measure(env.data)
        reach = lambda f: np.linalg.norm(f[0:3] - f[3:6])  # noqa: E731
        assert reach(end) < 0.5 * reach(start)  # 0.34 m -> ~0.09 m measured
        assert cost.cost(end) < cost.cost(start) - 1.0
    finally:
        env.close()


def test_noise_is_zero_at_the_first_step_and_for_the_nominal_sample():
    env = AdroitPointCloudEnv("pen", num_points=32, depth_height=16, depth_width=16)
    try:
        env.reset(seed=0)
        planner = MPPIPlanner(env, MPPIConfig(horizon=9, num_samples=6, num_knots=3, noise_sigma=0.3), seed=1)
        noise = planner._sample_noise()
        planner.close()
        assert noise.shape == (6, 9, 24)
        assert np.all(noise[:, 0] == 0) and np.all(noise[0] == 0)
        assert noise[1:, 1:].std() > 0.05
        # Piecewise linear between knots at t = 0, 4, 8.
        np.testing.assert_allclose(noise[:, 2], 0.5 * (noise[:, 0] + noise[:, 4]), atol=1e-12)
    finally:
        env.close()
    filtered = low_pass(np.ones((1, 3, 2)), np.zeros(2), alpha=0.5)
    np.testing.assert_allclose(filtered[0, :, 0], [0.5, 0.75, 0.875])


def test_mppi_door_expert_succeeds():
    env = AdroitPointCloudEnv("door")
    try:
        episode = run_expert_episode(env, seed=1, max_steps=150)  # measured: success at step 53, ~13 s
        assert episode.success and episode.successes[episode.first_success_step]
        assert episode.num_steps == episode.first_success_step + 1
        # Open-loop replay without noise is the demo itself: success at the same step.
        replay = replay_open_loop(env, 1, episode.actions, 0.0)
        assert replay == {"success": True, "first_success_step": episode.first_success_step,
                          "steps": episode.num_steps}
        report = replay_robustness(env, 1, episode.actions, 0.0, 3)
        assert report["successes"] == 3 and report["first_success_steps"] == [episode.first_success_step] * 3
        # Noisy replays are seeded: the same report twice.
        noisy = [replay_robustness(env, 1, episode.actions, 0.05, 2) for _ in range(2)]
        assert noisy[0] == noisy[1] and noisy[0]["replays"] == 2
    finally:
        env.close()


# ------------------------------------------------------------------------------------------ dataset


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    """A real (tiny-budget MPPI) door dataset: 2 kept of 4 candidates, no success required."""
    root = tmp_path_factory.mktemp("adroit") / "door"
    generate_adroit_dataset(tiny_config(root))
    return root


def test_tiny_dataset_round_trip(tiny_dataset):
    dataset = LeRobotDataset("local/adroit_tiny_door", root=tiny_dataset)
    assert dataset.meta.total_episodes == 2 and dataset.meta.total_frames == 16
    assert dataset.fps == 100
    shapes = {key: tuple(spec["shape"]) for key, spec in dataset.features.items()}
    assert shapes["observation.pointcloud"] == (128, 3)
    assert shapes["observation.state"] == (31,)
    assert shapes["observation.geometry"] == (geometric_feature_dim(4),)
    assert shapes["action"] == (28,) and shapes["label.target_position"] == (3,)
    assert dataset.features["observation.state"]["names"][:4] == ["palm_x", "palm_y", "palm_z", "ARTz"]

    meta = load_geodiff_meta(tiny_dataset)
    frame = dataset[3]
    assert frame["task"] == TASKS["door"].description
    cloud, state = frame["observation.pointcloud"].numpy(), frame["observation.state"].numpy()
    assert np.isfinite(cloud).all() and np.isfinite(state).all()
    params = adroit_dataset.adroit_geometry_params()
    np.testing.assert_allclose(
        frame["observation.geometry"].numpy(),
        geometric_feature_vector(cloud, state[:3], params, robot_mask=frame["observation.pointcloud_robot_mask"].numpy()).vector,
        atol=1e-6,
    )
    assert np.abs(frame["action"].numpy()).max() <= 1.0
    # Frame t's observation is the state the expert chose action t in: the palm is the FK of the joints.
    fk = AdroitForwardKinematics("door")
    np.testing.assert_allclose(fk.positions(torch.from_numpy(state[3:].astype(np.float64)), normalized=False).numpy(),
                               state[:3], atol=1e-4)

    assert meta["action_space"] == "joint" and meta["fps"] == 100 and meta["env"]["type"] == "adroit_pc"
    # The Meta-World rule, recomputed here: per-episode median kappa of the FK palm paths of the
    # stored actions (floored at 1e-4), d_max = max palm-to-handle distance (floored at D_MAX_FLOOR).
    table = dataset.hf_dataset.with_format("numpy")[:]
    episodes = np.asarray(table["episode_index"]).reshape(-1)
    kappas, distances = [], []
    for e in np.unique(episodes):
        rows = episodes == e
        path = fk.positions(torch.from_numpy(np.asarray(table["action"])[rows].astype(np.float64))).numpy()
        kappas.append(np.linalg.norm(path[2:] - 2 * path[1:-1] + path[:-2], axis=1).mean() if len(path) >= 3 else 0.0)
        states, targets = np.asarray(table["observation.state"])[rows], np.asarray(table["label.target_position"])[rows]
        distances.append(np.linalg.norm(states[0, :3] - targets[0]))
    assert meta["sigma_s"] == pytest.approx(max(float(np.median(kappas)), 1e-4), rel=1e-6)
    assert meta["d_max"] == pytest.approx(max(max(distances), adroit_dataset.D_MAX_FLOOR), rel=1e-5)
    assert meta["physics"]["sigma_s_mode"] == "episode"
    assert meta["geometry_params"]["eps"] == params.eps
    assert meta["kinematics"]["site"] == "S_grasp"
    assert meta["seeds"]["candidate_seed_range"] == [0, 4]
    assert meta["tasks"]["door"]["candidates"] == 4 and meta["tasks"]["door"]["kept"] == 2
    assert [e["seed"] for e in meta["episodes"]] == meta["tasks"]["door"]["selection_order"]
    # LeRobot types the cloud and the geometry as STATE features; labels are not policy inputs.
    policy_features = dataset_to_policy_features(dataset.features)
    assert "observation.pointcloud" in policy_features and "label.target_position" not in policy_features


def test_default_geometry_preset_is_accepted_by_the_policy(tiny_dataset):
    """The default "table" preset (the Adroit table top as the target region) is what a policy
    configured with the dataset's geometry overrides (the harness's, docs/usage's flags) clusters
    with; a policy left at Meta-World's region is refused with the fields to set."""
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.dataset_config import _check_geometry_params

    recorded = load_geodiff_meta(tiny_dataset)["geometry_params"]
    table = json.loads(json.dumps(dataclasses.asdict(adroit_dataset.adroit_geometry_params("table"))))
    assert recorded == table and table["target_region_low"] == [-0.45, -0.45, 0.0] and table["grasp_offset"] == [0, 0, 0]
    overrides = GeodiffConfig().geometry_overrides(recorded)
    assert set(overrides) == {"ee_exclusion_radius", "max_target_radius", "target_region_low", "target_region_high",
                              "grasp_offset", "gripper_state_index"}
    _check_geometry_params(GeodiffConfig(**overrides), recorded)
    _check_geometry_params(GeodiffConfig(**overrides, action_space="joint", kinematics_task="door"), recorded)
    with pytest.raises(ValueError, match="target_region"):
        _check_geometry_params(GeodiffConfig(ee_exclusion_radius=0.10, gripper_state_index=None), recorded)
    legacy = json.loads(json.dumps(dataclasses.asdict(adroit_dataset.adroit_geometry_params("policy"))))
    _check_geometry_params(GeodiffConfig(ee_exclusion_radius=0.10, gripper_state_index=None), legacy)


def test_policy_refuses_to_read_joint_actions_as_end_effector_deltas(tiny_dataset):
    """resolve_physics_constants checks the dataset's action space even when sigma_s/d_max are given."""
    from types import SimpleNamespace

    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.dataset_config import resolve_physics_constants

    meta = SimpleNamespace(root=tiny_dataset, repo_id="local/x")
    geometry = GeodiffConfig().geometry_overrides(load_geodiff_meta(tiny_dataset)["geometry_params"])  # the table preset
    with pytest.raises(ValueError, match="action_space=joint --policy.kinematics_task=door"):
        resolve_physics_constants(GeodiffConfig(**geometry, sigma_s=1e-3, d_max=0.5), meta)
    with pytest.raises(ValueError, match="kinematics_task=door"):
        resolve_physics_constants(GeodiffConfig(**geometry, action_space="joint",
                                                kinematics_task="pen"), meta)
    config = GeodiffConfig(**geometry, action_space="joint", kinematics_task="door")
    resolve_physics_constants(config, meta)
    recorded = load_geodiff_meta(tiny_dataset)
    assert config.sigma_s == pytest.approx(recorded["sigma_s"]) and config.d_max == pytest.approx(recorded["d_max"])


def test_only_successes_are_kept_when_required(tmp_path):
    calls: list = []
    config = tiny_config(tmp_path / "door", require_success=True, expert=fake_expert({1, 3}, calls=calls))
    generate_adroit_dataset(config)
    meta = load_geodiff_meta(config.output)
    assert sorted(meta["tasks"]["door"]["kept_seeds"]) == [1, 3]
    assert meta["tasks"]["door"]["successes"] == 2 and meta["tasks"]["door"]["kept_failures"] == []
    assert all(e["success"] for e in meta["episodes"])

    # Fewer successes than N: keep fewer; none: refuse to write an empty dataset. Retries reseed.
    calls.clear()
    few = tiny_config(tmp_path / "few", require_success=True, expert_retries=1, expert=fake_expert({2}, calls=calls))
    generate_adroit_dataset(few)
    assert load_geodiff_meta(few.output)["tasks"]["door"]["kept_seeds"] == [2]
    assert sorted(calls) == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (3, 0), (3, 1)]
    with pytest.raises(DatasetGenerationError, match="no candidate qualifies"):
        generate_adroit_dataset(tiny_config(tmp_path / "none", require_success=True, expert=fake_expert(set())))


def test_hammer_successes_must_strike_with_the_head():
    def record(seed, success, head, step=10):
        return {"seed": seed, "success": success, "first_success_step": step, "kappa": 0.01, "length": step + 1,
                "final_progress": 1.0 if success else 0.2, "layout": [0.05, 0.0, 0.1 + seed / 100],
                "hammer_strike": {"head_strike": head}}

    candidates = [record(0, True, False), record(1, True, True), record(2, False, False), record(3, True, True)]
    kept, _ = select_demos(candidates, 3, 0.1, require_success=True, task="hammer")
    assert sorted(kept) == [1, 3]
    kept, _ = select_demos(candidates, 3, 0.1, require_success=True, task="hammer", require_head_strike=False)
    assert sorted(kept) == [0, 1, 3]
    kept, _ = select_demos(candidates, 4, 0.1, require_success=False, task="hammer")
    assert kept[:2] in ([1, 3], [3, 1]) and sorted(kept) == [0, 1, 2, 3]


def test_resume_after_a_kill_continues_without_redoing_candidates(tmp_path, monkeypatch):
    root = tmp_path / "door"
    calls: list = []
    expert = fake_expert({0, 1, 2, 3}, calls=calls)
    real_run_candidate = adroit_dataset.AdroitDemoGenerator._run_candidate

    def run_then_die(self, task, env, seed, fk):
        if seed == 2:
            raise KeyboardInterrupt  # killed while planning the third candidate
        return real_run_candidate(self, task, env, seed, fk)

    monkeypatch.setattr(adroit_dataset.AdroitDemoGenerator, "_run_candidate", run_then_die)
    with pytest.raises(KeyboardInterrupt):
        generate_adroit_dataset(tiny_config(root, expert=expert))
    monkeypatch.setattr(adroit_dataset.AdroitDemoGenerator, "_run_candidate", real_run_candidate)
    progress = json.loads((Path(str(root) + ".geodiff-work") / "progress.json").read_text())
    assert [c["seed"] for c in progress["tasks"]["door"]["candidates"]] == [0, 1]

    with pytest.raises(DatasetGenerationError, match="already exist"):  # the work dir counts as output
        generate_adroit_dataset(tiny_config(root, expert=expert))
    with pytest.raises(DatasetGenerationError, match="differ"):  # resume with other settings
        generate_adroit_dataset(tiny_config(root, expert=expert, resume=True, max_steps=9))
    calls.clear()
    generate_adroit_dataset(tiny_config(root, expert=expert, resume=True))
    assert sorted(seed for seed, _ in calls) == [2, 3]  # finished candidates were not re-planned
    meta = load_geodiff_meta(root)
    assert meta["tasks"]["door"]["candidates"] == 4
    assert LeRobotDataset("local/adroit_tiny_door", root=root).meta.total_episodes == 2
    assert not Path(str(root) + ".geodiff-work").exists()
    # Resuming a finished output is a no-op.
    calls.clear()
    generate_adroit_dataset(tiny_config(root, expert=expert, resume=True))
    assert calls == []


def test_existing_output_errors_overwrite_and_cli(tiny_dataset, tmp_path, capsys):
    with pytest.raises(DatasetGenerationError, match="already exist"):
        generate_adroit_dataset(tiny_config(tiny_dataset))
    spec = importlib.util.spec_from_file_location("make_adroit_dataset", SCRIPT)
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    # The CLI writes OUTPUT/<task>: the tiny dataset's parent makes OUTPUT/door exist already.
    argv = ["--tasks=door", f"--output={tiny_dataset.parent}", "--repo_id=local/adroit_tiny_{task}", "--show_progress=false"]
    assert cli.main(argv) == 2
    assert "already exist" in capsys.readouterr().err
    assert cli.main(["--tasks=relocate", f"--output={tmp_path}"]) == 2
    assert cli.main(["--tasks=door,pen", f"--output={tmp_path}", "--repo_id=org/fixed"]) == 2
    assert "placeholder" in capsys.readouterr().err

    # overwrite regenerates (fake expert through the config: the CLI has no injection point).
    fresh = tmp_path / "door"
    generate_adroit_dataset(tiny_config(fresh, expert=fake_expert({0})))
    generate_adroit_dataset(tiny_config(fresh, expert=fake_expert({0, 1}), overwrite=True))
    assert load_geodiff_meta(fresh)["tasks"]["door"]["successes"] == 2
    not_a_dataset = tmp_path / "notes"
    not_a_dataset.mkdir()
    (not_a_dataset / "keep.txt").write_text("mine")
    with pytest.raises(DatasetGenerationError, match="not a LeRobot dataset"):
        generate_adroit_dataset(tiny_config(not_a_dataset, expert=fake_expert({0}), overwrite=True))
    assert (not_a_dataset / "keep.txt").is_file()


def test_push_to_hub_goes_through_lerobot_to_huggingface_hub(tiny_dataset, monkeypatch):
    import huggingface_hub
    import huggingface_hub.repocard

    calls: dict[str, list] = {}

    def recorder(name):
        def method(*args, **kwargs):
            calls.setdefault(name, []).append(kwargs)

        return method

    for name in ("create_repo", "upload_folder", "upload_large_folder", "create_tag", "delete_tag", "create_branch"):
        monkeypatch.setattr(huggingface_hub.HfApi, name, recorder(name))
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)
    monkeypatch.setattr(
        huggingface_hub.repocard,
        "upload_file",
        lambda **kwargs: calls.setdefault("card", []).append(Path(kwargs["path_or_fileobj"]).read_text()),
    )

    push_adroit_dataset_to_hub(tiny_dataset, "my-org/adroit-door")
    assert calls["create_repo"][0]["repo_id"] == "my-org/adroit-door"
    assert calls["create_repo"][0]["repo_type"] == "dataset"
    assert Path(calls["upload_folder"][0]["folder_path"]) == tiny_dataset
    card = calls["card"][0]
    assert "LeRobot" in card and "adroit-door" in card and "point-cloud" in card
    assert calls["create_tag"][0]["tag"].startswith("v3")
    with pytest.raises(ValueError, match="ORG/NAME"):
        push_adroit_dataset_to_hub(tiny_dataset, "no-slash")


def test_depth_recording_gives_the_env_cloud_from_recorded_depth(tmp_path):
    """``geometry_obs="both"`` on Adroit: the door's ``fixed`` camera as a LeRobot depth feature +
    the env's calibration file; the processor's cloud from the recorded depth (read in metres, the
    env's crop box, P and table margin) equals the stored env cloud bit for bit on every frame."""
    import dataclasses

    import torch
    from lerobot.datasets import LeRobotDataset

    from lerobot_geodiff.calibration import CALIBRATION_RELPATH, Calibration
    from lerobot_geodiff.depth_cloud import SupportPlaneParams
    from lerobot_geodiff.processor_geodiff import DepthToPointCloudProcessorStep

    root = tmp_path / "door"
    generate_adroit_dataset(tiny_config(root, episodes_per_task=1, candidate_factor=1, geometry_obs="both",
                                        expert=fake_expert({0})))
    key = "observation.images.fixed_depth"
    dataset = LeRobotDataset("local/adroit_tiny_door", root=root, depth_output_unit="m")
    assert dataset.meta.depth_keys == [key] and tuple(dataset.meta.features[key]["shape"]) == (64, 64, 1)
    env = AdroitPointCloudEnv("door", num_points=128, depth_height=64, depth_width=64)
    env.reset(seed=0)
    calibration, spec = env.depth_calibration(), env.cloud_spec
    env.close()
    assert Calibration.read(root / CALIBRATION_RELPATH) == calibration
    step = DepthToPointCloudProcessorStep(
        depth_keys=(key,), calibration=calibration.to_dict(), depth_unit="m", num_points=128,
        workspace_low=spec.workspace_low, workspace_high=spec.workspace_high,
        support_plane=dataclasses.asdict(SupportPlaneParams(margin=spec.table_margin)),
    )
    frames = [dataset[i] for i in range(len(dataset))]
    clouds = step.observation({key: torch.stack([f[key] for f in frames])})["observation.pointcloud"]
    assert len(frames) == 5
    for cloud, frame in zip(clouds, frames, strict=True):
        np.testing.assert_array_equal(cloud.numpy(), frame["observation.pointcloud"].numpy())


# ---------------------------------------------------------------------------- issue 44: the levers

LEVER_MPPI = MPPIConfig(horizon=8, num_samples=8, num_knots=3)


def test_gap_cost_adds_exactly_its_term_and_zero_skips_it(monkeypatch):
    """``mppi.gap_cost``: the rollout cost gains gap_cost x sum_t RMS(a_exec[t] - hold(q[t])), q[t]
    the joints before step t; at 0 (the default) the term is never computed (today's planner bit
    for bit, checked against the code before the option)."""
    env = AdroitPointCloudEnv("door", num_points=32, depth_height=16, depth_width=16)
    try:
        env.reset(seed=2)
        state = env.get_physics_state()
        plain = MPPIPlanner(env, LEVER_MPPI, seed=0)
        weighted = MPPIPlanner(env, dataclasses.replace(LEVER_MPPI, gap_cost=0.7), seed=0)
        for planner in (plain, weighted):
            planner.reset()
        candidates = np.clip(plain.plan[None] + plain._sample_noise(), -1, 1)
        base, _ = plain.rollout_costs(state, candidates)
        costs, _ = weighted.rollout_costs(state, candidates)
        # The gap by hand: roll out the filtered actions, read the joints before every step.
        executed = np.clip(low_pass(candidates, plain.last_executed, LEVER_MPPI.filter_alpha), -1, 1)
        sim = env.unwrapped_adroit
        gaps = np.empty(candidates.shape[:2])
        for k in range(len(candidates)):
            env.set_physics_state(state)
            for t in range(LEVER_MPPI.horizon):
                hold = np.clip((env.data.qpos[:28] - sim.act_mean) / sim.act_rng, -1, 1)
                gaps[k, t] = np.sqrt(np.mean((executed[k, t] - hold) ** 2))
                sim.step(executed[k, t])
        np.testing.assert_allclose(costs - base, 0.7 * gaps.sum(axis=1), rtol=1e-9, atol=1e-9)
        for planner in (plain, weighted):
            planner.close()

        def never(*args, **kwargs):
            raise AssertionError("gap term computed with gap_cost=0")

        monkeypatch.setattr(MPPIPlanner, "target_joint_gap", never)
        env.reset(seed=2)
        planner = MPPIPlanner(env, MPPIConfig(horizon=8, num_samples=8, gap_cost=0.0), seed=0)
        planner.act()
        planner.close()
    finally:
        env.close()
    assert "gap_cost" not in MPPIConfig().signature() and MPPIConfig(gap_cost=1.0).signature()["gap_cost"] == 1.0
    with pytest.raises(ValueError, match="gap_cost"):
        MPPIConfig(gap_cost=-1.0)


def test_action_repeat_and_dart_noise_in_the_expert():
    """``action_repeat=2``: states[t + 1] is two env steps of executed[t] (the planner's rollouts
    hold its actions as long). ``dart_noise``: the simulator gets clip(label + N(0, sigma)), the
    label is the clean planner action (a fresh planner fed the recorded states gives them again)."""
    from lerobot_geodiff.data.adroit_expert import DART_SEED_SALT

    env = AdroitPointCloudEnv("door", num_points=32, depth_height=16, depth_width=16)
    try:
        episode = run_expert_episode(env, 4, LEVER_MPPI, max_steps=5, action_repeat=2, dart_noise=0.1)
        assert episode.num_steps == 5 and episode.action_repeat == 2
        noise = np.random.default_rng([4, DART_SEED_SALT]).normal(0.0, 0.1, size=(5, 28))
        np.testing.assert_array_equal(episode.executed, np.clip(episode.actions + noise, -1, 1).astype(np.float32))
        assert np.abs(episode.executed - episode.actions).max() > 0.05
        sim = env.unwrapped_adroit
        for t in range(4):
            env.set_physics_state(episode.states[t])
            for _ in range(2):
                sim.step(episode.executed[t])
            np.testing.assert_array_equal(env.get_physics_state()[1:], episode.states[t + 1][1:])
        # The labels: what the planner chose from those states, without noise.
        env.reset(seed=4)
        planner = MPPIPlanner(env, LEVER_MPPI, seed=4, action_repeat=2)
        assert planner.substeps == 2 * sim.frame_skip
        planner.reset()
        for t in range(5):
            env.set_physics_state(episode.states[t])
            action, _ = planner.act()
            np.testing.assert_array_equal(action, episode.actions[t])
        planner.close()
        # No noise, no repeat: no executed_actions, and the same planner samples.
        clean = run_expert_episode(env, 4, LEVER_MPPI, max_steps=3)
        assert clean.executed_actions is None and clean.action_repeat == 1
        np.testing.assert_array_equal(clean.executed, clean.actions)
    finally:
        env.close()


def test_levers_reach_the_dataset(tmp_path):
    """A tiny real generation with action_repeat=2, dart_noise and gap_cost: frames are decisions
    (max_steps env steps // 2), fps 50, the labels are the clean actions (the candidate file keeps
    the executed ones, which the recorder's determinism check replays for 2 env steps each), and
    the meta / generation signature name every lever."""
    from lerobot_geodiff.envs.adroit_pc import check_env_action_repeat

    root = tmp_path / "door"
    config = tiny_config(root, episodes_per_task=1, candidate_factor=1, max_steps=20, mppi=dataclasses.replace(
        LEVER_MPPI, gap_cost=0.5), action_repeat=2, dart_noise=0.05, keep_work_dir=True)
    generate_adroit_dataset(config)
    dataset = LeRobotDataset("local/adroit_tiny_door", root=root)
    assert dataset.meta.total_frames == 10 and dataset.fps == 50
    meta = load_geodiff_meta(root)
    assert meta["fps"] == 50 and meta["env"]["action_repeat"] == 2
    check_env_action_repeat(meta["env"], 2)
    assert meta["expert"]["action_repeat"] == 2 and meta["expert"]["dart_noise"] == 0.05
    signature = meta["generation_signature"]
    assert signature["action_repeat"] == 2 and signature["dart_noise"] == 0.05 and signature["mppi"]["gap_cost"] == 0.5
    with np.load(Path(str(root) + ".geodiff-work") / "episodes" / "door" / "candidates" / "seed-000000.npz") as saved:
        labels, executed = saved["actions"], saved["executed_actions"]
    table = dataset.hf_dataset.with_format("numpy")[:]
    np.testing.assert_array_equal(np.asarray(table["action"]), labels)
    assert np.abs(executed - labels).max() > 0.02


def test_default_levers_leave_the_generation_signature_unchanged():
    """With every issue-44 lever at its default the signature is the one recorded before them
    (the door dataset of benchmarks/results/adroit; geometry params aside, which evolve on their own)."""
    recorded_path = (Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "adroit" / "records" / "datasets"
                     / "adroit-door-n10-c5-p512-m200-xd39cb7" / "door" / "meta" / "geodiff.json")
    if not recorded_path.is_file():
        pytest.skip("no recorded door meta")
    recorded = json.loads(recorded_path.read_text())["generation_signature"]
    config = AdroitDemoConfig(task="door", output=Path("/nonexistent/door"), with_image=True,
                              mppi=MPPIConfig(nthread=2), geometry_preset="table")
    signature = config.resume_signature()
    signature.pop("geometry_params"), recorded.pop("geometry_params")
    assert signature == recorded
    assert "action_repeat" not in config.env_kwargs()


def test_noise_robust_filter_replays_with_the_given_noise(tmp_path, monkeypatch):
    """``require_noise_robust=S``: each success is replayed open loop m times with action noise S
    (replay i seeded [layout seed, i, 1e6 S]); it qualifies with >= k successes, else it is
    retried like a failure, and selection keeps qualifying candidates only."""
    from lerobot_geodiff.data import adroit_expert
    from lerobot_geodiff.data.adroit_expert import replay_seed

    calls: list = []

    def fake_replay(env, seed, actions, noise_std, rng, *, action_repeat, extra_steps):
        calls.append((seed, noise_std, rng.random(), action_repeat))
        # Seed 1 is fragile (1 of 4 replays succeeds), the others robust.
        return {"success": seed != 1 or len([c for c in calls if c[0] == 1]) % 4 == 1,
                "first_success_step": 3, "steps": 4}

    monkeypatch.setattr(adroit_expert, "replay_open_loop", fake_replay)
    attempts: list = []
    config = tiny_config(tmp_path / "door", require_success=True, expert_retries=1, require_noise_robust=0.05,
                         noise_robust_replays=4, noise_robust_successes=3,
                         expert=fake_expert({0, 1, 2, 3}, calls=attempts))
    generate_adroit_dataset(config)
    assert {c[1] for c in calls} == {0.05} and {c[3] for c in calls} == {1}
    # Seeds 0, 2, 3 once, seed 1 twice (its first attempt failed the filter): 4 replays each.
    assert len(calls) == 4 * 5 and sorted(attempts) == [(0, 0), (1, 0), (1, 1), (2, 0), (3, 0)]
    expected = [np.random.default_rng(replay_seed(0, i, 0.05)).random() for i in range(4)]
    assert [c[2] for c in calls if c[0] == 0] == expected
    meta = load_geodiff_meta(config.output)
    assert 1 not in meta["tasks"]["door"]["kept_seeds"] and len(meta["tasks"]["door"]["kept_seeds"]) == 2
    assert meta["tasks"]["door"]["noise_robust_passed"] == 3
    assert all(e["noise_robust"]["passed"] and e["noise_robust"]["successes"] == 4 for e in meta["episodes"])
    assert meta["selection"]["noise_robust"]["noise_std"] == 0.05
    assert meta["generation_signature"]["require_noise_robust"] == 0.05
    assert meta["generation_signature"]["noise_robust"] == {"replays": 4, "successes": 3, "extra_steps": 10}
    with pytest.raises(ValueError, match="noise_robust_successes"):
        tiny_config(tmp_path / "bad", require_noise_robust=0.05, noise_robust_replays=2, noise_robust_successes=3)
