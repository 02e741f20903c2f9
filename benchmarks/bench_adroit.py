#!/usr/bin/env python
"""Adroit benchmark: simulator speed, cloud extraction, MPPI expert cost and success, hammer head strikes,
geometry target accuracy, and the (extrapolated) time to build the paper's 3 x 10-of-50 demo sets.

Usage (one core is enough; results depend on machine load)::

    MUJOCO_GL=egl python benchmarks/bench_adroit.py                 # 3 expert tries per task
    MUJOCO_GL=egl python benchmarks/bench_adroit.py --tries 5 --tasks door
    python benchmarks/bench_adroit.py --fk --tasks door                   # FK only: vectorized vs loop
    python benchmarks/bench_adroit.py --robustness data/adroit/door       # demos replayed under action noise
    python benchmarks/bench_adroit.py --levers --tasks door --seeds 0,1   # issue 44's levers, each alone

Measured, per task:

- simulator: env steps/s and MuJoCo steps/s of gymnasium-robotics' env with random actions (no
  rendering), and of the raw ``mj_step`` loop;
- cloud: ms per ``AdroitPointCloudEnv.point_cloud()`` (depth render, unproject, crop, FPS) and per
  ``geometric_feature_vector`` (DBSCAN, eq. 1-2) with ``adroit_geometry_params()``;
- forward kinematics: ms for a (64, 16, 16, A) batch of palm positions (a GeoDiff decision's
  candidates x horizon); ``--fk`` instead times only the FK, forward and forward + backward, of
  ``AdroitForwardKinematics.site_positions`` against the per-body loop it replaced
  (``LoopForwardKinematics`` in ``tests/test_adroit_kinematics_vectorized.py``), on one thread, for
  the palm and the six collision sites, (16, A) and (64, 14, A) actions, float32 and float64 (best
  of 5 rounds, process CPU time);
- expert: MPPI s per control step and s per episode, success over ``--tries`` layout seeds (first
  planner attempt, no retries), first-success step; hammer: head-strike report of every success;
- geometry: over every 5th expert frame, how often c_target (eq. 1, from the cloud only) is within
  3 cm of the task object's surface, and how often it is a real cluster (target_valid), for the two
  ``adroit_geometry_params`` presets;
- build time for 10 kept of 50 candidates per task: measured candidate time x expected attempts
  with ``expert_retries=2`` at the measured first-try success rate, plus recording 10 episodes
  (frames rendered from saved states). It is an extrapolation from ``--tries`` episodes, not a
  full build (say so when quoting it).

Demos a policy can imitate (issue 44; ``docs/benchmarks.md`` "Adroit demos a policy can imitate"):

- ``--robustness DATASET``: every demo of a recorded Adroit dataset (its ``data/`` parquet
  actions; for a dataset of which only ``meta/`` is kept, ``--regenerate`` reruns the MPPI
  expert from the meta's planner settings and seeds, checked against the recorded lengths)
  replayed open loop on its own layout, each action plus N(0, std^2) noise
  (``adroit_expert.replay_open_loop``: then the last action held 10 more decisions), ``--replays``
  m times per ``--noise`` std; success shares per demo and overall, and how many demos pass the
  generator's filter (k = ``--robust-k`` of m). Replay i of a demo is seeded
  ``[layout seed, i, round(1e6 std)]`` (the generator's filter uses the same seeds).
- ``--levers``: the MPPI expert (no rendering) on layout seeds ``--seeds`` with each lever alone
  (baseline; ``action_repeat=2``; ``mppi.gap_cost=--gap-cost``; ``dart_noise=--dart-noise``; and
  ``combined``, the three together),
  per episode: success, length, s per decision, the commanded-target gap (median over frames of
  the RMS normalized action minus normalized joints, and of the commanded palm's distance from
  the palm, FK of the action vs the observed palm), and the same noisy replays of each success's
  executed actions (for DART the noisy ones; a DART dataset's ``--robustness`` replays its clean
  labels, which are not what ran, so it fails even without noise); the
  ``require_noise_robust`` lever is the share of successes that pass k of m at the largest std.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch


def bench_simulator(task: str, steps: int = 500) -> dict:
    from lerobot_geodiff.envs.adroit_pc import make_adroit_simulator

    simulator = make_adroit_simulator(task)
    simulator.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, simulator.model.nu)).astype(np.float32)
    start = time.perf_counter()
    for action in actions:
        simulator.step(action)
    env_rate = steps / (time.perf_counter() - start)
    model, data = simulator.model, simulator.data
    start = time.perf_counter()
    for _ in range(steps * simulator.frame_skip):
        mujoco.mj_step(model, data)
    raw_rate = steps * simulator.frame_skip / (time.perf_counter() - start)
    simulator.close()
    return {"env_steps_per_s": env_rate, "mj_steps_per_s_env": env_rate * simulator.frame_skip, "mj_steps_per_s_raw": raw_rate}


def bench_cloud(task: str, repeats: int = 30) -> dict:
    from lerobot_geodiff.data.adroit_dataset import adroit_geometry_params
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv
    from lerobot_geodiff.geometry import geometric_feature_vector

    env = AdroitPointCloudEnv(task)
    try:
        observation, _ = env.reset(seed=0)  # geometry timed with the dataset's default preset
        env.point_cloud()  # warm-up (GL context)
        start = time.perf_counter()
        for _ in range(repeats):
            cloud = env.point_cloud()
        cloud_ms = 1e3 * (time.perf_counter() - start) / repeats
        params = adroit_geometry_params()
        palm = observation["agent_pos"][:3]
        start = time.perf_counter()
        for _ in range(repeats):
            geometric_feature_vector(cloud, palm, params)
        geometry_ms = 1e3 * (time.perf_counter() - start) / repeats
    finally:
        env.close()
    return {"cloud_ms": cloud_ms, "geometry_ms": geometry_ms}


def bench_fk(task: str) -> float:
    from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics

    fk = AdroitForwardKinematics(task)
    actions = torch.rand(64, 16, 16, fk.action_dim) * 2 - 1
    fk.positions(actions)
    start = time.perf_counter()
    for _ in range(5):
        fk.positions(actions)
    return 1e3 * (time.perf_counter() - start) / 5


def _best_ms(function, calls: int, rounds: int = 5) -> float:
    """Minimum over ``rounds`` of the mean ms per call of ``calls`` calls (after one warm-up call), in
    process CPU time (one thread: the work itself, not the waits for cores shared with other jobs)."""
    function()
    best = float("inf")
    for _ in range(rounds):
        start = time.process_time()
        for _ in range(calls):
            function()
        best = min(best, 1e3 * (time.process_time() - start) / calls)
    return best


def bench_fk_against_loop(tasks: list[str]) -> None:
    """``--fk``: vectorized ``site_positions`` vs the per-body loop, forward and forward + backward (ms, ratio)."""
    import importlib.util
    from pathlib import Path

    from lerobot_geodiff.adroit_kinematics import (
        COLLISION_SITES,
        PALM_SITE,
        AdroitForwardKinematics,
    )

    path = Path(__file__).resolve().parents[1] / "tests" / "test_adroit_kinematics_vectorized.py"
    spec = importlib.util.spec_from_file_location("_adroit_fk_loop_reference", path)
    reference = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reference)

    print("task    sites  actions        dtype    | fwd ms: loop    new   ratio | fwd+bwd ms: loop    new   ratio")
    for task in tasks:
        model = AdroitForwardKinematics(task).model
        for sites in ((PALM_SITE,), COLLISION_SITES):
            new = AdroitForwardKinematics(task, sites=sites, model=model)
            loop = reference.LoopForwardKinematics(new)
            for shape in ((16, new.action_dim), (64, 14, new.action_dim)):
                for dtype in (torch.float32, torch.float64):
                    generator = torch.Generator().manual_seed(0)
                    actions = (torch.rand(*shape, dtype=dtype, generator=generator) * 2 - 1).requires_grad_()
                    row = []
                    for fk, calls in ((loop, 3), (new, 20)):
                        forward = _best_ms(lambda fk=fk, a=actions: fk.site_positions(a.detach()), calls)
                        backward = _best_ms(lambda fk=fk, a=actions: fk.site_positions(a).sum().backward(), calls)
                        row.append((forward, backward))
                    (loop_f, loop_b), (new_f, new_b) = row
                    print(f"{task:<7} {len(sites):>5}  {shape!s:<14} {str(dtype)[6:]:<8} | {loop_f:>12.2f} {new_f:>6.2f} "
                          f"{loop_f / new_f:>6.1f}x | {loop_b:>16.2f} {new_b:>6.2f} {loop_b / new_b:>6.1f}x", flush=True)


def geometry_accuracy(task: str, episodes: list, stride: int = 5, tolerance: float = 0.03) -> dict:
    """Fraction of (every ``stride``-th) expert frames whose c_target lies within ``tolerance`` of the
    object's surface, and with target_valid = 1, for the two ``adroit_geometry_params`` presets
    ("table", the dataset default; "policy", the default before 2026-12-23) and for ``GeometryParams()``."""
    from lerobot_geodiff.data.adroit_dataset import adroit_geometry_params
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv, distance_to_geoms
    from lerobot_geodiff.envs.base import ROBOT_MASK_OBS
    from lerobot_geodiff.geometry import GeometryParams, geometric_feature_vector

    variants = {"policy": adroit_geometry_params("policy"), "table": adroit_geometry_params("table"), "default": GeometryParams()}
    env = AdroitPointCloudEnv(task)
    hits = dict.fromkeys(variants, 0)
    valid = dict.fromkeys(variants, 0)
    total = 0
    try:
        for episode in episodes:
            env.reset(seed=episode.seed)
            for t in range(0, episode.num_steps, stride):
                env.set_physics_state(episode.states[t])
                observation = env.observation()
                total += 1
                for name, params in variants.items():
                    # The policy's input: the cloud with the env's robot self-filter mask.
                    features = geometric_feature_vector(observation["pointcloud"], observation["agent_pos"][:3], params,
                                                        robot_mask=observation[ROBOT_MASK_OBS])
                    distance = distance_to_geoms(features.vector[None, :3], env.model, env.data, env.object_geom_ids())[0]
                    hits[name] += distance < tolerance
                    valid[name] += not features.fallback
    finally:
        env.close()
    out = {"frames": total}
    for name in variants:
        out[f"target_on_object_{name}"] = hits[name] / max(total, 1)
        out[f"target_valid_{name}"] = valid[name] / max(total, 1)
    return out


def bench_expert(task: str, tries: int, max_steps: int) -> dict:
    from lerobot_geodiff.data.adroit_expert import MPPIConfig, run_expert_episode
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv

    env = AdroitPointCloudEnv(task)
    episodes = []
    try:
        for seed in range(tries):
            episode = run_expert_episode(env, seed, MPPIConfig(), max_steps=max_steps)
            episodes.append(episode)
            strike = episode.extra.get("hammer_strike")
            note = ""
            if strike is not None:
                note = (f" nail travel {100 * strike['nail_travel_m']:.1f} cm, head {100 * strike['head_fraction']:.0f}%, "
                        f"hand {100 * strike['hand_fraction']:.0f}%, head strike {strike['head_strike']}")
            print(f"  {task} seed {seed}: success {episode.success} (step {episode.first_success_step}), "
                  f"{episode.num_steps} steps, {episode.wall_time_s:.1f} s, "
                  f"{episode.wall_time_s / episode.num_steps:.3f} s/step{note}", flush=True)
    finally:
        env.close()
    steps = sum(e.num_steps for e in episodes)
    wall = sum(e.wall_time_s for e in episodes)
    # Usable demos: successes, and for hammer only head strikes (what the generator keeps).
    usable = [e.success and (task != "hammer" or e.extra["hammer_strike"]["head_strike"]) for e in episodes]
    return {
        "episodes": episodes,
        "success_rate": float(np.mean([e.success for e in episodes])),
        "usable_rate": float(np.mean(usable)),
        "s_per_step": wall / steps,
        "s_per_episode": wall / len(episodes),
        "s_per_success_episode": float(np.mean([e.wall_time_s for e in episodes if e.success])) if any(e.success for e in episodes) else float("nan"),
        "head_strikes": [e.extra["hammer_strike"]["head_strike"] for e in episodes if e.success and "hammer_strike" in e.extra],
    }


def record_seconds_per_frame(task: str, episode) -> float:
    """Seconds per recorded frame (set state, render the cloud, geometry) for one episode."""
    from lerobot_geodiff.data.adroit_dataset import adroit_geometry_params
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv
    from lerobot_geodiff.geometry import geometric_feature_vector

    params = adroit_geometry_params()
    env = AdroitPointCloudEnv(task)
    try:
        env.reset(seed=episode.seed)
        start = time.perf_counter()
        for state in episode.states:
            env.set_physics_state(state)
            observation = env.observation()
            geometric_feature_vector(observation["pointcloud"], observation["agent_pos"][:3], params)
        return (time.perf_counter() - start) / max(episode.num_steps, 1)
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------------
# issue 44: demos under action noise


def load_dataset_demos(root, regenerate: bool = False) -> tuple[str, int, list[dict]]:
    """(task, action_repeat, [{"seed", "episode_index", "actions"}]) of a recorded Adroit dataset.

    Actions come from ``data/**/*.parquet``; with none there and ``regenerate``, the MPPI expert is
    rerun from ``meta/geodiff.json`` (planner config, expert seed per episode, action_repeat,
    dart_noise, max_steps): deterministic, so the same actions when the code's costs are the
    recorded ones (cost weights are compared; the regenerated length must match).
    """
    from pathlib import Path

    from lerobot_geodiff.data.adroit_expert import (
        TASK_COSTS,
        MPPIConfig,
        run_expert_episode,
    )
    from lerobot_geodiff.data.generator import load_geodiff_meta
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv

    root = Path(root)
    meta = load_geodiff_meta(root)
    task = meta["env"]["task"]
    action_repeat = int(meta["env"].get("action_repeat", 1))
    episodes = meta["episodes"]
    files = sorted((root / "data").rglob("*.parquet"))
    if files:
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.concat_tables([pq.read_table(f, columns=["episode_index", "frame_index", "action"]) for f in files])
        index = np.asarray(table["episode_index"].to_numpy()).reshape(-1)
        frame = np.asarray(table["frame_index"].to_numpy()).reshape(-1)
        actions = np.stack(table["action"].to_numpy(zero_copy_only=False)).astype(np.float32)
        demos = []
        for entry in episodes:
            rows = np.flatnonzero(index == entry["episode_index"])
            rows = rows[np.argsort(frame[rows])]
            demos.append({"seed": int(entry["seed"]), "episode_index": int(entry["episode_index"]), "actions": actions[rows]})
        return task, action_repeat, demos
    if not regenerate:
        raise SystemExit(f"{root} has no data/*.parquet (only meta?): pass --regenerate to rerun the expert from its meta")
    expert = meta["expert"]
    if not isinstance(expert.get("config"), dict):
        raise SystemExit(f"{root}: the demos came from a custom expert; they cannot be regenerated")
    weights = {k: v for k, v in vars(TASK_COSTS[task]).items() if not k.startswith("_") and isinstance(v, (int, float))}
    if expert.get("cost_weights") not in (None, weights):
        print(f"  warning: the recorded cost weights {expert['cost_weights']} differ from the code's {weights}: "
              "regenerated demos are not the recorded ones", flush=True)
    config = MPPIConfig(**expert["config"])
    max_steps = int(meta["selection"]["max_steps"]) // action_repeat
    env = AdroitPointCloudEnv(task, num_points=64, depth_height=32, depth_width=32)
    demos = []
    try:
        for entry in episodes:
            episode = run_expert_episode(env, entry["seed"], config, expert_seed=entry["expert_seed"], max_steps=max_steps,
                                         action_repeat=action_repeat, dart_noise=float(expert.get("dart_noise", 0.0)))
            note = "" if episode.num_steps == entry["length"] else f" (recorded length {entry['length']}: NOT the recorded demo)"
            print(f"  regenerated seed {entry['seed']}: {episode.num_steps} steps, success {episode.success}, "
                  f"{episode.wall_time_s:.0f} s{note}", flush=True)
            demos.append({"seed": int(entry["seed"]), "episode_index": int(entry["episode_index"]), "actions": episode.actions})
    finally:
        env.close()
    return task, action_repeat, demos


def demo_robustness(task: str, action_repeat: int, demos: list[dict], noise: list[float], replays: int) -> list[dict]:
    """Per demo: ``{"seed", "length", "by_std": {std: replay_robustness report}}``."""
    from lerobot_geodiff.data.adroit_expert import replay_robustness
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv

    env = AdroitPointCloudEnv(task, num_points=64, depth_height=32, depth_width=32)
    rows = []
    try:
        for demo in demos:
            by_std = {std: replay_robustness(env, demo["seed"], demo["actions"], std, replays, action_repeat=action_repeat)
                      for std in noise}
            rows.append({"seed": demo["seed"], "length": len(demo["actions"]), "by_std": by_std})
    finally:
        env.close()
    return rows


def print_robustness(rows: list[dict], noise: list[float], replays: int, k: int, label: str = "") -> None:
    header = f"{'demo seed':>9} {'frames':>6} " + " ".join(f"{'std ' + format(std, 'g'):>9}" for std in noise)
    print(("" if not label else f"-- {label}\n") + header)
    for row in rows:
        print(f"{row['seed']:>9} {row['length']:>6} "
              + " ".join(f"{row['by_std'][std]['successes']:>6}/{replays:<2}" for std in noise))
    if rows:
        print(f"{'overall':>9} {'':>6} " + " ".join(
            f"{100 * sum(r['by_std'][std]['successes'] for r in rows) / (replays * len(rows)):>8.0f}%" for std in noise))
        print(f"{'pass ' + str(k) + '/' + str(replays):>9} {'':>6} " + " ".join(
            f"{sum(r['by_std'][std]['successes'] >= k for r in rows):>6}/{len(rows):<2}" for std in noise), flush=True)


def commanded_gap(task: str, env, episode) -> dict:
    """Median over frames of the RMS (normalized action - normalized joints) and of the commanded
    palm's distance (FK of the action) from the observed palm, m."""
    from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics
    from lerobot_geodiff.envs.adroit_pc import PALM_SITE

    model = env.model
    simulator = env.unwrapped_adroit
    data = mujoco.MjData(model)
    palm_site = model.site(PALM_SITE).id
    palms, joints = [], []
    for state in episode.states:
        mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_kinematics(model, data)
        palms.append(data.site_xpos[palm_site].copy())
        joints.append(np.clip((data.qpos[: model.nu] - simulator.act_mean) / simulator.act_rng, -1, 1))
    fk = AdroitForwardKinematics(task, model=model)
    with torch.no_grad():
        commanded = fk.positions(torch.from_numpy(episode.actions.astype(np.float64))).numpy()
    rms = np.sqrt(np.mean((episode.actions - np.asarray(joints)) ** 2, axis=1))
    return {"gap_rms": float(np.median(rms)), "palm_gap_m": float(np.median(np.linalg.norm(commanded - np.asarray(palms), axis=1)))}


