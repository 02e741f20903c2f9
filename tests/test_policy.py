"""GeodiffConfig validation, ablation switches, best-of-N selection, save/load and plugin discovery."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_geodiff import candidate_selection
from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.features import OBS_POINTCLOUD_ROBOT_MASK
from lerobot_geodiff.geometry import GeometryParams, geometric_feature_vector
from lerobot_geodiff.encoders import HashedTextEmbedding
from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

from .conftest import make_config, make_stats, synthetic_scene


def _batch(cfg: GeodiffConfig, rng: np.random.Generator, batch_size: int = 3, with_action: bool = True):
    clouds, geos, states = [], [], []
    for _ in range(batch_size):
        cloud, _ = synthetic_scene(rng, cfg.pointcloud_num_points)
        ee = np.array([0.0, 0.6, 0.2], np.float32)
        geo = geometric_feature_vector(cloud, ee, cfg.geometry_params()).vector
        clouds.append(np.stack([cloud] * cfg.n_obs_steps))
        geos.append(np.stack([geo] * cfg.n_obs_steps))
        states.append(np.stack([np.r_[ee, 0.5]] * cfg.n_obs_steps))
    batch = {
        "observation.pointcloud": torch.tensor(np.stack(clouds)),
        "observation.geometry": torch.tensor(np.stack(geos)),
        "observation.state": torch.tensor(np.stack(states), dtype=torch.float32),
        "task": ["pick the puck and place it"] * batch_size,
    }
    if with_action:
        batch["action"] = torch.rand(batch_size, cfg.horizon, 4) * 2 - 1
        batch["action_is_pad"] = torch.zeros(batch_size, cfg.horizon, dtype=torch.bool)
    return batch


def _observation(batch: dict, step: int = -1) -> dict:
    """One env observation (B, ...) from a stacked (B, S, ...) batch."""
    return {
        "observation.pointcloud": batch["observation.pointcloud"][:, step],
        "observation.state": batch["observation.state"][:, step],
        "task": batch["task"],
    }


# ---- configuration -----------------------------------------------------------------------------


def test_defaults_follow_the_paper_and_cpu_sizing():
    cfg = GeodiffConfig()
    assert (cfg.noise_scheduler_type, cfg.num_train_timesteps) == ("DDPM", 100)
    assert (cfg.inference_scheduler_type, cfg.num_inference_steps) == ("DDIM", 10)
    assert (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps) == (16, 2, 8)
    assert cfg.num_candidates == 5
    assert cfg.down_dims == (64, 128, 256)
    assert cfg.pretrained_backbone_weights is None


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_candidates", 0),
        ("alpha", -1.0),
        ("sigma_s", 0.0),
        ("d_max", -0.1),
        ("cluster_eps", 0.0),
        ("max_resamples", -1),
        ("lambda_phys", -0.5),
        ("action_space", "joint_magic"),
        ("inference_scheduler_type", "PNDM"),
        ("pointcloud_encoder_dims", ()),
        ("state_position_slice", (0, 2)),
        ("n_action_steps", 20),
        ("pointcloud_obs_steps", 3),
    ],
)
def test_invalid_fields_are_rejected_by_name(field, value):
    with pytest.raises(ValueError, match=field.split("_")[0]):
        GeodiffConfig(**{field: value})


def test_alpha_and_beta_cannot_both_be_zero():
    with pytest.raises(ValueError, match="alpha \\+ beta"):
        GeodiffConfig(alpha=0.0, beta=0.0)


def test_clusters_without_pointcloud_is_rejected():
    with pytest.raises(ValueError, match="use_pointcloud"):
        GeodiffConfig(use_pointcloud=False, use_clusters=True)


def test_feature_validation_names_the_problem():
    cfg = make_config()
    cfg.input_features["observation.pointcloud"] = PolicyFeature(FeatureType.STATE, (64, 4))
    with pytest.raises(ValueError, match=r"shape \(P, 3\)"):
        cfg.validate_features()
    cfg = make_config()
    del cfg.input_features["observation.pointcloud"]
    with pytest.raises(ValueError, match="observation.pointcloud"):
        cfg.validate_features()
    cfg = make_config(max_clusters=2)
    with pytest.raises(ValueError, match="other geometry parameters"):
        cfg.validate_features()


def test_physics_constants_required_for_selection():
    cfg = make_config(sigma_s=None)
    with pytest.raises(ValueError, match="sigma_s"):
        GeodiffPolicy(cfg, dataset_stats=make_stats())


def test_geometry_params_mirror_the_config():
    cfg = make_config(cluster_eps=0.03, cluster_min_samples=4, ee_exclusion_radius=0.05)
    assert cfg.geometry_params() == GeometryParams(eps=0.03, min_samples=4, ee_exclusion_radius=0.05, max_clusters=4)


# ---- model -------------------------------------------------------------------------------------


def test_features_of_another_target_rule_are_refused_in_training_and_named_at_inference(caplog):
    """A gripper dataset recorded under another target rule is refused by name; a checkpoint saved
    before the rule was recorded (rule 1) still loads, with a warning; Adroit's hand (no opening)
    is neither."""
    from lerobot_geodiff.geometry import TARGET_RULE_VERSION
    from lerobot_geodiff.dataset_config import _check_target_rule
    from lerobot_geodiff.processor_geodiff import GeometricFeaturesProcessorStep, geometry_step

    gripper = {"geometry_params": dataclasses.asdict(GeometryParams())}
    _check_target_rule(GeodiffConfig(), {**gripper, "generation_signature": {"target_rule": TARGET_RULE_VERSION}})
    with pytest.raises(ValueError, match="recorded under target rule 1; this version computes rule"):
        _check_target_rule(GeodiffConfig(), {**gripper, "generation_signature": {"episodes_per_task": 10}})
    hand = {"geometry_params": dataclasses.asdict(GeometryParams(gripper_state_index=None)), "generation_signature": {}}
    _check_target_rule(GeodiffConfig(gripper_state_index=None), hand)

    step = geometry_step(GeodiffConfig())
    assert step.get_config()["target_rule"] == TARGET_RULE_VERSION
    caplog.clear()
    with caplog.at_level("WARNING", logger="lerobot_geodiff.processor_geodiff"):
        GeometricFeaturesProcessorStep(**{**step.get_config(), "target_rule": None})
        assert "trained under target rule 1" in caplog.text
        caplog.clear()
        GeometricFeaturesProcessorStep(**step.get_config())
        GeometricFeaturesProcessorStep(geometry_params=hand["geometry_params"])
        assert caplog.text == ""


def test_training_loss_logs_each_term(rng):
    cfg = make_config()
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    loss, logs = policy.forward(_batch(cfg, rng))
    assert set(logs) == {"loss_recon", "loss_phys", "loss_cont", "loss_goal", "loss_col"}
    assert all(isinstance(v, float) for v in logs.values())
    expected = logs["loss_recon"] + cfg.lambda_phys * logs["loss_phys"]
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    loss.backward()
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_goal_loss_is_free_for_a_chunk_that_ends_where_its_demo_does(rng, monkeypatch):
    """goal_loss_reference="demo": a U-Net that returns the demo chunk itself pays no L_goal, while
    eq. 16 as printed ("none") charges the demo's own end distance to c_target."""
    logs = {}
    for reference in ("demo", "none"):
        cfg = make_config(goal_loss_reference=reference)
        policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
        batch = _batch(cfg, rng)
        batch["observation.geometry"][..., 8] = 1.0  # c_target valid, so L_goal is active
        captured = {}
        real_add_noise = policy.diffusion.noise_scheduler.add_noise

        def add_noise(trajectory, eps, timesteps, captured=captured):
            captured["clean"] = trajectory
            return real_add_noise(trajectory, eps, timesteps)

        monkeypatch.setattr(policy.diffusion.noise_scheduler, "add_noise", add_noise)
        monkeypatch.setattr(policy.diffusion.unet, "forward", lambda noisy, t, global_cond: captured["clean"])
        _, logs[reference] = policy.forward(batch)
    assert logs["demo"]["loss_goal"] == pytest.approx(0.0, abs=1e-12)
    assert logs["none"]["loss_goal"] > 0.0


