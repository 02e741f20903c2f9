"""Bad inputs at the policy's boundary: each gives a finite action (documented fallback) or an
error naming the feature, the expected and received shape and the fixing flag (issue 10)."""

from __future__ import annotations

import importlib.util
import json
import logging
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.configs.policies import PreTrainedConfig

from lerobot_geodiff.dataset_meta import GeodiffMetaError, read_geodiff_meta
from lerobot_geodiff.input_checks import GeodiffInputError, NonFiniteActionError, check_env_features
from lerobot_geodiff.dataset_config import resolve_physics_constants
from lerobot_geodiff.encoders import PointCloudEncoder
from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

from .conftest import NUM_POINTS, make_config, make_stats, synthetic_scene

TASK = "pick the puck and place it"
SCRIPTS = Path(__file__).resolve().parents[1] / "datasets_scripts"


def _policy(**overrides):
    cfg = make_config(**overrides)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    pre, post = make_geodiff_pre_post_processors(cfg, make_stats())
    return policy, pre, post


def _obs(rng, batch_size: int = 1, num_points: int = NUM_POINTS) -> dict:
    clouds = np.stack([synthetic_scene(rng, num_points)[0] for _ in range(batch_size)])
    state = np.tile(np.array([0.0, 0.6, 0.2, 0.5], np.float32), (batch_size, 1))
    return {
        "observation.pointcloud": torch.tensor(clouds),
        "observation.state": torch.tensor(state),
        "task": [TASK] * batch_size,
    }


def _save(tmp_path, **overrides) -> Path:
    policy, pre, post = _policy(**overrides)
    for item in (policy, pre, post):
        item.save_pretrained(tmp_path)
    return tmp_path


# ---- 1. NaN / inf in the cloud or the state ----------------------------------------------------


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_encoder_masks_non_finite_points_exactly(bad):
    torch.manual_seed(0)
    encoder = PointCloudEncoder((8, 16), 4)
    cloud = torch.rand(2, 1, 10, 3)
    corrupted = cloud.clone()
    corrupted[0, 0, 3] = torch.tensor([bad, 0.0, 0.0])
    corrupted[0, 0, 7, 2] = bad
    out, valid = encoder.encode(corrupted)
    keep = [i for i in range(10) if i not in (3, 7)]
    assert torch.isfinite(out).all()
    # Row 0 equals the cloud without the two points; row 1 is untouched.
    assert torch.allclose(out[0], encoder(cloud[:1, :, keep])[0], atol=1e-6)
    assert torch.allclose(out[1], encoder(cloud[1:])[0], atol=1e-6)
    assert valid[0, 0].tolist() == [i in keep for i in range(10)] and valid[1].all()


def test_all_non_finite_cloud_encodes_like_an_empty_cloud():
    encoder = PointCloudEncoder((8, 16), 4)
    all_nan, valid = encoder.encode(torch.full((1, 1, 10, 3), float("nan")))
    empty = encoder(torch.zeros(1, 1, 0, 3))
    assert not valid.any()
    assert torch.isfinite(all_nan).all()
    assert torch.equal(all_nan, empty)
    assert torch.equal(empty, encoder.projection(torch.zeros(1, 1, 16)))


def test_nan_points_give_finite_actions_and_are_counted(rng):
    policy, pre, post = _policy()
    obs = _obs(rng, batch_size=2)
    obs["observation.pointcloud"][0, :5] = float("nan")
    obs["observation.pointcloud"][0, 5] = float("inf")
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (2, 4) and torch.isfinite(action).all()
    assert policy.selection_stats["non_finite_points"] == 1  # row 0 only
    assert policy.selection_stats["empty_cloud"] == 0
    assert policy.selection_stats["decisions"] == 2
    assert torch.isfinite(policy.last_selection["score"]).all()


