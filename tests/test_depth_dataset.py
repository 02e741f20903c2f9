"""Depth datasets and depth env observations: the generator's LeRobot depth features and
calibration file, the env's raw depth frames, and the processor's cloud from *recorded* depth
against the env's own cloud of the same frames.

One tiny Meta-World pick-place episode (1 kept of 1 candidate, capped at 60 steps: 53 frames) is
generated per module twice: ``both`` (cloud and depth of the same frames) and ``depth`` (no cloud).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import mujoco
import numpy as np
import pytest
import torch

import lerobot_geodiff  # noqa: F401
from lerobot.datasets import LeRobotDataset
from lerobot_geodiff.calibration import CALIBRATION_RELPATH, Calibration, mujoco_camera_calibration
from lerobot_geodiff.data import DemoGenerationConfig, generate_metaworld_dataset, load_geodiff_meta
from lerobot_geodiff.depth_cloud import SupportPlaneParams
from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv, MetaworldPointCloudEnvConfig
from lerobot_geodiff.processor_geodiff import DepthToPointCloudProcessorStep, GeometricFeaturesProcessorStep

TASK = "pick-place-v3"
KEY = "observation.images.corner2_depth"
ENV_KEY = "images.corner2_depth"


def generate(root: Path, mode: str) -> Path:
    generate_metaworld_dataset(DemoGenerationConfig(
        tasks=[TASK], output=root, repo_id=f"local/mw_{mode}", episodes_per_task=1, candidate_factor=1,
        max_steps=60, geometry_obs=mode, show_progress=False,
    ))
    return root


@pytest.fixture(scope="module")
def both_dataset(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("mw") / "both", "both")


@pytest.fixture(scope="module")
def depth_dataset(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("mw") / "depth", "depth")


def env_crop_step(calibration: Calibration, unit: str) -> DepthToPointCloudProcessorStep:
    """The depth step with the env's crop box, P and table margin (metaworld_pc defaults)."""
    return DepthToPointCloudProcessorStep(
        depth_keys=(KEY,), calibration=calibration.to_dict(), depth_unit=unit, num_points=512,
        workspace_low=MetaworldPointCloudEnv.DEFAULTS["workspace_low"],
        workspace_high=MetaworldPointCloudEnv.DEFAULTS["workspace_high"],
        support_plane=dataclasses.asdict(SupportPlaneParams(margin=0.005)),
    )


# ---- dataset layout --------------------------------------------------------------------------------


def test_depth_features_follow_lerobot_and_carry_the_calibration(both_dataset, depth_dataset):
    both = LeRobotDataset("local/mw_both", root=both_dataset)
    feature = both.meta.features[KEY]
    assert feature["dtype"] == "image" and tuple(feature["shape"]) == (128, 128, 1)
    assert feature["info"] == {"is_depth_map": True, "depth_unit": "m"} and both.meta.depth_keys == [KEY]
    assert "observation.pointcloud" in both.meta.features
    depth = LeRobotDataset("local/mw_depth", root=depth_dataset)
    assert depth.meta.depth_keys == [KEY]
    assert "observation.pointcloud" not in depth.meta.features
    assert "observation.pointcloud_robot_mask" not in depth.meta.features
    assert "observation.geometry" in depth.meta.features  # from the depth step's cloud (test below)
    # The calibration file is the env's own (the one writer, mujoco_depth_calibration).
    env = MetaworldPointCloudEnv(TASK)
    env.reset(seed=0)
    expected = env.depth_calibration()
    env.close()
    for root in (both_dataset, depth_dataset):
        assert Calibration.read(root / CALIBRATION_RELPATH) == expected
    meta = load_geodiff_meta(depth_dataset)
    assert meta["depth_cloud"]["geometry_obs"] == "depth"
    assert meta["depth_cloud"]["geometry_from_depth_step"]["calibration"] == expected.to_dict()
    assert load_geodiff_meta(both_dataset)["depth_cloud"]["geometry_obs"] == "both"