def test_pointcloud_normalization_is_per_channel():
    cfg = make_config()
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    assert policy.diffusion.pointcloud_low.tolist() == pytest.approx([-0.5, 0.4, 0.0])
    assert policy.diffusion.pointcloud_high.tolist() == pytest.approx([0.5, 1.0, 0.5])
    normalized = policy.diffusion.normalize_positions(torch.tensor([[0.5, 0.4, 0.25]]))
    assert normalized[0].tolist() == pytest.approx([1.0, -1.0, 0.0])


@pytest.mark.parametrize(
    "switches, active_terms",
    [
        (dict(), {"loss_cont", "loss_goal", "loss_col"}),
        (dict(use_physics_loss=False), set()),
        (dict(use_clusters=False), {"loss_cont", "loss_goal", "loss_col"}),
        (dict(use_pointcloud=False, use_clusters=False), set()),
        (dict(use_physics_selection=False), {"loss_cont", "loss_goal", "loss_col"}),
        (dict(pointcloud_obs_steps=2), {"loss_cont", "loss_goal", "loss_col"}),
    ],
)
def test_ablation_switches(switches, active_terms, rng):
    cfg = make_config(**switches)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    model = policy.diffusion
    assert hasattr(model, "pointcloud_encoder") == cfg.use_pointcloud
    batch = _batch(cfg, rng)
    _, logs = policy.forward(batch)
    for name in {"loss_cont", "loss_goal", "loss_col"} - active_terms:
        assert logs[name] == 0.0
    if not active_terms:
        assert logs["loss_phys"] == 0.0
    else:
        assert logs["loss_cont"] + logs["loss_goal"] + logs["loss_col"] > 0.0
    # Each active term enters the loss with its weight: doubling its lambda (same noise and
    # timesteps) adds exactly lambda_phys * lambda * term; an inactive one changes nothing.
    for name, weight in (("loss_cont", "lambda_smooth"), ("loss_goal", "lambda_goal"), ("loss_col", "lambda_collision")):
        torch.manual_seed(7)
        base, terms = policy.forward(batch)
        original = getattr(cfg, weight)
        setattr(cfg, weight, 2 * original)
        torch.manual_seed(7)
        doubled, _ = policy.forward(batch)
        setattr(cfg, weight, original)
        expected = cfg.lambda_phys * original * terms[name] if name in active_terms else 0.0
        assert doubled.item() - base.item() == pytest.approx(expected, rel=1e-3, abs=1e-6), name
    # Conditioning width follows the switches.
    state_dim = 4
    per_step = state_dim + (model.geometry_condition_dim(cfg.max_clusters) if cfg.use_clusters else 0)
    clouds = cfg.pointcloud_feature_dim * cfg.pointcloud_obs_steps if cfg.use_pointcloud else 0
    expected = per_step * cfg.n_obs_steps + clouds + cfg.task_embedding_dim
    assert model._prepare_global_conditioning(_batch(cfg, rng)).shape[-1] == expected


