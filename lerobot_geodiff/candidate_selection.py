"""Physics-aware best-of-N selection (paper Sec. III-B, eqs. 6-11, Algorithm 1) and the
sampling-time guidance, around a :class:`~lerobot_geodiff.modeling_geodiff.GeodiffModel`.

The model samples; this module decides what it executes:

- :class:`Scene`: the current scene in metres (target, end-effector, obstacle SDF, phase goal);
- :func:`score_candidates`: J = alpha*S + beta*G, or 0 on collision (eq. 6), for N candidates;
- :func:`select_candidates`: N candidates in one batched pass, scored, the rows whose N all collide
  re-sampled (``resample_goal_offset``: conditioned on goals moved along :func:`goal_ring`), the
  best executed (eq. 11);
- :func:`guidance_cost` / :func:`guided_output`: the collision and goal gradient on the predicted
  clean trajectory at a DDIM step (``GeodiffConfig.guidance_scale``).

Every function takes the model as its first argument: positions (eq. 3), clearance (eq. 10) and
the loss units are the model's, shared with the physics loss (eqs. 15-17). Joint actions are
scored on the commanded path or, with ``joint_path="servo"``, on the servo path from
``Scene.joints`` (``GeodiffModel.future_positions``).

Shapes: B observations, N candidates, H horizon, A action dim, T future steps, P points.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lerobot_geodiff import geometry, gripper_model, physics

# The model argument: a ``modeling_geodiff.GeodiffModel`` (not imported: that module imports this one).
GeodiffModel = nn.Module


@dataclass
class Scene:
    """Per-observation physics inputs in metres: target (B, 3), target_valid (B,), ee_position (B, 3),
    cloud points (B, P, 3), their obstacle mask (B, P) (``geometry.obstacle_mask``), the SDF
    point radius, the grasp offset (3,) from the end-effector to the grasp point, the phase goal
    (B, 3) and whether it is on (B,) (``geometry.phase_goal``), the collision body
    ("sawyer_gripper", "grasp_points" or "fk_sites", :meth:`GeodiffModel.body_clearance`) and the
    observed joints (B, A), raw, that the servo path of joint actions starts from
    (``joint_path="servo"``; None otherwise)."""

    target: Tensor
    target_valid: Tensor
    ee_position: Tensor
    points: Tensor
    obstacle_mask: Tensor
    sdf_radius: float
    grasp_offset: Tensor
    goal: Tensor | None = None
    goal_active: Tensor | None = None
    collision_body: str = "sawyer_gripper"
    joints: Tensor | None = None

    def __post_init__(self):
        if self.goal is None:
            self.goal = self.target
        if self.goal_active is None:
            self.goal_active = self.target_valid > 0.5
        self.sdf = geometry.PointCloudSDF(self.points, radius=self.sdf_radius, mask=self.obstacle_mask)

    def gripper_sdf(self, positions: Tensor, openings: Tensor | None = None) -> Tensor:
        """(B, ..., T, 3) end-effector positions [, (B, ..., T) finger openings, None: open] ->
        (B, ..., T) signed clearance of the collision body: the Sawyer gripper's boxes
        (``gripper_model.gripper_boxes``) or, for "grasp_points" / "fk_sites" (a point body), the
        smaller distance of the hand and of the grasp point."""
        if self.collision_body == "sawyer_gripper":
            return self.sdf.box_distance(*gripper_model.gripper_boxes(positions, openings))
        return torch.minimum(self.sdf(positions), self.sdf(positions + self.grasp_offset))

    def _select(self, index: Tensor) -> Scene:
        return Scene(
            self.target[index], self.target_valid[index], self.ee_position[index],
            self.points[index], self.obstacle_mask[index], self.sdf_radius, self.grasp_offset,
            self.goal[index], self.goal_active[index], self.collision_body,
            None if self.joints is None else self.joints[index],
        )

    def rows(self, rows: Tensor) -> Scene:
        return self._select(rows)

    def clone(self) -> Scene:
        return Scene(
            self.target.clone(), self.target_valid.clone(), self.ee_position.clone(), self.points.clone(),
            self.obstacle_mask.clone(), self.sdf_radius, self.grasp_offset.clone(), self.goal.clone(),
            self.goal_active.clone(), self.collision_body, None if self.joints is None else self.joints.clone(),
        )

    def repeat_interleave(self, repeats: int) -> Scene:
        """Each row ``repeats`` times in a row (the layout of :meth:`GeodiffModel.sample_candidates`)."""
        return self._select(torch.arange(self.target.shape[0], device=self.target.device).repeat_interleave(repeats))


# ---- selection (eqs. 6-11) ---------------------------------------------------------------------


def select_candidates(
    model: GeodiffModel, global_cond: Tensor, scene: Scene, noise: Tensor | None = None
) -> tuple[Tensor, dict[str, Tensor]]:
    """Sample N = ``num_candidates`` per observation, score (eq. 6) and select (eq. 11):
    (B, C) conditioning -> the executed (B, H, A) chunk and a report of (B, N) / (B,) tensors.

    Every collision-free candidate outranks every colliding one (``physics.select_best``); rows
    whose N candidates all collide are re-sampled up to ``max_resamples`` times (one host read per
    round: whether any row needs it), then the candidate with the largest clearance is executed
    (counted as a fallback). With ``resample_goal_offset`` round k conditions its candidates on
    the goal moved k * offset along :func:`goal_ring`.
    """
    cfg = model.config
    n = cfg.num_candidates
    bsize = global_cond.shape[0]
    candidates = model.sample_candidates(global_cond, n, noise=noise, scene=scene)  # (B, N, H, A)
    report = score_candidates(model, candidates, scene)
    resamples = torch.zeros(bsize, dtype=torch.long, device=global_cond.device)
    for round_index in range(cfg.max_resamples):
        all_invalid = report["collides"].all(dim=1)  # (B,)
        if not all_invalid.any():
            break
        rows = all_invalid.nonzero().squeeze(1)
        row_scene = scene.rows(rows)
        offsets = None
        if cfg.resample_goal_offset > 0:
            radius = cfg.resample_goal_offset * (round_index + 1)
            grasp = row_scene.ee_position + row_scene.grasp_offset
            offsets = goal_ring(model.conditioning_goal(global_cond[rows]), grasp, n, radius)
        fresh = model.sample_candidates(global_cond[rows], n, scene=row_scene, goal_offsets=offsets)
        fresh_report = score_candidates(model, fresh, row_scene)
        candidates[rows] = fresh
        for key, value in fresh_report.items():
            report[key][rows] = value
        resamples[rows] += 1

    chosen, all_invalid = physics.select_best(report["score"], report["collides"], report["min_clearance"])
    actions = candidates[torch.arange(bsize, device=candidates.device), chosen]
    report.update(chosen=chosen, resamples=resamples, fallback=all_invalid, candidates=candidates)
    return actions, report


def goal_ring(goal: Tensor, grasp_point: Tensor, num: int, radius: float) -> Tensor:
    """(B, 3) goal, (B, 3) grasp point -> (B, num, 3) offsets of length ``radius`` (m), evenly spread
    on the circle perpendicular to u = goal - grasp point: offset j = radius * (cos(2 pi j / num) e1 +
    sin(2 pi j / num) e2), e1 = z x u normalized (horizontal, sideways; x where u is vertical),
    e2 = u x e1 normalized (its z component >= 0: up where u is horizontal)."""
    u = goal - grasp_point
    up = torch.zeros_like(u)
    up[:, 2] = 1.0
    e1 = torch.linalg.cross(up, u)
    vertical = e1.norm(dim=-1, keepdim=True) < 1e-9 * u.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    e1 = torch.where(vertical, torch.tensor([1.0, 0.0, 0.0], dtype=u.dtype, device=u.device), e1)
    e1 = e1 / e1.norm(dim=-1, keepdim=True)
    e2 = torch.linalg.cross(u, e1)
    e2 = torch.where(e2.norm(dim=-1, keepdim=True) > 0, e2, up)
    e2 = e2 / e2.norm(dim=-1, keepdim=True)
    angle = torch.arange(num, dtype=u.dtype, device=u.device) * (2 * torch.pi / num)
    return radius * (angle.cos()[None, :, None] * e1[:, None] + angle.sin()[None, :, None] * e2[:, None])


def score_candidates(model: GeodiffModel, candidates: Tensor, scene: Scene) -> dict[str, Tensor]:
    """Eq. 6 for (B, N, H, A) candidates -> dict of (B, N) tensors (+ positions (B, N, T, 3)).

    S on the end-effector path, G at the grasp point toward the phase goal (rows with
    ``scene.goal_active``; G counts 0 elsewhere), C on :meth:`GeodiffModel.body_clearance` at
    every step."""
    cfg = model.config
    positions = model.future_positions(candidates, scene.ee_position, scene.joints)  # (B, N, T, 3)
    grasp = positions + scene.grasp_offset
    clearance = model.body_clearance(candidates, positions, scene)
    result = physics.trajectory_score(
        grasp,
        scene.goal.unsqueeze(1),
        clearance,
        alpha=cfg.alpha,
        beta=cfg.beta * scene.goal_active.to(positions.dtype).unsqueeze(1),
        sigma_s=cfg.sigma_s,
        d_max=cfg.d_max,
        margin=cfg.collision_margin,
    )
    return {
        "score": result.score,
        "smoothness": result.smoothness,
        "goal": result.goal,
        "collides": result.collides,
        "min_clearance": result.min_clearance,
        "positions": positions,
    }


# ---- guidance ----------------------------------------------------------------------------------


def guidance_cost(model: GeodiffModel, clean: Tensor, scene: Scene) -> Tensor:
    """Per-sample cost the guidance descends, (B, H, A) normalized actions -> (B,):
    lambda_c * sum_t min(0, (D - margin)/r)^2 (eq. 17 with the eq. 10 margin, D of
    :meth:`GeodiffModel.body_clearance`) + lambda_g * (||grasp_T - goal|| / D_max)^2 (eq. 16
    toward the phase goal, ``scene.goal_active`` rows)."""
    cfg = model.config
    _, goal_unit, col_unit = model.loss_scales()
    positions = model.future_positions(clean, scene.ee_position, scene.joints)  # (B, T, 3)
    clearance = model.body_clearance(clean, positions, scene)
    penetration = torch.clamp(clearance - cfg.collision_margin, max=0.0) / col_unit
    cost = cfg.lambda_collision * (penetration**2).sum(dim=-1)
    end_error = (positions[:, -1] + scene.grasp_offset - scene.goal) / goal_unit
    goal = (end_error**2).sum(dim=-1) * scene.goal_active.to(cost.dtype)
    return cost + cfg.lambda_goal * goal


def guided_output(model: GeodiffModel, model_output: Tensor, sample: Tensor, t: int, scene: Scene) -> Tensor:
    """Shift the predicted clean trajectory x0 (B, H, A) by -s * grad(cost)(x0) / max(1, peak),
    s = ``guidance_scale``, peak = the sample's largest |gradient| entry: proportional to the
    gradient while it is below 1 (a small cost moves x0 little, zero cost not at all), capped at
    s normalized units per entry above; then return the model output (epsilon or x0) that
    predicts the shifted x0 from the same x_t."""
    cfg = model.config
    alpha_bar = model.alphas_cumprod[t].to(sample.dtype)
    if cfg.prediction_type == "epsilon":
        clean = (sample - (1 - alpha_bar).sqrt() * model_output) / alpha_bar.sqrt()
    else:
        clean = model_output
    # lerobot-eval samples under torch.inference_mode, where enable_grad alone records nothing.
    with torch.inference_mode(False), torch.enable_grad():
        clean = clean.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(guidance_cost(model, clean, scene).sum(), clean)
    # Proportional below a unit peak gradient, capped at guidance_scale per entry above it (the
    # collision term's gradient is ~1e3x the goal term's; the cap keeps a deep penetration from
    # throwing x0 out of the data).
    peak = grad.abs().amax(dim=(-2, -1), keepdim=True)
    shifted = clean.detach() - cfg.guidance_scale * grad / peak.clamp_min(1.0)
    if cfg.prediction_type == "epsilon":
        return (sample - alpha_bar.sqrt() * shifted) / (1 - alpha_bar).sqrt()
    return shifted