def test_recorded_depth_is_the_rendered_depth_bit_for_bit(both_dataset):
    """float32 metres -> 32-bit TIFF -> LeRobotDataset: exact in "m"; in its default "mm" the frames
    are the float32 product x 1000 (what the env emits with depth_unit="mm")."""
    env = MetaworldPointCloudEnv(TASK, geometry_obs="depth", depth_unit="m")
    observation, _ = env.reset(seed=load_geodiff_meta(both_dataset)["episodes"][0]["seed"])
    env.close()
    rendered = observation[ENV_KEY][..., 0]
    metres = LeRobotDataset("local/mw_both", root=both_dataset, depth_output_unit="m")[0][KEY]
    millimetres = LeRobotDataset("local/mw_both", root=both_dataset)[0][KEY]
    assert metres.shape == (1, 128, 128) and metres.dtype == torch.float32
    np.testing.assert_array_equal(metres[0].numpy(), rendered)
    np.testing.assert_array_equal(millimetres[0].numpy(), rendered * np.float32(1000.0))


def nearest_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) distance of every row of a to its nearest row of b."""
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1)


def test_processor_cloud_from_recorded_depth_equals_the_env_cloud(both_dataset):
    """Every frame of the recorded episode, same crop box, P and table margin as the env.

    Depth read in metres: the processor's 512-point cloud equals the stored env cloud bit for bit
    on all 53 frames (tolerance 0: same unprojection, the fitted plane cuts where the env's table
    height does, FPS starts at index 0 of the same points). In LeRobot's default millimetres
    (float32 x 1000, then x 1e-3 in float64), every point of each cloud lies within 1e-6 m of the
    other cloud (measured worst 8.7e-8 m: the same points up to float rounding).
    """
    calibration = Calibration.read(both_dataset / CALIBRATION_RELPATH)
    for unit in ("m", "mm"):
        dataset = LeRobotDataset("local/mw_both", root=both_dataset, depth_output_unit=unit)
        step = env_crop_step(calibration, unit)
        frames = [dataset[i] for i in range(len(dataset))]
        assert len(frames) == 53
        batch = torch.stack([item[KEY] for item in frames])  # (53, 1, H, W), as a DataLoader batches them
        clouds = step.observation({KEY: batch})["observation.pointcloud"].numpy()
        for cloud, item in zip(clouds, frames, strict=True):
            env_cloud = item["observation.pointcloud"].numpy()
            if unit == "m":
                np.testing.assert_array_equal(cloud, env_cloud)
            else:
                assert nearest_distances(cloud, env_cloud).max() < 1e-6
                assert nearest_distances(env_cloud, cloud).max() < 1e-6


def test_depth_only_geometry_is_the_preprocessors(depth_dataset):
    """The stored observation.geometry of a depth-only dataset equals what the policy's
    preprocessor (depth step + geometry step, GeodiffConfig defaults) computes from the frames
    LeRobotDataset returns, so training can use it instead of clustering every item."""
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.processor_geodiff import depth_step, geometry_step

    dataset = LeRobotDataset("local/mw_depth", root=depth_dataset)
    config = GeodiffConfig(depth_keys=(KEY,), calibration_path=str(depth_dataset / CALIBRATION_RELPATH))
    indices = [0, 20, 52]
    batch = {KEY: torch.stack([dataset[i][KEY] for i in indices]),
             "observation.state": torch.stack([dataset[i]["observation.state"] for i in indices])}
    out = geometry_step(config).observation(depth_step(config).observation(batch))
    stored = torch.stack([dataset[i]["observation.geometry"] for i in indices])
    torch.testing.assert_close(out["observation.geometry"], stored, atol=1e-6, rtol=0)


def test_policy_refuses_a_depth_step_that_differs_from_the_stored_geometrys(depth_dataset):
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.dataset_config import check_stored_geometry_source

    meta = load_geodiff_meta(depth_dataset)
    calibration = str(depth_dataset / CALIBRATION_RELPATH)
    check_stored_geometry_source(GeodiffConfig(depth_keys=(KEY,), calibration_path=calibration), meta)
    with pytest.raises(ValueError, match=r"fields differing: \['workspace_high'\]"):
        check_stored_geometry_source(
            GeodiffConfig(depth_keys=(KEY,), calibration_path=calibration, workspace_high=(0.7, 1.2, 0.5)), meta
        )


# ---- env -------------------------------------------------------------------------------------------


def test_env_emits_depth_frames_instead_of_or_beside_the_cloud():
    both = MetaworldPointCloudEnv(TASK, geometry_obs="both")
    depth = MetaworldPointCloudEnv(TASK, geometry_obs="depth")
    try:
        seen_both, _ = both.reset(seed=3)
        seen_depth, _ = depth.reset(seed=3)
        assert set(seen_depth) == {"agent_pos", ENV_KEY} and set(depth.observation_space.spaces) == set(seen_depth)
        assert set(seen_both) == {"agent_pos", "pointcloud", "pointcloud_robot_mask", ENV_KEY}
        frame = seen_depth[ENV_KEY]
        assert frame.shape == (128, 128, 1) and frame.dtype == np.float32 and depth.observation_space[ENV_KEY].contains(frame)
        np.testing.assert_array_equal(seen_both[ENV_KEY], frame)  # "both" reuses the cloud's render
        # Millimetres by default: the table ~1 m from corner2.
        table = np.median(frame)
        assert 500 < table < 3000
        # The processor on the env's frame gives the env's cloud (mm: float rounding only).
        step = env_crop_step(depth.depth_calibration(), "mm")
        cloud = step.observation({KEY: torch.from_numpy(frame)[None]})["observation.pointcloud"][0].numpy()
        assert nearest_distances(cloud, seen_both["pointcloud"]).max() < 1e-6
    finally:
        both.close()
        depth.close()
    with pytest.raises(RuntimeError, match="Call reset"):
        MetaworldPointCloudEnv(TASK, geometry_obs="depth").depth_calibration()
    with pytest.raises(ValueError, match=r"`geometry_obs` must be one of \['cloud', 'depth', 'both'\]"):
        MetaworldPointCloudEnv(TASK, geometry_obs="rgbd")
    with pytest.raises(ValueError, match="`depth_unit` must be one of"):
        MetaworldPointCloudEnv(TASK, depth_unit="cm")


def test_env_config_features_for_lerobot_eval():
    from lerobot.envs.utils import env_to_policy_features

    features = env_to_policy_features(MetaworldPointCloudEnvConfig(geometry_obs="depth", video=False))
    assert set(features) == {"action", "observation.state", KEY}
    assert tuple(features[KEY].shape) == (1, 128, 128)  # the dataset's channel-first depth feature
    both = env_to_policy_features(MetaworldPointCloudEnvConfig(geometry_obs="both"))
    assert {"observation.pointcloud", KEY} <= set(both)
    assert MetaworldPointCloudEnvConfig().gym_kwargs["geometry_obs"] == "cloud"


MOVING_CAMERA = """
<mujoco><worldbody>
  <camera name="static" pos="0 0 1"/>
  <body name="arm"><joint type="hinge"/><geom size="0.1"/><camera name="wrist" pos="0 0 0.2"/></body>