def test_other_cluster_slots_leave_the_conditioning_when_switched_off(rng):
    """condition_on_other_clusters=False: F is the same whether the K slots hold a cluster (an
    obstacle no demo had) or are empty; the target entries still enter, and True keeps the slots."""
    for switch in (True, False):
        policy = GeodiffPolicy(make_config(condition_on_other_clusters=switch), dataset_stats=make_stats())
        batch = _batch(policy.config, rng, batch_size=1, with_action=False)
        k = policy.config.max_clusters
        geo = batch["observation.geometry"]
        assert geo[..., 9 + 4 * k].min() == 1.0  # the wall fills slot 0 of the synthetic scene
        empty = {**batch, "observation.geometry": geo.clone()}
        empty["observation.geometry"][..., 9:] = 0.0
        moved = {**batch, "observation.geometry": geo.clone()}
        moved["observation.geometry"][..., 0] += 0.05  # c_target x
        model = policy.diffusion
        cond, cond_empty, cond_moved = (model._prepare_global_conditioning(b) for b in (batch, empty, moved))
        assert torch.equal(cond, cond_empty) != switch
        assert not torch.equal(cond, cond_moved)


def test_encoder_crop_hides_far_points_from_the_conditioning_only(rng):
    """encoder_crop_radius: a point moved far from the end-effector and c_target changes F only
    without the crop; one moved near the end-effector changes it either way; the decision report's
    mask still names the cloud's own non-finite points alone."""
    for radius in (0.0, 0.15):
        policy = GeodiffPolicy(make_config(encoder_crop_radius=radius), dataset_stats=make_stats())
        model = policy.diffusion
        batch = _batch(policy.config, rng, batch_size=1, with_action=False)
        ee = torch.tensor([0.0, 0.6, 0.2])
        far, near = (batch | {"observation.pointcloud": batch["observation.pointcloud"].clone()} for _ in range(2))
        far["observation.pointcloud"][..., 0, :] = torch.tensor([0.5, 0.9, 0.6])  # > 0.5 m from the hand and the target
        near["observation.pointcloud"][..., 0, :] = ee + torch.tensor([0.0, 0.0, 0.05])
        cond, cond_far, cond_near = (model._prepare_global_conditioning(b) for b in (batch, far, near))
        assert torch.equal(cond, cond_far) == (radius > 0)
        assert not torch.equal(cond, cond_near)
        assert not model._conditioning(batch)[1].logical_not().any()


def test_encoder_crop_needs_the_geometry():
    with pytest.raises(ValueError, match="encoder_crop_radius"):
        GeodiffConfig(encoder_crop_radius=-0.1)
    with pytest.raises(ValueError, match="use_clusters"):
        GeodiffConfig(encoder_crop_radius=0.1, use_clusters=False)


def test_proprio_only_runs_without_a_pointcloud(rng):
    cfg = make_config(use_pointcloud=False, use_clusters=False)
    del cfg.input_features["observation.pointcloud"]
    del cfg.input_features["observation.geometry"]
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    batch = _batch(cfg, rng)
    for key in ("observation.pointcloud", "observation.geometry"):
        batch.pop(key)
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    policy.eval()
    action = policy.select_action({"observation.state": batch["observation.state"][:, -1], "task": batch["task"]})
    assert action.shape == (3, 4)


def test_task_embedding_is_stable_and_handles_unseen_text():
    emb = HashedTextEmbedding(64, 8)
    a, b, c = emb(["pick the puck", "Pick the PUCK", "open the drawer"])
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


# ---- inference: best of N (Algorithm 1) -------------------------------------------------------


def test_n_candidates_in_one_batched_pass_and_argmax_is_executed(rng, monkeypatch):
    cfg = make_config(num_candidates=5)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    model = policy.diffusion
    calls = []
    original = model.conditional_sample

    def spy(batch_size, **kwargs):
        calls.append(batch_size)
        return original(batch_size, **kwargs)

    monkeypatch.setattr(model, "conditional_sample", spy)
    batch = _batch(cfg, rng, batch_size=2, with_action=False)
    actions = policy.predict_action_chunk(batch)
    assert calls == [2 * 5]  # ONE pass for all N candidates of both observations
    report = policy.last_selection
    assert report["score"].shape == (2, 5)
    # Colliding candidates score exactly 0 (eq. 6).
    assert torch.all(report["score"][report["collides"]] == 0)


