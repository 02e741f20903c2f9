"""GeoDiff on the servo path of Adroit's joint actions (issue 44, ``GeodiffConfig.joint_path``): the
config rules, the observed joints read from the normalized state, a crafted scene where selection
flips with the path, old checkpoints, and a training step and a select_action on a tiny door dataset.
"""

from __future__ import annotations

import dataclasses
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_geodiff import candidate_selection, physics
from lerobot_geodiff.adroit_kinematics import COLLISION_SITES, AdroitForwardKinematics
from lerobot_geodiff.candidate_selection import Scene
from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

from .conftest import make_config, make_stats

A, STATE = 28, 31


def _door_config(**overrides) -> GeodiffConfig:
    cfg = make_config(action_space="joint", kinematics_task="door", **overrides)
    cfg.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (STATE,))
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (A,))}
    return cfg


def _door_stats() -> dict:
    stats = make_stats()
    # Not the identity: the joints must be unnormalized (raw = normalized * 2 + 0.5).
    stats["observation.state"] = {"min": torch.full((STATE,), -1.5), "max": torch.full((STATE,), 2.5)}
    stats["action"] = {"min": -torch.ones(A), "max": torch.ones(A)}
    return stats


def test_joint_path_is_validated():
    assert GeodiffConfig().joint_path == "commanded"
    with pytest.raises(ValueError, match="joint_path='servo'.*action_space='joint'"):
        GeodiffConfig(joint_path="servo")  # action_space="ee_delta"
    with pytest.raises(ValueError, match="joint_path"):
        GeodiffConfig(action_space="joint", kinematics_task="door", joint_path="achieved")
    GeodiffConfig(action_space="joint", kinematics_task="door", joint_path="servo")
    with pytest.raises(ValueError, match=r"observation.state\[3:3 \+ A\]"):
        make_config(action_space="joint", kinematics_task="door", joint_path="servo").validate_features()  # state (4,)


def test_config_json_without_joint_path_loads(tmp_path):
    from lerobot.configs import PreTrainedConfig

    _door_config()._save_pretrained(tmp_path)
    saved = json.loads((tmp_path / "config.json").read_text())
    del saved["joint_path"]  # a config.json written before issue 44
    (tmp_path / "config.json").write_text(json.dumps(saved))
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert isinstance(loaded, GeodiffConfig) and loaded.joint_path == "commanded"


def test_scene_carries_the_raw_observed_joints():
    policy = GeodiffPolicy(_door_config(joint_path="servo"), dataset_stats=_door_stats())
    model = policy.diffusion
    normalized = torch.rand(2, 2, STATE) * 2 - 1
    batch = {"observation.state": normalized}
    torch.testing.assert_close(model.observed_joints(batch), normalized[:, -1, 3:] * 2 + 0.5)
    joints = torch.arange(8.0).reshape(4, 2)
    scene = Scene(torch.zeros(4, 3), torch.ones(4), torch.zeros(4, 3), torch.zeros(4, 5, 3),
                  torch.ones(4, 5, dtype=torch.bool), 0.01, torch.zeros(3), joints=joints)
    assert torch.equal(scene.repeat_interleave(2).joints, joints.repeat_interleave(2, dim=0))
    assert torch.equal(scene.rows(torch.tensor([3, 1])).joints, joints[[3, 1]])
    assert torch.equal(scene.clone().joints, joints)
    assert dataclasses.replace(scene, joints=None).rows(torch.tensor([0])).joints is None
    # Without state stats the servo path has no observed joints: refused by name.
    unset = GeodiffPolicy(_door_config(joint_path="servo"), dataset_stats={"action": _door_stats()["action"]})
    with pytest.raises(ValueError, match="joint_path='servo'.*state stats"):
        unset.diffusion.observed_joints(batch)


