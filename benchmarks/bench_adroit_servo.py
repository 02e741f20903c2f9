#!/usr/bin/env python
"""How far the path GeoDiff scores on Adroit is from the path the hand takes.

On Adroit, GeoDiff's candidate path (eqs. 6-11, 15-17) is the forward kinematics of the commanded
joint targets (``adroit_kinematics``: "FK of the commanded targets"), i.e. where the palm would be
if the position servos tracked each target within one step. This prints, on a recorded Adroit
dataset (the demos' actions and observed joints), how far that commanded palm is from the palm
observed one step later and within ``--chunk``-step chunks; and the same for a first-order servo
model ``q[t+1] = q[t] + K_j (target[t] - q[t])`` with K fitted per joint on the same demos (least
squares), rolled out from the observed joints at each chunk start.

Then the palm-path residual over a ``--horizon``-step window (default 16, GeoDiff's horizon) from
every frame with that many frames after it: the distance of each step's predicted palm to the
observed palm (``observation.state[:3]``) after it, mean and max over every step of every window,
for FK of the commanded targets, FK of ``adroit_kinematics.servo_rollout`` with the stored gains
``SERVO_GAINS`` (what ``AdroitForwardKinematics.servo_positions`` gives), the same with the gains
fitted on this dataset (in-sample), and the palm held still.

``--fit`` prints the fitted gains as the ``SERVO_GAINS`` entry of ``lerobot_geodiff/adroit_kinematics.py``.

    python benchmarks/bench_adroit_servo.py --dataset results/adroit/datasets/<name>/door --task door
    python benchmarks/bench_adroit_servo.py --dataset <door dataset> --task door --fit

Prints figures; not a test. Reads the dataset's parquet files only (no simulator).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from lerobot_geodiff.adroit_kinematics import (
    SERVO_GAINS,
    AdroitForwardKinematics,
    servo_rollout,
)
from lerobot_geodiff.envs.adroit_pc import TASKS


def load(dataset: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(episode index (N,), actions (N, A), observed state (N, 3 + A): palm xyz, joints) of every frame."""
    columns = {"episode_index": [], "action": [], "observation.state": []}
    for path in sorted((dataset / "data").rglob("*.parquet")):
        table = pq.read_table(path, columns=list(columns)).to_pydict()
        for key in columns:
            columns[key] += table[key]
    state = np.asarray(columns["observation.state"], dtype=np.float64)
    return np.asarray(columns["episode_index"]), np.asarray(columns["action"], dtype=np.float64), state


def fit_gains(targets: dict, observed: dict) -> np.ndarray:
    """Per-joint least squares of (q[t+1] - q[t]) = K (target[t] - q[t]) over every demo step, clipped to [0, 1]."""
    x = np.concatenate([targets[e][:-1] - observed[e][:-1] for e in targets])
    y = np.concatenate([observed[e][1:] - observed[e][:-1] for e in targets])
    return np.clip((x * y).sum(0) / np.maximum((x * x).sum(0), 1e-12), 0.0, 1.0)