def test_the_best_collision_free_candidate_is_executed_with_stubbed_scores(rng, monkeypatch):
    cfg = make_config(num_candidates=4)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    # Row 0: the colliding candidate 0 ties at J = 0 with the valid candidate 3 (S = G = 0) and the
    # others collide; row 1: candidate 2 has the best J among the valid ones.
    scores = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.3, 0.9, 0.6, 0.1]])
    collides = torch.tensor([[True, True, True, False], [False, True, False, False]])

    def stub(model, candidates, scene):
        b, n = candidates.shape[:2]
        return {"score": scores.clone(), "smoothness": scores.clone(), "goal": scores.clone(),
                "collides": collides.clone(), "min_clearance": torch.zeros(b, n),
                "positions": torch.zeros(b, n, cfg.future_steps, 3)}

    monkeypatch.setattr(candidate_selection, "score_candidates", stub)
    actions = policy.predict_action_chunk(_batch(cfg, rng, batch_size=2, with_action=False))
    report = policy.last_selection
    assert report["chosen"].tolist() == [3, 2]
    assert report["resamples"].tolist() == [0, 0] and not report["fallback"].any()
    start = cfg.n_obs_steps - 1
    for row, index in enumerate([3, 2]):
        assert torch.equal(actions[row], report["candidates"][row, index, start : start + cfg.n_action_steps])


def test_resamples_when_every_candidate_collides_then_falls_back(rng, monkeypatch):
    cfg = make_config(num_candidates=3, max_resamples=2, collision_margin=10.0)  # everything collides
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    calls = []
    original = policy.diffusion.conditional_sample
    monkeypatch.setattr(
        policy.diffusion,
        "conditional_sample",
        lambda batch_size, **kw: calls.append(batch_size) or original(batch_size, **kw),
    )
    policy.predict_action_chunk(_batch(cfg, rng, batch_size=2, with_action=False))
    assert calls == [6, 6, 6]  # first pass + 2 resamples, each batched over both rows
    report = policy.last_selection
    assert report["resamples"].tolist() == [2, 2]
    assert report["fallback"].all()
    assert torch.equal(report["chosen"], report["min_clearance"].argmax(dim=1))
    assert policy.selection_stats["fallback"] == 2


def test_without_physics_selection_one_candidate_is_drawn(rng, monkeypatch):
    cfg = make_config(use_physics_selection=False)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    calls = []
    original = policy.diffusion.conditional_sample
    monkeypatch.setattr(
        policy.diffusion, "conditional_sample", lambda bs, **kw: calls.append(bs) or original(bs, **kw)
    )
    policy.predict_action_chunk(_batch(cfg, rng, batch_size=2, with_action=False))
    assert calls == [2]


def test_select_action_computes_geometry_from_the_cloud(rng):
    """In a live env the preprocessor computes observation.geometry from the cloud + state."""
    cfg = make_config()
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    pre, post = make_geodiff_pre_post_processors(cfg, make_stats())
    batch = _batch(cfg, rng, batch_size=2, with_action=False)
    processed = pre(_observation(batch))
    assert torch.allclose(processed["observation.geometry"], batch["observation.geometry"][:, -1])
    # The env's robot mask passes through un-normalized (0/1), for the obstacle field.
    robot = (torch.rand(2, cfg.pointcloud_num_points, generator=torch.Generator().manual_seed(0)) > 0.5).float()
    processed = pre({**_observation(batch), OBS_POINTCLOUD_ROBOT_MASK: robot})
    assert torch.equal(processed[OBS_POINTCLOUD_ROBOT_MASK], robot)
    for _ in range(cfg.n_action_steps + 1):
        action = post(policy.select_action(pre(_observation(batch))))
        assert action.shape == (2, 4) and torch.isfinite(action).all()