def test_all_nan_cloud_falls_back_and_is_counted(rng):
    policy, pre, post = _policy()
    obs = _obs(rng)
    obs["observation.pointcloud"][:] = float("nan")
    action = post(policy.select_action(pre(obs)))
    assert torch.isfinite(action).all()
    assert policy.selection_stats["empty_cloud"] == 1 and policy.selection_stats["non_finite_points"] == 1


def test_huge_finite_points_do_not_overflow_the_encoder():
    encoder = PointCloudEncoder((8, 16), 4)
    cloud = torch.rand(1, 1, 10, 3)
    cloud[0, 0, 0] = torch.tensor([3e38, -3e38, 1e30])
    out, valid = encoder.encode(cloud)
    assert valid.all() and torch.isfinite(out).all()


def test_finite_clouds_encode_as_before_the_mask():
    """The mask must not change a finite cloud's embedding (checkpoints keep their behaviour)."""
    encoder = PointCloudEncoder((8, 16), 4)
    cloud = torch.randn(3, 2, 20, 3)
    reference = encoder.projection(encoder.point_mlp(cloud).max(dim=-2).values)
    assert torch.equal(encoder(cloud), reference)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_state_is_refused_by_name(rng, bad):
    policy, pre, _ = _policy()
    obs = _obs(rng, batch_size=2)
    obs["observation.state"][1, 2] = bad
    with pytest.raises(GeodiffInputError, match=r"`observation\.state` is not finite .*rows \[1\]"):
        policy.select_action(pre(obs))
    assert len(policy._queues["observation.state"]) == 0  # the bad step was not queued


def test_a_non_finite_action_never_leaves_the_policy(rng, monkeypatch):
    policy, pre, _ = _policy()

    def nan_actions(batch, noise=None):
        return torch.full((1, policy.config.n_action_steps, 4), float("nan")), {}

    monkeypatch.setattr(policy.diffusion, "generate_actions", nan_actions)
    with pytest.raises(NonFiniteActionError, match="rows \\[0\\]"):
        policy.select_action(pre(_obs(rng)))


# ---- 2. degenerate shapes ----------------------------------------------------------------------


