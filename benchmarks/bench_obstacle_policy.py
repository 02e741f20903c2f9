"""Which part of a policy fails on an obstacle no demo had (issue 45)? A diagnostic, not a policy.

    python benchmarks/bench_obstacle_policy.py CHECKPOINT [--task pick-place-v3] [--obstacle bar]
        [--seeds 100000,100001,100002] [--view full|hidden|conditioning|encoder|features] [--set resample_goal_offset=0.1 ...]

Evaluates a trained checkpoint (``.../pretrained_model``) with ``lerobot_geodiff.evaluation``'s
lerobot-eval rollout on layouts with ``--env.obstacle``, the goal given when the checkpoint reads
it, and the obstacle seen three ways (``--view``):

- ``full``: as a policy sees it (the cloud shows the box: what ``table4_v2`` evaluates);
- ``hidden``: the box's points replaced in every cloud (by copies of other points), so neither the
  conditioning nor the physics (selection's SDF, guidance) sees it;
- ``conditioning``: hidden from the conditioning only, the box's points given back to the physics
  (the SDF of :meth:`GeodiffModel.scene_physics`);
- ``encoder``: hidden from the point encoder only (F and the physics see the box);
- ``features``: hidden from F (c_target, d, the cluster slots) only (the encoder and the physics
  see it).

The box's points are found from ``env.obstacle_pose()`` (simulator state): the views are a
diagnostic that tells a derailed conditioning (``full`` fails where ``hidden`` succeeds) from a
physics half that cannot keep clear (``conditioning`` still touches the box). ``--set`` changes
inference fields of the policy (``lerobot-eval --policy.<field>``). Per episode it prints success,
steps, the obstacle's contact steps and the selection counters, then success and obstacle contact
rates with Wilson intervals. ~30-60 s an episode on one core.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from pathlib import Path
from unittest import mock

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

import lerobot_geodiff  # noqa: E402,F401  (registers the env and policy types)
from lerobot_geodiff import candidate_selection, modeling_geodiff  # noqa: E402
from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv  # noqa: E402
from lerobot_geodiff.evaluation import CollisionCriterion, evaluate_checkpoint, wilson_interval  # noqa: E402

VIEWS = ("full", "hidden", "conditioning", "encoder", "features")
# Points within this distance of the box's faces are its own (the cloud's depth noise is < 2 mm).
ON_BOX = 0.006


def box_points(env: MetaworldPointCloudEnv, points: np.ndarray) -> np.ndarray:
    """(P,) bool: the cloud points on the env's obstacle (simulator state: diagnostics only)."""
    return on_pose(env.obstacle_pose(), points)


def on_pose(pose: dict | None, points: np.ndarray) -> np.ndarray:
    """(..., P) bool: which of (..., P, 3) points lie on the box of ``obstacle_pose()``."""
    if pose is None:
        return np.zeros(points.shape[:-1], dtype=bool)
    rel = points[..., :3] - pose["centre"]
    local = np.stack([rel @ pose["along"], rel @ pose["across"], rel[..., 2]], axis=-1)
    return (np.abs(local) <= pose["half_size"] + ON_BOX).all(axis=-1)


def replace_points(points: np.ndarray, on: np.ndarray) -> np.ndarray:
    """(P, 3) points with the ``on`` ones replaced by copies of the others (a copy)."""
    if not on.any():
        return points
    keep = np.flatnonzero(~on)
    points = points.copy()
    points[on] = points[keep[np.arange(on.sum()) % len(keep)]]
    return points


def _without_box(clouds: torch.Tensor, pose: dict | None) -> torch.Tensor:
    """(..., P, 3) metres -> the same with the box's points replaced, row by row."""
    flat = clouds.detach().cpu().numpy().reshape(-1, *clouds.shape[-2:])
    rows = [replace_points(row, on_pose(pose, row)) for row in flat]
    return torch.as_tensor(np.stack(rows).reshape(clouds.shape), dtype=clouds.dtype, device=clouds.device)


