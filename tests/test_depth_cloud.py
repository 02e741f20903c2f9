"""Depth maps + calibration -> point cloud: calibration schema, pure functions, processor step,
equality with the Meta-World env's own cloud, saved-pipeline (live) use, end-effector source."""

from __future__ import annotations

import dataclasses
import json
import math

import mujoco
import numpy as np
import pytest
import torch

from lerobot.configs import FeatureType, PolicyFeature

from lerobot_geodiff import depth_cloud
from lerobot_geodiff.geometry import GeometryParams
from lerobot_geodiff.calibration import Calibration, CalibrationError, CameraCalibration, mujoco_camera_calibration
from lerobot_geodiff.input_checks import GeodiffInputError
from lerobot_geodiff.processor_geodiff import (
    DepthToPointCloudProcessorStep,
    GeometricFeaturesProcessorStep,
    make_geodiff_pre_post_processors,
)
from tests.conftest import make_config

KEY = "observation.images.cam_depth"
H, W = 24, 32
# Asymmetric intrinsics: swapping fx/fy or cx/cy, or using the image centre, moves every point.
FX, FY, CX, CY = 30.0, 36.0, 14.25, 10.5
# Camera 1 m above the base origin looking straight down: camera x -> base x, y -> base -y, z -> base -z.
DOWN = ((1.0, 0.0, 0.0, 0.0), (0.0, -1.0, 0.0, 0.0), (0.0, 0.0, -1.0, 1.0), (0.0, 0.0, 0.0, 1.0))


def camera_dict(**changes):
    entry = dict(width=W, height=H, fx=FX, fy=FY, cx=CX, cy=CY, camera_to_base=[list(r) for r in DOWN])
    entry.update(changes)
    return entry


def calibration_dict(**changes):
    return {"version": 1, "convention": "opencv", "base_frame": "robot_base", "cameras": {KEY: camera_dict(**changes)}}


def scene_depth():
    """(H, W) metres: the floor z = 0 at depth 1, a 0.2 m box under rows 5-9 / cols 8-15, one hole."""
    depth = np.ones((H, W), dtype=np.float32)
    depth[5:10, 8:16] = 0.8
    depth[0, 0] = 0.0  # no reading (RealSense writes 0)
    return depth


def analytic_points(depth):
    v, u = np.mgrid[0:H, 0:W]
    x, y, z = (u - CX) * depth / FX, (v - CY) * depth / FY, depth
    base = np.stack([x, -y, 1.0 - z], axis=-1).reshape(-1, 3)
    return base[depth.reshape(-1) > 0]


# ---- calibration -------------------------------------------------------------------------------


def test_calibration_round_trips_exactly(tmp_path):
    calibration = Calibration.from_dict(calibration_dict(fx=1 / 3))
    path = calibration.write(tmp_path / "meta" / "geodiff_calibration.json")
    again = Calibration.read(path)
    assert again == calibration and again.cameras[KEY].fx == 1 / 3
    np.testing.assert_array_equal(again.cameras[KEY].rotation, np.asarray(DOWN)[:3, :3])


SCALED = [[1.01, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]]
MIRRORED = [[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]]


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ({**calibration_dict(), "version": 2}, "`version` must be 1"),
        ({**calibration_dict(), "convention": "mujoco"}, "`convention` must be 'opencv'"),
        ({**calibration_dict(), "cameras": {}}, "`cameras` must be a non-empty object"),
        ({"version": 1, "convention": "opencv", "cameras": {KEY: {"width": W}}}, "missing field(s) ['height'"),
        (calibration_dict(height=0), f"cameras['{KEY}'].height must be an int >= 1"),
        (calibration_dict(fx=math.nan), f"cameras['{KEY}'].fx is not finite"),
        (calibration_dict(cy=math.inf), f"cameras['{KEY}'].cy is not finite"),
        (calibration_dict(fy=-1.0), f"cameras['{KEY}'].fy must be > 0"),
        (calibration_dict(camera_to_base=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "must be a 4 x 4 list"),
        (calibration_dict(camera_to_base=[[1, 0, 0, math.nan], *SCALED[1:]]), "camera_to_base[0][3] is not finite"),
        (calibration_dict(camera_to_base=SCALED), "is not rigid: |R^T R - I| = 2.01e-02"),
        (calibration_dict(camera_to_base=MIRRORED), "det R = -1.0000"),
        (calibration_dict(camera_to_base=[*SCALED[:3], [0, 0, 1, 1]]), "last row must be [0, 0, 0, 1]"),
    ],
)
def test_calibration_errors_name_the_problem(content, message):
    with pytest.raises(CalibrationError) as err:
        Calibration.from_dict(content, "calib.json")
    assert message in str(err.value) and "calib.json" in str(err.value)


