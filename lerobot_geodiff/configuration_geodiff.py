"""Configuration of the GeoDiff policy (paper Sec. III; ``../shared/paper/geodiff.txt``).

``GeodiffConfig`` extends LeRobot's :class:`DiffusionConfig`, so every U-Net, scheduler and
optimiser knob of Diffusion Policy keeps its name and meaning; GeoDiff adds the point-cloud
encoder, the geometric features of Sec. III-A, the physics-aware selection of Sec. III-B
(eqs. 6-11), the physical-consistency loss of Sec. III-C (eqs. 12-17) and a switch for each of
the paper's ablations (Fig. 5, Table IV). Defaults are sized for a 2-core CPU; paper-scale
settings live in ``configs/policy/``.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

from lerobot_geodiff.cloud_augmentation import KINDS as DISTRACTOR_KINDS
from lerobot_geodiff.features import OBS_GEOMETRY, OBS_GOAL, OBS_POINTCLOUD
from lerobot_geodiff.geometry import GeometryParams
from lerobot_geodiff.physics import ACTION_SPACES, METAWORLD_ACTION_SCALE

logger = logging.getLogger(__name__)

# Clustering defaults come from geometry.py, where they were measured on metaworld_pc clouds.
_GEOMETRY_DEFAULTS = GeometryParams()
# geometry.GeometryParams field -> GeodiffConfig field (the two DBSCAN parameters carry a prefix).
GEOMETRY_CONFIG_FIELDS = {
    name: {"eps": "cluster_eps", "min_samples": "cluster_min_samples"}.get(name, name)
    for name in GeometryParams.__dataclass_fields__
}


# What eqs. 10 and 17 check at every step of an end-effector action chunk (joint actions always use
# the hand's forward-kinematics sites): the Sawyer gripper's boxes (lerobot_geodiff.gripper_model)
# or the hand and grasp points only.
COLLISION_BODIES = ("sawyer_gripper", "grasp_points")

# The joint path a joint-space chunk is scored on (``joint_path``): FK of the commanded targets, or of
# the first-order servo model rolled out from the observed joints (``adroit_kinematics.servo_rollout``).
JOINT_PATHS = ("commanded", "servo")


def check_ee_source(ee_from: str, urdf_path: str | None, joint_slice: Any) -> None:
    """Raise ValueError naming the field unless the end-effector source is complete."""
    if ee_from not in ("state", "kinematics"):
        raise ValueError(f"`ee_from` must be 'state' or 'kinematics', got {ee_from!r}.")
    if ee_from == "kinematics":
        if not urdf_path:
            raise ValueError("`ee_from='kinematics'` needs `ee_urdf_path` (the robot's URDF).")
        if joint_slice is None or len(joint_slice) != 2 or not 0 <= joint_slice[0] < joint_slice[1]:
            raise ValueError(
                f"`ee_from='kinematics'` needs `ee_joint_slice` = (start, stop) of the joint positions in "
                f"observation.state, got {joint_slice!r}."
            )


@functools.cache
def _warn_use_amp_once() -> None:
    logger.warning(
        "GeoDiff: --policy.use_amp=true does not change training: lerobot-train 0.7.1 reads "
        "--accelerator.mixed_precision=bf16|fp16 instead (lerobot-eval still autocasts with use_amp)."
    )


@PreTrainedConfig.register_subclass("geodiff")
@dataclass
class GeodiffConfig(DiffusionConfig):
    """GeoDiff policy configuration.

    Inherited from ``DiffusionConfig`` (only the defaults change):
        n_obs_steps=2, horizon=16, n_action_steps=8, down_dims=(64, 128, 256) (4.9 M params,
        CPU-sized; the paper uses LeRobot's 512-1024-2048), DDPM with ``num_train_timesteps=100``
        for training, ``pretrained_backbone_weights=None`` (nothing is downloaded),
        ``prediction_type="sample"`` (the U-Net predicts the clean action chunk, as DP3 trains its
        DDIM sampler; the recipe study, ``docs/benchmarks.md``: demo-layout fit 7/10 against 3/10
        with epsilon on pick-place), ``scheduler_warmup_steps=500`` (LeRobot's and DP3's; kept).

    Inputs (feature keys are read from the dataset / env features):
        pointcloud_key: observation key of the (P, 3) world-frame point cloud in metres.
        geometry_key: observation key of the geometric feature vector of Sec. III-A
            (``lerobot_geodiff.geometry.geometric_feature_vector``). Datasets store it per frame;
            when an observation lacks it (live env), the preprocessor computes it from the cloud.
        pointcloud_num_points: P, the number of points per cloud the encoder expects.
        state_position_slice: ``(start, stop)`` of the end-effector xyz inside ``observation.state``.
        goal_key: observation key of the task's goal position (3,), metres, world frame (opt-in:
            datasets generated and envs built with ``goal_observable=true``). When it is an input
            feature it is part of the label l of eq. 2 (normalized like the cloud) and, while the
            object is in the hand, the goal of G and L_goal (eqs. 9, 16; ``geometry.phase_goal``);
            otherwise the policy is goal-blind (DP3's Meta-World protocol).
        train_tasks: the task texts of the training dataset (filled from the dataset at policy
            creation, saved with the checkpoint); ``select_action`` warns once per task text
            outside them. ``None``: unknown (no warning).

    Depth inputs (recorded depth datasets, live depth cameras; ``depth_cloud``, ``calibration``):
        depth_keys: depth-map features (LeRobot's ``info["is_depth_map"]``, e.g.
            ``observation.images.front_depth``) that the preprocessor turns into ``pointcloud_key``
            (``processor_geodiff.DepthToPointCloudProcessorStep``). ``()``: the data holds the cloud;
            a dataset with depth maps and no ``pointcloud_key`` fills it at policy creation
            (``dataset_config.detect_depth_inputs``).
        calibration_path: the calibration JSON (``calibration`` module docstring). ``None``: the
            dataset's ``meta/geodiff_calibration.json`` at policy creation. Its content is saved
            in the preprocessor, so deployment needs no separate copy.
        depth_unit: ``"m"`` or ``"mm"``, the unit of the depth frames as they reach the policy
            (LeRobotDataset returns ``--dataset.depth_output_unit``, default ``"mm"``; LeRobot
            cameras read millimetres).
        workspace_low, workspace_high: (3,) crop box in the base frame, metres (defaults: the
            Meta-World env's box).
        support_plane_removal, support_plane_margin, support_plane_tolerance: fit and remove the
            table plane (``depth_cloud.fit_support_plane``): points at most ``margin`` above it
            are removed; ``tolerance`` is the widest inlier band of the fit (metres).
        support_plane_rim_width: except the plane points within this xy distance of a point
            below the plane, the rim of a hole (the env's ``rim_width``,
            ``envs.pointcloud.surface_cut_mask``), metres; 0 removes the whole plane.
        depth_cache_size: clouds of this many distinct frames are kept by the preprocessor (about
            12 * P bytes each), so training converts each frame once; 0 disables.

    End-effector source (the ``d``, robot mask and scores of the geometry):
        ee_from: ``"state"``: ``observation.state[state_position_slice]`` holds the xyz;
            ``"kinematics"``: forward kinematics of ``observation.state[ee_joint_slice]`` (joint
            positions in degrees) with ``lerobot.model.kinematics.RobotKinematics`` (placo).
        ee_urdf_path, ee_frame, ee_joint_names: the URDF, its end-effector frame, and its joints
            in state order (``None``: the URDF's joint order); used with ``"kinematics"`` only.
        ee_joint_slice: ``(start, stop)`` of the joint positions inside ``observation.state``.

    Point-cloud encoder (DP3-style: per-point MLP with LayerNorm, max-pool, projection):
        pointcloud_encoder_dims: widths of the per-point MLP layers: (64, 128, 256), DP3's (the
            recipe study: 9/10 demo layouts fitted on pick-place against 3/10 with (32, 64, 128)
            on the latest cloud, ``docs/benchmarks.md``); (32, 64, 128) costs 1/2.7 of it.
        pointcloud_feature_dim: size of the projected cloud embedding per encoded step.
        pointcloud_obs_steps: how many of the most recent observation steps' clouds are encoded
            (1..n_obs_steps): 2, both observed steps, as DP3. Each encoded cloud costs about as
            much as the U-Net step; 1 (the latest only) halves that for a weaker fit.

    Task / sub-goal label l (eq. 2):
        use_task_label: condition on an embedding of the task text.
        task_embedding_buckets: hash buckets of the bag-of-words text embedding (words are
            hashed, so unseen task strings still embed; no vocabulary file needs shipping).
        task_embedding_dim: size of the task embedding.

    Clustering and target selection (eq. 1, Sec. III-A), see ``geometry.GeometryParams``:
        cluster_eps, cluster_min_samples: DBSCAN parameters (metres, points).
        ee_exclusion_radius: points this close to the end-effector are removed before clustering.
        max_clusters: K, the number of non-target centroids kept in the feature vector.
        augment_distractor_prob: beyond the paper, training only: the share of samples whose
            encoded clouds get a random box drawn in (``cloud_augmentation``: on the way from the
            end-effector to the goal, the demo actions unchanged, the physics loss on the recorded
            cloud), so that an object no demo had does not derail the point encoder (issue 45).
            0 = off. Pair it with ``condition_on_other_clusters=false``: F's slots come from the
            recorded cloud and never see the box.
        augment_distractor_kind: ``"boxes"`` (boxes of 1-15 cm half-extents on the way from the
            end-effector, every face) or ``"clutter"`` (bars, posts and blocks on the way from the
            end-effector or the object, the faces a camera above sees, as many points as the
            env's clouds give such a box): ``cloud_augmentation``'s module docstring.
        encoder_crop_radius: beyond the paper: the point encoder (P of eq. 2) pools only the
            points within this many metres of the end-effector or c_target (each encoded
            observation's own, from ``observation.geometry``); the others are masked as non-finite
            points are. 0 = the whole cloud (the paper). An object no demo had derails the encoder
            from across the workspace (issue 45: hidden from the encoder alone, pick-place + bar
            succeeds); cropped, it enters P only near the hand or the target. F's clusters,
            selection and guidance read the whole cloud either way. The goal is no centre: pass it
            as an input (``observation.goal``) where the encoder would need to see it.
        condition_on_other_clusters: beyond eq. 2, F holds the K non-target centroids, radii and
            slot mask (nearest to T_r first). ``False`` reads every slot as empty in F, which is
            eq. 2 as printed (c_target, s_r, d, P, l): an object no demo showed then enters F only
            through the cloud encoder, not as a filled slot that shifts the others (issue 45's
            obstacle fills slot 0 on 97 % of pick-place frames, where every demo frame has all four
            empty; docs/method.md). Selection and guidance read the cloud itself either way.
        max_target_radius, arm_contact_margin, arm_height_margin, target_region_low,
        target_region_high, grasp_offset, use_robot_mask, support_plane_max_z, fixture_part_radius,
        gripper_state_index, held_opening, hold_distance: target-selection knobs, same names and meaning as in
            ``GeometryParams`` (defaults measured on metaworld_pc clouds). All of them must match
            the dataset's ``meta/geodiff.json`` when ``observation.geometry`` comes from the data.

    Inference speed:
        frozen_inference_unet: no effect; accepted so that a config.json saved before issue 42 loads.
            The U-Net samples eagerly: the TorchScript freeze it selected (``torch.jit.freeze``) is
            deprecated in torch 2.15 and measured no faster (``benchmarks/bench_speed.py``).

    Mixed precision: ``use_amp`` (LeRobot's field) is read by ``lerobot-eval`` (autocast around
    the rollout) but not by ``lerobot-train`` 0.7.1, which takes
    ``--accelerator.mixed_precision=bf16`` (or ``fp16``) instead; ``use_amp=true`` warns once at
    config creation.

    Physics-aware selection (eqs. 6-11):
        num_candidates: N trajectories sampled in ONE batched denoising pass per decision.
        alpha, beta: weights of the smoothness S (eq. 8) and goal G (eq. 9) terms of J (eq. 6).
        collision_margin: epsilon of eq. 10 (metres).
        sigma_s: scale of eq. 8, the median kappa of the expert demos. ``None``: read from the
            dataset's ``meta/geodiff.json`` at policy creation (then stored in this config).
        d_max: D_max of eq. 9 (metres). ``None``: read like ``sigma_s``.
        max_resamples: extra batched passes when every candidate collides (J = 0); after them
            the candidate with the largest minimum signed distance is executed (documented
            fallback, counted in ``policy.selection_stats``).
        resample_goal_offset: beyond the paper: the resampling rounds' candidates differ by design.
            Round k (1..``max_resamples``) conditions its N candidates on the given goal
            (``goal_key``) moved k * ``resample_goal_offset`` metres along N directions evenly
            spread on the circle perpendicular to the grasp point -> goal direction (the first
            sideways, ``candidate_selection.goal_ring``); S, G and C still score against the real
            goal. 0 = the paper's resampling (same conditioning, fresh noise: a clean-sample model
            returns the same chunk). Needs a goal input (a goal-given policy).
        sdf_point_radius: radius of the sphere around each obstacle point in the point-cloud SDF.
        gripper_exclusion_radius: fallback robot model of the obstacle field when a batch has no
            ``observation.pointcloud_robot_mask`` (the env's self-filter): cloud points this close to
            the end-effector are the gripper, not obstacles (``geometry.obstacle_mask``).
        target_exclusion_margin: cloud points within target radius + this margin of c_target are
            not obstacles (the target is meant to be touched).
        guidance_scale: beyond the paper: at every DDIM step but the last the predicted clean
            trajectory moves by -guidance_scale * grad / max(1, peak |grad|) of the collision and
            goal terms (``GeodiffModel.guidance_cost``): proportional to the gradient, capped at
            ``guidance_scale`` normalized action units an entry (0.1 = 1 mm per Meta-World step per
            DDIM step), before the candidates are scored; 0 = plain best-of-N (the paper).
        guidance_final_step: also guide the last DDIM step, so the returned x0 itself moves
            (needs ``guidance_scale > 0``). Off, a clean-sample model that maps every x_t to about
            one x0 (candidate spread ~0) predicts the unguided x0 again at the last step and undoes
            every earlier shift.
        collision_body: what eq. 10 / 17 check at every step of an end-effector chunk:
            ``"sawyer_gripper"``: the hand base, claws and pads as boxes
            (``lerobot_geodiff.gripper_model``, from Meta-World's MJCF), fingers opened by the
            candidate's gripper channel; ``"grasp_points"``: the hand and grasp points only (the
            model before issue 26, for other robots). Joint actions (Adroit) check the palm and
            the five fingertips (forward kinematics) whatever this says.

    Action space (physics runs on end-effector positions, eq. 3):
        action_space: ``"ee_delta"`` (Meta-World: mocap moves ``action_position_scale`` metres
            per unit action), ``"ee_absolute"`` (actions are xyz positions) or ``"joint"``
            (Adroit joint targets, mapped to palm positions by differentiable forward kinematics,
            ``adroit_kinematics.AdroitForwardKinematics``; the same map serves scoring and loss).
        action_position_scale: metres per unit delta action.
        kinematics_task: the Adroit task (``door``, ``hammer``, ``pen``) whose hand model the
            forward kinematics uses; required with ``action_space="joint"``.
        joint_path: which joint path of a joint-space chunk is scored, guided and penalised
            (eqs. 6-11, 15-17; ``action_space="joint"`` only): ``"commanded"``: the FK of the
            commanded joint targets (where the palm would be if the servos tracked each target
            at once); ``"servo"``: the FK of the first-order servo model
            (``adroit_kinematics.servo_rollout`` with ``SERVO_GAINS[kinematics_task]``) rolled out
            from the observed joints (``observation.state[3:3 + A]``, unnormalized with the
            dataset's state stats saved in the checkpoint), the palm and fingertips alike; sigma_s
            (eq. 8) then comes from the servo paths of the dataset's demos
            (``physics_stats_from_dataset(joint_path="servo")``), not ``meta/geodiff.json``'s
            commanded-path value. On door demos the servo path is 8.3 cm from the palm's path
            (16-step windows), the commanded one 30.1 cm (``benchmarks/bench_adroit_servo.py``).

    Physical-consistency loss (eqs. 12-17):
        lambda_phys: lambda_1 of eq. 12.
        lambda_smooth, lambda_goal, lambda_collision: lambda_s, lambda_g, lambda_c of eq. 14.
        physics_loss_units: ``"normalized"``: L_cont, L_goal, L_col (eqs. 15-17) in units of
            sigma_s, d_max and sdf_point_radius, so each is O(1) against L_recon; ``"metres"``: as
            printed (then L_cont ~ 1e-6 and does nothing; ``benchmarks/bench_loss_scales.py``).
        goal_loss_reference: ``"demo"``: L_goal (eq. 16) charges only the distance by which the
            predicted chunk ends farther from the goal than the demo chunk it reconstructs,
            max(0, ||p_T - g|| - ||p*_T - g||)^2, so the term never pulls against L_recon (a
            deviation from eq. 16, docs/method.md); ``"none"``: eq. 16 as printed, ||p_T - g||^2.

    Ablations (Fig. 5, Table IV):
        use_pointcloud: ``False`` is the paper's "proprio-only" (no P, no clusters).
        use_clusters: ``False`` is "w/o Cluster": no geometric features in the conditioning
            (physics scoring still derives its target and SDF from the cloud).
        use_physics_selection: ``False`` is "w/o physics-aware evaluation": one candidate.
        use_physics_loss: ``False`` is "w/o physics loss": L = L_recon.
        The DP3-style baseline is ``use_clusters=False, use_physics_selection=False,
        use_physics_loss=False, use_task_label=False`` (see ``configs/policy/dp3_style.json``).
    """

    # Inherited structure, CPU-sized defaults (paper: horizon 16, n_obs 2, n_action 8).
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    drop_n_last_frames: int = 7
    down_dims: tuple[int, ...] = (64, 128, 256)
    pretrained_backbone_weights: str | None = None
    noise_scheduler_type: str = "DDPM"
    num_train_timesteps: int = 100
    prediction_type: str = "sample"
    scheduler_warmup_steps: int = 500
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Inference sampler (the paper: DDIM with 10 steps; training keeps DDPM 100).
    inference_scheduler_type: str = "DDIM"
    num_inference_steps: int | None = 10
    frozen_inference_unet: bool = False

    # Inputs.
    pointcloud_key: str = OBS_POINTCLOUD
    geometry_key: str = OBS_GEOMETRY
    goal_key: str = OBS_GOAL
    pointcloud_num_points: int = 512
    state_position_slice: tuple[int, int] = (0, 3)
    train_tasks: list[str] | None = None

    # Depth inputs.
    depth_keys: tuple[str, ...] = ()
    calibration_path: str | None = None
    depth_unit: str = "mm"
    workspace_low: tuple[float, float, float] = (-0.7, 0.21, -0.1)
    workspace_high: tuple[float, float, float] = (0.7, 1.2, 0.8)
    support_plane_removal: bool = True
    support_plane_margin: float = 0.005
    support_plane_tolerance: float = 0.01
    # envs.pointcloud.RIM_WIDTH, written out: importing it would load MuJoCo with the config.
    support_plane_rim_width: float = 0.02
    depth_cache_size: int = 20000

    # End-effector source.
    ee_from: str = "state"
    ee_urdf_path: str | None = None
    ee_frame: str = "gripper_frame_link"
    ee_joint_names: tuple[str, ...] | None = None
    ee_joint_slice: tuple[int, int] | None = None

    # Point-cloud encoder.
    pointcloud_encoder_dims: tuple[int, ...] = (64, 128, 256)
    pointcloud_feature_dim: int = 64
    pointcloud_obs_steps: int = 2

    # Task label.
    use_task_label: bool = True
    task_embedding_buckets: int = 1024
    task_embedding_dim: int = 16

    # Clustering.
    cluster_eps: float = _GEOMETRY_DEFAULTS.eps
    cluster_min_samples: int = _GEOMETRY_DEFAULTS.min_samples
    ee_exclusion_radius: float = _GEOMETRY_DEFAULTS.ee_exclusion_radius
    max_clusters: int = _GEOMETRY_DEFAULTS.max_clusters
    condition_on_other_clusters: bool = True
    encoder_crop_radius: float = 0.0
    augment_distractor_prob: float = 0.0
    augment_distractor_kind: str = "boxes"
    max_target_radius: float = _GEOMETRY_DEFAULTS.max_target_radius
    arm_contact_margin: float = _GEOMETRY_DEFAULTS.arm_contact_margin
    arm_height_margin: float = _GEOMETRY_DEFAULTS.arm_height_margin
    target_region_low: tuple[float, float, float] = _GEOMETRY_DEFAULTS.target_region_low
    target_region_high: tuple[float, float, float] = _GEOMETRY_DEFAULTS.target_region_high
    grasp_offset: tuple[float, float, float] = _GEOMETRY_DEFAULTS.grasp_offset
    use_robot_mask: bool = _GEOMETRY_DEFAULTS.use_robot_mask
    support_plane_max_z: float = _GEOMETRY_DEFAULTS.support_plane_max_z
    fixture_part_radius: float = _GEOMETRY_DEFAULTS.fixture_part_radius
    gripper_state_index: int | None = _GEOMETRY_DEFAULTS.gripper_state_index
    held_opening: float = _GEOMETRY_DEFAULTS.held_opening
    hold_distance: float = _GEOMETRY_DEFAULTS.hold_distance

    # Physics-aware selection.
    num_candidates: int = 5
    alpha: float = 0.5
    beta: float = 0.5
    collision_margin: float = 0.005
    sigma_s: float | None = None
    d_max: float | None = None
    max_resamples: int = 2
    resample_goal_offset: float = 0.0
    sdf_point_radius: float = 0.01
    gripper_exclusion_radius: float = 0.08
    target_exclusion_margin: float = 0.02
    guidance_scale: float = 0.0
    guidance_final_step: bool = False
    collision_body: str = "sawyer_gripper"

    # Action space.
    action_space: str = "ee_delta"
    action_position_scale: float = METAWORLD_ACTION_SCALE
    kinematics_task: str | None = None
    joint_path: str = "commanded"

    # Physical-consistency loss.
    lambda_phys: float = 1.0
    # With physics_loss_units="normalized" these give each physics term 5-20 percent of the gradient
    # on the U-Net output (benchmarks/bench_loss_scales.py). No percent sign in a field's comment:
    # it becomes argparse help, where a percent sign starts a format code (tests/test_cli_help.py).
    lambda_smooth: float = 0.001
    lambda_goal: float = 0.1
    lambda_collision: float = 1.0
    physics_loss_units: str = "normalized"
    goal_loss_reference: str = "demo"

    # Ablation switches.
    use_pointcloud: bool = True
    use_clusters: bool = True
    use_physics_selection: bool = True
    use_physics_loss: bool = True

    def __post_init__(self):
        super().__post_init__()
        self._validate_geodiff_fields()
        if self.use_amp:
            _warn_use_amp_once()

    def _validate_geodiff_fields(self) -> None:
        def positive(name: str, allow_none: bool = False) -> None:
            value = getattr(self, name)
            if value is None and allow_none:
                return
            if value is None or not value > 0:
                raise ValueError(f"`{name}` must be > 0, got {value!r}.")

        def non_negative(name: str) -> None:
            value = getattr(self, name)
            if value is None or value < 0:
                raise ValueError(f"`{name}` must be >= 0, got {value!r}.")

        for name in ("pointcloud_num_points", "pointcloud_feature_dim", "task_embedding_buckets",
                     "task_embedding_dim", "cluster_eps", "cluster_min_samples", "num_candidates",
                     "sdf_point_radius", "action_position_scale"):
            positive(name)
        for name in ("sigma_s", "d_max"):
            positive(name, allow_none=True)
        for name in ("alpha", "beta", "collision_margin", "max_resamples", "ee_exclusion_radius",
                     "max_clusters", "gripper_exclusion_radius", "target_exclusion_margin",
                     "lambda_phys", "lambda_smooth", "lambda_goal", "lambda_collision", "guidance_scale",
                     "resample_goal_offset"):
            non_negative(name)
        if not 0.0 <= self.augment_distractor_prob <= 1.0:
            raise ValueError(f"`augment_distractor_prob` must be in [0, 1], got {self.augment_distractor_prob!r}.")
        if self.augment_distractor_kind not in DISTRACTOR_KINDS:
            raise ValueError(f"`augment_distractor_kind` must be one of {DISTRACTOR_KINDS}, got {self.augment_distractor_kind!r}.")
        if self.encoder_crop_radius < 0 or not math.isfinite(self.encoder_crop_radius):
            raise ValueError(f"`encoder_crop_radius` must be a finite distance >= 0 (metres; 0 = off), got {self.encoder_crop_radius!r}.")
        if self.encoder_crop_radius > 0 and not self.use_clusters:
            raise ValueError("`encoder_crop_radius` > 0 crops the encoded clouds around the end-effector and c_target of "
                             "`observation.geometry`: it needs `use_clusters=True` (and `use_pointcloud=True`).")
        if self.augment_distractor_prob > 0 and not self.use_pointcloud:
            raise ValueError("`augment_distractor_prob` > 0 draws boxes into the encoded clouds: it needs `use_pointcloud=True`.")
        if self.guidance_final_step and self.guidance_scale <= 0:
            raise ValueError("`guidance_final_step` needs `guidance_scale` > 0 (there is no guidance to extend).")
        if self.collision_body not in COLLISION_BODIES:
            raise ValueError(f"`collision_body` must be one of {COLLISION_BODIES}, got {self.collision_body!r}.")
        if self.physics_loss_units not in ("normalized", "metres"):
            raise ValueError(f"`physics_loss_units` must be 'normalized' or 'metres', got {self.physics_loss_units!r}.")
        if self.goal_loss_reference not in ("demo", "none"):
            raise ValueError(f"`goal_loss_reference` must be 'demo' or 'none', got {self.goal_loss_reference!r}.")
        if not 1 <= self.pointcloud_obs_steps <= self.n_obs_steps:
            raise ValueError(
                f"`pointcloud_obs_steps` must be in [1, n_obs_steps={self.n_obs_steps}], got {self.pointcloud_obs_steps}."
            )
        if self.alpha + self.beta <= 0:
            raise ValueError("`alpha + beta` must be > 0, or every candidate scores J = 0 (eq. 6).")
        if not self.pointcloud_encoder_dims or any(d <= 0 for d in self.pointcloud_encoder_dims):
            raise ValueError(
                f"`pointcloud_encoder_dims` must be non-empty positive widths, got {self.pointcloud_encoder_dims}."
            )
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"`action_space` must be one of {ACTION_SPACES}, got {self.action_space!r}.")
        if self.action_space == "joint" and not self.kinematics_task:
            raise ValueError("`action_space='joint'` needs `kinematics_task` (door, hammer or pen) for the FK.")
        if self.joint_path not in JOINT_PATHS:
            raise ValueError(f"`joint_path` must be one of {JOINT_PATHS}, got {self.joint_path!r}.")
        if self.joint_path == "servo" and self.action_space != "joint":
            raise ValueError(
                f"`joint_path='servo'` models Adroit's joint servos and needs `action_space='joint'` (and "
                f"`kinematics_task`), got action_space={self.action_space!r}; end-effector action spaces have "
                "one path (leave joint_path='commanded')."
            )
        if self.action_space == "joint":
            self.gripper_state_index = None  # Adroit's joint state has no gripper opening (held rule off)
        self.geometry_params()  # GeometryParams validates every clustering/selection field by name
        if self.inference_scheduler_type not in ("DDPM", "DDIM"):
            raise ValueError(
                f"`inference_scheduler_type` must be 'DDPM' or 'DDIM', got {self.inference_scheduler_type!r}."
            )
        start, stop = self.state_position_slice
        if not (0 <= start and stop - start == 3):
            raise ValueError(f"`state_position_slice` must span 3 entries (x, y, z), got {self.state_position_slice}.")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                "`n_action_steps` must be <= horizon - n_obs_steps + 1, got "
                f"{self.n_action_steps} > {self.horizon - self.n_obs_steps + 1}."
            )
        if self.horizon - self.n_obs_steps + 1 < 3:
            raise ValueError("The future part of the horizon needs >= 3 steps for kappa (eq. 7).")
        self._validate_depth_fields()
        if not self.use_pointcloud and self.use_clusters:
            # Proprio-only removes P and therefore the clusters computed from it.
            raise ValueError("`use_clusters=True` needs `use_pointcloud=True` (set both False for proprio-only).")

    def _validate_depth_fields(self) -> None:
        from lerobot_geodiff.depth_cloud import DEPTH_UNITS

        self.depth_keys = tuple(self.depth_keys)
        if len(set(self.depth_keys)) != len(self.depth_keys) or self.pointcloud_key in self.depth_keys:
            raise ValueError(f"`depth_keys` must be distinct depth features, got {list(self.depth_keys)}.")
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(f"`depth_unit` must be one of {sorted(DEPTH_UNITS)}, got {self.depth_unit!r}.")
        if len(self.workspace_low) != 3 or len(self.workspace_high) != 3 or not all(
            lo < hi for lo, hi in zip(self.workspace_low, self.workspace_high)
        ):
            raise ValueError(
                f"`workspace_low` < `workspace_high` per axis (x, y, z) required, got {self.workspace_low}, "
                f"{self.workspace_high}."
            )
        for name in ("support_plane_margin", "support_plane_tolerance", "support_plane_rim_width"):
            value = getattr(self, name)
            if not value >= 0 or value != value:
                raise ValueError(f"`{name}` must be >= 0, got {value!r}.")
        if self.depth_cache_size < 0:
            raise ValueError(f"`depth_cache_size` must be >= 0, got {self.depth_cache_size}.")
        check_ee_source(self.ee_from, self.ee_urdf_path, self.ee_joint_slice)

    # ---- derived quantities -------------------------------------------------------------------

    def support_plane_params(self):
        """The ``depth_cloud.SupportPlaneParams`` these fields describe."""
        from lerobot_geodiff.depth_cloud import SupportPlaneParams

        return SupportPlaneParams(margin=self.support_plane_margin, tolerance=self.support_plane_tolerance,
                                  rim_width=self.support_plane_rim_width)

    @property
    def needs_geometry(self) -> bool:
        """Whether the geometric features (target, clusters) are computed at all."""
        return self.use_pointcloud and (
            self.use_clusters or self.physics_selection_active or self.physics_loss_active
        )

    @property
    def physics_selection_active(self) -> bool:
        return self.use_pointcloud and self.use_physics_selection and self.num_candidates > 1

    @property
    def physics_loss_active(self) -> bool:
        return self.use_pointcloud and self.use_physics_loss and self.lambda_phys > 0

    @property
    def future_steps(self) -> int:
        """Steps of the action chunk from the current observation on: horizon - n_obs_steps + 1."""
        return self.horizon - self.n_obs_steps + 1

    def geometry_params(self) -> GeometryParams:
        """The ``geometry.GeometryParams`` these fields describe."""
        values = {name: getattr(self, field_name) for name, field_name in GEOMETRY_CONFIG_FIELDS.items()}
        return GeometryParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})

    def geometry_overrides(self, recorded: dict) -> dict:
        """Config fields (name -> value) that differ from a recorded ``GeometryParams`` dict, e.g. a
        dataset's ``meta/geodiff.json["geometry_params"]``: what to set to cluster like it."""
        def plain(value):  # JSON has lists where GeometryParams has tuples
            return list(value) if isinstance(value, tuple) else value

        ours = self.geometry_params()
        return {GEOMETRY_CONFIG_FIELDS[name]: value for name, value in recorded.items()
                if name in GEOMETRY_CONFIG_FIELDS and plain(getattr(ours, name)) != plain(value)}

    @property
    def pointcloud_feature(self):
        return self.input_features.get(self.pointcloud_key) if self.input_features else None

    @property
    def goal_feature(self):
        """The goal input feature (``goal_key``), or None: a goal-blind policy."""
        return self.input_features.get(self.goal_key) if self.input_features else None

    @property
    def geometry_feature(self):
        return self.input_features.get(self.geometry_key) if self.input_features else None

    def validate_features(self) -> None:
        """GeoDiff needs a state and, unless proprio-only, a (P, 3) point cloud, or one-channel depth
        features named by ``depth_keys`` (then the (P, 3) cloud feature is added: the preprocessor
        computes it).

        (``DiffusionConfig.validate_features`` demands an image or environment_state, which
        GeoDiff does not use.)
        """
        if self.robot_state_feature is None:
            raise ValueError("GeoDiff needs `observation.state` among the input features.")
        state_dim = self.robot_state_feature.shape[0]
        if self.state_position_slice[1] > state_dim:
            raise ValueError(
                f"`state_position_slice` {self.state_position_slice} exceeds the state size {state_dim}."
            )
        if self.action_feature is None:
            raise ValueError("GeoDiff needs an `action` output feature.")
        if self.action_feature.shape[0] < 3:
            raise ValueError(f"Actions must start with 3 translational entries, got shape {self.action_feature.shape}.")
        if self.joint_path == "servo":
            action_dim = self.action_feature.shape[0]
            if state_dim != 3 + action_dim or tuple(self.state_position_slice) != (0, 3):
                raise ValueError(
                    f"`joint_path='servo'` reads the observed joints as observation.state[3:3 + A] after the palm "
                    f"xyz (Adroit's layout); got a state of {state_dim} entries for A={action_dim} actions and "
                    f"state_position_slice={tuple(self.state_position_slice)} (expected {3 + action_dim} and (0, 3))."
                )
        if self.use_pointcloud and self.depth_keys:
            self._validate_depth_features()
        if self.use_pointcloud:
            pc = self.pointcloud_feature
            if pc is None:
                raise ValueError(
                    f"`use_pointcloud=True` but `{self.pointcloud_key}` is not an input feature; available: "
                    f"{sorted(self.input_features)}. Set `use_pointcloud=false` for the proprio-only ablation."
                )
            if len(pc.shape) != 2 or pc.shape[1] != 3:
                raise ValueError(f"`{self.pointcloud_key}` must have shape (P, 3), got {tuple(pc.shape)}.")
            if pc.shape[0] != self.pointcloud_num_points:
                raise ValueError(
                    f"`{self.pointcloud_key}` has {pc.shape[0]} points but `pointcloud_num_points` is "
                    f"{self.pointcloud_num_points}."
                )
        goal = self.goal_feature
        if goal is not None and tuple(goal.shape) != (3,):
            raise ValueError(f"`{self.goal_key}` must have shape (3,) (a position in metres), got {tuple(goal.shape)}.")
        geo = self.geometry_feature
        if geo is not None:
            from lerobot_geodiff.geometry import geometric_feature_dim

            expected = geometric_feature_dim(self.max_clusters)
            if tuple(geo.shape) != (expected,):
                raise ValueError(
                    f"`{self.geometry_key}` has shape {tuple(geo.shape)} but max_clusters={self.max_clusters} "
                    f"needs ({expected},): the dataset was built with other geometry parameters."
                )

    def depth_image_sizes(self) -> dict[str, tuple[int, int]]:
        """depth key -> (H, W) from the input features ((1, H, W) or (H, W, 1))."""
        sizes = {}
        for key in self.depth_keys:
            feature = self.input_features.get(key)
            if feature is None:
                raise ValueError(
                    f"`depth_keys` names {key!r}, which is not an input feature; available: {sorted(self.input_features)}."
                )
            shape = tuple(feature.shape)
            if len(shape) == 3 and shape[0] == 1:
                sizes[key] = shape[1:]
            elif len(shape) == 3 and shape[2] == 1:
                sizes[key] = shape[:2]
            else:
                raise ValueError(f"Depth feature {key!r} must be one channel, (1, H, W) or (H, W, 1); got {shape}.")
        return sizes

    def _validate_depth_features(self) -> None:
        """Depth inputs replace the cloud feature: the preprocessor's depth step declares it.

        The depth frames are typed STATE, (1, H, W): they are metric inputs of the depth step, not
        images a vision backbone sees, and LeRobot 0.7's simulators report float frames as tensors,
        so ``lerobot-eval``'s checks (same shape; visual features a subset of the env's) admit a
        depth-trained checkpoint. Checkpoints saved with VISUAL depth features load the same way."""
        from lerobot.configs.types import FeatureType, PolicyFeature

        sizes = self.depth_image_sizes()
        for key, (height, width) in sizes.items():
            self.input_features[key] = PolicyFeature(FeatureType.STATE, (1, height, width))
        self.input_features[self.pointcloud_key] = PolicyFeature(FeatureType.STATE, (self.pointcloud_num_points, 3))

    @property
    def image_features(self) -> dict:
        # GeoDiff conditions on geometry, not pixels: a dataset's optional RGB stream (kept for the
        # image Diffusion Policy baseline) is ignored instead of building a ResNet.
        return {}