@contextlib.contextmanager
def obstacle_view(view: str):
    """Patch the env's cloud (and, for ``conditioning``, GeoDiff's scene; for ``encoder`` /
    ``features`` the clouds GeoDiff encodes / computes F from) for the duration."""
    if view == "full":
        yield
        return
    if view in ("encoder", "features"):
        with _split_view(view):
            yield
        return
    hidden: list[np.ndarray] = []
    cloud, scene_physics = MetaworldPointCloudEnv.point_cloud, modeling_geodiff.GeodiffModel.scene_physics

    def point_cloud(self):
        points = cloud(self)
        on = box_points(self, points)
        hidden[:] = [points[on, :3].copy()]
        return replace_points(points, on)

    def scene_with_box(self, batch):
        scene = scene_physics(self, batch)
        if not hidden or not len(hidden[0]):
            return scene
        box = torch.as_tensor(hidden[0], dtype=scene.points.dtype, device=scene.points.device)
        box = box.expand(scene.points.shape[0], -1, -1)
        mask = torch.ones(box.shape[:2], dtype=torch.bool, device=box.device)
        return candidate_selection.Scene(
            scene.target, scene.target_valid, scene.ee_position, torch.cat([scene.points, box], 1),
            torch.cat([scene.obstacle_mask, mask], 1), scene.sdf_radius, scene.grasp_offset, scene.goal,
            scene.goal_active, scene.collision_body, scene.joints)

    with mock.patch.object(MetaworldPointCloudEnv, "point_cloud", point_cloud), contextlib.ExitStack() as stack:
        if view == "conditioning":
            stack.enter_context(mock.patch.object(modeling_geodiff.GeodiffModel, "scene_physics", scene_with_box))
        yield


@contextlib.contextmanager
def _split_view(view: str):
    """``encoder``: the clouds GeoDiff's point encoder reads lose the box's points, F (computed by
    the preprocessor from the cloud) keeps them; ``features``: the other way round. The physics
    (selection's SDF, guidance) sees the box in both."""
    from lerobot_geodiff import processor_geodiff

    poses: list[dict | None] = [None]
    cloud, conditioning = MetaworldPointCloudEnv.point_cloud, modeling_geodiff.GeodiffModel._conditioning
    features_batch = processor_geodiff.geometry.geometric_features_batch

    def point_cloud(self):
        poses[0] = self.obstacle_pose()
        return cloud(self)

    def encode_without_box(self, batch):
        key = self.config.pointcloud_key
        return conditioning(self, {**batch, key: _without_box(batch[key], poses[0])})

    def features_without_box(points, *args, **kwargs):
        return features_batch(_without_box(points, poses[0]), *args, **kwargs)

    target = ((modeling_geodiff.GeodiffModel, "_conditioning", encode_without_box) if view == "encoder"
              else (processor_geodiff.geometry, "geometric_features_batch", features_without_box))
    with mock.patch.object(MetaworldPointCloudEnv, "point_cloud", point_cloud), mock.patch.object(*target):
        yield


def _value(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return text


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help=".../pretrained_model of a metaworld_pc run")
    parser.add_argument("--task", default="pick-place-v3")
    parser.add_argument("--obstacle", default="bar")
    parser.add_argument("--seeds", default="100000,100001,100002")
    parser.add_argument("--view", default="full", choices=VIEWS)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="policy inference override")
    args = parser.parse_args(argv)
    from lerobot.envs.factory import make_env_config

    config = json.loads((args.checkpoint / "config.json").read_text())
    goal = "observation.goal" in config.get("input_features", {})
    env_cfg = make_env_config("metaworld_pc", task=args.task, obstacle=args.obstacle, goal_observable=goal)
    overrides = dict(field.split("=", 1) for field in args.set)
    seeds = [int(s) for s in args.seeds.split(",")]
    with obstacle_view(args.view):
        result = evaluate_checkpoint(args.checkpoint, env_cfg, seeds, sigma_s=float(config["sigma_s"]),
                                     criterion=CollisionCriterion(),
                                     policy_overrides={k: _value(v) for k, v in overrides.items()})
    print(f"{args.task} + {args.obstacle}, view {args.view}, overrides {overrides or 'none'}")
    for episode in result["episodes"]:
        print(f"  seed {episode['seed']}: success {episode['success']}, {episode['steps']} steps, "
              f"obstacle contact steps {episode.get('obstacle_contact_steps')}, selection {episode.get('selection')}")
    n = len(result["episodes"])
    wins = sum(bool(e["success"]) for e in result["episodes"])
    touched = sum(bool(e.get("obstacle_contact_collided")) for e in result["episodes"])
    for name, k in (("success", wins), ("obstacle contact", touched)):
        low, high = wilson_interval(k, n)
        print(f"{name}: {k}/{n} = {100 * k / n:.0f} % [{100 * low:.0f}-{100 * high:.0f}]")


if __name__ == "__main__":
    main()
