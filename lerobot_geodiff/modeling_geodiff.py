"""GeoDiff policy: LeRobot's conditional 1-D U-Net diffusion, conditioned on geometry, with
physics-aware best-of-N selection (paper Sec. III, Algorithms 1-2).

The thin :class:`GeodiffPolicy` wraps :class:`GeodiffModel`, a subclass of LeRobot's
``DiffusionModel`` that reuses its U-Net (``DiffusionConditionalUnet1d``), its noise scheduler
factory and its sampling loop (``conditional_sample``), and replaces only:

- the conditioning ``F = f(c_target, s_r, d, P, l)`` (eq. 2): state, a DP3-style point-cloud
  embedding, the geometric feature vector of ``geometry.py`` and a task-text embedding, over
  ``n_obs_steps``;
- the loss: ``L = L_recon + lambda1 * (ls*L_cont + lg*L_goal + lc*L_col)`` (eqs. 12-17), the
  physics terms computed on the predicted clean trajectory in metres;
- generation: N candidates per observation in one batched pass, scored with
  ``physics.trajectory_score`` (eq. 6) and the best executed (eq. 11).

Tensor shapes: B batch, S n_obs_steps, P points, H horizon, A action dim, N candidates,
T future steps (H - S + 1), D geometric-feature dim, K max clusters.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot.configs import NormalizationMode
from lerobot.policies.diffusion.modeling_diffusion import (
    DiffusionConditionalUnet1d,
    DiffusionModel,
    DiffusionPolicy,
    _make_noise_scheduler,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_geodiff import candidate_selection, cloud_augmentation, geometry, gripper_model, physics
from lerobot_geodiff.candidate_selection import Scene
from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.dataset_config import detect_depth_inputs, resolve_depth_inputs, resolve_physics_constants
from lerobot_geodiff.encoders import HashedTextEmbedding, PointCloudEncoder, crop_to_spheres
from lerobot_geodiff.patches import patch_dataset_reads
from lerobot_geodiff.input_checks import GeodiffInputError, check_finite_actions, check_policy_observation
from lerobot_geodiff.features import OBS_POINTCLOUD_ROBOT_MASK

# The model guides a lone candidate too (selection off, guidance_scale > 0): the benchmark harness
# evaluates its "guidance w/o selection" variants only on a checkout that says so.
GUIDES_WITHOUT_SELECTION = True

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------------------------


class GeodiffModel(DiffusionModel):
    """LeRobot's ``DiffusionModel`` with GeoDiff conditioning, physics loss and best-of-N sampling.

    Buffers (saved in the checkpoint, filled from dataset stats on creation):
        pointcloud_low, pointcloud_high (3,): per-xyz bounds of the cloud (never per point index).
        action_offset, action_scale (A,): raw action = normalized * scale + offset, so physics runs
            in physical units whatever the ACTION normalization mode.
        state_offset, state_scale (state_dim,), joint actions only: raw state = normalized * scale +
            offset (the STATE normalization), NaN until filled: the servo path
            (``joint_path="servo"``) rolls out from the observed joints ``raw state[3:3 + A]``. A
            checkpoint saved before them loads without them (and refuses ``joint_path="servo"``).
    """

    def __init__(self, config: GeodiffConfig):
        # Not DiffusionModel.__init__: it sizes the U-Net for images/env state with no hook, so
        # calling it would build (and draw the init RNG for) a second U-Net.
        nn.Module.__init__(self)
        self.config = config
        state_dim = config.robot_state_feature.shape[0]
        action_dim = config.action_feature.shape[0]

        per_step_dim = state_dim
        if config.use_clusters:
            per_step_dim += self.geometry_condition_dim(config.max_clusters)
        global_cond_dim = per_step_dim * config.n_obs_steps
        if config.use_pointcloud:
            self.pointcloud_encoder = PointCloudEncoder(config.pointcloud_encoder_dims, config.pointcloud_feature_dim)
            global_cond_dim += config.pointcloud_feature_dim * config.pointcloud_obs_steps
        if config.use_task_label:
            self.task_embedding = HashedTextEmbedding(config.task_embedding_buckets, config.task_embedding_dim)
            global_cond_dim += config.task_embedding_dim
        # The goal position, when given (config.goal_key): part of l, the current step's only.
        self.uses_goal = config.goal_feature is not None
        if self.uses_goal:
            global_cond_dim += 3
        elif config.resample_goal_offset > 0:
            raise ValueError(
                "`resample_goal_offset` > 0 moves the given goal of the resampled candidates, but this policy "
                f"has no goal input (`{config.goal_key}` is not among its input features): train it goal-given "
                "(the dataset recorded with --goal_observable=true) or set resample_goal_offset=0."
            )

        self.unet = DiffusionConditionalUnet1d(config, global_cond_dim=global_cond_dim)
        if config.compile_model:
            self.unet = torch.compile(self.unet, mode=config.compile_mode)

        scheduler_kwargs = dict(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            prediction_type=config.prediction_type,
        )
        self.noise_scheduler = _make_noise_scheduler(config.noise_scheduler_type, **scheduler_kwargs)
        # Trained with DDPM's forward process; sampled with DDIM (same betas, so the same eps-model).
        self.inference_scheduler = _make_noise_scheduler(config.inference_scheduler_type, **scheduler_kwargs)
        self.num_inference_steps = config.num_inference_steps or config.num_train_timesteps

        # Joint-space actions (Adroit): differentiable FK to palm positions, for scoring and loss.
        self.joint_kinematics = None
        if config.action_space == "joint":
            from lerobot_geodiff.adroit_kinematics import COLLISION_SITES, AdroitForwardKinematics

            self.joint_kinematics = AdroitForwardKinematics(config.kinematics_task)
            # The collision body of a joint-space hand: its palm and five fingertips (FK sites).
            self.collision_kinematics = AdroitForwardKinematics(config.kinematics_task, sites=COLLISION_SITES)

        self.register_buffer("pointcloud_low", torch.full((3,), -1.0))
        self.register_buffer("pointcloud_high", torch.full((3,), 1.0))
        self.register_buffer("action_offset", torch.zeros(action_dim))
        self.register_buffer("action_scale", torch.ones(action_dim))
        # Joint actions: the raw observed joints for the servo path (NaN = unset; persistent, so a
        # checkpoint carries them; absent from checkpoints saved before issue 44, see _load_as_safetensor).
        self._state_stats_set = False
        if self.joint_kinematics is not None:
            self.register_buffer("state_offset", torch.full((state_dim,), float("nan")))
            self.register_buffer("state_scale", torch.full((state_dim,), float("nan")))
        self.register_buffer(
            "alphas_cumprod", torch.as_tensor(self.noise_scheduler.alphas_cumprod, dtype=torch.float32)
        )
        # The horizon the U-Net was trained on: a 1-D conv net loads with any horizon, so an edited
        # config.json would silently change the actions; from_pretrained compares the two.
        # goal_point_offset's value, on the model's device (no host copy per step; not in the state dict).
        offset = [0.0, 0.0, 0.0] if self.joint_kinematics is not None else list(config.grasp_offset)
        self.register_buffer("grasp_point_offset", torch.tensor(offset, dtype=torch.float32), persistent=False)
        self.register_buffer("trained_horizon", torch.tensor(config.horizon, dtype=torch.long))

    @staticmethod
    def geometry_condition_dim(max_clusters: int) -> int:
        # target xyz, d, target radius, target valid, K centroids xyz, K radii, K mask.
        return 3 + 1 + 1 + 1 + max_clusters * 5

    # ---- normalization helpers ---------------------------------------------------------------

    def set_normalization_from_stats(self, dataset_stats: dict[str, dict[str, Any]] | None) -> None:
        """Fill the buffers from LeRobot dataset stats (per-index stats are reduced per channel);
        with ``depth_keys`` the cloud bounds are the crop box (the dataset has no cloud stats)."""
        cfg = self.config
        if cfg.depth_keys:
            # Clouds computed from depth have no dataset stats; every point lies in the crop box.
            self.pointcloud_low.copy_(torch.as_tensor(cfg.workspace_low, dtype=torch.float32))
            self.pointcloud_high.copy_(torch.as_tensor(cfg.workspace_high, dtype=torch.float32))
        if self.joint_kinematics is not None:
            self._set_state_normalization((dataset_stats or {}).get(OBS_STATE))
        if not dataset_stats:
            return
        pc_stats = dataset_stats.get(cfg.pointcloud_key)
        if pc_stats is not None and "min" in pc_stats and not cfg.depth_keys:
            low = torch.as_tensor(pc_stats["min"], dtype=torch.float32).reshape(-1, 3).amin(0)
            high = torch.as_tensor(pc_stats["max"], dtype=torch.float32).reshape(-1, 3).amax(0)
            self.pointcloud_low.copy_(low)
            self.pointcloud_high.copy_(torch.maximum(high, low + 1e-3))
        act_stats = dataset_stats.get(ACTION)
        mode = cfg.normalization_mapping.get("ACTION", NormalizationMode.IDENTITY)
        if act_stats is None or mode is NormalizationMode.IDENTITY:
            return
        # LeRobot's own unnormalizer (its eps rule, every mode it supports) is affine per channel:
        # offset = unnorm(0), scale = unnorm(1) - unnorm(0).
        from lerobot.configs import FeatureType
        from lerobot.processor.normalize_processor import UnnormalizerProcessorStep

        action_dim = self.action_offset.shape[0]
        unnormalizer = UnnormalizerProcessorStep(
            features={ACTION: cfg.action_feature}, norm_map={FeatureType.ACTION: mode}, stats={ACTION: act_stats}
        )
        probe = torch.stack([torch.zeros(action_dim), torch.ones(action_dim)])
        zero, one = unnormalizer._apply_transform(probe, ACTION, FeatureType.ACTION, inverse=True).to(torch.float32)
        self.action_offset.copy_(zero)
        self.action_scale.copy_(one - zero)

    def _set_state_normalization(self, state_stats: dict[str, Any] | None) -> None:
        """state_offset / state_scale from the STATE stats, exactly as the action buffers (LeRobot's
        unnormalizer probed at 0 and 1); identity under IDENTITY; left unset (NaN) without stats."""
        cfg = self.config
        mode = cfg.normalization_mapping.get("STATE", NormalizationMode.IDENTITY)
        state_dim = self.state_offset.shape[0]
        if mode is NormalizationMode.IDENTITY:
            zero, one = torch.zeros(state_dim), torch.ones(state_dim)
        elif state_stats is None:
            return
        else:
            from lerobot.configs import FeatureType
            from lerobot.processor.normalize_processor import UnnormalizerProcessorStep

            unnormalizer = UnnormalizerProcessorStep(
                features={OBS_STATE: cfg.robot_state_feature}, norm_map={FeatureType.STATE: mode},
                stats={OBS_STATE: state_stats},
            )
            probe = torch.stack([torch.zeros(state_dim), torch.ones(state_dim)])
            zero, one = unnormalizer._apply_transform(probe, OBS_STATE, FeatureType.STATE, inverse=True).to(torch.float32)
        self.state_offset.copy_(zero)
        self.state_scale.copy_(one - zero)
        self._refresh_state_stats_set()

    def _refresh_state_stats_set(self) -> None:
        """Whether the state buffers are usable (finite), read once when they change, not per decision."""
        self._state_stats_set = bool(torch.isfinite(self.state_offset).all() and torch.isfinite(self.state_scale).all())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The loaded (or, for a checkpoint without them, the unset) state buffers.
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        if self.joint_kinematics is not None:
            self._refresh_state_stats_set()

    def observed_joints(self, batch: dict[str, Any]) -> Tensor | None:
        """(B, A) raw joint positions of the current observation, ``observation.state[3:3 + A]``
        unnormalized (Adroit's state: palm xyz, then the A actuated joints; checked by
        ``GeodiffConfig.validate_features``), for the servo path; None unless ``joint_path="servo"``."""
        if self.config.joint_path != "servo":
            return None
        if not self._state_stats_set:
            raise ValueError(
                "GeoDiff joint_path='servo' rolls the servo model out from the observed joints, which needs the "
                "dataset's observation.state stats (state_offset / state_scale buffers), but they are unset: the "
                "policy was built without dataset stats, or the checkpoint predates them (saved before issue 44). "
                "Build the policy from the dataset (lerobot-train) or use joint_path='commanded'."
            )
        state = self._current(batch, OBS_STATE)
        raw = state * self.state_scale.to(state.dtype) + self.state_offset.to(state.dtype)
        return raw[..., 3 : 3 + self.action_offset.shape[0]]

    def normalize_positions(self, xyz: Tensor) -> Tensor:
        """(..., 3) metres -> [-1, 1] per channel using the cloud bounds."""
        return (xyz - self.pointcloud_low) / (self.pointcloud_high - self.pointcloud_low) * 2 - 1

    def unnormalize_positions(self, normalized: Tensor) -> Tensor:
        """The inverse of :meth:`normalize_positions`: (..., 3) [-1, 1] -> metres."""
        return (normalized + 1) / 2 * (self.pointcloud_high - self.pointcloud_low) + self.pointcloud_low

    def unnormalize_actions(self, actions: Tensor) -> Tensor:
        return actions * self.action_scale + self.action_offset

    # ---- conditioning F (eq. 2) --------------------------------------------------------------

    def _geometry_condition(self, geometry_vec: Tensor) -> Tensor:
        """(B, S, D) raw geometric features -> (B, S, geometry_condition_dim) normalized; the K
        other-cluster slots read as empty unless ``condition_on_other_clusters``."""
        parts = geometry.split_geometric_features(geometry_vec, self.config.max_clusters)
        extent = (self.pointcloud_high - self.pointcloud_low).norm()
        mask = parts["mask"].to(geometry_vec.dtype)
        if not self.config.condition_on_other_clusters:
            mask = torch.zeros_like(mask)
        centroids = self.normalize_positions(parts["centroids"]) * mask.unsqueeze(-1)
        return torch.cat(
            [
                self.normalize_positions(parts["target"]),
                parts["distance"] / extent,
                (parts["target_radius"] / extent).unsqueeze(-1),
                parts["target_valid"].to(geometry_vec.dtype).unsqueeze(-1),
                centroids.flatten(-2),
                (parts["radii"] / extent) * mask,
                mask,
            ],
            dim=-1,
        )

    def _prepare_global_conditioning(self, batch: dict[str, Any]) -> Tensor:
        """Encode F over the n_obs_steps observations -> (B, global_cond_dim)."""
        return self._conditioning(batch)[0]

    def _conditioning(self, batch: dict[str, Any]) -> tuple[Tensor, Tensor | None]:
        """(B, global_cond_dim) conditioning and the (B, k, P) bool mask of the encoded cloud
        points that were finite (None without a point cloud); k = pointcloud_obs_steps."""
        cfg = self.config
        features = [batch[OBS_STATE]]  # (B, S, state_dim), normalized by the preprocessor
        if cfg.use_clusters:
            features.append(self._geometry_condition(batch[cfg.geometry_key]))
        cond = torch.cat(features, dim=-1).flatten(start_dim=1)
        valid = None
        if cfg.use_pointcloud:
            clouds = batch[cfg.pointcloud_key][:, -cfg.pointcloud_obs_steps :]  # (B, k, P, 3)
            cropped = clouds
            if cfg.encoder_crop_radius > 0:
                cropped = self.encoder_crop(clouds, batch[cfg.geometry_key][:, -cfg.pointcloud_obs_steps :])
            encoded, valid = self.pointcloud_encoder.encode(self.normalize_positions(cropped))  # (B, k, E)
            if cropped is not clouds:  # the report's mask: the cloud's own non-finite points, not the crop's
                valid = torch.isfinite(clouds).all(dim=-1)
            cond = torch.cat([cond, encoded.flatten(start_dim=1)], dim=-1)
        if cfg.use_task_label:
            cond = torch.cat([cond, self.task_embedding(_task_texts(batch, cond.shape[0]))], dim=-1)
        if self.uses_goal:  # last: conditioning_goal / sample_candidates' goal_offsets read it there
            cond = torch.cat([cond, self.normalize_positions(self._current(batch, cfg.goal_key))], dim=-1)
        return cond, valid

    def encoder_crop(self, clouds: Tensor, geometry_vec: Tensor) -> Tensor:
        """(B, k, P, 3) clouds, (B, k, D) their raw geometric features -> the clouds with the points
        farther than ``encoder_crop_radius`` from the end-effector and from c_target (where valid)
        set to NaN, i.e. out of the encoder's max-pool (:func:`encoders.crop_to_spheres`)."""
        parts = geometry.split_geometric_features(geometry_vec, self.config.max_clusters)
        target = torch.where(parts["target_valid"].unsqueeze(-1) > 0.5, parts["target"], parts["ee_position"])
        centres = torch.stack([parts["ee_position"], target], dim=-2)  # (B, k, 2, 3)
        return crop_to_spheres(clouds, centres, self.config.encoder_crop_radius)

    def distractor_view(self, batch: dict[str, Any]) -> dict[str, Any]:
        """The batch the conditioning encodes while training: with ``augment_distractor_prob`` > 0
        a shallow copy whose clouds (B, S, P, 3) hold a random box in that share of the samples
        (:func:`cloud_augmentation.insert_distractor_boxes`); else (and in eval mode) ``batch``."""
        cfg = self.config
        if not self.training or cfg.augment_distractor_prob <= 0:
            return batch
        if cfg.geometry_key not in batch:
            raise ValueError(f"`augment_distractor_prob` > 0 places its boxes from `{cfg.geometry_key}` (the end-effector "
                             "and c_target), which this batch lacks.")
        parts = geometry.split_geometric_features(self._current(batch, cfg.geometry_key), cfg.max_clusters)
        anchor = self._current(batch, cfg.goal_key) if self.uses_goal else parts["target"]
        robot_mask = self._current(batch, OBS_POINTCLOUD_ROBOT_MASK) if OBS_POINTCLOUD_ROBOT_MASK in batch else None
        clouds = cloud_augmentation.insert_distractor_boxes(
            batch[cfg.pointcloud_key], parts["ee_position"], anchor, parts["target"], cfg.augment_distractor_prob, robot_mask,
            kind=cfg.augment_distractor_kind,
        )
        return {**batch, cfg.pointcloud_key: clouds}

    def conditioning_goal(self, global_cond: Tensor) -> Tensor:
        """(B, C) conditioning -> (B, 3) the given goal it holds, metres (its last 3 entries)."""
        if not self.uses_goal:
            raise ValueError("This policy has no goal input: its conditioning holds no goal.")
        return self.unnormalize_positions(global_cond[:, -3:])

    # ---- physics in metres -------------------------------------------------------------------

    def _current(self, batch: dict[str, Any], key: str) -> Tensor:
        return batch[key][:, self.config.n_obs_steps - 1]

    def scene_physics(self, batch: dict[str, Any]) -> Scene:
        """The current scene in metres: target, end-effector, grasp offset and the obstacle SDF.

        Obstacles are ``geometry.obstacle_mask`` of the current cloud: every point but the robot's
        own (``observation.pointcloud_robot_mask``, the env's self-filter; without it the
        documented fallback is a ball of ``gripper_exclusion_radius`` about the end-effector), the
        target's and, while the target is in the hand, the whole held object's. The goal of G and
        L_goal (eqs. 9, 16) is ``geometry.phase_goal`` with :meth:`place_goal`: c_target while
        reaching; while holding or touching, the given goal position, or off for a goal-blind policy.
        """
        cfg = self.config
        parts = geometry.split_geometric_features(self._current(batch, cfg.geometry_key), cfg.max_clusters)
        points = self._current(batch, cfg.pointcloud_key)[..., :3]
        robot_mask = self._current(batch, OBS_POINTCLOUD_ROBOT_MASK) if OBS_POINTCLOUD_ROBOT_MASK in batch else None
        if robot_mask is None and not getattr(self, "_warned_no_robot_mask", False):
            logger.warning(
                "GeoDiff: no `%s` in the batch; the robot is approximated by a %.2f m ball about the "
                "end-effector in the obstacle field (the arm counts as an obstacle).",
                OBS_POINTCLOUD_ROBOT_MASK, cfg.gripper_exclusion_radius,
            )
            self._warned_no_robot_mask = True
        target_valid = parts["target_valid"] > 0.5
        mask = geometry.obstacle_mask(
            points,
            parts["target"],
            parts["target_radius"],
            target_margin=cfg.target_exclusion_margin,
            robot_mask=robot_mask,
            ee_position=parts["ee_position"],
            ee_radius=cfg.gripper_exclusion_radius,
            grasp_offset=self.goal_point_offset(points),
            held_radius=cfg.max_target_radius,
        )
        offset = self.goal_point_offset(points)
        goal, goal_active = geometry.phase_goal(
            parts["target"], target_valid, parts["ee_position"] + offset, self.place_goal(batch)
        )
        return Scene(
            parts["target"], target_valid, parts["ee_position"], points, mask, cfg.sdf_point_radius,
            offset, goal, goal_active, self.collision_body, self.observed_joints(batch),
        )

    def place_goal(self, batch: dict[str, Any]) -> Tensor | None:
        """(B, 3) goal point while the object is in the hand: the given goal (``config.goal_key``,
        metres), or None for a goal-blind policy, whose goal terms are then off while holding
        (``geometry.phase_goal``)."""
        return self._current(batch, self.config.goal_key) if self.uses_goal else None

    @property
    def collision_body(self) -> str:
        """What eq. 10 / 17 check at every step: "fk_sites" (joint actions: palm and fingertips),
        else ``config.collision_body`` ("sawyer_gripper" boxes or the "grasp_points")."""
        return "fk_sites" if self.joint_kinematics is not None else self.config.collision_body

    def future_raw_actions(self, normalized_actions: Tensor) -> Tensor:
        """(..., H, A) normalized -> (..., T, A) raw actions from the current step on."""
        return self.unnormalize_actions(normalized_actions[..., self.config.n_obs_steps - 1 :, :])

    def body_clearance(self, normalized_actions: Tensor, positions: Tensor, scene: Scene) -> Tensor:
        """Signed clearance D of the robot's collision body at each step (eqs. 10, 17): (B, ..., H, A)
        normalized actions and their (B, ..., T, 3) end-effector positions -> (B, ..., T).

        "sawyer_gripper": ``gripper_model`` boxes (hand base, claws, pads) at the hand position,
        the fingers opened by the candidate's gripper channel (``opening_from_commands``);
        "grasp_points": the hand and the grasp point; "fk_sites": Adroit's palm and five fingertips
        by forward kinematics (of the servo path from ``scene.joints`` with ``joint_path="servo"``).
        One function for selection, L_col and guidance."""
        body = self.collision_body
        if body == "fk_sites":
            future = self.future_raw_actions(normalized_actions)
            if self.config.joint_path == "servo":
                sites = self.collision_kinematics.servo_site_positions(future, self._require_joints(scene.joints))
            else:
                sites = self.collision_kinematics.site_positions(future)
            return scene.sdf(sites).amin(dim=-1)
        openings = None
        if body == "sawyer_gripper" and normalized_actions.shape[-1] >= 4:
            openings = gripper_model.opening_from_commands(self.future_raw_actions(normalized_actions)[..., 3])
        return scene.gripper_sdf(positions, openings)

    def goal_point_offset(self, like: Tensor) -> Tensor:
        """(3,) offset from the scored end-effector position to the grasp point (eqs. 9, 16).

        ``grasp_offset`` for end-effector action spaces (Meta-World's TCP is 4.5 cm below the hand
        body); zero for joint actions, whose forward kinematics give the grasp point (Adroit's
        ``S_grasp``) directly.
        """
        return self.grasp_point_offset.to(like.dtype)

    def future_positions(
        self, normalized_actions: Tensor, ee_position: Tensor, joints: Tensor | None = None
    ) -> Tensor:
        """(B, ..., H, A) normalized actions -> (B, ..., T, 3) end-effector positions in metres (eq. 3).

        Joint actions: the palm of the commanded targets, or with ``joint_path="servo"`` the palm of
        the servo model rolled out from ``joints`` (B, A), the observed joints (``Scene.joints``)."""
        cfg = self.config
        future = self.future_raw_actions(normalized_actions)
        if self.joint_kinematics is not None:
            if cfg.joint_path == "servo":
                return self.joint_kinematics.servo_positions(future, self._require_joints(joints))
            # Absolute joint targets -> palm positions of the commanded configuration.
            return self.joint_kinematics.positions(future)
        start = ee_position.reshape(ee_position.shape[:1] + (1,) * (future.ndim - 3) + (3,))
        start = start.expand(future.shape[:-2] + (3,))
        return physics.actions_to_positions(
            future, start, action_space=cfg.action_space, scale=cfg.action_position_scale
        )

    @staticmethod
    def _require_joints(joints: Tensor | None) -> Tensor:
        if joints is None:
            raise ValueError("joint_path='servo' needs the observed joints (Scene.joints, from scene_physics).")
        return joints

    # ---- training (Algorithm 2) --------------------------------------------------------------

    def compute_loss(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """L = L_recon + lambda1 * L_phys (eq. 12). Returns the loss and its logged terms."""
        cfg = self.config
        terms = self.loss_terms(batch)
        loss = terms["loss_recon"]
        names = ("loss_recon", "loss_phys", "loss_cont", "loss_goal", "loss_col")
        if "loss_cont" not in terms:
            return loss, dict(zip(names, [loss.item(), 0.0, 0.0, 0.0, 0.0], strict=True))
        loss_phys = (
            cfg.lambda_smooth * terms["loss_cont"] + cfg.lambda_goal * terms["loss_goal"]
            + cfg.lambda_collision * terms["loss_col"]
        )
        terms["loss_phys"] = loss_phys
        logged = torch.stack([terms[name].detach() for name in names]).tolist()  # one host read, not five
        return loss + cfg.lambda_phys * loss_phys, dict(zip(names, logged, strict=True))

    def loss_terms(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """The unweighted terms of eq. 12: ``loss_recon`` and, with the physics loss active,
        ``loss_cont`` / ``loss_goal`` / ``loss_col`` (eqs. 15-17), plus the U-Net output ``pred``
        (B, H, A) they all depend on (``benchmarks/bench_loss_scales.py`` reads its gradients).

        LeRobot's ``DiffusionModel.compute_loss`` body, repeated because it asserts image or
        env-state inputs and returns only the loss, while the physics terms need ``pred``, the noisy
        sample and the timesteps."""
        cfg = self.config
        trajectory = batch[ACTION]  # (B, H, A)
        global_cond = self._prepare_global_conditioning(self.distractor_view(batch))

        eps, timesteps = self.training_noise(trajectory)
        noisy = self.noise_scheduler.add_noise(trajectory, eps, timesteps)  # eq. 4
        pred = self.unet(noisy, timesteps, global_cond=global_cond)

        target = eps if cfg.prediction_type == "epsilon" else trajectory
        recon = F.mse_loss(pred, target, reduction="none")  # eq. 13
        if cfg.do_mask_loss_for_padding:
            if "action_is_pad" not in batch:  # LeRobot's DiffusionModel.compute_loss refuses it too
                raise ValueError(
                    "GeoDiff needs 'action_is_pad' in the batch when do_mask_loss_for_padding=True."
                )
            valid = (~batch["action_is_pad"]).unsqueeze(-1).to(recon.dtype)
            loss_recon = (recon * valid).sum() / (valid.sum() * recon.shape[-1]).clamp_min(1)
            (factor,) = _data_parallel_factors(valid.sum().reshape(1))
            loss_recon = loss_recon * factor
        else:
            loss_recon = recon.mean()
        terms = {"pred": pred, "loss_recon": loss_recon}
        if not cfg.physics_loss_active:
            return terms

        # Predicted clean trajectory tau^(0) from the network output.
        alpha_bar = self.alphas_cumprod.to(trajectory.device)[timesteps].view(-1, 1, 1)
        if cfg.prediction_type == "epsilon":
            clean = (noisy - (1 - alpha_bar).sqrt() * pred) / alpha_bar.sqrt()
        else:
            clean = pred
        # Weight by alpha_bar_k: at high noise the clean estimate is meaningless and its
        # 1/sqrt(alpha_bar) factor would blow up the gradient.
        weight = alpha_bar.view(-1)
        if "action_is_pad" in batch:
            weight = weight * (~batch["action_is_pad"][:, cfg.n_obs_steps - 1 :].any(-1)).to(weight.dtype)
        scene = self.scene_physics(batch)
        positions = self.future_positions(clean, scene.ee_position, scene.joints)  # (B, T, 3)
        clearance = self.body_clearance(clean, positions, scene)
        reference = None
        if cfg.goal_loss_reference == "demo":
            with torch.no_grad():  # the demo chunk's own end point: what L_goal may keep for free
                reference = self.future_positions(trajectory, scene.ee_position, scene.joints)
        terms["loss_cont"], terms["loss_goal"], terms["loss_col"] = self.physics_terms(
            positions, scene, weight, clearance, reference
        )
        # sum(w * l) / sum(w) over this rank's rows -> its share of the global batch's ratio.
        goal_weight = weight * scene.goal_active.to(weight.dtype)
        cont_col, goal = _data_parallel_factors(torch.stack([weight.sum(), goal_weight.sum()]))
        terms["loss_cont"], terms["loss_col"] = terms["loss_cont"] * cont_col, terms["loss_col"] * cont_col
        terms["loss_goal"] = terms["loss_goal"] * goal
        return terms

    def training_noise(self, trajectory: Tensor) -> tuple[Tensor, Tensor]:
        """The noise eps (B, H, A) and diffusion steps k (B,) of a training batch, from torch's
        global RNG. Under data-parallel training (``torchrun ... lerobot-train``: a process group
        of W ranks, rank r holding rows [r*B, (r+1)*B) of the global batch) every rank takes rank
        0's RNG state (one broadcast: an in-training evaluation on rank 0 alone, or ranks seeded
        apart, would otherwise leave the streams apart), draws them for the whole global batch (W*B
        rows) and keeps its own rows: the ranks' noise differs (each drawing its own B rows from the
        same seed would repeat rank 0's noise on every rank), and a W-process run draws the noise
        of a 1-process run at the same global batch (tests/test_multiprocess_training)."""
        bsize = trajectory.shape[0]
        world, rank = _data_parallel()
        if world > 1:
            _take_rank0_rng(trajectory.device)
        rows = slice(rank * bsize, (rank + 1) * bsize)
        eps = torch.randn((world * bsize, *trajectory.shape[1:]), dtype=trajectory.dtype, device=trajectory.device)
        timesteps = torch.randint(0, self.config.num_train_timesteps, (world * bsize,), device=trajectory.device)
        return eps[rows], timesteps[rows].long()

    def loss_scales(self) -> tuple[float, float, float]:
        """Units of L_cont, L_goal, L_col (m): (sigma_s, d_max, sdf_point_radius) with
        ``physics_loss_units="normalized"`` (each term O(1) when the demos' kappa, the workspace
        distance and the obstacle radius are the scale), (1, 1, 1) with "metres" (eqs. 15-17 as
        printed). A missing sigma_s / d_max falls back to 1 m."""
        cfg = self.config
        if cfg.physics_loss_units == "metres":
            return 1.0, 1.0, 1.0
        return (cfg.sigma_s or 1.0), (cfg.d_max or 1.0), cfg.sdf_point_radius

    def physics_terms(
        self, positions: Tensor, scene: Scene, weight: Tensor | None, clearance: Tensor | None = None,
        reference: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """L_cont, L_goal, L_col (eqs. 15-17) of (B, T, 3) end-effector positions, in the units of
        :meth:`loss_scales`; L_goal at the grasp point toward the phase goal (``scene.goal``, rows
        with ``goal_active``), charged beyond the end distance of ``reference`` (B, T, 3), the demo
        chunk's positions (``goal_loss_reference="demo"``; None: eq. 16 as printed); L_col on
        ``clearance`` (B, T) (:meth:`body_clearance`; None: the scene's body with open fingers)."""
        smooth_unit, goal_unit, col_unit = self.loss_scales()
        grasp = positions + scene.grasp_offset
        loss_cont = physics.continuity_loss(positions / smooth_unit, weight=weight)  # eq. 15
        active = scene.goal_active.to(positions.dtype)
        goal_weight = active if weight is None else weight * active
        keep = None
        if reference is not None:
            keep = torch.linalg.vector_norm((reference + scene.grasp_offset)[..., -1, :] - scene.goal, dim=-1) / goal_unit
        loss_goal = physics.goal_loss(grasp / goal_unit, scene.goal / goal_unit, weight=goal_weight, reference=keep)  # eq. 16
        if clearance is None:
            clearance = scene.gripper_sdf(positions)
        loss_col = physics.collision_loss(clearance / col_unit, weight=weight)  # eq. 17
        return loss_cont, loss_goal, loss_col

    # ---- inference (Algorithm 1) -------------------------------------------------------------

    def conditional_sample(
        self,
        batch_size: int,
        global_cond: Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        guide: Scene | None = None,
    ) -> Tensor:
        """Reverse diffusion with the inference scheduler (DDIM, 10 steps by default): (B*, H, A).

        LeRobot's ``DiffusionModel.conditional_sample`` loop, repeated here because it always
        steps ``self.noise_scheduler`` (the DDPM training schedule) and has no hook on the
        predicted clean trajectory. With ``guide`` (a :class:`Scene` with one row per sample) and
        ``guidance_scale > 0``, every step but the last moves the predicted clean trajectory down the
        gradient of the collision and goal terms (``candidate_selection.guidance_cost``) before the scheduler step;
        the last step too with ``guidance_final_step``.
        """
        # Caller-supplied noise goes to the model's device and dtype; else it is drawn there.
        sample = None if noise is None else noise.to(device=self.action_scale.device, dtype=self.action_scale.dtype)
        if sample is None:
            sample = torch.randn(
                size=(batch_size, self.config.horizon, self.config.action_feature.shape[0]),
                dtype=self.action_scale.dtype,
                device=self.action_scale.device,
                generator=generator,
            )
        scheduler = self.inference_scheduler
        scheduler.set_timesteps(self.num_inference_steps)
        guided = guide is not None and self.config.guidance_scale > 0
        if guided:
            with torch.inference_mode(False):
                guide = guide.clone()  # tensors autograd may save (inference tensors cannot be)
        # Unguided last step: what is scored is the model's own x0 (``guidance_final_step``: the shifted one).
        last = len(scheduler.timesteps) - (0 if self.config.guidance_final_step else 1)
        for step, t in enumerate(scheduler.timesteps):
            timestep = torch.full(sample.shape[:1], t, dtype=torch.long, device=sample.device)
            model_output = self.unet(sample, timestep, global_cond=global_cond)
            if guided and step < last:
                model_output = candidate_selection.guided_output(self, model_output, sample, int(t), guide)
            sample = scheduler.step(model_output, t, sample, generator=generator).prev_sample
        return sample

    def sample_candidates(
        self, global_cond: Tensor, num_candidates: int, noise: Tensor | None = None, scene: Scene | None = None,
        goal_offsets: Tensor | None = None,
    ) -> Tensor:
        """N candidates per observation in ONE batched denoising pass: (B, C) -> (B, N, H, A).

        ``goal_offsets`` (B, N, 3), metres: candidate j is conditioned on the given goal moved by
        ``goal_offsets[:, j]`` (``resample_goal_offset``; a goal-given policy only)."""
        bsize = global_cond.shape[0]
        cond = global_cond.repeat_interleave(num_candidates, dim=0)
        if goal_offsets is not None:
            if not self.uses_goal:
                raise ValueError("goal_offsets need a goal input: this policy's conditioning holds no goal.")
            if tuple(goal_offsets.shape) != (bsize, num_candidates, 3):
                raise ValueError(f"goal_offsets must have shape {(bsize, num_candidates, 3)}, got {tuple(goal_offsets.shape)}")
            goal = self.conditioning_goal(cond) + goal_offsets.reshape(-1, 3).to(cond.dtype)
            cond = torch.cat([cond[:, :-3], self.normalize_positions(goal)], dim=-1)
        if noise is not None:
            noise = noise.reshape(bsize * num_candidates, *noise.shape[-2:])
        guide = scene.repeat_interleave(num_candidates) if scene is not None else None
        samples = self.conditional_sample(bsize * num_candidates, global_cond=cond, noise=noise, guide=guide)
        return samples.reshape(bsize, num_candidates, *samples.shape[1:])

    def generate_actions(self, batch: dict[str, Any], noise: Tensor | None = None) -> tuple[Tensor, dict]:
        """Sample, score (eq. 6) and select (eq. 11): returns (B, n_action_steps, A) and a report.

        With selection (``physics_selection_active``) :func:`candidate_selection.select_candidates`
        picks the executed chunk out of N; else the one candidate sampled is executed, guided
        (``guidance_scale > 0`` with a point cloud) like a selection's candidates.
        """
        cfg = self.config
        global_cond, valid = self._conditioning(batch)
        inputs: dict[str, Tensor] = {}
        if valid is not None:
            # (B,) per decision: any encoded cloud point masked / no finite point in an encoded cloud.
            inputs["non_finite_points"] = (~valid).flatten(1).any(dim=1)
            inputs["empty_cloud"] = (~valid.any(dim=-1)).any(dim=-1)
        if not cfg.physics_selection_active:
            # Guidance needs the scene, not the selection: a lone guided candidate (GUIDES_WITHOUT_SELECTION).
            scene = self.scene_physics(batch) if cfg.guidance_scale > 0 and cfg.use_pointcloud else None
            actions = self.sample_candidates(global_cond, 1, noise=noise, scene=scene)[:, 0]
            return self._executed_part(actions), inputs

        actions, report = candidate_selection.select_candidates(self, global_cond, self.scene_physics(batch), noise)
        report.update(inputs)
        return self._executed_part(actions), report

    def _executed_part(self, actions: Tensor) -> Tensor:
        start = self.config.n_obs_steps - 1
        return actions[:, start : start + self.config.n_action_steps]


def _data_parallel() -> tuple[int, int]:
    """(world size, rank) of the torch.distributed process group; (1, 0) without one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_world_size(), torch.distributed.get_rank()
    return 1, 0


def _take_rank0_rng(device: torch.device) -> None:
    """Set this rank's RNG of ``device`` (CPU or CUDA; others are left as seeded) to rank 0's."""
    if device.type == "cuda":
        state = torch.cuda.get_rng_state(device)
    elif device.type == "cpu":
        state = torch.get_rng_state()
    else:
        return
    carrier = state.to(device)  # NCCL moves device tensors only (gloo: CPU)
    torch.distributed.broadcast(carrier, src=0)
    if device.type == "cuda":
        torch.cuda.set_rng_state(carrier.cpu(), device)
    else:
        torch.set_rng_state(carrier.cpu())


def _data_parallel_factors(local_sums: Tensor) -> Tensor:
    """Factors that turn each rank's weighted batch mean sum_r(w l) / sum_r(w) into its share of
    the global one: with f_r = W * sum_r(w) / sum_all(w), the mean over the W ranks of f_r * L_r
    (what data-parallel training optimises: DDP averages the ranks' gradients, LeRobot the logged
    losses) is sum_all(w l) / sum_all(w), the 1-process loss at the same global batch. Ones
    outside a process group (no collective). ``local_sums`` (n,): this rank's weight sums (one
    per weighted term); every rank must call this (it is an all-reduce), as every rank computes
    the loss."""
    world, _ = _data_parallel()
    if world == 1:
        return torch.ones_like(local_sums)
    local = local_sums.detach().clone()
    total = local.clone()
    torch.distributed.all_reduce(total)
    return world * local / total.clamp_min(1e-12)


def _check_servo_state_layout(config: GeodiffConfig, dataset_meta: Any | None, kinematics: Any) -> None:
    """``joint_path="servo"`` reads the observed joints at ``observation.state[3:3 + A]``: when the
    dataset names its state entries (Adroit datasets do), they must be the palm xyz, then the
    actuated joints of ``kinematics_task`` in actuator order (``data.adroit_dataset.state_names``)."""
    if config.joint_path != "servo" or kinematics is None:
        return
    features = getattr(dataset_meta, "features", None) or {}
    names = (features.get(OBS_STATE) or {}).get("names")
    if not isinstance(names, (list, tuple)):
        return
    model = kinematics.model
    joints = [model.joint(int(model.actuator_trnid[i, 0])).name for i in range(kinematics.action_dim)]
    expected = ["palm_x", "palm_y", "palm_z", *joints]
    if list(names) != expected:
        raise ValueError(
            f"joint_path='servo' reads observation.state as the palm xyz then the {config.kinematics_task} hand's "
            f"{len(joints)} actuated joints ({expected[:5]}...), but the dataset's state is named {list(names)[:5]}... "
            f"({len(names)} entries)."
        )


def _task_texts(batch: dict[str, Any], batch_size: int) -> list[str]:
    """The task strings of a batch; a missing label embeds as "" (logged once)."""
    task = batch.get("task")
    if task is None:
        if not getattr(_task_texts, "_warned", False):
            logger.warning("GeoDiff: no 'task' in the batch; the task label l embeds as an empty string.")
            _task_texts._warned = True
        return [""] * batch_size
    if isinstance(task, str):
        return [task] * batch_size
    task = list(task)
    if len(task) == 1 and batch_size > 1:
        return task * batch_size
    if len(task) != batch_size:
        raise ValueError(f"'task' has {len(task)} entries for a batch of {batch_size}.")
    return task


# ---------------------------------------------------------------------------------------------
# Policy
# ---------------------------------------------------------------------------------------------


class GeodiffPolicy(DiffusionPolicy):
    """GeoDiff (Algorithm 1 at inference, Algorithm 2 in training) as a LeRobot policy.

    Inherits ``DiffusionPolicy``'s action queue, ``select_action`` and ``get_optim_params`` (every
    parameter lives in ``self.diffusion``); adds queues for the cloud and geometric features.
    After each decision ``self.last_selection`` holds the candidates, their scores and the choice.

    Inputs are checked where they enter (``input_checks.check_policy_observation``): a wrong shape,
    a missing feature or a non-finite ``observation.state`` raises ``GeodiffInputError`` naming the
    feature; non-finite cloud points are masked (``PointCloudEncoder``). ``selection_stats`` counts
    decisions, "resampled", "fallback" (every candidate collided), "non_finite_points" (decisions
    whose encoded cloud had a masked point) and "empty_cloud" (decisions with no finite point in an
    encoded cloud). An action leaving the policy is finite or ``NonFiniteActionError`` is raised.
    """

    config_class = GeodiffConfig
    name = "geodiff"

    def __init__(
        self,
        config: GeodiffConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        dataset_meta: Any | None = None,
        **kwargs,
    ):
        # Not DiffusionPolicy.__init__: it builds a DiffusionModel (a second U-Net, and other init RNG draws).
        PreTrainedPolicy.__init__(self, config)
        # GeoDiff's dataset reads: single-column queries and the frame cache (lerobot_geodiff.patches).
        patch_dataset_reads()
        detect_depth_inputs(config, dataset_meta)
        config.validate_features()
        resolve_depth_inputs(config, dataset_meta)
        resolve_physics_constants(config, dataset_meta)
        if config.train_tasks is None and getattr(dataset_meta, "tasks", None) is not None:
            config.train_tasks = sorted(str(t) for t in dataset_meta.tasks.index)
        self.config = config
        self._queues = None
        self.diffusion = GeodiffModel(config)
        self.diffusion.set_normalization_from_stats(dataset_stats)
        _check_servo_state_layout(config, dataset_meta, self.diffusion.joint_kinematics)
        self._last_report: dict[str, Tensor] | None = None  # the device report, until last_selection reads it
        self._last_selection: dict[str, Tensor] = {}
        self._selection_stats: Counter = Counter()
        self._pending_counts: dict[str, Tensor] = {}
        self._task: list[str] | None = None
        self._warned_tasks: set[str] = set()
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: GeodiffConfig | None = None, **kwargs):
        """LeRobot's loading, plus: a named error for a missing local path or unreadable
        config.json; refusal of a config whose horizon differs from the one the weights were
        trained with, or whose clustering differs from the checkpoint's preprocessor; refusal of
        ``joint_path="servo"`` for a checkpoint without the state stats."""
        from lerobot_geodiff.checkpoint import check_pretrained_config, saved_geometry_step_config
        from lerobot_geodiff.processor_geodiff import check_geometry_step_matches

        if config is None:
            check_pretrained_config(pretrained_name_or_path)
        policy = super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        trained = int(policy.diffusion.trained_horizon)
        if trained != policy.config.horizon:
            raise ValueError(
                f"{pretrained_name_or_path}: config horizon={policy.config.horizon} but the weights were trained "
                f"with horizon={trained}; the U-Net would load and predict other actions. Restore "
                f"horizon={trained} (--policy.horizon={trained}); n_action_steps and num_inference_steps are "
                "the inference-time settings."
            )
        if policy.config.joint_path == "servo" and not policy.diffusion._state_stats_set:
            raise ValueError(
                f"{pretrained_name_or_path}: joint_path='servo' rolls the servo model out from the observed joints, "
                "which needs the observation.state stats saved with the weights (diffusion.state_offset / "
                "state_scale); this checkpoint has none (saved before issue 44, or built without dataset stats). "
                "Use joint_path='commanded' (--policy.joint_path=commanded) or retrain."
            )
        if policy.config.needs_geometry:
            step_config = saved_geometry_step_config(pretrained_name_or_path)
            if step_config is not None:
                check_geometry_step_matches(step_config, policy.config, str(pretrained_name_or_path))
        return policy

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's non-strict load, refusing missing or unexpected weights: a config.json
        edited so the architecture changed (e.g. use_task_label) would otherwise run with
        randomly initialised modules. ``trained_horizon`` and the joint models' ``state_offset`` /
        ``state_scale`` may be missing (older checkpoints)."""
        from safetensors.torch import load_model

        from lerobot.utils.device_utils import resolve_safetensors_device

        mismatch = f"{model_file} does not match the policy built from its config.json (edited config?)"
        try:
            missing, unexpected = load_model(
                model, model_file, strict=False, device=resolve_safetensors_device(map_location)
            )
        except RuntimeError as err:  # torch's "size mismatch for <key>" list
            raise ValueError(f"{mismatch}: {err}") from err
        # Optional: trained_horizon, and the state buffers of joint-action models (issue 44), which
        # then stay unset (joint_path="servo" refuses, GeodiffModel.observed_joints).
        optional = ("diffusion.trained_horizon", "diffusion.state_offset", "diffusion.state_scale")
        missing = [k for k in missing if k not in optional]
        if missing or unexpected:
            raise ValueError(f"{mismatch}: missing weights {missing[:8]}, unexpected weights {unexpected[:8]}.")
        return model

    def reset(self):
        super().reset()
        if self.config.use_pointcloud:
            for key in (self.config.pointcloud_key, self.config.geometry_key, OBS_POINTCLOUD_ROBOT_MASK):
                self._queues[key] = deque(maxlen=self.config.n_obs_steps)
        if self.config.goal_feature is not None:
            self._queues[self.config.goal_key] = deque(maxlen=self.config.n_obs_steps)
        self._task = None

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        # LeRobot's queue stacking, repeated: it keeps only tensor keys of the batch, and GeoDiff
        # needs the task text (not queueable) and its report beside the actions.
        queues_populated = any(len(q) > 0 for q in self._queues.values())
        if queues_populated:
            stacked = {k: torch.stack(list(self._queues[k]), dim=1) for k in self._queues if k != ACTION and self._queues[k]}
        else:
            check_policy_observation(batch, self.config, stacked=True)
            stacked = dict(batch)
        if "task" in batch:
            stacked["task"] = batch["task"]
        elif self._task is not None:
            stacked["task"] = self._task
        actions, report = self.diffusion.generate_actions(stacked, noise=noise)
        if report:
            self._last_report = report
            self._count_decision(report)
        check_finite_actions(actions, "predict_action_chunk")
        return actions

    def _count_decision(self, report: dict[str, Tensor]) -> None:
        """Add a decision's counts to ``selection_stats``, on the report's device (no host read)."""
        counts = {key: report[key].sum() for key in ("non_finite_points", "empty_cloud") if key in report}
        if "chosen" in report:
            counts.update(decisions=report["chosen"].new_tensor(report["chosen"].numel()),
                          resampled=(report["resamples"] > 0).sum(), fallback=report["fallback"].sum())
        for key, value in counts.items():
            pending = self._pending_counts.get(key)
            self._pending_counts[key] = value if pending is None else pending + value

    @property
    def selection_stats(self) -> Counter:
        """Counts over every decision since the policy was built: "decisions", "resampled",
        "fallback", "non_finite_points", "empty_cloud" (read from the device when read)."""
        for key, value in self._pending_counts.items():
            self._selection_stats[key] += int(value)
        self._pending_counts = {}
        return self._selection_stats

    @property
    def last_selection(self) -> dict[str, Tensor]:
        """The last decision's report (candidates, positions, scores, collision flags, the chosen
        index), copied to the CPU when first read after the decision."""
        if self._last_report is not None:
            self._last_selection = {k: v.detach().cpu() for k, v in self._last_report.items()}
            self._last_report = None
        return self._last_selection

    @last_selection.setter
    def last_selection(self, value: dict[str, Tensor]) -> None:
        self._last_selection, self._last_report = dict(value), None

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], noise: Tensor | None = None) -> Tensor:
        """One action (B, A) per env step; the observation is checked before it is queued."""
        bsize = check_policy_observation(batch, self.config, stacked=False)
        history = self._queues[OBS_STATE]
        if history and history[-1].shape[0] != bsize:
            raise GeodiffInputError(
                f"`{OBS_STATE}` has batch size {bsize} but the policy's observation history has "
                f"{history[-1].shape[0]}: call policy.reset() when the number of envs changes."
            )
        if "task" in batch:
            self._task = batch["task"]
            self._warn_unseen_tasks(batch["task"])
        # The action comes out of a chunk predict_action_chunk checked (no per-step host read).
        return super().select_action(batch, noise=noise)

    def _warn_unseen_tasks(self, task: Any) -> None:
        """Warn once per task text the training dataset did not contain (config.train_tasks)."""
        if not self.config.train_tasks:
            return
        texts = [task] if isinstance(task, str) else [str(t) for t in task]
        for text in texts:
            if text not in self.config.train_tasks and text not in self._warned_tasks:
                self._warned_tasks.add(text)
                logger.warning(
                    "GeoDiff: task %r is not among the %d task(s) this checkpoint was trained on (%s); the "
                    "task embedding and the learned behaviour may not transfer.",
                    text, len(self.config.train_tasks), "; ".join(self.config.train_tasks[:4]),
                )

    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """Training loss (eq. 12) and its terms for lerobot-train's logger (and its tracker)."""
        return self.diffusion.compute_loss(batch)