def test_selection_follows_the_servo_path():
    """Candidate 0 holds the joints; candidate 1 commands the arm slide 40 cm forward. Its commanded
    path is at the far end from the first step (clear, ending at the goal: the best J), its servo path
    creeps forward and, at the last step, puts the thumb tip on an obstacle point: with
    joint_path="servo" it collides (J = 0) and the hold is chosen. Scores are eq. 6 of the servo FK."""
    stats = _door_stats()
    commanded = GeodiffPolicy(_door_config(), dataset_stats=stats).diffusion
    servo = GeodiffPolicy(_door_config(joint_path="servo"), dataset_stats=stats).diffusion
    cfg = servo.config
    fk = AdroitForwardKinematics("door", sites=COLLISION_SITES)
    hold = torch.zeros(A)
    q0 = fk.joint_targets(hold.double()).float()  # the observed joints: the hold's targets
    forward = hold.clone()
    forward[0] = 1.0  # ARTz, the arm slide, at its limit
    candidates = torch.stack([hold, forward])[None, :, None].expand(1, 2, cfg.horizon, A).contiguous()
    future = candidates[..., cfg.n_obs_steps - 1 :, :]
    servo_sites = fk.servo_site_positions(future.double(), q0[None].double()).float()  # (1, 2, T, 6, 3)
    commanded_sites = fk.site_positions(future.double()).float()
    obstacle = servo_sites[0, 1, -1, 5]  # candidate 1's thumb tip at the last servo step
    others = torch.cat([servo_sites[0, 0].reshape(-1, 3), commanded_sites[0].reshape(-1, 3)])
    assert torch.linalg.vector_norm(others - obstacle, dim=-1).min() > 0.03  # clear of everything else
    goal = commanded_sites[0, 1, -1, 0]  # candidate 1's commanded palm: G = 1 on the commanded path
    scene = Scene(goal[None], torch.ones(1), q0.new_zeros(1, 3), obstacle.reshape(1, 1, 3),
                  torch.ones(1, 1, dtype=torch.bool), cfg.sdf_point_radius, torch.zeros(3), goal[None],
                  torch.ones(1, dtype=torch.bool), "fk_sites", q0[None])

    before = candidate_selection.score_candidates(commanded, candidates, scene)
    after = candidate_selection.score_candidates(servo, candidates, scene)
    torch.testing.assert_close(before["positions"], commanded_sites[..., 0, :])
    torch.testing.assert_close(after["positions"], servo_sites[..., 0, :])
    assert before["collides"].tolist() == [[False, False]] and after["collides"].tolist() == [[False, True]]
    assert physics.select_best(before["score"], before["collides"])[0].item() == 1
    assert physics.select_best(after["score"], after["collides"])[0].item() == 0
    expected = physics.trajectory_score(
        servo_sites[..., 0, :], goal, scene.sdf(servo_sites).amin(-1), alpha=cfg.alpha, beta=cfg.beta,
        sigma_s=cfg.sigma_s, d_max=cfg.d_max, margin=cfg.collision_margin,
    )
    torch.testing.assert_close(after["score"], expected.score)
    torch.testing.assert_close(after["min_clearance"], expected.min_clearance)
    # Guidance and L_col see the same servo clearance: candidate 1 penetrates, the hold does not.
    cost = candidate_selection.guidance_cost(servo, candidates[0], scene.repeat_interleave(2))
    goal_part = cfg.lambda_goal * ((after["positions"][0, :, -1] - goal) / cfg.d_max).pow(2).sum(-1)
    assert cost[1] - goal_part[1] > 0 and cost[0] - goal_part[0] == pytest.approx(0.0, abs=1e-9)


def test_checkpoint_without_state_buffers_loads_and_refuses_servo(tmp_path):
    from safetensors.torch import load_file, save_file

    policy = GeodiffPolicy(_door_config(), dataset_stats=_door_stats())
    policy.save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    assert torch.equal(weights["diffusion.state_scale"], torch.full((STATE,), 2.0))
    save_file({k: v for k, v in weights.items() if not k.startswith("diffusion.state_")}, tmp_path / "model.safetensors")
    old = GeodiffPolicy.from_pretrained(tmp_path)  # as a checkpoint saved before issue 44
    assert old.config.joint_path == "commanded" and torch.isnan(old.diffusion.state_offset).all()
    batch = {"observation.state": torch.zeros(1, 2, STATE)}
    assert old.diffusion.observed_joints(batch) is None
    config = old.config
    config.joint_path = "servo"
    with pytest.raises(ValueError, match="joint_path='servo'.*state stats"):
        GeodiffPolicy.from_pretrained(tmp_path, config=config)
    # Saved with them, the buffers come back and the servo path reads the joints.
    policy.save_pretrained(tmp_path / "new")
    new = GeodiffPolicy.from_pretrained(tmp_path / "new", config=config)
    torch.testing.assert_close(new.diffusion.observed_joints(batch), torch.full((1, A), 0.5))


# ---- a tiny door dataset: servo sigma_s, a training step, select_action -------------------------------


