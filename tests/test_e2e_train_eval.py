"""End to end through the real commands: tiny dataset -> lerobot-train -> lerobot-eval (offline)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from .synthetic_data import make_synthetic_dataset

BIN = Path(sys.executable).parent


def _run(args: list[str], cwd: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "TRACKIO_DIR": str(cwd / "trackio")}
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
            "--trackio.enable=true",
            "--trackio.push_to_hub=false",
            f"--output_dir={train_dir}",
        ],
        cwd=tmp_path,
    )
    log = out.stdout + out.stderr
    for term in ("loss_recon", "loss_phys", "loss_cont", "loss_goal", "loss_col"):
        assert f"{term}:" in log, f"{term} not logged by lerobot-train"
    # LeRobot 0.7 tracks runs with trackio; kept local (TRACKIO_DIR, push_to_hub=false).
    tracked = [p for p in (tmp_path / "trackio").rglob("*") if p.is_file() and b"loss_col" in p.read_bytes()]
    assert tracked, "loss terms not in the trackio run"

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


def test_ema_trains_evaluates_averaged_weights_saves_and_resumes(tmp_path):
    """``lerobot-train --ema.type=warmup`` (LeRobot 0.7): each checkpoint holds the live weights in
    ``pretrained_model`` and the averages in ``pretrained_model_ema`` (what to evaluate and deploy);
    the in-training evaluation on metaworld_pc runs; ``--resume`` continues the average (its update
    count) instead of restarting it; ``lerobot-eval`` rolls out ``pretrained_model_ema``."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    root = tmp_path / "dataset"
    make_synthetic_dataset(root, num_points=64)
    train_dir = tmp_path / "train"
    common = ["--policy.device=cpu", "--policy.push_to_hub=false", "--num_workers=0", "--log_freq=1"]
    out = _run([
        str(BIN / "lerobot-train"), "--policy.type=geodiff", "--dataset.repo_id=local/geodiff_tiny",
        f"--dataset.root={root}", "--policy.pointcloud_num_points=64", "--ema.type=warmup", *common,
        "--steps=4", "--batch_size=4", "--save_freq=2", "--trackio.enable=false",
        "--env.type=metaworld_pc", "--env.task=pick-place-v3", "--env.num_points=64", "--env.episode_length=4",
        "--env_eval_freq=4", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={train_dir}",
    ], cwd=tmp_path)
    step4 = train_dir / "checkpoints" / "000004"
    live = load_file(step4 / "pretrained_model" / "model.safetensors")
    averaged = load_file(step4 / "pretrained_model_ema" / "model.safetensors")
    assert live.keys() == averaged.keys()
    assert any(not torch.equal(live[k], averaged[k]) for k in live), "pretrained_model_ema holds the live weights"
    for name in ("config.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (step4 / "pretrained_model_ema" / name).is_file(), name
    with safe_open(step4 / "training_state" / "ema_state.safetensors", framework="pt") as f:
        assert f.metadata()["num_updates"] == "4"
    assert "Suite overall aggregated" in out.stdout + out.stderr, "the in-training evaluation did not run"

    _run([str(BIN / "lerobot-train"), f"--config_path={step4 / 'pretrained_model' / 'train_config.json'}",
          "--resume=true", "--steps=6", "--env_eval_freq=0"], cwd=tmp_path)
    with safe_open(train_dir / "checkpoints" / "000006" / "training_state" / "ema_state.safetensors", framework="pt") as f:
        assert f.metadata()["num_updates"] == "6"  # continued, not restarted

    eval_dir = tmp_path / "eval"
    _run([
        str(BIN / "lerobot-eval"), f"--policy.path={train_dir / 'checkpoints' / 'last' / 'pretrained_model_ema'}",
        "--policy.device=cpu", "--env.type=metaworld_pc", "--env.task=pick-place-v3", "--env.num_points=64",
        "--env.episode_length=4", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={eval_dir}",
    ], cwd=tmp_path)
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert list((eval_dir / "videos").rglob("*.mp4")), "lerobot-eval drew no video from the env's frames"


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
            "--batch_size=4", "--num_workers=0", "--log_freq=1", "--save_freq=2", "--trackio.enable=false",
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