def _reshape(obs: dict, kind: str) -> dict:
    if "observation.pointcloud" not in obs:
        return obs
    cloud, state = obs["observation.pointcloud"], obs["observation.state"]
    if kind == "no_points":
        obs["observation.pointcloud"] = cloud[:, :0]
    elif kind == "empty_batch":
        obs["observation.pointcloud"], obs["observation.state"], obs["task"] = cloud[:0], state[:0], []
    elif kind == "unbatched":
        obs["observation.pointcloud"] = cloud[0]
    elif kind == "xyz1":
        obs["observation.pointcloud"] = torch.cat([cloud, torch.ones_like(cloud[..., :1])], dim=-1)
    elif kind == "rgb":
        obs["observation.pointcloud"] = torch.cat([cloud, torch.rand_like(cloud)], dim=-1)
    elif kind == "fewer_points":
        obs["observation.pointcloud"] = cloud[:, : NUM_POINTS // 2]
    return obs


DEGENERATE = {
    "no_points": r"`observation\.pointcloud` has 0 points, shape \(1, 0, 3\).*--env\.num_points=64",
    "empty_batch": r"`observation\.pointcloud` has shape \(0, 64, 3\): a batch of 0",
    "unbatched": r"`observation\.pointcloud` has shape \(64, 3\), an unbatched cloud; expected \(B, (P|64), 3\)",
    "xyz1": r"`observation\.pointcloud` has 4 channels per point, shape \(1, 64, 4\)",
    "rgb": r"has 6 channels .*--env\.pointcloud_rgb=false",
    "fewer_points": r"has 32 points, shape \(1, 32, 3\).*pointcloud_num_points=64.*--env\.num_points=64",
}


@pytest.mark.parametrize("kind", list(DEGENERATE))
def test_degenerate_clouds_are_refused_by_name_through_the_pipeline(rng, kind):
    policy, pre, _ = _policy()
    with pytest.raises(GeodiffInputError, match=DEGENERATE[kind]):
        policy.select_action(pre(_reshape(_obs(rng), kind)))


@pytest.mark.parametrize("kind", list(DEGENERATE))
def test_degenerate_clouds_are_refused_by_the_policy_itself(rng, kind):
    """The same checks when a caller skips the preprocessor (geometry given directly)."""
    policy, pre, _ = _policy()
    processed = pre(_obs(rng))
    bad = _reshape(dict(processed), kind)
    bad.pop("observation.pointcloud_robot_mask", None)
    expected = DEGENERATE[kind] if kind != "empty_batch" else r"`observation\.state` has shape \(0, 4\)"
    with pytest.raises(GeodiffInputError, match=expected):
        policy.select_action(bad)


def test_missing_or_misshaped_features_are_named(rng):
    policy, pre, _ = _policy()
    processed = pre(_obs(rng))
    without_geometry = {k: v for k, v in processed.items() if k != "observation.geometry"}
    with pytest.raises(GeodiffInputError, match=r"`observation\.geometry` is missing: run the policy's preprocessor"):
        policy.select_action(without_geometry)
    with pytest.raises(GeodiffInputError, match=r"`observation\.state` has shape \(1, 3\); expected \(B, 4\)"):
        policy.select_action({**processed, "observation.state": processed["observation.state"][:, :3]})
    with pytest.raises(GeodiffInputError, match=r"GeoDiff needs `observation\.pointcloud` to compute"):
        pre({"observation.state": processed["observation.state"]})
    geo = processed["observation.geometry"].clone()
    geo[0, 0] = float("nan")
    with pytest.raises(GeodiffInputError, match=r"`observation\.geometry` is not finite"):
        policy.select_action({**processed, "observation.geometry": geo})


def test_offline_chunk_prediction_checks_the_stacked_batch(rng):
    policy, _, _ = _policy()
    s = policy.config.n_obs_steps
    geo_dim = policy.config.geometry_feature.shape[0]
    batch = {
        "observation.state": torch.zeros(2, s, 4),
        "observation.pointcloud": torch.rand(2, s, NUM_POINTS, 3),
        "observation.geometry": torch.zeros(2, s, geo_dim),
    }
    assert torch.isfinite(policy.predict_action_chunk(batch)).all()
    with pytest.raises(GeodiffInputError, match=r"`observation\.state` has shape \(2, 4\); expected \(B, 2, 4\)"):
        policy.predict_action_chunk({**batch, "observation.state": torch.zeros(2, 4)})


# ---- 3. eval-time settings ---------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [("cluster_eps", 0.03), ("ee_exclusion_radius", 0.1)])
def test_clustering_override_at_eval_is_refused(tmp_path, field, value):
    path = _save(tmp_path)
    cfg = PreTrainedConfig.from_pretrained(path, cli_overrides=[f"--{field}={value}"])
    assert getattr(cfg, field) == value
    with pytest.raises(ValueError, match=rf"disagree .*'{field}': \({value}, .*--policy\.{field}="):
        GeodiffPolicy.from_pretrained(path, config=cfg)
    # Without the override the same checkpoint loads.
    GeodiffPolicy.from_pretrained(path, config=PreTrainedConfig.from_pretrained(path))


def test_edited_horizon_in_a_saved_config_is_refused(tmp_path):
    path = _save(tmp_path)
    config_file = path / "config.json"
    config = json.loads(config_file.read_text())
    config["horizon"] = 12
    config_file.write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"config horizon=12 but the weights were trained with horizon=8"):
        GeodiffPolicy.from_pretrained(path)


def test_edited_architecture_in_a_saved_config_is_refused(tmp_path):
    path = _save(tmp_path)
    config_file = path / "config.json"
    config = json.loads(config_file.read_text())
    config["use_task_label"] = False
    config_file.write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"(?s)does not match the policy built from its config\.json.*size mismatch"):
        GeodiffPolicy.from_pretrained(path)


