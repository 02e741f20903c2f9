"""Meta-World expert-demo generation: LeRobotDataset v3 contents, meta/geodiff.json, resume,
overwrite, errors, and the Hub push at the huggingface_hub boundary (no network).

One tiny dataset (pick-place, 2 kept of 4 candidates, episodes capped at 120 steps) is generated
per module and reused; the resume / overwrite tests write their own small ones.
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
from lerobot_geodiff.data import (
    DatasetGenerationError,
    DemoGenerationConfig,
    generate_metaworld_dataset,
    greedy_coverage_selection,
    load_geodiff_meta,
    push_dataset_to_hub,
)
from lerobot_geodiff.data import metaworld_demos
from lerobot_geodiff.envs.metaworld_pc import TASK_POLICY_MAPPING, MetaworldPointCloudEnv
from lerobot_geodiff.geometry import GeometryParams, geometric_feature_dim, geometric_feature_vector

REPO_ID = "local/mw_tiny"
TASK = "pick-place-v3"
SCRIPT = Path(__file__).resolve().parents[1] / "datasets_scripts" / "make_metaworld_dataset.py"


def tiny_config(output: Path, **overrides) -> DemoGenerationConfig:
    kwargs = dict(
        tasks=[TASK],
        output=output,
        repo_id=REPO_ID,
        episodes_per_task=2,
        candidate_factor=2,
        max_steps=120,
        show_progress=False,
    )
    kwargs.update(overrides)
    return DemoGenerationConfig(**kwargs)


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("mw") / "dataset"
    generate_metaworld_dataset(tiny_config(root))
    return root


def file_snapshot(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def test_features_shapes_and_task_text(tiny_dataset):
    dataset = LeRobotDataset(REPO_ID, root=tiny_dataset)
    assert dataset.num_episodes == 2 and dataset.fps == 80
    features = dataset.features
    assert features["observation.pointcloud"]["shape"] == (512, 3)
    assert features["observation.state"]["shape"] == (4,)
    assert features["observation.geometry"]["shape"] == (geometric_feature_dim(GeometryParams().max_clusters),)
    assert features["action"]["shape"] == (4,)
    assert features["label.target_position"]["shape"] == (3,)
    item = dataset[0]
    assert tuple(item["observation.pointcloud"].shape) == (512, 3)
    assert item["task"] == "Pick and place a puck to a goal"
    actions = dataset.hf_dataset.with_format("numpy")["action"]
    assert np.abs(actions).max() <= 1.0
    # Only observation.* / action reach a policy: the labels and next.* stay diagnostics.
    policy_features = dataset_to_policy_features(features)
    assert {"observation.pointcloud", "observation.state", "observation.geometry", "action"} <= set(policy_features)
    assert not any(key.startswith(("label.", "next.")) for key in policy_features)
    # Every episode ends in success (only successful rollouts are kept).
    table = dataset.hf_dataset.with_format("numpy")
    success, episode_index = np.asarray(table["next.success"]).reshape(-1), np.asarray(table["episode_index"])
    for episode in range(2):
        assert success[episode_index == episode][-1]


def test_frame_t_observation_is_the_one_action_t_was_chosen_from(tiny_dataset):
    meta = load_geodiff_meta(tiny_dataset)
    first = meta["episodes"][0]
    dataset = LeRobotDataset(REPO_ID, root=tiny_dataset)
    env = MetaworldPointCloudEnv(TASK, episode_length=120)
    policy = TASK_POLICY_MAPPING[TASK]()
    try:
        observation, _ = env.reset(seed=first["seed"])
        for t in range(3):
            frame = dataset[t]
            np.testing.assert_allclose(frame["observation.state"].numpy(), observation["agent_pos"], atol=1e-6)
            np.testing.assert_allclose(frame["observation.pointcloud"].numpy(), observation["pointcloud"], atol=1e-6)
            expected_geometry = geometric_feature_vector(
                observation["pointcloud"], observation["agent_pos"][:3], GeometryParams(),
                robot_mask=observation["pointcloud_robot_mask"], gripper_opening=float(observation["agent_pos"][3]),
            ).vector
            np.testing.assert_allclose(frame["observation.geometry"].numpy(), expected_geometry, atol=1e-5)
            np.testing.assert_allclose(frame["label.target_position"].numpy(), env.object_position(), atol=1e-6)
            action = metaworld_demos.scripted_action(policy, env.raw_observation)
            np.testing.assert_allclose(frame["action"].numpy(), action, atol=1e-6)
            observation, *_ = env.step(action)
    finally:
        env.close()


def test_geodiff_meta(tiny_dataset):
    meta = load_geodiff_meta(tiny_dataset)
    assert meta["action_space"] == "ee_delta" and meta["action_scale"] == 0.01
    assert meta["num_points"] == 512 and meta["camera"] == "corner2" and meta["fps"] == 80
    # sigma_s / d_max recomputed here from the stored frames (eq. 7 by hand, not the package's code):
    # the per-episode median kappa of the commanded path, and the max start-to-object distance.
    table = LeRobotDataset(REPO_ID, root=tiny_dataset).hf_dataset.with_format("numpy")[:]
    episodes = np.asarray(table["episode_index"]).reshape(-1)
    kappas, distances = [], []
    for e in np.unique(episodes):
        rows = episodes == e
        start = np.asarray(table["observation.state"])[rows][0, :3].astype(np.float64)
        path = start + 0.01 * np.cumsum(np.clip(np.asarray(table["action"])[rows][:, :3].astype(np.float64), -1, 1), 0)
        kappas.append(np.linalg.norm(path[2:] - 2 * path[1:-1] + path[:-2], axis=1).mean())
        distances.append(np.linalg.norm(start - np.asarray(table["label.target_position"])[rows][0]))
    assert meta["sigma_s"] == pytest.approx(max(float(np.median(kappas)), 1e-4), rel=1e-6)
    assert meta["d_max"] == pytest.approx(max(distances), rel=1e-5)
    assert meta["geometry_params"] == json.loads(json.dumps(dataclasses.asdict(GeometryParams())))
    task = meta["tasks"][TASK]
    assert task["candidates"] == 4 and task["kept"] == 2 and len(task["kept_seeds"]) == 2
    assert set(task["kept_seeds"]) <= set(range(0, 4)) and meta["seeds"]["candidate_seed_range"] == [0, 4]
    assert task["description"] == "Pick and place a puck to a goal"
    coverage = task["coverage"]
    assert set(coverage["successes_range"]) == {"object_x", "object_y", "object_z", "goal_x", "goal_y", "goal_z"}
    assert "rule" in meta["selection"]
    dataset = LeRobotDataset(REPO_ID, root=tiny_dataset)
    lengths = [int(dataset.meta.episodes[i]["length"]) for i in range(dataset.num_episodes)]
    assert [e["length"] for e in meta["episodes"]] == lengths
    assert [e["seed"] for e in meta["episodes"]] == task["kept_seeds"]
    assert meta["dataset"]["total_frames"] == dataset.num_frames
    assert not Path(str(tiny_dataset) + ".geodiff-work").exists()  # cleaned after success
    with pytest.raises(FileNotFoundError, match="geodiff.json"):
        load_geodiff_meta(tiny_dataset.parent)


def test_existing_output_is_an_error_and_nothing_is_deleted(tiny_dataset):
    before = file_snapshot(tiny_dataset)
    with pytest.raises(DatasetGenerationError, match="--resume.*--overwrite"):
        generate_metaworld_dataset(tiny_config(tiny_dataset))
    assert file_snapshot(tiny_dataset) == before


def test_resume_after_a_kill_continues_without_duplicates(tmp_path, monkeypatch):
    root = tmp_path / "killed"
    real_record = metaworld_demos.MetaworldDemoGenerator._record_episode
    calls = []

    def record_then_die(self, *args, **kwargs):
        if calls:
            raise KeyboardInterrupt  # "killed" while recording the second kept episode
        calls.append(1)
        return real_record(self, *args, **kwargs)

    monkeypatch.setattr(metaworld_demos.MetaworldDemoGenerator, "_record_episode", record_then_die)
    with pytest.raises(KeyboardInterrupt):
        generate_metaworld_dataset(tiny_config(root))
    work = Path(str(root) + ".geodiff-work")
    assert len(list((work / "episodes" / TASK).glob("*.npz"))) == 1  # the finished episode is kept
    monkeypatch.setattr(metaworld_demos.MetaworldDemoGenerator, "_record_episode", real_record)

    with pytest.raises(DatasetGenerationError):  # the work dir counts as existing output
        generate_metaworld_dataset(tiny_config(root))

    # The candidates and the selection are reused, not re-rolled.
    monkeypatch.setattr(metaworld_demos, "rollout_candidate", lambda *a, **k: pytest.fail("re-rolled"))
    generate_metaworld_dataset(tiny_config(root, resume=True))
    dataset = LeRobotDataset(REPO_ID, root=root)
    meta = load_geodiff_meta(root)
    assert dataset.num_episodes == 2
    assert sorted(e["seed"] for e in meta["episodes"]) == meta["tasks"][TASK]["kept_seeds"]
    assert not work.exists()

    # Resuming a finished dataset is a no-op.
    before = file_snapshot(root)
    generate_metaworld_dataset(tiny_config(root, resume=True))
    assert file_snapshot(root) == before
    # Resuming with different settings is refused.
    with pytest.raises(DatasetGenerationError, match="differ"):
        generate_metaworld_dataset(tiny_config(root, resume=True, num_points=256))


def test_resume_extends_with_a_new_task(tmp_path):
    root = tmp_path / "extend"
    generate_metaworld_dataset(tiny_config(root, episodes_per_task=1))
    generate_metaworld_dataset(tiny_config(root, tasks=[TASK, "reach-v3"], episodes_per_task=1, resume=True))
    dataset = LeRobotDataset(REPO_ID, root=root)
    meta = load_geodiff_meta(root)
    assert dataset.num_episodes == 2
    assert [e["task"] for e in meta["episodes"]] == [TASK, "reach-v3"]
    assert set(dataset.meta.tasks.index) == {"Pick and place a puck to a goal", "Reach a goal position"}
    assert dataset[dataset.num_frames - 1]["task"] == "Reach a goal position"


def test_overwrite_regenerates_and_refuses_foreign_directories(tmp_path):
    root = tmp_path / "over"
    generate_metaworld_dataset(tiny_config(root, episodes_per_task=1, candidate_factor=1))
    generate_metaworld_dataset(tiny_config(root, episodes_per_task=1, candidate_factor=1, base_seed=10, overwrite=True))
    assert load_geodiff_meta(root)["episodes"][0]["seed"] == 10
    foreign = tmp_path / "not_a_dataset"
    foreign.mkdir()
    (foreign / "precious.txt").write_text("keep me")
    with pytest.raises(DatasetGenerationError, match="not a LeRobot dataset"):
        generate_metaworld_dataset(tiny_config(foreign, overwrite=True))
    assert (foreign / "precious.txt").read_text() == "keep me"


def test_bad_requests_fail_clearly(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="Unknown Meta-World task.*pick-place-v3"):
        tiny_config(tmp_path / "x", tasks=["pick-plase-v3"])
    a_file = tmp_path / "file"
    a_file.write_text("")
    with pytest.raises(DatasetGenerationError, match="not a directory"):
        generate_metaworld_dataset(tiny_config(a_file, resume=True))
    monkeypatch.delitem(TASK_POLICY_MAPPING, TASK)
    with pytest.raises(ValueError, match="no Meta-World scripted policy"):
        tiny_config(tmp_path / "y")


def test_cli_reports_errors_with_exit_code(tiny_dataset, capsys):
    spec = importlib.util.spec_from_file_location("make_metaworld_dataset", SCRIPT)
    cli = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cli)
    assert cli.main([f"--tasks={TASK}", f"--output={tiny_dataset}", f"--repo_id={REPO_ID}", "--show_progress=false"]) == 2
    assert "already exist" in capsys.readouterr().err
    assert cli.main(["--tasks=nope-v3", f"--output={tiny_dataset}"]) == 2


def test_push_to_hub_goes_through_lerobot_to_huggingface_hub(tiny_dataset, monkeypatch):
    import huggingface_hub
    import huggingface_hub.repocard

    calls: dict[str, list] = {}

    def recorder(name, result=None):
        def method(*args, **kwargs):
            calls.setdefault(name, []).append(kwargs)
            return result

        return method

    for name in ("create_repo", "upload_folder", "upload_large_folder", "create_tag", "delete_tag", "create_branch"):
        monkeypatch.setattr(huggingface_hub.HfApi, name, recorder(name))
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)

    def upload_card(**kwargs):
        calls.setdefault("card", []).append(Path(kwargs["path_or_fileobj"]).read_text())

    monkeypatch.setattr(huggingface_hub.repocard, "upload_file", upload_card)

    push_dataset_to_hub(tiny_dataset, "my-org/metaworld-pc")
    assert calls["create_repo"][0]["repo_id"] == "my-org/metaworld-pc"
    assert calls["create_repo"][0]["repo_type"] == "dataset"
    assert Path(calls["upload_folder"][0]["folder_path"]) == tiny_dataset
    card = calls["card"][0]
    assert "LeRobot" in card and "geodiff" in card and "point-cloud" in card
    assert calls["create_tag"][0]["tag"].startswith("v3")
    with pytest.raises(ValueError, match="ORG/NAME"):
        push_dataset_to_hub(tiny_dataset, "no-slash")


def test_push_to_hub_setting_uploads_after_generating(tiny_dataset, monkeypatch):
    from lerobot_geodiff.data import generator

    pushed = []
    monkeypatch.setattr(generator, "push_to_hub",
                        lambda root, repo_id, tags, private=False: pushed.append((root, repo_id, tags, private)))
    with pytest.raises(ValueError, match="ORG/NAME"):  # refused before anything runs
        tiny_config(tiny_dataset, resume=True, push_to_hub=True, repo_id="no-slash")
    generate_metaworld_dataset(tiny_config(tiny_dataset, resume=True, push_to_hub=True, private=True))
    assert pushed == [(tiny_dataset, REPO_ID, ["metaworld", "point-cloud"], True)]


def test_coverage_selection_keeps_the_spread_that_shortest_n_loses():
    rng = np.random.default_rng(0)
    layouts = np.c_[rng.uniform(-0.1, 0.1, 50), rng.uniform(0.6, 0.7, 50)]
    # Easy (central) layouts are the short ones: keeping the shortest narrows the x range.
    lengths = 50 + 400 * np.abs(layouts[:, 0])
    kept = greedy_coverage_selection(layouts, lengths[:, None], 10)
    shortest = np.argsort(lengths)[:10]
    assert len(set(kept)) == 10
    assert np.ptp(layouts[kept, 0]) > 0.9 * np.ptp(layouts[:, 0])
    assert np.ptp(layouts[shortest, 0]) < 0.5 * np.ptp(layouts[:, 0])
    # The first pick is the best by quality.
    assert kept[0] == int(np.argmin(lengths))


def test_goal_observable_records_the_goal_the_env_reports(tmp_path, tiny_dataset):
    """--goal_observable=true adds observation.goal: per frame the env's goal observation, which is
    the layout's goal (label.goal_position), and the same demos otherwise; off by default."""
    root = tmp_path / "goal"
    generate_metaworld_dataset(tiny_config(root, episodes_per_task=1, goal_observable=True))
    dataset = LeRobotDataset(REPO_ID, root=root)
    assert dataset.meta.features["observation.goal"]["shape"] == (3,)
    for index in (0, dataset.num_frames - 1):
        item = dataset[index]
        torch.testing.assert_close(item["observation.goal"], item["label.goal_position"], atol=1e-6, rtol=0)
    assert load_geodiff_meta(root)["env"]["goal_observable"] is True
    assert "observation.goal" not in LeRobotDataset(REPO_ID, root=tiny_dataset).meta.features
    assert "goal_observable" not in load_geodiff_meta(tiny_dataset)["env"]


