"""Data-parallel training equals 1-process training at the same global batch.

``torchrun --nproc_per_node=W lerobot-train --batch_size=B`` (LeRobot's accelerate path; gloo on
CPU, NCCL on GPUs) gives rank r rows [r*B, (r+1)*B) of each global batch of W*B samples (LeRobot's
EpisodeAwareSampler order, sharded by accelerate), seeds every rank alike, averages the ranks'
gradients (DDP) and their logged losses. GeoDiff draws each step's noise and diffusion steps for
the whole global batch on every rank and keeps its rows (``GeodiffModel.training_noise``), and
scales its weighted batch means (the physics terms, eqs. 15-17) to the global batch's
(``_data_parallel_factors``), so the W-process loss and gradient are the 1-process ones up to
float rounding (the all-reduce adds the ranks' gradients in another order than one backward).
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

from .conftest import make_config, make_stats
from .test_policy import _batch

BIN = Path(sys.executable).parent
WORLD = 2
GLOBAL_BATCH = 4
# L_goal as eq. 16 prints it: positive on these random rows (the demo-referenced default can be 0 on
# all four), so its data-parallel share is checked; the reference does not enter the averaging.
CONFIG = dict(goal_loss_reference="none")


def _rank_loss(rank: int, work: str, port: int) -> None:
    """One rank: this rank's rows of the saved batch, seeded as lerobot-train seeds every rank."""
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=WORLD)
    try:
        torch.set_num_threads(1)
        saved = torch.load(Path(work) / "inputs.pt", weights_only=False)
        policy = GeodiffPolicy(make_config(**CONFIG), dataset_stats=make_stats())
        policy.load_state_dict(saved["state"])
        rows = slice(rank * GLOBAL_BATCH // WORLD, (rank + 1) * GLOBAL_BATCH // WORLD)
        batch = {k: v[rows] for k, v in saved["batch"].items()}
        torch.manual_seed(1 if rank == 0 else 99)  # rank 1's own stream: the policy takes rank 0's
        loss, logs = policy.forward(batch)
        loss.backward()
        # What DDP and LeRobot's loggers do: average the gradients and the logged terms over ranks.
        grads = {}
        for name, p in policy.named_parameters():
            if p.grad is not None:
                dist.all_reduce(p.grad)
                grads[name] = p.grad / WORLD
        values = torch.tensor([loss.item()] + [logs[k] for k in sorted(logs)], dtype=torch.float64)
        dist.all_reduce(values)
        if rank == 0:
            torch.save({"grads": grads, "values": values / WORLD, "names": ["loss"] + sorted(logs)},
                       Path(work) / "ranks.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_ranks_give_the_global_batch_loss_and_gradient(tmp_path):
    """Two gloo ranks, each with half of a batch of 4 (rank 1 seeded apart) -> the averaged loss,
    logged terms and gradients of one process on the whole batch (physics terms included), to
    float rounding."""
    cfg = make_config(**CONFIG)
    assert cfg.physics_loss_active
    torch.manual_seed(0)
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    batch = _batch(cfg, np.random.default_rng(0), batch_size=GLOBAL_BATCH)
    # Rows of the second half far from the first: per-rank weighted means differ from the global one.
    batch["observation.state"][2:, :, 2] += 0.1
    torch.save({"state": policy.state_dict(), "batch": batch}, tmp_path / "inputs.pt")

    torch.manual_seed(1)
    loss, logs = policy.forward(dict(batch))
    loss.backward()
    assert logs["loss_cont"] > 0 and logs["loss_goal"] > 0

    torch.multiprocessing.spawn(_rank_loss, args=(str(tmp_path), _free_port()), nprocs=WORLD, join=True)
    ranks = torch.load(tmp_path / "ranks.pt", weights_only=False)
    expected = torch.tensor([loss.item()] + [logs[k] for k in sorted(logs)], dtype=torch.float64)
    assert ranks["names"] == ["loss"] + sorted(logs)
    torch.testing.assert_close(ranks["values"], expected, rtol=1e-5, atol=1e-7)
    grads = {name: p.grad for name, p in policy.named_parameters() if p.grad is not None}
    assert ranks["grads"].keys() == grads.keys()
    for name, grad in grads.items():
        # float32 sums in another order: ~1e-7 to 1.3e-6 of the largest entry measured (a rank that
        # did not average would be off by ~50 %).
        torch.testing.assert_close(ranks["grads"][name], grad, rtol=1e-4, atol=5e-6 * grad.abs().max().item() + 1e-9,
                                   msg=lambda m, name=name: f"{name}: {m}")


# ---- the real commands ------------------------------------------------------------------------

_STEP = re.compile(r"step:(\d+) .*? loss:([0-9.]+) grdn:([0-9.]+)")


def _run(args: list[str], cwd: Path, timeout: int = 600) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    out = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{args[0]} failed:\n{out.stdout[-4000:]}\n{out.stderr[-6000:]}"
    return out.stdout + out.stderr


def _logged_steps(log: str) -> dict[int, tuple[float, float]]:
    return {int(m[1]): (float(m[2]), float(m[3])) for m in _STEP.finditer(log)}


@pytest.mark.slow  # ~70-110 s on 2 shared cores: two trainings (one of two processes), five evaluations
def test_torchrun_two_processes_train_like_one_and_evaluate(tmp_path):
    """``torchrun --nproc_per_node=2 lerobot-train --batch_size=2`` against ``lerobot-train
    --batch_size=4`` (same seed, EMA on): both finish; the logged loss and gradient norm of every
    step agree to the log's rounding (3 decimals: 1.5e-3 covers two roundings and float error); the
    live and the averaged (EMA) weights after 6 steps agree to 1e-5 (float rounding of the
    all-reduce, ~1e-7 a step, grown by Adam's normalised steps), with an in-training evaluation
    at step 3 in both; the 2-process checkpoint loads in lerobot-eval and rolls out."""
    from safetensors.torch import load_file

    from .synthetic_data import make_synthetic_dataset

    root = tmp_path / "dataset"
    make_synthetic_dataset(root, num_points=64)
    common = ["--policy.type=geodiff", "--dataset.repo_id=local/geodiff_tiny", f"--dataset.root={root}",
              "--policy.pointcloud_num_points=64", "--policy.device=cpu", "--policy.push_to_hub=false",
              "--steps=6", "--num_workers=0", "--log_freq=1", "--save_freq=6", "--trackio.enable=false",
              "--seed=1", "--ema.type=warmup"]
    # Both evaluate in training at step 3 (under DDP rank 0 rolls out the EMA weights while rank 1
    # waits; its RNG moves on alone, and the policy's noise takes rank 0's state on every rank).
    common += ["--env.type=metaworld_pc", "--env.task=pick-place-v3", "--env.num_points=64", "--env.episode_length=4",
               "--env_eval_freq=3", "--eval.n_episodes=1", "--eval.batch_size=1"]
    one = _run([str(BIN / "lerobot-train"), *common, "--batch_size=4", f"--output_dir={tmp_path / 'one'}"], tmp_path)
    two = _run([str(BIN / "torchrun"), f"--nproc_per_node={WORLD}", "--standalone", str(BIN / "lerobot-train"),
                *common, "--batch_size=2", f"--output_dir={tmp_path / 'two'}"], tmp_path)
    assert "Effective batch size: 2 x 2 dp workers" in two
    assert two.count("Suite overall aggregated") == 2, "the in-training evaluations did not run"
    steps_one, steps_two = _logged_steps(one), _logged_steps(two)
    assert sorted(steps_one) == sorted(steps_two) == list(range(1, 7))
    for step in steps_one:
        assert np.allclose(steps_one[step], steps_two[step], rtol=0, atol=1.5e-3), (step, steps_one[step], steps_two[step])

    for folder in ("pretrained_model", "pretrained_model_ema"):
        a = load_file(tmp_path / "one" / "checkpoints" / "last" / folder / "model.safetensors")
        b = load_file(tmp_path / "two" / "checkpoints" / "last" / folder / "model.safetensors")
        assert a.keys() == b.keys()
        worst = max((a[k].double() - b[k].double()).abs().max().item() for k in a)
        assert worst < 1e-5, (folder, worst)

    eval_dir = tmp_path / "eval"
    _run([str(BIN / "lerobot-eval"), f"--policy.path={tmp_path / 'two' / 'checkpoints' / 'last' / 'pretrained_model_ema'}",
          "--policy.device=cpu", "--env.type=metaworld_pc", "--env.task=pick-place-v3", "--env.num_points=64",
          "--env.episode_length=4", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={eval_dir}"], tmp_path)
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