def test_robot_points_are_not_obstacles_and_a_wall_beside_the_gripper_is(rng):
    """The collision body is the whole Sawyer gripper (gripper_model boxes): a wall 3 cm beside the
    open right claw's outer face (y = -0.053 m from the hand) is 2 cm clear (3 cm - the 1 cm point
    radius) although the hand and grasp points are 8 cm from it; closed, the claws move 3.65 cm away."""
    cfg = make_config()
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    batch = _batch(cfg, rng, batch_size=1, with_action=False)
    ee = batch["observation.geometry"][0, -1, 3:6]
    cloud = batch["observation.pointcloud"].clone()
    # Last 8 points: the gripper's own (on the robot); 8 before them: a wall 3 cm beside the claw.
    cloud[0, :, -8:] = ee + torch.tensor([0.0, 0.0, -0.03])
    # z from -4 cm to 0: beside the claws (z within +-4.5 cm), below the gripper base (z >= 3.2 cm).
    wall = torch.tensor([[0.0, -0.083, dz] for dz in np.linspace(-0.04, 0.0, 8)], dtype=torch.float32)
    cloud[0, :, -16:-8] = ee + wall
    cloud[0, :, :-16] = ee + torch.tensor([0.0, 0.0, 1.0])  # everything else 1 m away
    robot = torch.zeros(1, cfg.n_obs_steps, cfg.pointcloud_num_points)
    robot[:, :, -8:] = 1.0
    scene = policy.diffusion.scene_physics({**batch, "observation.pointcloud": cloud, OBS_POINTCLOUD_ROBOT_MASK: robot})
    assert not scene.obstacle_mask[0, -8:].any()
    assert scene.obstacle_mask[0, -16:-8].all()
    still = ee.expand(1, 4, 3)
    assert scene.gripper_sdf(still).min().item() == pytest.approx(0.02, abs=1e-5)
    # Closed, the claw is 3.65 cm farther in; the base's lower corner (dy 2.94 cm, dz 3.21 cm) is nearest.
    closed = torch.full((1, 4), 0.27)
    assert scene.gripper_sdf(still, closed).min().item() == pytest.approx(float(np.hypot(0.0294, 0.0321)) - 0.01, abs=1e-4)
    into_wall = ee - torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.02, 0.0], [0.0, 0.03, 0.0]])
    assert scene.gripper_sdf(into_wall[None]).min().item() < cfg.collision_margin
    # The hand and grasp points alone ("grasp_points", the model before) see 7.3 cm of clearance.
    points_only = dataclasses.replace(scene, collision_body="grasp_points")
    assert points_only.gripper_sdf(into_wall[None]).min().item() > 0.04


def test_goal_is_scored_at_the_grasp_point(rng, monkeypatch):
    """G (eq. 9) compares the grasp point, 4.5 cm below Meta-World's hand body, with c_target."""
    cfg = make_config(num_candidates=2)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    batch = _batch(cfg, rng, batch_size=1, with_action=False)
    geometry_vec = batch["observation.geometry"].clone()
    geometry_vec[..., 0:3] = torch.tensor([0.05, 0.65, 0.02])
    geometry_vec[..., 8] = 1.0  # target_valid
    scene = policy.diffusion.scene_physics({**batch, "observation.geometry": geometry_vec})
    target = scene.target[0]
    steps = cfg.horizon - cfg.n_obs_steps + 1
    hand_at_target = target.expand(1, 1, steps, 3)
    grasp_at_target = hand_at_target - torch.tensor(cfg.grasp_offset)
    monkeypatch.setattr(
        policy.diffusion, "future_positions", lambda actions, ee, joints=None: torch.cat([hand_at_target, grasp_at_target], dim=1)
    )
    report = candidate_selection.score_candidates(policy.diffusion, torch.zeros(1, 2, cfg.horizon, 4), scene)
    assert report["goal"][0, 1].item() == pytest.approx(1.0)
    assert report["goal"][0, 0].item() == pytest.approx(1 - 0.045 / cfg.d_max, abs=1e-6)


# ---- save / load -------------------------------------------------------------------------------


def test_save_load_round_trip_gives_identical_actions(tmp_path, rng):
    cfg = make_config()
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    pre, post = make_geodiff_pre_post_processors(cfg, make_stats())
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)

    loaded = GeodiffPolicy.from_pretrained(tmp_path)
    assert loaded.config.sigma_s == cfg.sigma_s and loaded.config.d_max == cfg.d_max
    assert torch.equal(loaded.diffusion.pointcloud_low, policy.diffusion.pointcloud_low)

    from lerobot.policies.factory import make_pre_post_processors

    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    assert any(type(s).__name__ == "GeometricFeaturesProcessorStep" for s in pre2.steps)

    batch = _batch(cfg, rng, batch_size=2, with_action=False)
    outputs = []
    for pol, p, q in ((policy, pre, post), (loaded, pre2, post2)):
        pol.eval()
        pol.reset()
        torch.manual_seed(123)
        outputs.append(q(pol.select_action(p(_observation(batch)))))
    assert torch.equal(outputs[0], outputs[1])


# ---- plugin discovery --------------------------------------------------------------------------


