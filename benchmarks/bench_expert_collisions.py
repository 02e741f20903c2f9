"""How often Meta-World's own scripted experts collide, by the contact criterion the benchmark
uses for every policy (``lerobot_geodiff.envs.robot_body.ContactMonitor``), and what they hit.

A policy cannot be expected to collide less than the expert it imitates on tasks whose expert
touches fixtures by design; this prints the reference per task.

    python benchmarks/bench_expert_collisions.py [--tasks pick-place-v3,...] [--episodes 20] [--seed 0]

Prints per task: expert success, episodes with a robot contact other than the manipulated
object(s) and their support, the bodies hit (robot body > other body: episodes), and the mean
colliding steps per colliding episode. Simulator only (no rendering).

With ``--model``: also GeoDiff's model-based verdict on the expert's own executed chunks
(``evaluation.CollisionCriterion``, the evaluator's and the selection's obstacle model: the
decision-time cloud every ``--chunk`` steps, the whole-gripper boxes along the next steps), the
episodes where it says "collides" and where it agrees with the contact verdict. An expert that
never touches a fixture but "collides" in the model is a false alarm the selection and L_col act
on (renders the cloud once a chunk).

    python benchmarks/bench_expert_collisions.py --tasks hand-insert-v3,shelf-place-v3 --episodes 10 --model

``--hold-distance``: the model's target rule with another ``GeometryParams.hold_distance`` (how far
from the closed claws' axis a fixture is taken as the part they grip), to see what a rule change
would do to the verdict before any data is recorded with it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot.sim.integrations.metaworld import TASK_POLICY_MAPPING  # noqa: E402

import numpy as np  # noqa: E402

from lerobot_geodiff.data.metaworld_demos import scripted_action  # noqa: E402
from lerobot_geodiff.geometry import GeometryParams  # noqa: E402
from lerobot_geodiff.evaluation import CollisionCriterion  # noqa: E402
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
    parser.add_argument("--model", action="store_true", help="also the model-based verdict on the expert's chunks")
    parser.add_argument("--chunk", type=int, default=8, help="executed steps per decision (n_action_steps)")
    parser.add_argument("--hold-distance", type=float, default=None,
                        help="GeometryParams.hold_distance of the model's target rule (m; default: the datasets')")
    args = parser.parse_args(argv)
    params = GeometryParams()  # Meta-World defaults, as the datasets record
    if args.hold_distance is not None:
        params = dataclasses.replace(params, hold_distance=args.hold_distance)
    criterion = CollisionCriterion(geometry_params=params) if args.model else None
    model_head = f" {'model':>9} {'agree':>9} {'model chunks':>12}" if args.model else ""
    print(f"{'task':<20} {'expert SR':>9} {'colliding':>9}{model_head}  bodies hit (episodes); mean colliding steps")
    for task in args.tasks.split(","):
        env = MetaworldPointCloudEnv(task, episode_length=args.max_steps)
        policy = TASK_POLICY_MAPPING[task]()
        successes, colliding, steps_hit, model_colliding, agree, chunks, chunks_hit = 0, 0, 0, 0, 0, 0, 0
        bodies: collections.Counter[str] = collections.Counter()
        try:
            for seed in range(args.seed, args.seed + args.episodes):
                raw = env.simulate_reset(seed)
                hit, hit_steps, model_hit, step, chunk = set(), 0, False, 0, None
                while True:
                    if criterion is not None and step % args.chunk == 0:
                        chunk = _decision(env)
                    raw, _, terminated, truncated, info = env.simulate_step(scripted_action(policy, raw))
                    step += 1
                    if info["robot_collision"]:
                        hit |= set(info["robot_collision_bodies"].split(";"))
                        hit_steps += 1
                    if chunk is not None:
                        chunk["path"].append(env.agent_pos())
                        if step % args.chunk == 0 or terminated or truncated:
                            collides = _model_verdict(criterion, chunk)
                            chunks, chunks_hit, model_hit = chunks + 1, chunks_hit + collides, model_hit or collides
                    if terminated or truncated:
                        break
                successes += bool(info["is_success"])
                colliding += bool(hit)
                model_colliding += model_hit
                agree += model_hit == bool(hit)
                steps_hit += hit_steps
                bodies.update(hit)
        finally:
            env.close()
        n = args.episodes
        mean_steps = steps_hit / colliding if colliding else 0.0
        hits = ", ".join(f"{k} ({v})" for k, v in bodies.most_common(4)) or "-"
        model_cells = (f" {model_colliding:>4}/{n:<4} {agree:>4}/{n:<4} {chunks_hit:>5}/{chunks:<6}" if args.model else "")
        print(f"{task:<20} {successes:>4}/{n:<4} {colliding:>4}/{n:<4}{model_cells}  {hits}; {mean_steps:.1f}", flush=True)


def _decision(env) -> dict:
    """What the evaluator records at a decision: cloud, robot mask, end-effector and opening."""
    cloud, state = env.point_cloud(), env.agent_pos()
    return {"cloud": cloud, "robot_mask": env.robot_point_mask(cloud), "state": state, "path": []}


def _model_verdict(criterion: CollisionCriterion, chunk: dict) -> bool:
    """eq. 10 on the executed chunk, as ``evaluation.rollout`` checks a policy's chunks."""
    path = np.stack(chunk["path"])
    state = chunk["state"]
    index = criterion.geometry_params.gripper_state_index
    collides, _ = criterion.check(chunk["cloud"][:, :3], state[:3], path[:, :3], chunk["robot_mask"],
                                  float(state[index]), path_openings=path[:, index])
    return collides


if __name__ == "__main__":
    main()