def bench_levers(task: str, seeds: list[int], args) -> None:
    """``--levers``: the expert with each issue-44 lever alone (and ``combined``: all three), its demos'
    gap and robustness."""
    from lerobot_geodiff.data.adroit_expert import MPPIConfig, run_expert_episode
    from lerobot_geodiff.envs.adroit_pc import AdroitPointCloudEnv

    base = {"num_samples": args.mppi_samples, "horizon": args.mppi_horizon}
    levers = {  # short name -> (label, MPPIConfig fields, run_expert_episode kwargs)
        "baseline": ("baseline", {}, {}),
        "action_repeat": ("action_repeat=2", {}, {"action_repeat": 2}),
        "gap_cost": (f"gap_cost={args.gap_cost:g}", {"gap_cost": args.gap_cost}, {}),
        "dart_noise": (f"dart_noise={args.dart_noise:g}", {}, {"dart_noise": args.dart_noise}),
        # The three together (DP3's action repeat, targets near the joints, recoveries in the demos).
        "combined": (f"repeat 2 + gap {args.gap_cost:g} + dart {args.dart_noise:g}", {"gap_cost": args.gap_cost},
                     {"action_repeat": 2, "dart_noise": args.dart_noise}),
    }
    wanted = [name.strip() for name in args.lever_names.split(",") if name.strip()] or list(levers)
    unknown = sorted(set(wanted) - set(levers))
    if unknown:
        raise SystemExit(f"--lever-names: unknown {unknown}; known {list(levers)}")
    noise, std_max = args.noise_list, max(args.noise_list)
    summary = []
    for short in wanted:
        name, mppi_kwargs, run_kwargs = levers[short]
        repeat = run_kwargs.get("action_repeat", 1)
        env = AdroitPointCloudEnv(task, num_points=64, depth_height=32, depth_width=32)
        episodes, gaps = [], []
        try:
            for seed in seeds:
                episode = run_expert_episode(env, seed, MPPIConfig(**base, **mppi_kwargs), max_steps=args.max_steps // repeat,
                                             **run_kwargs)
                gap = commanded_gap(task, env, episode)
                episodes.append(episode)
                gaps.append(gap)
                print(f"  {name} seed {seed}: success {episode.success} ({episode.num_steps} decisions x {repeat}), "
                      f"{episode.wall_time_s / episode.num_steps:.2f} s/decision, gap rms {gap['gap_rms']:.3f}, "
                      f"commanded palm {100 * gap['palm_gap_m']:.1f} cm", flush=True)
        finally:
            env.close()
        # The executed actions (the labels unless DART): what the generator's filter replays.
        demos = [{"seed": e.seed, "actions": e.executed} for e in episodes if e.success]
        rows = demo_robustness(task, repeat, demos, noise, args.replays)
        print_robustness(rows, noise, args.replays, args.robust_k, label=f"{name}: successful demos replayed open loop")
        passed = sum(r["by_std"][std_max]["successes"] >= args.robust_k for r in rows)
        summary.append((name, sum(e.success for e in episodes), len(episodes),
                        float(np.median([g["gap_rms"] for g in gaps])), float(np.median([g["palm_gap_m"] for g in gaps])),
                        {std: (sum(r["by_std"][std]["successes"] for r in rows), args.replays * len(rows)) for std in noise},
                        passed, len(rows)))
    print(f"\n{'lever':<18} {'success':>7} {'gap rms':>7} {'palm gap':>8} "
          + " ".join(f"{'std ' + format(std, 'g'):>9}" for std in noise) + f"  pass {args.robust_k}/{args.replays} @ {std_max:g}")
    for name, ok, n, gap, palm, shares, passed, total in summary:
        print(f"{name:<18} {ok:>3}/{n:<3} {gap:>7.3f} {100 * palm:>6.1f}cm "
              + " ".join(f"{s:>5}/{t:<3}" for s, t in shares.values()) + f"  {passed}/{total}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", default="door,hammer,pen")
    parser.add_argument("--tries", type=int, default=3, help="expert episodes per task (layout seeds 0..tries-1)")
    parser.add_argument("--max-steps", type=int, default=200)
    parser.add_argument("--kept", type=int, default=10)
    parser.add_argument("--candidate-factor", type=int, default=5)
    parser.add_argument("--retries", type=int, default=2, help="expert_retries assumed in the build-time estimate")
    parser.add_argument("--fk", action="store_true", help="only time the vectorized FK against the per-body loop")
    parser.add_argument("--robustness", metavar="DATASET", help="replay a dataset's demos open loop under action noise")
    parser.add_argument("--regenerate", action="store_true",
                        help="--robustness on a meta-only dataset: rerun the expert from its meta")
    parser.add_argument("--levers", action="store_true", help="issue 44's levers, each alone, on --seeds")
    parser.add_argument("--lever-names", default="", help="subset of baseline,action_repeat,gap_cost,dart_noise,combined")
    parser.add_argument("--noise", default="0,0.02,0.05", help="action-noise stds of the replays")
    parser.add_argument("--replays", type=int, default=5, help="m, noisy replays per demo and std")
    parser.add_argument("--robust-k", type=int, default=3, help="k, successes of m the generator's filter needs")
    parser.add_argument("--seeds", default="0,1", help="--levers: layout seeds")
    parser.add_argument("--gap-cost", type=float, default=1.0, help="--levers: mppi.gap_cost of the gap lever")
    parser.add_argument("--dart-noise", type=float, default=0.05, help="--levers: dart_noise of the DART lever")
    parser.add_argument("--mppi-samples", type=int, default=32, help="--levers: mppi.num_samples")
    parser.add_argument("--mppi-horizon", type=int, default=16, help="--levers: mppi.horizon")
    args = parser.parse_args()
    torch.set_num_threads(1)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    args.noise_list = [float(v) for v in args.noise.split(",") if v.strip()]
    if args.fk:
        bench_fk_against_loop(tasks)
        return
    if args.robustness:
        task, action_repeat, demos = load_dataset_demos(args.robustness, args.regenerate)
        print(f"== {task}: {len(demos)} demos of {args.robustness} (action_repeat {action_repeat}), "
              f"{args.replays} replays per std", flush=True)
        rows = demo_robustness(task, action_repeat, demos, args.noise_list, args.replays)
        print_robustness(rows, args.noise_list, args.replays, args.robust_k)
        return
    if args.levers:
        for task in tasks:
            print(f"== {task}: levers on seeds {args.seeds}", flush=True)
            bench_levers(task, [int(v) for v in args.seeds.split(",") if v.strip()], args)
        return

    rows = {}
    for task in tasks:
        print(f"== {task}", flush=True)
        row = {**bench_simulator(task), **bench_cloud(task), "fk_ms": bench_fk(task)}
        print(f"  simulator: {row['env_steps_per_s']:.0f} env steps/s ({row['mj_steps_per_s_env']:.0f} MuJoCo steps/s; "
              f"raw mj_step {row['mj_steps_per_s_raw']:.0f}/s); cloud {row['cloud_ms']:.1f} ms; geometry "
              f"{row['geometry_ms']:.1f} ms; FK of 64x16x16 actions {row['fk_ms']:.1f} ms", flush=True)
        expert = bench_expert(task, args.tries, args.max_steps)
        row.update({k: v for k, v in expert.items() if k != "episodes"})
        row.update(geometry_accuracy(task, expert["episodes"]))
        row["record_s_per_frame"] = record_seconds_per_frame(task, expert["episodes"][0])
        successes = [e for e in expert["episodes"] if e.success]
        mean_kept_length = np.mean([e.num_steps for e in successes]) if successes else args.max_steps
        # Expected planner attempts per candidate with `retries` reseeded retries (independent tries).
        p = max(row["usable_rate"], 1e-9)
        attempts = sum((1 - p) ** k for k in range(args.retries + 1))
        mean_attempt_s = row["s_per_episode"]
        row["build_s"] = (args.kept * args.candidate_factor * attempts * mean_attempt_s
                          + args.kept * mean_kept_length * row["record_s_per_frame"])
        row["expected_success_after_retries"] = 1 - (1 - row["usable_rate"]) ** (args.retries + 1)
        rows[task] = row

    print("\n" + "task    env st/s  cloud ms  MPPI s/step  s/episode  success  head strikes  usable"
          "  c_target on obj / valid (policy | table preset)  build (extrap.)")
    for task, r in rows.items():
        strikes = f"{sum(r['head_strikes'])}/{len(r['head_strikes'])}" if task == "hammer" else "-"
        print(f"{task:<7} {r['env_steps_per_s']:>8.0f} {r['cloud_ms']:>9.1f} {r['s_per_step']:>12.3f} {r['s_per_episode']:>10.1f} "
              f"{100 * r['success_rate']:>7.0f}% {strikes:>13} {100 * r['usable_rate']:>6.0f}%"
              f"   {100 * r['target_on_object_policy']:>3.0f}% / {100 * r['target_valid_policy']:>3.0f}%"
              f" | {100 * r['target_on_object_table']:>3.0f}% / {100 * r['target_valid_table']:>3.0f}%"
              f" {r['build_s'] / 60:>15.1f} min")
    total = sum(r["build_s"] for r in rows.values())
    print(f"\nExtrapolated time to build {len(rows)} task(s) x {args.kept} kept of {args.kept * args.candidate_factor} "
          f"(retries={args.retries}, one core): {total / 60:.1f} min ({total / 3600:.2f} h). "
          f"Expected success per candidate after retries: "
          + ", ".join(f"{t} {100 * r['expected_success_after_retries']:.0f}%" for t, r in rows.items()))


if __name__ == "__main__":
    main()