def test_plugin_discovery_registers_policy_and_env_like_lerobot_train():
    code = textwrap.dedent(
        """
        from lerobot.configs import PreTrainedConfig
        from lerobot.envs.configs import EnvConfig
        from lerobot.utils.import_utils import register_third_party_plugins
        assert "geodiff" not in PreTrainedConfig.get_known_choices()
        register_third_party_plugins()
        assert "geodiff" in PreTrainedConfig.get_known_choices()
        from lerobot.policies.factory import get_policy_class
        print(get_policy_class("geodiff").__name__)
        print("metaworld_pc" in EnvConfig.get_known_choices())
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["GeodiffPolicy", "True"]


# ---- joint-space actions (Adroit) ---------------------------------------------------------------


def test_joint_action_space_needs_a_kinematics_task():
    with pytest.raises(ValueError, match="kinematics_task"):
        GeodiffConfig(action_space="joint")


def test_joint_actions_are_scored_through_forward_kinematics(rng):
    from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics

    cfg = make_config(action_space="joint", kinematics_task="door")
    cfg.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (31,))
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (28,))}
    stats = make_stats()
    stats["observation.state"] = {"min": -torch.ones(31), "max": torch.ones(31)}
    stats["action"] = {"min": -torch.ones(28), "max": torch.ones(28)}
    policy = GeodiffPolicy(cfg, dataset_stats=stats)
    actions = torch.rand(2, 5, cfg.horizon, 28) * 2 - 1
    positions = policy.diffusion.future_positions(actions, torch.zeros(2, 3))
    expected = AdroitForwardKinematics("door").positions(actions[..., cfg.n_obs_steps - 1 :, :])
    assert positions.shape == (2, 5, cfg.future_steps, 3)
    assert torch.allclose(positions, expected)
    batch = _batch(cfg, rng, batch_size=2)
    batch["observation.state"] = torch.rand(2, cfg.n_obs_steps, 31) * 2 - 1
    batch["action"] = torch.rand(2, cfg.horizon, 28) * 2 - 1
    loss, logs = policy.forward(batch)
    assert torch.isfinite(loss) and logs["loss_cont"] > 0


def _guided_setup(cfg: GeodiffConfig, rng: np.random.Generator):
    """An eval-mode policy, a 2-observation batch and its scene repeated for 4 candidates each."""
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    batch = _batch(cfg, rng, batch_size=2, with_action=False)
    return policy, batch, policy.diffusion.scene_physics(batch).repeat_interleave(4)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
def test_guidance_step_follows_the_cost_capped_and_none_at_the_last_step(rng, monkeypatch, prediction_type):
    """x0 moves by -s * grad / max(1, peak|grad|) (s = guidance_scale): proportional to a small
    gradient, capped at s an entry for a large one, zero for zero cost, and not at the last DDIM step;
    for an epsilon model (x0 recovered from epsilon and x_t) and a clean-sample model alike."""
    cfg = make_config(num_candidates=4, guidance_scale=0.1, prediction_type=prediction_type)
    policy, batch, scene = _guided_setup(cfg, rng)
    model = policy.diffusion
    slope = torch.zeros(cfg.horizon, 4)
    monkeypatch.setattr(candidate_selection, "guidance_cost", lambda model, clean, scene: (clean * slope).sum(dim=(-2, -1)))
    sample = torch.randn(8, cfg.horizon, 4, generator=torch.Generator().manual_seed(0))
    output = torch.randn(8, cfg.horizon, 4, generator=torch.Generator().manual_seed(1))
    t = 10  # a low-noise step: the x0 -> epsilon -> x0 round trip keeps float32 precision
    alpha_bar = model.alphas_cumprod[t]

    def x0(model_output):
        if prediction_type == "sample":
            return model_output
        return (sample - (1 - alpha_bar).sqrt() * model_output) / alpha_bar.sqrt()

    for peak, expected_step in ((0.0, 0.0), (0.3, 0.1 * 0.3), (1.0, 0.1), (40.0, 0.1)):
        slope.zero_()
        slope[3, 0] = peak
        slope[5, 1] = -peak / 2
        shift = x0(candidate_selection.guided_output(model, output, sample, t, scene)) - x0(output)
        torch.testing.assert_close(shift[:, 3, 0], torch.full((8,), -expected_step), atol=1e-5, rtol=0)
        torch.testing.assert_close(shift[:, 5, 1], torch.full((8,), expected_step / 2), atol=1e-5, rtol=0)
        others = torch.ones_like(shift, dtype=torch.bool)
        others[:, 3, 0] = others[:, 5, 1] = False
        assert shift[others].abs().max() < 1e-5
    # The last DDIM step is never guided: one inference step = no guidance at all.
    slope[3, 0] = 40.0
    cond = model._prepare_global_conditioning(batch).repeat_interleave(4, dim=0)
    model.num_inference_steps = 1
    with torch.no_grad():
        plain = model.conditional_sample(8, global_cond=cond, noise=sample.clone())
        guided = model.conditional_sample(8, global_cond=cond, noise=sample.clone(), guide=scene)
    torch.testing.assert_close(guided, plain, atol=0, rtol=0)
    model.num_inference_steps = 2
    with torch.no_grad():
        guided = model.conditional_sample(8, global_cond=cond, noise=sample.clone(), guide=scene)
        plain = model.conditional_sample(8, global_cond=cond, noise=sample.clone())
    assert not torch.equal(guided, plain)
    # lerobot-eval samples under inference_mode: the guidance must still get its gradient there.
    with torch.inference_mode():
        in_eval = model.conditional_sample(8, global_cond=cond, noise=sample.clone(), guide=scene)
    torch.testing.assert_close(in_eval, guided)
    # Off by default: the paper's plain best-of-N.
    assert GeodiffConfig().guidance_scale == 0.0


def test_guidance_of_a_model_that_ignores_x_t_acts_only_at_the_final_step(rng, monkeypatch):
    """A clean-sample model whose x0 does not depend on x_t (the recipe's collapsed candidates)
    predicts the same x0 after every guided step: guidance leaves its output unchanged, and only
    ``guidance_final_step`` moves it, by exactly -s * grad / max(1, peak) once."""
    cfg = make_config(num_candidates=4, guidance_scale=0.1, prediction_type="sample")
    policy, batch, scene = _guided_setup(cfg, rng)
    model = policy.diffusion
    slope = torch.zeros(cfg.horizon, 4)
    slope[3, 0], slope[5, 1] = 40.0, -20.0
    monkeypatch.setattr(candidate_selection, "guidance_cost", lambda model, clean, scene: (clean * slope).sum(dim=(-2, -1)))
    fixed = torch.rand(cfg.horizon, 4, generator=torch.Generator().manual_seed(2)) * 1.6 - 0.8
    monkeypatch.setattr(model.unet, "forward", lambda x, t, global_cond: fixed.expand_as(x).clone())
    cond = model._prepare_global_conditioning(batch).repeat_interleave(4, dim=0)
    noise = torch.randn(8, cfg.horizon, 4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        plain = model.conditional_sample(8, global_cond=cond, noise=noise.clone())
        guided = model.conditional_sample(8, global_cond=cond, noise=noise.clone(), guide=scene)
        model.config.guidance_final_step = True
        final = model.conditional_sample(8, global_cond=cond, noise=noise.clone(), guide=scene)
    torch.testing.assert_close(plain, fixed.expand_as(plain), atol=1e-6, rtol=0)
    torch.testing.assert_close(guided, plain, atol=1e-6, rtol=0)
    expected = fixed.clone()
    expected[3, 0] -= 0.1
    expected[5, 1] += 0.05
    torch.testing.assert_close(final, expected.expand_as(final), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="guidance_final_step"):
        make_config(guidance_final_step=True)


def test_guidance_lowers_the_collision_cost_of_the_whole_gripper(rng):
    """With the real cost (body_clearance of the gripper boxes), guided samples collide less."""
    torch.manual_seed(0)  # the weights: this test must not depend on which tests ran before it
    cfg = make_config(num_candidates=4, guidance_scale=0.1, collision_margin=0.1)
    policy, batch, scene = _guided_setup(cfg, rng)
    model = policy.diffusion
    cond = model._prepare_global_conditioning(batch).repeat_interleave(4, dim=0)
    noise = torch.randn(8, cfg.horizon, 4, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        plain = model.conditional_sample(8, global_cond=cond, noise=noise.clone())
        guided = model.conditional_sample(8, global_cond=cond, noise=noise.clone(), guide=scene)
        actions = policy.predict_action_chunk(batch)
    assert candidate_selection.guidance_cost(model, guided, scene).sum() < candidate_selection.guidance_cost(model, plain, scene).sum()
    assert torch.isfinite(actions).all()


def test_the_policy_imports_when_a_simulator_is_broken():
    """Latent bug: the package promised the policy still imports with a broken simulator, but the
    env import was unguarded. A failing metaworld import now leaves only metaworld_pc unavailable."""
    code = textwrap.dedent(
        """
        import sys
        sys.modules["metaworld"] = None  # any `import metaworld` raises ImportError
        import lerobot_geodiff
        from lerobot_geodiff import envs
        from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
        from lerobot.envs.configs import EnvConfig
        assert set(envs.IMPORT_ERRORS) == {"metaworld_pc"}, envs.IMPORT_ERRORS
        assert "adroit_pc" in EnvConfig.get_known_choices() and "metaworld_pc" not in EnvConfig.get_known_choices()
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "ok"
    assert "env type 'metaworld_pc' is unavailable" in out.stderr


# ---- the goal as an input (goal_observable) ----------------------------------------------------


def _goal_config(**overrides):
    cfg = make_config(**overrides)
    cfg.input_features["observation.goal"] = PolicyFeature(FeatureType.STATE, (3,))
    cfg.validate_features()
    return cfg


def test_a_given_goal_conditions_the_policy_and_is_the_goal_while_holding(rng):
    """observation.goal is part of l (different goals, same noise: different chunks) and, once the
    target is in the hand, the goal of G / L_goal; a goal-blind policy's goal terms are off then."""
    cfg = _goal_config(num_candidates=1)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    batch = _batch(cfg, rng, batch_size=1, with_action=False)
    noise = torch.randn(1, cfg.horizon, 4, generator=torch.Generator().manual_seed(0))
    actions = []
    for goal in ([0.1, 0.8, 0.2], [-0.2, 0.6, 0.3]):
        goal_batch = {**batch, "observation.goal": torch.tensor(goal).expand(1, cfg.n_obs_steps, 3)}
        actions.append(policy.diffusion.generate_actions(goal_batch, noise=noise.clone())[0])
    assert (actions[0] - actions[1]).abs().max() > 1e-4
    # Held: c_target at the grasp point (the target valid, 1 cm from it).
    held = batch["observation.geometry"].clone()
    grasp = batch["observation.state"][..., :3] + torch.tensor(cfg.grasp_offset)
    held[..., 0:3] = grasp + torch.tensor([0.01, 0.0, 0.0])
    held[..., 8] = 1.0
    goal = torch.tensor([0.1, 0.8, 0.2])
    scene = policy.diffusion.scene_physics(
        {**batch, "observation.geometry": held, "observation.goal": goal.expand(1, cfg.n_obs_steps, 3)})
    assert torch.allclose(scene.goal[0], goal) and bool(scene.goal_active[0])
    blind = GeodiffPolicy(make_config(num_candidates=1), dataset_stats=make_stats())
    scene = blind.diffusion.scene_physics({**batch, "observation.geometry": held})
    assert not bool(scene.goal_active[0])


def test_a_goal_trained_policy_names_the_missing_goal(rng):
    from lerobot_geodiff.input_checks import GeodiffInputError, check_env_features

    cfg = _goal_config()
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    pre, _ = make_geodiff_pre_post_processors(cfg, make_stats())
    observation = pre(_observation(_batch(cfg, rng, batch_size=1, with_action=False)))
    with pytest.raises(GeodiffInputError, match="goal_observable=true"):
        policy.select_action(observation)
    with pytest.raises(GeodiffInputError, match="goal_observable=true"):
        check_env_features(cfg, {k: v for k, v in cfg.input_features.items() if k != "observation.goal"})
    observation["observation.goal"] = torch.tensor([[0.1, 0.8, 0.2]])
    assert torch.isfinite(policy.select_action(observation)).all()
    assert "observation.goal" not in pre.steps[-1].features  # metres: not normalized by the preprocessor


def test_goal_ring_is_perpendicular_sideways_first_then_up():
    """u = goal - grasp along +y: e1 = z x u = -x, e2 = u x e1 = +z; radius 0.1, 4 directions."""
    goal = torch.tensor([[0.0, 0.9, 0.2], [0.1, 0.6, 0.5]])
    grasp = torch.tensor([[0.0, 0.6, 0.2], [0.1, 0.6, 0.1]])  # row 1: the goal straight above
    ring = candidate_selection.goal_ring(goal, grasp, 4, 0.1)
    expected = torch.tensor([[-0.1, 0.0, 0.0], [0.0, 0.0, 0.1], [0.1, 0.0, 0.0], [0.0, 0.0, -0.1]])
    torch.testing.assert_close(ring[0], expected, atol=1e-7, rtol=0)
    # Vertical u: e1 = x, e2 = u x x = +y (every offset horizontal, still perpendicular to u).
    torch.testing.assert_close(ring[1], torch.tensor([[0.1, 0, 0], [0, 0.1, 0], [-0.1, 0, 0], [0, -0.1, 0]]),
                               atol=1e-7, rtol=0)


def test_resampled_candidates_are_conditioned_on_goals_moved_along_the_ring(rng, monkeypatch):
    """resample_goal_offset: round k's candidates see the given goal moved k * offset along
    goal_ring (the first pass sees the goal itself); every candidate colliding forces both rounds."""
    cfg = _goal_config(num_candidates=3, max_resamples=2, collision_margin=10.0, resample_goal_offset=0.05)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    model = policy.diffusion
    seen = []
    original = model.conditional_sample
    monkeypatch.setattr(model, "conditional_sample",
                        lambda batch_size, **kw: seen.append(model.conditioning_goal(kw["global_cond"])) or original(batch_size, **kw))
    goal = torch.tensor([0.1, 0.85, 0.2])
    batch = {**_batch(cfg, rng, batch_size=1, with_action=False), "observation.goal": goal.expand(1, cfg.n_obs_steps, 3)}
    policy.predict_action_chunk(batch)
    assert len(seen) == 3 and policy.last_selection["resamples"].tolist() == [2]
    torch.testing.assert_close(seen[0], goal.expand(3, 3), atol=1e-5, rtol=0)
    grasp = batch["observation.state"][:, -1, :3] + torch.tensor(cfg.grasp_offset)
    for k in (1, 2):
        ring = candidate_selection.goal_ring(goal[None], grasp, 3, 0.05 * k)[0]
        torch.testing.assert_close(seen[k], goal + ring, atol=1e-5, rtol=0)
        assert torch.allclose((seen[k] - goal).norm(dim=-1), torch.full((3,), 0.05 * k), atol=1e-5)


def test_resample_goal_offset_needs_a_goal_input():
    with pytest.raises(ValueError, match="no goal input"):
        GeodiffPolicy(make_config(resample_goal_offset=0.1), dataset_stats=make_stats())
    with pytest.raises(ValueError, match="resample_goal_offset"):
        make_config(resample_goal_offset=-0.1)


def test_a_lone_candidate_is_guided_without_selection(rng, monkeypatch):
    """use_physics_selection=false with guidance_scale > 0: the one candidate is sampled with the
    scene and guided at every DDIM step but the last (modeling_geodiff.GUIDES_WITHOUT_SELECTION)."""
    from lerobot_geodiff import modeling_geodiff

    calls = []
    original = candidate_selection.guided_output
    monkeypatch.setattr(candidate_selection, "guided_output",
                        lambda model, out, sample, t, scene: calls.append(out.shape[0]) or original(model, out, sample, t, scene))
    for scale, expected in ((0.1, [2] * 9), (0.0, [])):
        calls.clear()
        cfg = make_config(use_physics_selection=False, guidance_scale=scale)
        policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
        policy.eval()
        policy.predict_action_chunk(_batch(cfg, rng, batch_size=2, with_action=False))
        assert calls == expected and cfg.num_inference_steps == 10
    assert modeling_geodiff.GUIDES_WITHOUT_SELECTION
