"""How often Meta-World's own scripted experts collide, by the contact criterion the benchmark
uses for every policy (``lerobot_geodiff.envs.robot_body.ContactMonitor``), and what they hit.

A policy cannot be expected to collide less than the expert it imitates on tasks whose expert
touches fixtures by design; this prints the reference per task.

    python benchmarks/bench_expert_collisions.py [--tasks pick-place-v3,...] [--episodes 20] [--seed 0]

Prints per task: expert success, episodes with a robot contact other than the manipulated
object(s) and their support, the bodies hit (robot body > other body: episodes), and the mean
colliding steps per colliding episode. Simulator only (no rendering).
"""

from __future__ import annotations

import argparse
import collections
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot.envs.metaworld import TASK_POLICY_MAPPING  # noqa: E402

from lerobot_geodiff.data.metaworld_demos import scripted_action  # noqa: E402
from lerobot_geodiff.envs.metaworld_pc import METAWORLD_MAX_PATH_LENGTH, MetaworldPointCloudEnv  # noqa: E402

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.harness.profiles import TABLE_III_METAWORLD_TASKS  # noqa: E402  (the one Table III list)

TABLE_III = ",".join(TABLE_III_METAWORLD_TASKS)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default=TABLE_III)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="first layout seed")
    parser.add_argument("--max-steps", type=int, default=METAWORLD_MAX_PATH_LENGTH)
    args = parser.parse_args(argv)
    print(f"{'task':<20} {'expert SR':>9} {'colliding':>9}  bodies hit (episodes); mean colliding steps")
    for task in args.tasks.split(","):
        env = MetaworldPointCloudEnv(task, episode_length=args.max_steps)
        policy = TASK_POLICY_MAPPING[task]()
        successes, colliding, steps_hit = 0, 0, 0
        bodies: collections.Counter[str] = collections.Counter()
        try:
            for seed in range(args.seed, args.seed + args.episodes):
                raw = env.simulate_reset(seed)
                hit, hit_steps = set(), 0
                while True:
                    raw, _, terminated, truncated, info = env.simulate_step(scripted_action(policy, raw))
                    if info["robot_collision"]:
                        hit |= set(info["robot_collision_bodies"].split(";"))
                        hit_steps += 1
                    if terminated or truncated:
                        break
                successes += bool(info["is_success"])
                colliding += bool(hit)
                steps_hit += hit_steps
                bodies.update(hit)
        finally:
            env.close()
        n = args.episodes
        mean_steps = steps_hit / colliding if colliding else 0.0
        hits = ", ".join(f"{k} ({v})" for k, v in bodies.most_common(4)) or "-"
        print(f"{task:<20} {successes:>4}/{n:<4} {colliding:>4}/{n:<4}  {hits}; {mean_steps:.1f}", flush=True)


if __name__ == "__main__":
    main()