def test_calibration_checks_the_depth_features(tmp_path):
    calibration = Calibration.from_dict(calibration_dict())
    calibration.check_depth_features({KEY: (H, W)})
    with pytest.raises(CalibrationError, match=r"has no camera 'observation.images.wrist_depth'; it has \["):
        calibration.check_depth_features({"observation.images.wrist_depth": (H, W)})
    with pytest.raises(CalibrationError, match=r"calibrated for 32 x 24 \(W x H\) but its depth frames are 24 x 32"):
        calibration.check_depth_features({KEY: (W, H)})
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="not readable JSON"):
        Calibration.read(tmp_path / "bad.json")
    with pytest.raises(CalibrationError, match="does not exist"):
        Calibration.read(tmp_path / "missing.json")


# ---- pure functions ------------------------------------------------------------------------------


def test_unprojection_gives_the_analytic_floor_and_box():
    calibration = Calibration.from_dict(calibration_dict())
    depth = scene_depth()
    points = depth_cloud.fused_base_points({KEY: depth.astype(np.float64)}, calibration)
    np.testing.assert_allclose(points, analytic_points(depth), rtol=0, atol=1e-12)
    assert len(points) == H * W - 1  # the zero pixel is dropped
    box = np.isclose(points[:, 2], 0.2)
    assert box.sum() == 40 and np.isclose(points[~box, 2], 0.0).all()
    # Millimetres (uint16, as cameras read them) give the same points.
    millimetres = np.round(depth * 1000).astype(np.uint16)
    np.testing.assert_allclose(
        depth_cloud.fused_base_points({KEY: depth_cloud.depth_to_metres(millimetres, "mm")}, calibration), points, atol=1e-12
    )


def test_support_plane_is_fitted_not_a_fixed_height():
    """A 3 degree tilted table: a horizontal cut at the table height would keep its raised half."""
    rng = np.random.default_rng(0)
    slope = math.tan(math.radians(3.0))
    xy = rng.uniform([-0.5, 0.0], [0.5, 1.0], size=(4000, 2))
    table = np.column_stack([xy, slope * xy[:, 1] + 0.02])
    box_xy = rng.uniform([0.0, 0.5], [0.05, 0.55], size=(200, 2))
    box = np.column_stack([box_xy, slope * box_xy[:, 1] + 0.02 + rng.uniform(0.01, 0.05, 200)])
    points = np.concatenate([table, box])
    low, high = (-1.0, -1.0, -0.1), (1.0, 2.0, 1.0)
    params = depth_cloud.SupportPlaneParams(margin=0.005)
    a, b, c = depth_cloud.fit_support_plane(points, low, high, params)
    assert abs(a) < 1e-9 and abs(b - slope) < 1e-9 and abs(c - 0.02) < 1e-9
    kept = depth_cloud.above_plane_mask(points, (a, b, c), params.margin)
    assert not kept[:4000].any() and kept[4000:].all()
    # 1 mm sensor noise: the plane is still found to 0.5 mm.
    noisy = points + np.column_stack([np.zeros((len(points), 2)), rng.normal(0, 0.001, len(points))])
    a, b, c = depth_cloud.fit_support_plane(noisy, low, high, depth_cloud.SupportPlaneParams())
    assert abs(b - slope) < 5e-4 and abs(c - 0.02) < 5e-4
    # No point in the search range: no plane (nothing is removed).
    assert depth_cloud.fit_support_plane(points + [0, 0, 5.0], low, high, params) is None