def test_a_distractor_dataset_has_the_same_demos_with_the_box_in_the_clouds(tmp_path, tiny_dataset):
    """--distractor=bar: the same kept seeds and actions (the ghost box is never touched), other
    clouds (the box's points), the option in the env meta and the signature; off by default."""
    root = tmp_path / "distractor"
    generate_metaworld_dataset(tiny_config(root, distractor="bar", distractor_prob=1.0))
    meta, plain_meta = load_geodiff_meta(root), load_geodiff_meta(tiny_dataset)
    assert meta["tasks"][TASK]["kept_seeds"] == plain_meta["tasks"][TASK]["kept_seeds"]
    table = LeRobotDataset(REPO_ID, root=root).hf_dataset.with_format("numpy")[:]
    plain = LeRobotDataset(REPO_ID, root=tiny_dataset).hf_dataset.with_format("numpy")[:]
    np.testing.assert_array_equal(table["action"], plain["action"])
    assert (np.abs(table["observation.pointcloud"] - plain["observation.pointcloud"]).max(axis=(1, 2)) > 0).all()
    assert meta["env"]["obstacle"] == "bar" and meta["env"]["obstacle_ghost"] is True
    assert meta["generation_signature"]["distractor"] == "bar"
    assert "distractor" not in plain_meta["generation_signature"] and "obstacle" not in plain_meta["env"]
    with pytest.raises(ValueError, match="distractor must be one of"):
        tiny_config(root, distractor="wall")
