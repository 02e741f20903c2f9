"""A new user's first commands: ``--help`` of lerobot-train and lerobot-eval with GeoDiff's
policy configs and env types. LeRobot's parser turns each config field's comment into argparse
help, and argparse reads a percent sign there as a format code (it crashed ``--help`` once)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _cli(name: str) -> str:
    found = shutil.which(name, path=str(Path(sys.executable).parent)) or shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed next to {sys.executable}")
    return found


@pytest.mark.parametrize(
    "command, expected",
    [
        (["lerobot-train", "--policy.type=geodiff", "--help"], ["--ema.type", "--policy.lambda_smooth", "--policy.num_candidates"]),
        (["lerobot-train", "--config_path=configs/policy/dp3_style.json", "--help"], ["--ema.type", "--dataset.repo_id"]),
        (["lerobot-eval", "--env.type=metaworld_pc", "--help"], ["--env.task", "--env.obstacle", "--eval.n_episodes"]),
        (["lerobot-eval", "--env.type=adroit_pc", "--help"], ["--env.task"]),
    ],
    ids=["train-geodiff", "train-dp3_style", "eval-metaworld_pc", "eval-adroit_pc"],
)
def test_help_prints_every_option(command, expected):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run([_cli(command[0]), *command[1:]], cwd=REPO_ROOT, env=env, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    for option in expected:
        assert option in result.stdout, f"{option} missing from `{' '.join(command)}`"