def test_env_cloud_size_or_rgb_is_refused_before_the_rollout(tmp_path):
    cfg = make_config()
    good = {"observation.pointcloud": PolicyFeature(FeatureType.STATE, (NUM_POINTS, 3)),
            "observation.state": PolicyFeature(FeatureType.STATE, (4,))}
    check_env_features(cfg, good)
    with pytest.raises(GeodiffInputError, match=r"shape \(512, 3\).*\(64, 3\)\. Set --env\.num_points=64"):
        check_env_features(cfg, {**good, "observation.pointcloud": PolicyFeature(FeatureType.STATE, (512, 3))})
    with pytest.raises(GeodiffInputError, match=r"--env\.pointcloud_rgb=false"):
        check_env_features(cfg, {**good, "observation.pointcloud": PolicyFeature(FeatureType.STATE, (64, 6))})

    # evaluation.load_policy (the benchmark's lerobot-eval loading) runs the check.
    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnvConfig
    from lerobot_geodiff.evaluation import load_policy

    path = _save(tmp_path)
    load_policy(path, MetaworldPointCloudEnvConfig(task="pick-place-v3", num_points=NUM_POINTS))
    with pytest.raises(GeodiffInputError, match=r"--env\.num_points=64"):
        load_policy(path, MetaworldPointCloudEnvConfig(task="pick-place-v3"))


def test_training_tasks_are_recorded_and_other_tasks_warn_once(rng, caplog, tmp_path):
    meta = types.SimpleNamespace(root=None, tasks=pd.DataFrame({"task_index": [0, 1]}, index=[TASK, "push the puck"]))
    policy = GeodiffPolicy(make_config(), dataset_stats=make_stats(), dataset_meta=meta)
    assert policy.config.train_tasks == sorted([TASK, "push the puck"])
    policy.save_pretrained(tmp_path)
    assert GeodiffPolicy.from_pretrained(tmp_path).config.train_tasks == sorted([TASK, "push the puck"])
    policy.eval()
    pre, _ = make_geodiff_pre_post_processors(policy.config, make_stats())
    with caplog.at_level(logging.WARNING, logger="lerobot_geodiff.modeling_geodiff"):
        policy.select_action(pre(_obs(rng)))
        assert not [r for r in caplog.records if "not among" in r.message]
        for _ in range(2):
            obs = _obs(rng)
            obs["task"] = ["open the door"]
            policy.select_action(pre(obs))
    warnings = [r.message for r in caplog.records if "not among" in r.message]
    assert len(warnings) == 1 and "'open the door'" in warnings[0]


# ---- 4. meta/geodiff.json and config.json ------------------------------------------------------


BAD_META = {
    "empty": ("", r"the file is empty"),
    "invalid_json": ("{", r"not valid JSON"),
    "list": ("[]", r"the top level must be a JSON object, got list"),
    "nan_sigma": ('{"sigma_s": NaN, "d_max": 0.5}', r"field 'sigma_s' must be a finite number > 0"),
    "negative_d_max": ('{"sigma_s": 0.01, "d_max": -0.5}', r"field 'd_max' must be a finite number > 0"),
    "bool_sigma": ('{"sigma_s": true}', r"field 'sigma_s'"),
    "bad_geometry": ('{"geometry_params": {"eps": -1}}', r"field 'geometry_params' is invalid: GeometryParams\.eps"),
    "unknown_geometry": ('{"geometry_params": {"epsilon": 0.1}}', r"unknown GeometryParams fields \['epsilon'\]"),
    "action_space": ('{"action_space": "joints"}', r"field 'action_space' must be one of"),
    "tasks": ('{"tasks": []}', r"field 'tasks' must be an object of objects"),
}