</worldbody></mujoco>
"""


def test_calibration_refuses_a_moving_camera():
    model = mujoco.MjModel.from_xml_string(MOVING_CAMERA)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = mujoco_camera_calibration(model, data, "static", 4, 6)
    # MuJoCo camera looking down -z: OpenCV z (forward) is world -z, OpenCV y (down) is world -y.
    np.testing.assert_array_equal(camera.rotation, np.diag([1.0, -1.0, -1.0]))
    assert (camera.cx, camera.cy) == (2.5, 1.5)
    with pytest.raises(ValueError, match="Camera 'wrist' moves"):
        mujoco_camera_calibration(model, data, "wrist", 4, 6)


def test_live_camera_frames_through_the_saved_preprocessor(both_dataset, tmp_path):
    """The camera boundary with recorded frames: a frame as a depth camera hands it over (uint16
    millimetres, (H, W, 1)), through LeRobot's ``prepare_observation_for_inference`` and the
    preprocessor of a depth-trained policy reloaded from disk with the calibration file gone.

    Its cloud is the depth step's cloud of the same uint16 frame exactly, and close to the env's
    own cloud: uint16 rounds depth to 1 mm, so FPS picks other points of the same surfaces; every
    point lies within 2 cm of the env cloud and the mean distance (both ways) is under 5 mm
    (FPS spacing of 512 points over the scene is ~2-3 cm).
    """
    import shutil

    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

    dataset = LeRobotDataset("local/mw_both", root=both_dataset, depth_output_unit="m")
    calibration_path = tmp_path / "calibration.json"
    shutil.copy(both_dataset / CALIBRATION_RELPATH, calibration_path)
    config = GeodiffConfig(depth_keys=(KEY,), calibration_path=str(calibration_path), sigma_s=0.005, d_max=0.6)
    features = dataset_to_policy_features(dataset.meta.features)
    config.input_features = {k: v for k, v in features.items() if k in (KEY, "observation.state")}
    config.output_features = {"action": features["action"]}
    config.validate_features()
    pre, _ = make_geodiff_pre_post_processors(config)
    pre.save_pretrained(tmp_path / "checkpoint")
    calibration_path.unlink()
    live = PolicyProcessorPipeline.from_pretrained(tmp_path / "checkpoint", config_filename="policy_preprocessor.json")
    reference = env_crop_step(Calibration.read(both_dataset / CALIBRATION_RELPATH), "mm")
    for index in (0, 26, 52):
        item = dataset[index]
        camera_frame = np.round(item[KEY][0].numpy() * 1000).astype(np.uint16)[..., None]  # what the camera reads
        observation = prepare_observation_for_inference(
            {KEY: camera_frame, "observation.state": item["observation.state"].numpy()}, torch.device("cpu"), TASK
        )
        assert observation[KEY].shape == (1, 1, 128, 128) and observation[KEY].dtype == torch.uint16
        cloud = live(observation)["observation.pointcloud"][0].numpy()
        direct = reference.observation({KEY: torch.from_numpy(camera_frame)[None]})["observation.pointcloud"][0]
        np.testing.assert_array_equal(cloud, direct.numpy())
        env_cloud = item["observation.pointcloud"].numpy()
        there, back = nearest_distances(cloud, env_cloud), nearest_distances(env_cloud, cloud)
        assert there.max() < 0.02 and back.max() < 0.02 and there.mean() < 0.005 and back.mean() < 0.005


def test_dataset_clis_take_the_geometry_obs_flag():
    from lerobot_geodiff.data.adroit_dataset import AdroitDatasetsConfig
    from lerobot_geodiff.data.cli import parse_config

    for config_class, task in ((DemoGenerationConfig, TASK), (AdroitDatasetsConfig, "door")):
        base = [f"--tasks={task}", "--output=/tmp/x"]
        assert parse_config(config_class, base).geometry_obs == "cloud"
        assert parse_config(config_class, [*base, "--geometry_obs=depth"]).geometry_obs == "depth"
        with pytest.raises(ValueError, match="geometry_obs"):
            parse_config(config_class, [*base, "--geometry_obs=rgbd"])
    with pytest.raises(ValueError, match="`geometry_obs` must be one of"):
        DemoGenerationConfig(tasks=[TASK], output=Path("/tmp/x"), geometry_obs="rgbd")


def test_checkpoint_and_env_geometry_must_match():
    """evaluation.load_policy's env check: a cloud checkpoint on a depth-only env, a depth
    checkpoint on a cloud-only env or at another depth size is refused with the flag to set."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.envs.utils import env_to_policy_features

    from lerobot_geodiff.input_checks import GeodiffInputError, check_env_features
    from tests.conftest import make_config

    def env(**kwargs):
        return env_to_policy_features(MetaworldPointCloudEnvConfig(num_points=64, **kwargs))

    cloud_policy = make_config()
    check_env_features(cloud_policy, env())
    check_env_features(cloud_policy, env(geometry_obs="both"))
    with pytest.raises(GeodiffInputError, match="Set --env.geometry_obs=cloud"):
        check_env_features(cloud_policy, env(geometry_obs="depth"))
    depth_policy = make_config(depth_keys=(KEY,))
    depth_policy.input_features[KEY] = PolicyFeature(FeatureType.VISUAL, (1, 128, 128))
    check_env_features(depth_policy, env(geometry_obs="depth"))
    with pytest.raises(GeodiffInputError, match="does not emit \\['observation.images.corner2_depth'\\].*geometry_obs=depth"):
        check_env_features(depth_policy, env())
    with pytest.raises(GeodiffInputError, match=r"has shape \(1, 64, 64\), the checkpoint was trained on \(1, 128, 128\)"):
        check_env_features(depth_policy, env(geometry_obs="depth", depth_height=64, depth_width=64))