# ---- processor step ------------------------------------------------------------------------------


def make_step(**kwargs):
    defaults = dict(
        depth_keys=(KEY,), calibration=calibration_dict(), depth_unit="mm", num_points=16,
        workspace_low=(-1.0, -1.0, -0.05), workspace_high=(1.0, 1.0, 0.5),
    )
    return DepthToPointCloudProcessorStep(**{**defaults, **kwargs})


def test_step_accepts_lerobot_depth_layouts_and_units():
    depth = scene_depth()
    millimetres = torch.from_numpy(np.round(depth * 1000).astype(np.uint16).astype(np.int32)).to(torch.uint16)
    expected = depth_cloud.farthest_point_sample(analytic_points(depth)[analytic_points(depth)[:, 2] > 0.1], 16)
    layouts = [
        ((1,), millimetres[None]),  # (B, H, W)
        ((1,), millimetres[None, None]),  # (B, 1, H, W): LeRobot's channel-first, uint16 mm (live camera)
        ((2,), torch.stack([millimetres, millimetres])[..., None]),  # (B, H, W, 1)
        ((2, 3), millimetres.float().expand(2, 3, 1, H, W)),  # (B, S, 1, H, W) from a dataset, float32 mm
    ]
    for lead, frames in layouts:
        cloud = make_step().observation({KEY: frames})["observation.pointcloud"]
        assert cloud.shape == (*lead, 16, 3) and cloud.dtype == torch.float32
        np.testing.assert_allclose(cloud.reshape(-1, 16, 3)[0].numpy(), expected, atol=1e-6)
    metres = make_step(depth_unit="m").observation({KEY: torch.from_numpy(depth)[None]})["observation.pointcloud"]
    np.testing.assert_allclose(metres[0].numpy(), expected, atol=1e-6)
    assert (expected[:, 2] > 0.19).all()  # only the box top survives the plane cut


def test_step_errors_name_the_problem():
    with pytest.raises(GeodiffInputError, match=r"needs \['observation.images.cam_depth'\]"):
        make_step().observation({"observation.state": torch.zeros(1, 4)})
    with pytest.raises(GeodiffInputError, match=r"has shape \(1, 24, 24\); its calibration is 32 x 24"):
        make_step().observation({KEY: torch.zeros(1, H, H)})
    with pytest.raises(GeodiffInputError, match="needs a batch dim"):
        make_step().observation({KEY: torch.zeros(H, W)})
    with pytest.raises(CalibrationError, match="has no camera 'observation.images.other'"):
        make_step(depth_keys=("observation.images.other",))
    with pytest.raises(ValueError, match="`depth_unit` must be one of"):
        make_step(depth_unit="cm")


def test_step_replaces_a_stored_cloud_and_its_derived_features():
    stored = {KEY: torch.from_numpy(scene_depth())[None] * 1000, "observation.pointcloud": torch.zeros(1, 16, 3),
              "observation.pointcloud_robot_mask": torch.zeros(1, 16), "observation.geometry": torch.zeros(1, 29)}
    out = make_step().observation(stored)
    assert "observation.pointcloud_robot_mask" not in out and "observation.geometry" not in out
    assert (out["observation.pointcloud"][..., 2] > 0.19).all()


def test_cache_returns_the_same_cloud_once_per_distinct_frame():
    step = make_step(cache_size=2)
    frames = torch.from_numpy(scene_depth())[None] * 1000
    first = step.observation({KEY: frames})["observation.pointcloud"]
    again = step.observation({KEY: frames.clone()})["observation.pointcloud"]
    assert torch.equal(first, again) and len(step._cache) == 1
    shifted = frames.clone()
    shifted[0, 5:10, 8:16] = 700.0  # the box grows to 0.3 m: a new frame, a new cloud
    other = step.observation({KEY: shifted})["observation.pointcloud"]
    assert len(step._cache) == 2 and (other[..., 2] > 0.29).all()


