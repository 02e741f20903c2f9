"""Analytic tests of the physics-aware scoring (eqs. 6-11), losses (eqs. 15-17) and action integration."""

import numpy as np
import pytest
import torch

from lerobot_geodiff.geometry import PointCloudSDF
from lerobot_geodiff.physics import (
    SIGMA_S_FLOOR,
    absolute_actions_to_positions,
    actions_to_positions,
    collision_loss,
    collision_mask,
    continuity_loss,
    delta_actions_to_positions,
    goal_loss,
    goal_score,
    kappa,
    physics_stats_from_dataset,
    select_best,
    sigma_s_from_episodes,
    smoothness_score,
    trajectory_score,
    window_kappas,
)

DT = torch.float64


def straight_line(num_steps=16, start=(0.0, 0.6, 0.2), velocity=(0.01, -0.005, 0.002)):
    t = torch.arange(num_steps, dtype=DT).unsqueeze(-1)
    return torch.tensor(start, dtype=DT) + t * torch.tensor(velocity, dtype=DT)


def zig_zag(num_steps=10, step=0.01):
    """x advances by `step`, y alternates 0, step, 0, step...: every second difference is (0, +-2 step, 0)."""
    t = torch.arange(num_steps, dtype=DT)
    return torch.stack([t * step, (t % 2) * step, torch.zeros_like(t)], dim=-1)


# ---------------------------------------------------------------- eq. 7, 8, 9, 10


def test_kappa_straight_line_is_zero():
    assert kappa(straight_line()).item() == pytest.approx(0.0, abs=1e-15)


def test_kappa_zig_zag_hand_value_and_batching():
    # ||(0, +-2*0.01, 0)|| = 0.02 at every interior step.
    assert kappa(zig_zag()).item() == pytest.approx(0.02, abs=1e-12)
    batch = torch.stack([straight_line(10), zig_zag(10)]).reshape(2, 1, 10, 3)
    np.testing.assert_allclose(kappa(batch).numpy(), [[0.0], [0.02]], atol=1e-12)


def test_kappa_needs_three_steps():
    with pytest.raises(ValueError, match="T >= 3"):
        kappa(torch.zeros(4, 2, 3))
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 3\)"):
        kappa(torch.zeros(5, 2))


def test_smoothness_score_equation_8():
    """S = max(0, 1 - kappa / (2 sigma_s)): a chunk as rough as the median expert (kappa = sigma_s)
    scores 0.5 (eq. 8 as printed: 0), twice as rough 0."""
    path = zig_zag()  # kappa = 0.02
    assert smoothness_score(path, sigma_s=0.02).item() == pytest.approx(0.5)
    assert smoothness_score(path, sigma_s=0.04).item() == pytest.approx(0.75)
    assert smoothness_score(path, sigma_s=0.01).item() == pytest.approx(0.0, abs=1e-12)
    assert smoothness_score(path, sigma_s=0.005).item() == 0.0  # clipped at 0, not -1
    assert smoothness_score(straight_line(), sigma_s=0.01).item() == pytest.approx(1.0)
    with pytest.raises(ValueError):
        smoothness_score(path, sigma_s=0.0)


def test_goal_score_equation_9_is_clipped_to_unit_interval():
    path = straight_line(5, start=(0, 0, 0), velocity=(0.1, 0, 0))  # ends at (0.4, 0, 0)
    end = path[-1]
    assert goal_score(path, end, d_max=1.0).item() == pytest.approx(1.0)
    assert goal_score(path, end + torch.tensor([0, 0.5, 0], dtype=DT), d_max=1.0).item() == pytest.approx(0.5)
    # 2 m from the target with D_max = 1 m: eq. 9 as printed gives -1; clipped to 0 so that a
    # collision-free J never drops below the J = 0 of a colliding candidate.
    assert goal_score(path, end + torch.tensor([0, 0, 2.0], dtype=DT), d_max=1.0).item() == 0.0


def test_collision_mask_is_strict_below_margin():
    sdf_values = torch.tensor([[0.05, 0.02, 0.05], [0.05, 0.0199, 0.05], [1.0, 1.0, -0.1]])
    assert collision_mask(sdf_values, margin=0.02).tolist() == [False, True, True]


# ---------------------------------------------------------------- eq. 6, 11 with a real SDF


