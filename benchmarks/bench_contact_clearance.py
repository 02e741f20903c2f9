#!/usr/bin/env python
"""What eq. 10's margin catches: GeoDiff's model clearance at the simulator's first real contact,
against its clearance at contact-free steps, on Meta-World.

The scripted expert drives each episode for a random number of steps, then the hand is driven
to the task's goal plus a random offset (up to ``--offset`` metres an axis, the gripper held as
the expert left it), so that it runs into the fixtures around the goal. At every step the model
clearance of the whole gripper (``gripper_model``'s boxes, opened by the observed opening)
against the current cloud's obstacle SDF (``evaluation.CollisionCriterion``, the evaluator's and
the selection's obstacle model) is compared with the contact metric (``info["robot_collision"]``:
a robot contact with anything but the manipulated objects and their support).

    python benchmarks/bench_contact_clearance.py [--tasks shelf-place-v3,...] [--episodes 10]

Prints per task: episodes with a contact, the clearance at the first contact (median / p90 /
max, cm) and, for each margin, the share of first contacts the model calls colliding and the
share of contact-free steps it calls colliding (false alarms). The driver reads the goal from
the simulator (a benchmark, not a policy); the clearance uses only the cloud and the state.
Renders a cloud every step.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot.sim.integrations.metaworld import TASK_POLICY_MAPPING  # noqa: E402

from lerobot_geodiff import gripper_model  # noqa: E402
from lerobot_geodiff.data.metaworld_demos import scripted_action  # noqa: E402
from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnv  # noqa: E402
from lerobot_geodiff.evaluation import CollisionCriterion  # noqa: E402

TABLE_IV = "pick-out-of-hole-v3,hand-insert-v3,shelf-place-v3,handle-pull-v3"
MARGINS_CM = (0.5, 1.0, 1.5, 2.0, 3.0)


def clearance(criterion: CollisionCriterion, env: MetaworldPointCloudEnv) -> float:
    """The model's signed clearance (m) of the gripper at its current pose, on the current cloud."""
    cloud, state = env.point_cloud(), env.agent_pos()
    opening = float(state[criterion.geometry_params.gripper_state_index])
    sdf = criterion.obstacle_field(cloud[:, :3], state[:3], env.robot_point_mask(cloud), opening)["sdf"]
    hand = torch.as_tensor(state[None, None, :3], dtype=torch.float32)
    boxes = gripper_model.gripper_boxes(hand, torch.tensor([[opening]], dtype=torch.float32))
    return float(sdf.box_distance(*boxes)[0].min())


def run_task(task: str, episodes: int, seed: int, offset: float, drive_steps: int) -> tuple[list[float], list[float]]:
    """(clearance at each episode's first contact, clearance at every contact-free step) in metres."""
    env = MetaworldPointCloudEnv(task, episode_length=500)
    expert, criterion = TASK_POLICY_MAPPING[task](), CollisionCriterion()
    rng = np.random.default_rng(seed)
    at_contact, free = [], []
    try:
        for episode in range(episodes):
            raw = env.simulate_reset(seed + episode)
            switch = int(rng.integers(0, 150))
            target = env.goal_position() + rng.uniform(-offset, offset, size=3)
            grip = 0.0
            for step in range(switch + drive_steps):
                if step < switch:
                    action = scripted_action(expert, raw)
                    grip = float(action[3])
                else:
                    action = np.zeros(4)
                    action[:3] = np.clip((target - env.agent_pos()[:3]) * 10.0, -1.0, 1.0)
                    action[3] = grip
                raw, _, terminated, truncated, info = env.simulate_step(action)
                value = clearance(criterion, env)
                if info["robot_collision"]:
                    at_contact.append(value)
                    break
                free.append(value)
                if terminated or truncated:
                    break
    finally:
        env.close()
    return at_contact, free


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=TABLE_IV)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=200000, help="first layout seed (no demo's)")
    parser.add_argument("--offset", type=float, default=0.08, help="goal offset, metres an axis (uniform)")
    parser.add_argument("--drive-steps", type=int, default=150, help="steps driven toward the offset goal")
    args = parser.parse_args(argv)
    head = " ".join(f"{m:>4.1f}cm" for m in MARGINS_CM)
    print(f"{'task':<20} {'contacts':>8} {'clearance at contact cm (median/p90/max)':>42}   caught | false alarms at margin {head}")
    for task in args.tasks.split(","):
        hits, free = run_task(task, args.episodes, args.seed, args.offset, args.drive_steps)
        hits_cm, free_cm = np.asarray(hits) * 100, np.asarray(free) * 100
        spread = (f"{np.median(hits_cm):6.1f} / {np.percentile(hits_cm, 90):5.1f} / {hits_cm.max():5.1f}"
                  if len(hits_cm) else "-")
        cells = " ".join(
            f"{(hits_cm < m).mean() * 100 if len(hits_cm) else float('nan'):3.0f}|{(free_cm < m).mean() * 100:3.0f}"
            for m in MARGINS_CM
        )
        print(f"{task:<20} {len(hits):>3}/{args.episodes:<4} {spread:>42}   {cells}   ({len(free)} free steps)", flush=True)


if __name__ == "__main__":
    main()