def horizon_residuals(fk: AdroitForwardKinematics, targets: np.ndarray, joints: np.ndarray, palm: np.ndarray,
                      horizon: int, gains: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Palm errors (W, horizon) in metres of every window of one episode: start k, steps k+1 .. k+horizon.

    Keys: "commanded" (FK of targets k .. k+horizon-1), "servo <name>" (FK of the servo rollout from
    joints[k] with ``gains[name]``), "held" (the palm at k).
    """
    starts = np.arange(len(joints) - horizon)
    if starts.size == 0:
        return {}
    window = starts[:, None] + np.arange(horizon)[None]  # (W, H) target indices
    truth = palm[window + 1]
    chunk = torch.from_numpy(targets[window])  # (W, H, A)
    out = {}
    with torch.no_grad():
        out["commanded"] = np.linalg.norm(fk.positions(chunk, normalized=False).numpy() - truth, axis=-1)
        for name, gain in gains.items():
            rolled = servo_rollout(torch.from_numpy(joints[starts]), chunk, torch.from_numpy(gain))
            out[f"servo {name}"] = np.linalg.norm(fk.positions(rolled, normalized=False).numpy() - truth, axis=-1)
    out["held"] = np.linalg.norm(palm[starts][:, None] - truth, axis=-1)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="an Adroit task's LeRobotDataset root")
    parser.add_argument("--task", required=True, choices=("door", "hammer", "pen"))
    parser.add_argument("--chunk", type=int, default=8, help="executed steps per decision (n_action_steps)")
    parser.add_argument("--horizon", type=int, default=16, help="steps of the scored path (GeoDiff's horizon)")
    parser.add_argument("--fit", action="store_true", help="print the fitted gains as a SERVO_GAINS entry")
    args = parser.parse_args(argv)

    episodes, actions, state = load(args.dataset)
    joints, palm_observed = state[:, 3:], state[:, :3]
    stored = SERVO_GAINS.get(args.task)
    fk = AdroitForwardKinematics(args.task, servo_gains=stored or [1.0] * TASKS[args.task].action_dim)
    names = np.unique(episodes)
    targets = {e: fk.joint_targets(torch.from_numpy(actions[episodes == e])).numpy() for e in names}
    observed = {e: joints[episodes == e] for e in names}
    gain = fit_gains(targets, observed)

    if args.fit:
        model = fk.model
        joint_names = [model.joint(int(model.actuator_trnid[i, 0])).name for i in range(fk.action_dim)]
        print(f"# {args.task}: {len(names)} demos, {len(actions)} frames of {args.dataset}")
        print(f'    "{args.task}": (')
        for start in range(0, len(gain), 7):
            print("        " + " ".join(f"{g:.4f}," for g in gain[start:start + 7]))
        print("    ),")
        print("# joints: " + ", ".join(f"{n}={g:.4f}" for n, g in zip(joint_names, gain, strict=True)))
        return

    def palm(q: np.ndarray) -> np.ndarray:
        return fk.positions(torch.from_numpy(q), normalized=False).numpy()

    next_gap, step, chunk_cmd, chunk_lag, chunk_hold = [], [], [], [], []
    n = args.chunk
    gain_t = torch.from_numpy(gain)
    for e in targets:
        tgt, q = targets[e], observed[e]
        reached, commanded = palm(q), palm(tgt)
        next_gap += list(np.linalg.norm(commanded[:-1] - reached[1:], axis=1))
        step += list(np.linalg.norm(reached[1:] - reached[:-1], axis=1))
        for k in range(0, len(q) - n, n):
            truth = reached[k + 1:k + n + 1]
            chunk_cmd.append(np.linalg.norm(commanded[k:k + n] - truth, axis=1).max())
            chunk_hold.append(np.linalg.norm(reached[k] - truth, axis=1).max())
            rolled = servo_rollout(torch.from_numpy(q[k]), torch.from_numpy(tgt[k:k + n]), gain_t).numpy()
            chunk_lag.append(np.linalg.norm(palm(rolled) - truth, axis=1).max())

    def cm(values, p=50) -> str:
        return f"{100 * np.percentile(values, p):.1f}"

    print(f"{args.task}: {len(names)} demos, {len(actions)} frames; palm moves {cm(step)} cm a step (median)")
    print(f"commanded palm (FK of the targets) vs palm one step later: median {cm(next_gap)} cm, p90 {cm(next_gap, 90)} cm")
    print(f"largest palm error over a {n}-step chunk, median / p90 (cm):")
    print(f"  FK of the commanded targets (GeoDiff's path today): {cm(chunk_cmd)} / {cm(chunk_cmd, 90)}")
    print(f"  first-order servo model, K fitted per joint:       {cm(chunk_lag)} / {cm(chunk_lag, 90)}")
    print(f"  the palm held where it is:                        {cm(chunk_hold)} / {cm(chunk_hold, 90)}")
    print(f"fitted K: arm/wrist joints {np.round(gain[:6], 3).tolist()}, fingers median {np.median(gain[6:]):.3f}")

    h = args.horizon
    gains = {"fitted here": gain}
    if stored is not None:
        gains = {"stored (SERVO_GAINS)": fk.servo_gains.numpy(), **gains}
    pooled: dict[str, list] = {}
    for e in names:
        rows = episodes == e
        for key, errors in horizon_residuals(fk, targets[e], observed[e], palm_observed[rows], h, gains).items():
            pooled.setdefault(key, []).append(errors)
    if not pooled:
        print(f"no episode has more than {h} frames: no {h}-step residual")
        return
    windows = sum(len(x) for x in pooled["commanded"])
    print(f"palm-path residual against the observed palm over a {h}-step horizon, {windows} windows "
          f"(every start frame), cm: mean / max (mean of the window's last step)")
    labels = {"commanded": "FK of the commanded targets (scored today)", "held": "the palm held where it is"}
    for key, parts in pooled.items():
        errors = np.concatenate(parts)
        label = labels.get(key, f"FK of the servo rollout, gains {key.removeprefix('servo ')}")
        print(f"  {label:<52} {100 * errors.mean():5.1f} / {100 * errors.max():5.1f}  ({100 * errors[:, -1].mean():.1f})")


if __name__ == "__main__":
    main()