@pytest.fixture(scope="module")
def tiny_door(tmp_path_factory):
    from lerobot_geodiff.data.adroit_dataset import AdroitDemoConfig, generate_adroit_dataset
    from lerobot_geodiff.data.adroit_expert import MPPIConfig

    root = tmp_path_factory.mktemp("servo") / "door"
    generate_adroit_dataset(AdroitDemoConfig(
        task="door", output=root, repo_id="local/servo_door", episodes_per_task=2, candidate_factor=1,
        max_steps=12, expert_retries=0, mppi=MPPIConfig(horizon=4, num_samples=4, num_knots=2), num_points=64,
        depth_size=64, require_success=False, show_progress=False,
    ))
    return root


def test_training_step_and_select_action_on_the_servo_path(tiny_door):
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_geodiff.data.generator import load_geodiff_meta
    from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

    meta_json = load_geodiff_meta(tiny_door)
    plain = LeRobotDataset("local/servo_door", root=tiny_door)
    geometry = GeodiffConfig().geometry_overrides(meta_json["geometry_params"])
    cfg = GeodiffConfig(
        **geometry, action_space="joint", kinematics_task="door", joint_path="servo", pointcloud_num_points=64,
        down_dims=(16, 32), horizon=8, n_action_steps=4, drop_n_last_frames=3, pointcloud_encoder_dims=(16, 32),
        pointcloud_feature_dim=16, diffusion_step_embed_dim=16, num_candidates=3, device="cpu",
    )
    features = dataset_to_policy_features(plain.features)
    cfg.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    cfg.input_features = {k: f for k, f in features.items() if k not in cfg.output_features}
    stats = plain.meta.stats
    policy = GeodiffPolicy(cfg, dataset_stats=stats, dataset_meta=plain.meta)
    # sigma_s from the demos' servo paths, not meta/geodiff.json's commanded-path value; d_max the same.
    servo_stats = physics.physics_stats_from_dataset(plain, action_space="joint", kinematics_task="door",
                                                     horizon=cfg.future_steps, joint_path="servo")
    assert cfg.sigma_s == pytest.approx(servo_stats["sigma_s"]) and servo_stats["joint_path"] == "servo"
    assert cfg.sigma_s < 0.5 * meta_json["sigma_s"]  # the lagging servo path is far smoother (tiny demos: ~7x)
    # The rule, recomputed: per-episode kappa (eq. 7) of the servo palm path from the episode's first
    # observed joints, median over episodes.
    table = plain.hf_dataset.with_format("numpy")[:]
    episodes = np.asarray(table["episode_index"]).reshape(-1)
    fk, kappas = AdroitForwardKinematics("door"), []
    for e in np.unique(episodes):
        rows = episodes == e
        actions = torch.from_numpy(np.asarray(table["action"])[rows].astype(np.float64))
        start = torch.from_numpy(np.asarray(table["observation.state"])[rows][0, 3:].astype(np.float64))
        path = fk.servo_positions(actions, start).numpy()
        kappas.append(np.linalg.norm(path[2:] - 2 * path[1:-1] + path[:-2], axis=1).mean())
    assert cfg.sigma_s == pytest.approx(max(float(np.median(kappas)), physics.SIGMA_S_FLOOR), rel=1e-6)
    assert cfg.d_max == pytest.approx(meta_json["d_max"])
    pre, post = make_geodiff_pre_post_processors(cfg, stats)

    dataset = LeRobotDataset("local/servo_door", root=tiny_door, delta_timestamps=resolve_delta_timestamps(cfg, plain.meta))
    batch = pre(next(iter(torch.utils.data.DataLoader(dataset, batch_size=2, shuffle=False))))
    policy.train()
    loss, logs = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and logs["loss_cont"] > 0
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)

    policy.eval()
    policy.reset()
    frame = plain[5]
    keys = ("observation.pointcloud", "observation.state", "observation.pointcloud_robot_mask")
    observation = {k: frame[k][None] for k in keys if k in frame}
    observation["task"] = [frame["task"]]
    action = post(policy.select_action(pre(observation)))
    assert action.shape == (1, A) and torch.isfinite(action).all()
    report = policy.last_selection
    model = policy.diffusion
    raw = model.unnormalize_actions(report["candidates"])[..., cfg.n_obs_steps - 1 :, :]
    expected = model.joint_kinematics.servo_positions(raw, frame["observation.state"][None, 3:])
    torch.testing.assert_close(report["positions"], expected, atol=1e-5, rtol=0)