# ---- the env's own cloud -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def metaworld_frame():
    """A mid-episode pick-place frame: the env's cloud, cropped points, its depth image and camera."""
    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv

    env = MetaworldPointCloudEnv("pick-place-v3")
    observation, _ = env.reset(seed=1)
    for _ in range(5):
        observation, *_ = env.step(np.array([0.3, 0.3, -0.5, 0.0], dtype=np.float32))
    sim = env.unwrapped_metaworld
    renderer = env._cloud_renderer
    camera_id = renderer.camera_ids[0]
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0  # as the env renders: no marker sites
    depth_renderer = mujoco.Renderer(sim.model, renderer.spec.height, renderer.spec.width)
    depth_renderer.enable_depth_rendering()
    depth_renderer.update_scene(sim.data, camera=camera_id, scene_option=option)
    depth = depth_renderer.render().copy()
    depth_renderer.close()
    frame = dict(
        cloud=observation["pointcloud"], cropped=renderer.cropped_points(sim.data), depth=depth,
        calibration=Calibration({KEY: mujoco_camera_calibration(sim.model, sim.data, camera_id, *depth.shape)}, "world"),
        spec=renderer.spec,
    )
    env.close()
    return frame


def env_step(frame, unit):
    spec = frame["spec"]
    return make_step(
        calibration=frame["calibration"].to_dict(), depth_unit=unit, num_points=spec.num_points,
        workspace_low=spec.workspace_low, workspace_high=spec.workspace_high,
        support_plane=dict(margin=spec.table_margin),
    )


def nearest(a, b):
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1)


def test_processor_cloud_equals_the_env_cloud(metaworld_frame):
    """Metric float depth (MuJoCo's, or a dataset read in metres): the cropped, plane-cut points equal
    the env's bit for bit, so FPS picks the same cloud: tolerance 0."""
    frame = metaworld_frame
    step = env_step(frame, "m")
    points = depth_cloud.cropped_base_points(
        {KEY: frame["depth"].astype(np.float64)}, frame["calibration"], step.workspace_low, step.workspace_high, step._plane
    )
    assert points.shape == frame["cropped"].shape and len(points) > 1000
    np.testing.assert_array_equal(points, frame["cropped"])
    cloud = step.observation({KEY: torch.from_numpy(frame["depth"])[None, None]})["observation.pointcloud"][0]
    np.testing.assert_array_equal(cloud.numpy(), frame["cloud"])


def test_processor_cloud_from_millimetres_matches_the_env_cloud(metaworld_frame):
    """float32 mm (LeRobotDataset's default output): same cropped set, every point within 1e-6 m.
    uint16 mm (cameras, image datasets; 0.5 mm quantization): Chamfer both ways on the cropped sets,
    99 % of points within 1 mm of the other set and all within 15 mm (points crossing the 5 mm cut)."""
    frame = metaworld_frame
    step = env_step(frame, "mm")
    for depth_mm, exact in ((frame["depth"] * np.float32(1000), True), (np.round(frame["depth"] * 1000).astype(np.uint16), False)):
        points = depth_cloud.cropped_base_points(
            {KEY: depth_cloud.depth_to_metres(depth_mm, "mm")}, frame["calibration"], step.workspace_low,
            step.workspace_high, step._plane,
        )
        if exact:
            assert points.shape == frame["cropped"].shape
            assert np.abs(points - frame["cropped"]).max() < 1e-6
        else:
            for distances in (nearest(points, frame["cropped"]), nearest(frame["cropped"], points)):
                assert np.quantile(distances, 0.99) < 1e-3 and distances.max() < 0.015


# ---- policy wiring and live use ------------------------------------------------------------------


def depth_config(tmp_path, **overrides):
    path = Calibration.from_dict(calibration_dict()).write(tmp_path / "calibration.json")
    cfg = make_config(**{**dict(depth_keys=(KEY,), calibration_path=str(path), workspace_low=(-1.0, -1.0, -0.05),
                                workspace_high=(1.0, 1.0, 0.5)), **overrides})
    del cfg.input_features["observation.pointcloud"]
    cfg.input_features[KEY] = PolicyFeature(FeatureType.VISUAL, (1, H, W))
    return cfg