@pytest.mark.parametrize("case", list(BAD_META))
def test_invalid_geodiff_meta_is_refused_at_policy_creation_naming_file_and_field(tmp_path, case):
    text, message = BAD_META[case]
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "geodiff.json").write_text(text)
    cfg = make_config(sigma_s=None, d_max=None)
    with pytest.raises(GeodiffMetaError, match=rf"{tmp_path}/meta/geodiff\.json: .*{message}"):
        resolve_physics_constants(cfg, types.SimpleNamespace(root=tmp_path, repo_id="local/x"))
    assert cfg.sigma_s is None and cfg.d_max is None


def test_generators_read_meta_through_the_same_validator(tmp_path):
    from lerobot_geodiff.data import load_geodiff_meta

    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "geodiff.json").write_text("[]")
    with pytest.raises(GeodiffMetaError, match="JSON object"):
        load_geodiff_meta(tmp_path)
    (tmp_path / "meta" / "geodiff.json").write_text('{"sigma_s": 0.01, "d_max": 0.5, "extra": 1}')
    assert read_geodiff_meta(tmp_path)["d_max"] == 0.5  # unknown keys are kept
    assert read_geodiff_meta(tmp_path / "nowhere", required=False) is None


def test_valid_meta_values_are_copied_into_the_config(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "geodiff.json").write_text('{"sigma_s": 0.01, "d_max": 0.5}')
    cfg = make_config(sigma_s=None, d_max=None)
    resolve_physics_constants(cfg, types.SimpleNamespace(root=tmp_path))
    assert (cfg.sigma_s, cfg.d_max) == (0.01, 0.5)


@pytest.mark.parametrize(
    "text, message",
    [("", r"policy config is empty"), ("{", r"not valid JSON"), ("[]", r"must be a JSON object, got list"),
     ('{"horizon": 8}', r"field 'type'")],
)
def test_unreadable_config_json_is_named(tmp_path, text, message):
    (tmp_path / "config.json").write_text(text)
    for load in (PreTrainedConfig.from_pretrained, GeodiffPolicy.from_pretrained):
        with pytest.raises(ValueError, match=rf"{tmp_path}/config\.json: .*{message}"):
            load(tmp_path)


# ---- 5. generator and path messages ------------------------------------------------------------


def test_missing_local_policy_path_is_named(tmp_path):
    for path in (tmp_path / "outputs" / "train" / "run" / "pretrained_model", "outputs/train/run/pretrained_model"):
        for load in (PreTrainedConfig.from_pretrained, GeodiffPolicy.from_pretrained):
            with pytest.raises(FileNotFoundError, match=r"--policy\.path=.*pretrained_model: the local path .* does not exist"):
                load(path)


def test_metaworld_generator_accepts_the_groups_its_error_offers(tmp_path):
    from lerobot_geodiff.data import DemoGenerationConfig
    from lerobot_geodiff.envs.metaworld_pc import DIFFICULTY_TO_TASKS

    with pytest.raises(ValueError, match="or a difficulty group: ") as err:
        DemoGenerationConfig(tasks="nope-v3", output=tmp_path / "x")
    offered = str(err.value).split("or a difficulty group: ")[1].split(";")[0].split(", ")
    assert offered == list(DIFFICULTY_TO_TASKS)
    for group in offered:
        config = DemoGenerationConfig(tasks=group, output=tmp_path / "x")
        assert len(config.tasks) == len(DIFFICULTY_TO_TASKS[group]) > 0
    assert DemoGenerationConfig(tasks="hard,reach-v3", output=tmp_path / "x").tasks[-1] == "reach-v3"


def _load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt


