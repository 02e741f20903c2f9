"""The obstacle env (issue 45): does the scripted expert's own path hit it, and can a scripted
detour go around it?

    python benchmarks/bench_obstacle.py [--tasks pick-place-v3:post,pick-place-v3:bar,shelf-place-v3:bar]
                                        [--episodes 25] [--seed 100000] [--max-steps 500]

For every task:kind and every layout seed (held-out seeds from 100000), the point-cloud Meta-World
env with ``obstacle=<kind>`` (its default size, ``envs.metaworld_pc.OBSTACLE_LAYOUTS``) runs

- ``expert``: Meta-World's scripted expert (``TASK_POLICY_MAPPING``), unaware of the obstacle;
- ``detour``: the same expert whose waypoints (its own ``_desired_pos``) are replaced, once it
  carries the object, by via points around the obstacle's known pose (``env.obstacle_pose()``,
  simulator state: a scripted reference, not a policy): sideways past a post, over a bar (and on
  shelf-place back down to the shelf's height, with a low approach under the bar);
- ``expert, none``: the expert without the obstacle, same seeds (its reference success).

It prints, per row, the success rate, the share of layouts where anything touched the obstacle
(``info["obstacle_collision"]``, every simulator substep), where the robot touched it, the share
with any robot contact (``robot_collision``, the obstacle included), the mean episode length and
the row's wall time. Simulator only (no rendering): 5-15 s a row, ~1.5 min for the default rows
on one CPU core.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
from lerobot.sim.integrations.metaworld import TASK_POLICY_MAPPING  # noqa: E402

from lerobot_geodiff.data.metaworld_demos import scripted_action  # noqa: E402
from lerobot_geodiff.envs.metaworld_pc import METAWORLD_MAX_PATH_LENGTH, MetaworldPointCloudEnv  # noqa: E402

DEFAULT_ROWS = "pick-place-v3:post,pick-place-v3:bar,shelf-place-v3:bar"
# The experts' proportional gains (their get_action's ``move(..., p=...)``).
EXPERT_GAIN = {"pick-place-v3": 10.0, "shelf-place-v3": 25.0}
# ... and the grip effort they hold the object with.
GRIP_EFFORT = {"pick-place-v3": 1.0, "shelf-place-v3": 0.7}
# Clearances of the detour around the obstacle's faces (m): the gripper reaches 4.5 cm sideways
# from the hand position (its pads' half length) and its body 4 cm forward / back; 2-3 cm spare.
SIDE_CLEARANCE = 0.08
ALONG_CLEARANCE = 0.065
# How high above a bar's top the hand position passes (the pads and the held object hang below it).
OVER_CLEARANCE = 0.09
# The hand body reaches ~11 cm above the hand position: the approach stays this far under a bar.
UNDER_CLEARANCE = 0.13
# shelf-place: the fingers have closed on the block below this opening (open: 1.0; on the block 0.3-0.4).
GRIPPED = 0.45
# Moves between via points at most this fraction of the full action (1 cm a step): faster, a
# block held off-centre slides out along the pads.
VIA_SPEED = 0.5
# A via point counts as reached within this distance (the mocap-driven hand lags its target).
REACHED = 0.01


class Detour:
    """The expert with its waypoints moved around the obstacle (module docstring)."""

    def __init__(self, task: str, expert):
        if task not in EXPERT_GAIN:
            raise ValueError(f"no scripted detour for {task!r}; known: {', '.join(EXPERT_GAIN)}")
        self.task, self.expert, self.gain = task, expert, EXPERT_GAIN[task]

    def reset(self, env: MetaworldPointCloudEnv, raw: np.ndarray) -> None:
        self.pose = env.obstacle_pose()
        self.goal = env.goal_position()
        self.via: list[np.ndarray] | None = None

    def _plan(self, hand: np.ndarray) -> list[np.ndarray]:
        pose = self.pose
        centre, along, across, (a, b, h) = pose["centre"], pose["along"], pose["across"], pose["half_size"]
        back = min(float((hand - centre) @ along), -(a + ALONG_CLEARANCE))  # behind the obstacle
        past = a + ALONG_CLEARANCE
        side = float((hand - centre) @ across)

        def at(s: float, t: float, z: float) -> np.ndarray:  # (along, across) from the centre, height z
            return np.array([*(centre + s * along + t * across)[:2], z])

        if pose["kind"] == "post":  # sideways past it, on the side the hand is on
            offset = np.copysign(b + SIDE_CLEARANCE, side if abs(side) > 1e-3 else 1.0)
            lift = hand[2] + 0.02  # the object a little off the table
            return [at(back, offset, lift), at(past, offset, max(lift, self.goal[2]))]
        over = centre[2] + h + OVER_CLEARANCE  # over the bar
        if self.task == "shelf-place-v3":
            # Straight along +y at the shelf's x: back (low), up, over, and down to the expert's
            # carrying height (its forward phase starts at hand z >= 0.30).
            x = self.goal[0]
            return [np.array([hand[0], centre[1] + back, hand[2]]), np.array([x, centre[1] + back, over]),
                    np.array([x, centre[1] + past, over]), np.array([x, centre[1] + past, 0.305])]
        return [at(back, side, over), at(past, side, over)]

    def _carrying(self, raw: np.ndarray, target: np.ndarray) -> bool:
        """Whether the expert has the object and now heads for the goal (its own phases)."""
        if self.task == "pick-place-v3":  # its last phase's waypoint is the goal
            return bool(np.allclose(target, raw[-3:]))
        # shelf-place: gripping once the hand is at the block (its _desired_pos' first two tests).
        block = raw[4:7] + np.array([-0.005, 0.0, 0.015])
        return bool(np.linalg.norm(raw[:2] - block[:2]) <= 0.04 and abs(raw[2] - block[2]) <= 0.04)

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        action = scripted_action(self.expert, raw)
        target = np.array(self.expert._desired_pos(self.expert._parse_obs(raw)), dtype=np.float64)
        hand = raw[:3]
        if self.via is None and self._carrying(raw, target):
            if self.task == "shelf-place-v3" and raw[3] > GRIPPED:
                action[:3] = 0.0  # hold at the block until the fingers have closed on it
                return action
            self.via = self._plan(hand)
        while self.via and np.linalg.norm(hand - self.via[0]) < REACHED:
            self.via.pop(0)
        if self.via:
            target = self.via[0]
            action[3] = GRIP_EFFORT[self.task]  # keep holding (the expert lets go once the object slips 4 cm)
        elif self.via is None and self.task == "shelf-place-v3" and self.pose["kind"] == "bar":
            # The approach passes under the bar (the hand body reaches 11 cm above the hand
            # position), fingers open until the hand is down at the block.
            target[2] = min(target[2], self.pose["centre"][2] - self.pose["half_size"][2] - UNDER_CLEARANCE)
            action[3] = -1.0
        else:
            return action
        # The expert's proportional step, scaled down as a whole (not clipped per axis, which would
        # bend a straight pass along the obstacle towards it).
        step = self.gain * (target - hand)
        speed = VIA_SPEED if self.via else 1.0
        action[:3] = step * min(1.0, speed / max(float(np.abs(step).max()), 1e-9))
        return action


def run(env: MetaworldPointCloudEnv, controller, seeds, max_steps: int, detour: Detour | None = None) -> dict:
    """Shares of layouts: success, anything touched the obstacle, the robot did, any robot contact."""
    env.simulate_reset(seeds[0])
    robot_bodies = {env.model.body(i).name for i in np.flatnonzero(env._robot.body_mask)}
    success, touched, robot_touched, any_contact, steps = [], [], [], [], []
    for seed in seeds:
        raw = env.simulate_reset(seed)
        if detour is not None:
            detour.reset(env, raw)
        won, hit, robot_hit, contact = False, False, False, False
        for step in range(max_steps):
            raw, _, terminated, truncated, info = env.simulate_step(controller(raw))
            won |= bool(info["is_success"])
            contact |= bool(info["robot_collision"])
            if info.get("obstacle_collision"):
                hit = True
                robot_hit |= any(pair.split(">")[0] in robot_bodies for pair in info["obstacle_collision_bodies"].split(";"))
            if terminated or truncated:
                break
        success.append(won), touched.append(hit), robot_touched.append(robot_hit), any_contact.append(contact)
        steps.append(step + 1)
    return {"success": np.mean(success), "touched": np.mean(touched), "robot_touched": np.mean(robot_touched),
            "contact": np.mean(any_contact), "steps": np.mean(steps)}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=DEFAULT_ROWS, help="comma-separated task:kind")
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--seed", type=int, default=100_000, help="first layout seed (held out: demos use small seeds)")
    parser.add_argument("--max-steps", type=int, default=METAWORLD_MAX_PATH_LENGTH)
    args = parser.parse_args(argv)
    seeds = list(range(args.seed, args.seed + args.episodes))
    print(f"{args.episodes} layouts (seeds {args.seed}..{args.seed + args.episodes - 1}), <= {args.max_steps} steps")
    print(f"{'task':<16} {'obstacle':<8} {'controller':<10} {'SR %':>5} {'touched %':>9} {'robot %':>7} "
          f"{'any contact %':>13} {'steps':>6} {'s':>5}")
    done_baseline: set[str] = set()
    for row in args.tasks.split(","):
        task, kind = row.split(":")
        expert = TASK_POLICY_MAPPING[task]()
        runs = [("expert", None)] if task not in done_baseline else []
        done_baseline.add(task)
        for name, obstacle in [*runs, ("expert", kind), ("detour", kind)]:
            env = MetaworldPointCloudEnv(task, obstacle=obstacle, episode_length=args.max_steps)
            detour = Detour(task, expert) if name == "detour" else None
            start = time.perf_counter()
            try:
                r = run(env, detour or functools.partial(scripted_action, expert), seeds, args.max_steps, detour)
            finally:
                env.close()
            touched = "-" if obstacle is None else f"{100 * r['touched']:.0f}"
            robot = "-" if obstacle is None else f"{100 * r['robot_touched']:.0f}"
            print(f"{task.removesuffix('-v3'):<16} {obstacle or 'none':<8} {name:<10} {100 * r['success']:>5.0f} "
                  f"{touched:>9} {robot:>7} {100 * r['contact']:>13.0f} {r['steps']:>6.0f} "
                  f"{time.perf_counter() - start:>5.0f}", flush=True)

if __name__ == "__main__":
    main()