def test_config_accepts_depth_inputs_instead_of_a_cloud(tmp_path):
    cfg = depth_config(tmp_path)
    cfg.validate_features()
    assert cfg.input_features["observation.pointcloud"].shape == (cfg.pointcloud_num_points, 3)
    assert cfg.image_features == {}  # no image encoder for the depth maps
    bad = depth_config(tmp_path)
    bad.input_features[KEY] = PolicyFeature(FeatureType.VISUAL, (3, H, W))
    with pytest.raises(ValueError, match=r"must be one channel, \(1, H, W\) or \(H, W, 1\); got \(3, 24, 32\)"):
        bad.validate_features()
    with pytest.raises(ValueError, match="names 'observation.images.nope', which is not an input feature"):
        depth_config(tmp_path, depth_keys=("observation.images.nope",)).validate_features()
    with pytest.raises(ValueError, match="`depth_unit` must be one of"):
        make_config(depth_unit="cm")
    with pytest.raises(ValueError, match="`workspace_low` < `workspace_high`"):
        make_config(workspace_low=(0, 0, 1), workspace_high=(1, 1, 0))
    with pytest.raises(ValueError, match="needs a calibration file"):
        make_geodiff_pre_post_processors(depth_config(tmp_path, calibration_path=None))


def test_saved_preprocessor_carries_the_calibration_and_gives_the_same_cloud(tmp_path):
    """Live use: recorded uint16 frames as LeRobot's prepare_observation_for_inference hands them over
    ((1, 1, H, W)), through the training preprocessor and the one reloaded from its directory after
    the calibration file is gone."""
    from lerobot.processor import PolicyProcessorPipeline

    cfg = depth_config(tmp_path, n_obs_steps=2)
    cfg.validate_features()
    pre, _ = make_geodiff_pre_post_processors(cfg)
    names = [type(step).__name__ for step in pre.steps]
    assert names.index("DepthToPointCloudProcessorStep") < names.index("GeometricFeaturesProcessorStep")
    normalizer = next(step for step in pre.steps if type(step).__name__ == "NormalizerProcessorStep")
    assert KEY not in normalizer.features and "observation.pointcloud" not in normalizer.features
    pre.save_pretrained(tmp_path / "checkpoint")
    (tmp_path / "calibration.json").unlink()
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path / "checkpoint", config_filename="policy_preprocessor.json")
    frames = [np.round(scene_depth() * 1000).astype(np.uint16), np.full((H, W), 900, dtype=np.uint16)]
    for depth in frames:
        observation = {KEY: torch.from_numpy(depth[..., None]).permute(2, 0, 1)[None],
                       "observation.state": torch.tensor([[0.0, 0.0, 0.4, 0.0]])}
        ours, theirs = pre(dict(observation)), loaded(dict(observation))
        assert ours["observation.pointcloud"].shape == (1, cfg.pointcloud_num_points, 3)
        assert torch.equal(ours["observation.pointcloud"], theirs["observation.pointcloud"])
        assert torch.equal(ours["observation.geometry"], theirs["observation.geometry"])


def test_policy_trains_from_depth_batches(tmp_path):
    from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

    cfg = depth_config(tmp_path)
    policy = GeodiffPolicy(cfg)
    assert torch.equal(policy.diffusion.pointcloud_low, torch.tensor([-1.0, -1.0, -0.05]))  # the crop box, no cloud stats
    pre, _ = make_geodiff_pre_post_processors(cfg)
    depth = torch.from_numpy(scene_depth() * 1000).expand(2, cfg.n_obs_steps, 1, H, W)
    batch = pre({
        KEY: depth, "observation.state": torch.zeros(2, cfg.n_obs_steps, 4) + torch.tensor([0.0, 0.0, 0.4, 0.0]),
        "action": torch.zeros(2, cfg.horizon, 4), "action_is_pad": torch.zeros(2, cfg.horizon, dtype=torch.bool),
    })
    assert batch["observation.pointcloud"].shape == (2, cfg.n_obs_steps, cfg.pointcloud_num_points, 3)
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