def _main(cli, argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except KeyboardInterrupt:  # must not escape main(), nor stop the test session
        pytest.fail("KeyboardInterrupt escaped main()")


def test_ctrl_c_during_generation_says_rerun_with_resume(tmp_path, monkeypatch, capsys):
    import lerobot_geodiff.data
    import lerobot_geodiff.data.adroit_dataset

    monkeypatch.setattr(lerobot_geodiff.data, "generate_metaworld_dataset", _interrupt)
    cli = _load_script("make_metaworld_dataset")
    assert _main(cli, ["--tasks=pick-place-v3", f"--output={tmp_path / 'mw'}", "--show_progress=false"]) == 130
    assert "interrupted: rerun the same command with --resume=true" in capsys.readouterr().err

    monkeypatch.setattr(lerobot_geodiff.data.adroit_dataset, "generate_adroit_dataset", _interrupt)
    cli = _load_script("make_adroit_dataset")
    assert _main(cli, ["--tasks=door", f"--output={tmp_path / 'ad'}", "--repo_id=local/a_{task}",
                       "--show_progress=false"]) == 130
    assert "interrupted: rerun the same command with --resume=true" in capsys.readouterr().err


# ---- fuzz ----------------------------------------------------------------------------------------


def _corrupt(obs: dict, rng: np.random.Generator) -> dict:
    cloud, state = obs["observation.pointcloud"], obs["observation.state"]
    kinds = ["nan_points", "inf_points", "all_nan", "huge_points", "nan_state", "inf_state", "no_points",
             "empty_batch", "unbatched", "rgb", "fewer_points", "no_cloud", "clean"]
    weights = np.array([4, 3, 2, 1, 1, 1, 1, 1, 1, 1, 1, 1, 4], dtype=float)
    for kind in rng.choice(kinds, size=int(rng.integers(1, 3)), p=weights / weights.sum()):
        if kind == "nan_points":
            cloud[:, rng.integers(0, cloud.shape[1], 5)] = float("nan")
        elif kind == "inf_points":
            cloud[:, rng.integers(0, cloud.shape[1], 3), rng.integers(0, 3)] = float(rng.choice([np.inf, -np.inf]))
        elif kind == "all_nan":
            cloud[:] = float("nan")
        elif kind == "nan_state":
            state[:, rng.integers(0, 4)] = float("nan")
        elif kind == "huge_points":
            cloud[:, 0] = 1e30
        elif kind == "inf_state":
            state[:, 0] = float("inf")
        elif kind == "no_cloud":
            obs.pop("observation.pointcloud", None)
        elif kind != "clean":
            obs = _reshape(obs, kind)
    return obs


def test_fuzz_every_action_is_finite_or_a_named_error_is_raised():
    rng = np.random.default_rng(10)
    policy, pre, post = _policy(num_inference_steps=2)
    outcomes = {"action": 0, "error": 0}
    for _ in range(40):
        if rng.random() < 0.3:
            policy.reset()
        obs = _corrupt(_obs(rng, batch_size=int(rng.integers(1, 3))), rng)
        try:
            action = post(policy.select_action(pre(obs)))
        except GeodiffInputError as err:
            assert "`observation." in str(err)
            outcomes["error"] += 1  # the refused step was not queued: the next one may proceed
            continue
        assert action.ndim == 2 and action.shape[-1] == 4 and torch.isfinite(action).all()
        outcomes["action"] += 1
    assert outcomes["action"] > 5 and outcomes["error"] > 5


def test_geometry_step_declares_the_feature_it_adds():
    """transform_features read a missing attribute (AttributeError) before the fix."""
    from lerobot.configs import PipelineFeatureType

    from lerobot_geodiff.geometry import GeometryParams, geometric_feature_dim
    from lerobot_geodiff.processor_geodiff import GeometricFeaturesProcessorStep

    step = GeometricFeaturesProcessorStep(geometry_params={**vars(GeometryParams()), "max_clusters": 2})
    features = {PipelineFeatureType.OBSERVATION: {"observation.pointcloud": PolicyFeature(FeatureType.STATE, (64, 3))}}
    out = step.transform_features(features)[PipelineFeatureType.OBSERVATION]
    assert out["observation.geometry"].shape == (geometric_feature_dim(2),)