def sphere_surface(radius, num_points=2000, center=(0.0, 0.0, 0.0)):
    """Fibonacci lattice on a sphere: near-uniform spacing (~4 mm for R = 5 cm, 2000 points)."""
    i = np.arange(num_points) + 0.5
    polar = np.arccos(1 - 2 * i / num_points)
    azimuth = np.pi * (1 + 5**0.5) * i
    unit = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], -1)
    return torch.tensor(np.asarray(center) + radius * unit, dtype=DT)


def test_sphere_cloud_sdf_matches_solid_ball_and_flags_crossing():
    # Surface samples at R = 5 cm, each a ball of r = 1 cm: the field is the solid ball of radius
    # R + r = 6 cm everywhere outside it and within r of its surface (inside the sample shell,
    # deeper than r, a surface-only cloud cannot know it is inside: see the next test).
    surface_radius, point_radius = 0.05, 0.01
    ball_radius = surface_radius + point_radius
    sdf = PointCloudSDF(sphere_surface(surface_radius), radius=point_radius)
    rng = np.random.default_rng(0)
    directions = rng.standard_normal((200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    inside = rng.uniform(surface_radius, ball_radius, size=100)  # up to 1 cm deep
    outside = rng.uniform(ball_radius, 0.2, size=100)
    distances_from_center = np.concatenate([inside, outside])
    queries = torch.tensor(directions * distances_from_center[:, None], dtype=DT)
    true_sdf = torch.tensor(distances_from_center - ball_radius, dtype=DT)
    error = (sdf(queries) - true_sdf).abs().max().item()
    assert error < 0.005

    # A straight 1 cm-step path through the centre is flagged; one passing 15 cm away is not.
    through = straight_line(21, start=(-0.1, 0.0, 0.0), velocity=(0.01, 0.0, 0.0))
    clear = straight_line(21, start=(-0.1, 0.15, 0.0), velocity=(0.01, 0.0, 0.0))
    sdf_values = sdf(torch.stack([through, clear]))
    assert collision_mask(sdf_values, margin=0.01).tolist() == [True, False]


def test_surface_cloud_interior_reads_positive_beyond_the_shell():
    # Documented limitation: at the centre the nearest surface sample is R away.
    sdf = PointCloudSDF(sphere_surface(0.05), radius=0.01)
    assert sdf(torch.zeros(3, dtype=DT)).item() == pytest.approx(0.04, abs=1e-3)


def test_trajectory_score_zero_exactly_when_colliding_and_argmax():
    target = torch.tensor([0.2, 0.0, 0.0], dtype=DT)
    sdf = PointCloudSDF(torch.tensor([[0.1, 0.0, 0.0]], dtype=DT), radius=0.02)
    straight_to_target = straight_line(11, start=(0.0, 0.0, 0.0), velocity=(0.02, 0.0, 0.0))  # through obstacle
    detour = straight_to_target + torch.tensor([0.0, 0.1, 0.0], dtype=DT)  # clear, ends 10 cm off
    wiggly_detour = detour + torch.cat([zig_zag(11)[:, 1:2] * 0, zig_zag(11)[:, 1:2], torch.zeros(11, 1, dtype=DT)], -1)
    candidates = torch.stack([straight_to_target, wiggly_detour, detour])  # (N=3, T, 3)
    result = trajectory_score(candidates, target, sdf, alpha=1.0, beta=2.0, sigma_s=0.04, d_max=1.0, margin=0.005)
    assert result.collides.tolist() == [True, False, False]
    assert result.score[0].item() == 0.0
    expected = 1.0 * result.smoothness + 2.0 * result.goal
    torch.testing.assert_close(result.score[1:], expected[1:])
    assert result.goal[2].item() == pytest.approx(1 - 0.1 / 1.0)
    assert result.smoothness[1].item() == pytest.approx(1 - 0.02 / (2 * 0.04))  # eq. 8 at 2 sigma_s
    chosen, all_collide = select_best(result.score, result.collides, result.min_clearance)
    assert chosen.item() == 2 and not all_collide.item()


def _select(scores, collides, clearance=None):
    chosen, all_collide = select_best(
        torch.tensor(scores, dtype=DT), torch.tensor(collides),
        None if clearance is None else torch.tensor(clearance, dtype=DT),
    )
    return chosen.tolist(), all_collide.tolist()


def test_select_best_never_executes_a_colliding_candidate_while_a_valid_one_exists():
    # Ties at 0: the colliding first candidate (J = 0 by eq. 6) ties with a valid J = 0 (S = G = 0).
    assert _select([[0.0, 0.0, 0.0]], [[True, False, True]]) == ([1], [False])
    # A negative J (an unclipped G < 0) of the only valid candidate still beats colliding ones.
    assert _select([[0.0, -0.3, 0.0]], [[True, False, True]]) == ([1], [False])
    # A colliding candidate with a (wrongly) high score never wins.
    assert _select([[0.9, 0.2, 0.1]], [[True, False, False]]) == ([1], [False])
    # All valid: plain argmax, first on exact ties.
    assert _select([[0.2, 0.7, 0.7]], [[False, False, False]]) == ([1], [False])
    # All colliding: flagged, and the largest clearance is returned (first without clearances).
    assert _select([[0.0, 0.0, 0.0]], [[True, True, True]], [[-0.02, 0.001, -0.01]]) == ([1], [True])
    assert _select([[0.0, 0.0]], [[True, True]]) == ([0], [True])
    # Batched (B=2): rows are independent.
    assert _select([[0.5, 0.0], [0.0, 0.4]], [[False, True], [True, False]]) == ([0, 1], [False, False])
    with pytest.raises(ValueError, match="same shape"):
        _select([[0.5, 0.0]], [[False]])


# ---------------------------------------------------------------- eq. 15, 16, 17 gradients


def test_collision_loss_pushes_penetrating_point_outward():
    sdf = PointCloudSDF(torch.zeros(1, 3, dtype=DT), radius=0.05)
    point = torch.tensor([[0.03, 0.0, 0.0]], dtype=DT, requires_grad=True)  # 2 cm deep
    loss = collision_loss(sdf(point).unsqueeze(0))  # (B=1, T=1)
    loss.backward()
    assert loss.item() == pytest.approx(0.02**2 / 1)
    step = -point.grad[0]
    assert torch.isfinite(point.grad).all() and step[0] > 0 and step[1:].abs().max() < 1e-12
    # Outside points are not penalised.
    outside = torch.tensor([[0.08, 0.0, 0.0]], dtype=DT, requires_grad=True)
    collision_loss(sdf(outside).unsqueeze(0)).backward()
    assert outside.grad.abs().max().item() == 0.0


def test_goal_loss_pulls_end_point_toward_target():
    positions = straight_line(5).clone().requires_grad_(True)
    target = torch.tensor([0.3, 0.3, 0.0], dtype=DT)
    loss = goal_loss(positions.unsqueeze(0), target.unsqueeze(0))
    loss.backward()
    torch.testing.assert_close(loss, ((positions[-1] - target) ** 2).sum())
    step = -positions.grad[-1]
    direction = target - positions[-1].detach()
    assert torch.isfinite(positions.grad).all()
    torch.testing.assert_close(step / step.norm(), direction / direction.norm())
    assert positions.grad[:-1].abs().max().item() == 0.0


def test_goal_loss_with_a_reference_charges_only_the_shortfall():
    """max(0, ||p_T - g|| - r)^2: 0 at or inside the reference distance, (excess)^2 beyond it,
    and its gradient points the end point at the goal."""
    positions = straight_line(5).clone()
    target = positions[-1] + torch.tensor([0.3, 0.4, 0.0], dtype=DT)  # 0.5 from the end point
    batch = torch.stack([positions, positions]).requires_grad_(True)
    loss = goal_loss(batch, torch.stack([target, target]), reference=torch.tensor([0.5, 0.2], dtype=DT))
    torch.testing.assert_close(loss, torch.tensor(0.3**2 / 2, dtype=DT))
    loss.backward()
    assert batch.grad[0].abs().max().item() == 0.0  # ends as close as its reference: free
    step = -batch.grad[1, -1]
    direction = target - positions[-1]
    torch.testing.assert_close(step / step.norm(), direction / direction.norm())
    with pytest.raises(ValueError, match="reference must have shape"):
        goal_loss(batch, torch.stack([target, target]), reference=torch.zeros(3, dtype=DT))


def test_continuity_loss_straightens_a_kink():
    positions = straight_line(5, start=(0, 0, 0), velocity=(0.01, 0, 0)).clone()
    positions[2, 1] = 0.01  # one kinked point
    positions.requires_grad_(True)
    loss = continuity_loss(positions.unsqueeze(0))
    loss.backward()
    assert torch.isfinite(positions.grad).all() and loss.item() > 0
    assert -positions.grad[2, 1] < 0  # descent moves the kinked point back toward y = 0
    before = loss.item()
    with torch.no_grad():
        positions -= 0.1 * positions.grad / positions.grad.norm() * 0.01
    assert continuity_loss(positions.unsqueeze(0)).item() < before


def test_loss_weights_exclude_invalid_samples_even_nan():
    good = straight_line(6).unsqueeze(0)
    bad = torch.full_like(good, float("nan"))
    positions = torch.cat([good, good + 0.01, bad]).requires_grad_(True)
    valid = torch.tensor([True, True, False])
    target = torch.zeros(3, 3, dtype=DT)
    for loss in (
        continuity_loss(positions, valid),
        goal_loss(positions, target, valid),
        collision_loss(positions[..., 0] - 0.5, valid),
    ):
        assert torch.isfinite(loss)
        (grad,) = torch.autograd.grad(loss, positions)
        assert torch.isfinite(grad).all() and grad[2].abs().max().item() == 0.0
    unweighted = goal_loss(positions[:2], target[:2])
    torch.testing.assert_close(goal_loss(positions, target, valid), unweighted)
    # Float weights: weighted mean.
    weights = torch.tensor([1.0, 3.0], dtype=DT)
    per_sample = ((positions[:2, -1] - target[:2]) ** 2).sum(-1)
    torch.testing.assert_close(goal_loss(positions[:2], target[:2], weights), (per_sample * weights).sum() / 4)


# ---------------------------------------------------------------- actions -> positions


def test_delta_integration_hand_example():
    actions = torch.tensor([[1.0, 0.0, -0.5, 1.0], [2.0, 0.5, 0.0, -1.0], [0.0, -3.0, 0.25, 0.0]], dtype=DT)
    start = torch.tensor([0.0, 0.6, 0.2], dtype=DT)
    expected = torch.tensor(
        [[0.01, 0.6, 0.195], [0.02, 0.605, 0.195], [0.02, 0.595, 0.1975]],  # clip 2 -> 1 and -3 -> -1
        dtype=DT,
    )
    torch.testing.assert_close(delta_actions_to_positions(actions, start), expected)
    torch.testing.assert_close(actions_to_positions(actions, start, "ee_delta", 0.01), expected)
    batched = delta_actions_to_positions(actions.expand(2, 5, 3, 4), start.expand(2, 5, 3))
    assert batched.shape == (2, 5, 3, 3)
    torch.testing.assert_close(batched[1, 4], expected)


def test_absolute_actions_and_dispatcher():
    actions = torch.rand(2, 7, 4, dtype=DT)
    torch.testing.assert_close(absolute_actions_to_positions(actions), actions[..., :3])
    torch.testing.assert_close(actions_to_positions(actions, torch.zeros(2, 3), "ee_absolute"), actions[..., :3])
    with pytest.raises(ValueError, match="joint"):
        actions_to_positions(actions, torch.zeros(2, 3), "joint")


# ---------------------------------------------------------------- sigma_s, d_max from data


def test_sigma_s_from_episodes_median_windows_and_floor():
    assert sigma_s_from_episodes([straight_line(20).numpy()]) == SIGMA_S_FLOOR
    episodes = [zig_zag(10, 0.01).numpy(), zig_zag(10, 0.02).numpy(), zig_zag(10, 0.05).numpy()]
    assert sigma_s_from_episodes(episodes) == pytest.approx(0.04)  # median of 0.02, 0.04, 0.10
    # Windows: a path still for 10 steps then zig-zagging; horizon-5 windows see both phases.
    still_then_busy = np.concatenate([np.zeros((10, 3)), zig_zag(10, 0.01).numpy()])
    values = window_kappas(still_then_busy, horizon=5)
    assert values.shape == (16,)
    assert values[0] == 0.0 and values[-1] == pytest.approx(0.02)
    assert sigma_s_from_episodes([still_then_busy], horizon=5) == pytest.approx(float(np.median(values)))


def test_physics_stats_from_lerobot_dataset(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "action": {"dtype": "float32", "shape": (4,), "names": None},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": None},
        "label.target_position": {"dtype": "float32", "shape": (3,), "names": None},
    }
    dataset = LeRobotDataset.create("test/physics", fps=10, features=features, root=tmp_path / "ds", use_videos=False)
    starts = [np.array([0.0, 0.6, 0.2]), np.array([0.1, 0.5, 0.3])]
    target = np.array([0.0, 0.7, 0.0])
    for episode, start in enumerate(starts):
        for t in range(8):
            y = 1.0 if t % 2 else -1.0  # zig-zag in y: second differences 0.01 * 2 * amplitude
            action = np.array([0.5, y * (episode + 1) / 2, 0.0, 0.0], dtype=np.float32)
            state = np.concatenate([start, [1.0]]).astype(np.float32)  # only the first frame's is used
            frame = {"action": action, "observation.state": state, "label.target_position": target.astype(np.float32)}
            dataset.add_frame({**frame, "task": "test"})
        dataset.save_episode()
    dataset.finalize()

    stats = physics_stats_from_dataset(dataset, horizon=4)
    # Episode kappas: 0.01 * 2 * |y amplitude| -> 0.01 and 0.02; median 0.015 (windows identical).
    assert stats["n_episodes"] == 2
    assert stats["sigma_s_episode"] == pytest.approx(0.015, rel=1e-5)
    assert stats["sigma_s_window"] == pytest.approx(0.015, rel=1e-5)
    assert stats["sigma_s"] == stats["sigma_s_episode"] and stats["sigma_s_mode"] == "episode"
    # The end-effector xyz is read at state_position_slice (here a deliberately shifted one).
    shifted = physics_stats_from_dataset(dataset, state_position_slice=(1, 4))
    expected = max(np.linalg.norm(np.r_[s[1:], 1.0] - target) for s in starts)
    assert shifted["d_max"] == pytest.approx(expected, rel=1e-5)
    assert stats["d_max_source"] == "dataset"
    assert stats["d_max"] == pytest.approx(max(np.linalg.norm(s - target) for s in starts), rel=1e-5)
    no_horizon = physics_stats_from_dataset(dataset)
    assert no_horizon["sigma_s"] == no_horizon["sigma_s_episode"]
    no_label = physics_stats_from_dataset(dataset, target_key="label.missing")
    assert no_label["d_max_source"] == "workspace" and no_label["d_max"] == pytest.approx(np.sqrt(1 + 0.36 + 0.25))


def _joint_dataset(root, state_offset: int = 0):
    """A 2-episode Adroit-door-shaped dataset (28 joint actions, palm xyz at state[offset:offset+3])
    with no meta/geodiff.json."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    state_dim = 31 + state_offset
    features = {
        "action": {"dtype": "float32", "shape": (28,), "names": None},
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "label.target_position": {"dtype": "float32", "shape": (3,), "names": None},
    }
    dataset = LeRobotDataset.create("test/joint", fps=100, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    palms = [np.array([0.0, -0.2, 0.3]), np.array([0.1, -0.1, 0.2])]
    target = np.array([0.0, 0.3, 0.3], dtype=np.float32)
    for palm in palms:
        for t in range(10):
            state = np.zeros(state_dim, dtype=np.float32)
            state[state_offset : state_offset + 3] = palm
            action = np.clip(rng.normal(scale=0.3, size=28), -1, 1).astype(np.float32)
            dataset.add_frame({"action": action, "observation.state": state, "label.target_position": target,
                               "task": "open the door"})
        dataset.save_episode()
    dataset.finalize()
    return dataset, max(float(np.linalg.norm(p - target)) for p in palms)


@pytest.mark.parametrize("state_offset", [0, 2])
def test_resolve_physics_constants_on_a_joint_dataset_without_geodiff_meta(tmp_path, state_offset):
    """Latent bug: a joint-space dataset without meta/geodiff.json raised inside
    physics_stats_from_dataset (no joint action space there) and ignored state_position_slice."""
    from types import SimpleNamespace

    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.dataset_config import resolve_physics_constants

    dataset, expected_d_max = _joint_dataset(tmp_path / "ds", state_offset)
    config = GeodiffConfig(action_space="joint", kinematics_task="door",
                           state_position_slice=(state_offset, state_offset + 3), device="cpu")
    resolve_physics_constants(config, SimpleNamespace(root=tmp_path / "ds", repo_id="test/joint"))
    assert config.d_max == pytest.approx(expected_d_max, rel=1e-5)  # the palm read at the slice
    stats = physics_stats_from_dataset(dataset, action_space="joint", kinematics_task="door",
                                       state_position_slice=(state_offset, state_offset + 3))
    # sigma_s: the per-episode median kappa of the FK palm paths, a value above the floor.
    assert config.sigma_s == pytest.approx(stats["sigma_s_episode"]) and config.sigma_s > SIGMA_S_FLOOR