# ---- end-effector source -------------------------------------------------------------------------


class StubKinematics:
    """Planar 2-link arm in the xz plane, links 0.3 m and 0.2 m, base at z = 0.1 (degrees in)."""

    def __init__(self, urdf_path, target_frame_name, joint_names=None):
        self.frame = target_frame_name

    def forward_kinematics(self, joint_pos_deg):
        q1, q2 = np.radians(joint_pos_deg[0]), np.radians(joint_pos_deg[1])
        pose = np.eye(4)
        pose[:3, 3] = [0.3 * np.cos(q1) + 0.2 * np.cos(q1 + q2), 0.0, 0.1 + 0.3 * np.sin(q1) + 0.2 * np.sin(q1 + q2)]
        return pose


def test_end_effector_from_kinematics_matches_the_state_path(tmp_path, monkeypatch, rng):
    from lerobot.model import kinematics

    from tests.conftest import synthetic_scene

    urdf = tmp_path / "arm.urdf"
    urdf.write_text("<robot name='arm'/>")
    monkeypatch.setattr(kinematics, "RobotKinematics", StubKinematics)
    cloud, _ = synthetic_scene(rng)
    joints = np.array([[30.0, -60.0], [10.0, 20.0]])
    ee = np.stack([StubKinematics(None, "tip").forward_kinematics(q)[:3, 3] for q in joints])
    no_gripper = {**dataclasses.asdict(GeometryParams()), "gripper_state_index": None}  # the state has none
    by_state = GeometricFeaturesProcessorStep(geometry_params=no_gripper).observation(
        {"observation.pointcloud": torch.from_numpy(np.stack([cloud, cloud])), "observation.state": torch.from_numpy(ee).float()}
    )
    by_fk = GeometricFeaturesProcessorStep(geometry_params=no_gripper, ee_from="kinematics", ee_urdf_path=str(urdf), ee_frame="tip",
                                           ee_joint_slice=(1, 3)).observation(
        {"observation.pointcloud": torch.from_numpy(np.stack([cloud, cloud])),
         "observation.state": torch.from_numpy(np.column_stack([np.zeros(2), joints])).float()}
    )
    torch.testing.assert_close(by_fk["observation.geometry"], by_state["observation.geometry"], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="needs `ee_joint_slice`"):
        make_config(ee_from="kinematics", ee_urdf_path=str(urdf))
    with pytest.raises(ValueError, match="`ee_from` must be 'state' or 'kinematics'"):
        make_config(ee_from="fk")


def test_kinematics_without_placo_says_what_to_install(tmp_path):
    from lerobot.utils.import_utils import is_package_available

    from lerobot_geodiff.processor_geodiff import make_robot_kinematics

    if is_package_available("placo"):
        pytest.skip("placo is installed here")
    urdf = tmp_path / "arm.urdf"
    urdf.write_text("<robot name='arm'/>")
    with pytest.raises(ImportError, match=r"needs placo: pip install 'lerobot\[placo-dep\]'"):
        make_robot_kinematics(str(urdf), "tip", None)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_robot_kinematics(str(tmp_path / "none.urdf"), "tip", None)


def test_calibration_json_is_plain_json(tmp_path):
    """The file users write by hand: no NaN tokens, nested lists, the documented keys only."""
    path = Calibration.from_dict(calibration_dict()).write(tmp_path / "c.json")
    content = json.loads(path.read_text())
    assert set(content) == {"version", "convention", "base_frame", "cameras"}
    assert set(content["cameras"][KEY]) == {"width", "height", "fx", "fy", "cx", "cy", "camera_to_base"}
    assert isinstance(CameraCalibration(**{**camera_dict(), "camera_to_base": DOWN}).rotation, np.ndarray)
