"""End to end through the real commands: tiny dataset -> lerobot-train -> lerobot-eval (offline)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .synthetic_data import make_synthetic_dataset

BIN = Path(sys.executable).parent


def _run(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "WANDB_MODE": "offline", "WANDB_DIR": str(cwd), "WANDB_SILENT": "true"}
    out = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"{args[0]} failed:\n{out.stdout[-4000:]}\n{out.stderr[-6000:]}"
    return out


def test_lerobot_train_then_lerobot_eval(tmp_path):
    root = tmp_path / "dataset"
    make_synthetic_dataset(root, num_points=64)
    train_dir = tmp_path / "train"
    out = _run(
        [
            str(BIN / "lerobot-train"),
            "--policy.type=geodiff",
            "--dataset.repo_id=local/geodiff_tiny",
            f"--dataset.root={root}",
            "--policy.pointcloud_num_points=64",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            "--steps=3",
            "--batch_size=4",
            "--num_workers=0",
            "--log_freq=1",
            "--save_freq=3",
            "--wandb.enable=true",
            "--wandb.mode=offline",
            f"--output_dir={train_dir}",
        ],
        cwd=tmp_path,
    )
    log = out.stdout + out.stderr
    for term in ("loss_recon", "loss_phys", "loss_cont", "loss_goal", "loss_col"):
        assert f"{term}:" in log, f"{term} not logged by lerobot-train"
    wandb_runs = list(tmp_path.rglob("run-*.wandb"))
    assert wandb_runs and b"loss_col" in wandb_runs[0].read_bytes(), "loss terms not in the wandb run"

    model_dir = train_dir / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((model_dir / "config.json").read_text())
    assert config["type"] == "geodiff"
    # sigma_s and d_max come from the dataset's meta/geodiff.json and travel with the checkpoint.
    assert (config["sigma_s"], config["d_max"]) == (0.002, 0.6)
    preprocessor = json.loads((model_dir / "policy_preprocessor.json").read_text())
    assert "geodiff_geometric_features" in {step.get("registry_name") for step in preprocessor["steps"]}

    eval_dir = tmp_path / "eval"
    _run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={model_dir}",
            "--policy.device=cpu",
            "--env.type=metaworld_pc",
            "--env.task=pick-place-v3",
            "--env.num_points=64",
            "--env.episode_length=12",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            f"--output_dir={eval_dir}",
        ],
        cwd=tmp_path,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]  # LeRobot 0.6's multi-task eval schema; no fallback to other layouts
    assert overall["n_episodes"] == 1 and info["per_group"]["pick-place-v3"]["n_episodes"] == 1
    # A 3-step policy cannot place the puck within 12 steps: an eval that reports success is broken.
    assert overall["pc_success"] == 0.0
    assert math.isfinite(overall["avg_sum_reward"]) and overall["avg_sum_reward"] > 0  # Meta-World's dense reward


@pytest.mark.slow  # 50-65 s on 2 shared cores (generation, two CLI start-ups)
def test_depth_only_dataset_trains_and_evaluates_from_depth(tmp_path):
    """Depth-only Meta-World demos (no cloud in the data) -> lerobot-train with no depth flags (the
    depth maps and meta/geodiff_calibration.json are found) -> lerobot-eval on an env that emits
    raw depth frames and no cloud, so the checkpoint's preprocessor builds every cloud."""
    from lerobot_geodiff.data import DemoGenerationConfig, generate_metaworld_dataset

    root = tmp_path / "dataset"
    generate_metaworld_dataset(DemoGenerationConfig(
        tasks=["pick-place-v3"], output=root, repo_id="local/mw_depth", episodes_per_task=1, candidate_factor=1,
        max_steps=60, geometry_obs="depth", show_progress=False,
    ))
    train_dir = tmp_path / "train"
    _run(
        [
            str(BIN / "lerobot-train"), "--policy.type=geodiff", "--dataset.repo_id=local/mw_depth",
            f"--dataset.root={root}", "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=2",
            "--batch_size=4", "--num_workers=0", "--log_freq=1", "--save_freq=2", "--wandb.enable=false",
            f"--output_dir={train_dir}",
        ],
        cwd=tmp_path,
    )
    model_dir = train_dir / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((model_dir / "config.json").read_text())
    assert config["depth_keys"] == ["observation.images.corner2_depth"]
    assert "observation.pointcloud" not in json.loads((root / "meta" / "info.json").read_text())["features"]
    steps = json.loads((model_dir / "policy_preprocessor.json").read_text())["steps"]
    depth = next(step for step in steps if step.get("registry_name") == "geodiff_depth_to_pointcloud")
    calibration = json.loads((root / "meta" / "geodiff_calibration.json").read_text())
    assert depth["config"]["calibration"] == calibration  # the rollout needs no separate file

    eval_dir = tmp_path / "eval"
    _run(
        [
            str(BIN / "lerobot-eval"), f"--policy.path={model_dir}", "--policy.device=cpu",
            "--env.type=metaworld_pc", "--env.task=pick-place-v3", "--env.geometry_obs=depth",
            "--env.episode_length=12", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={eval_dir}",
        ],
        cwd=tmp_path,
    )
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 1 and overall["pc_success"] == 0.0
    assert math.isfinite(overall["avg_sum_reward"]) and overall["avg_sum_reward"] > 0
