"""Pinned actions of a saved tiny GeoDiff checkpoint (LeRobot-style regression artifact).

``tests/artifacts/regression_checkpoint/`` holds a tiny policy with its processors, a fixed
observation batch and the actions the policy selected for it under a fixed seed, written by
``tests/artifacts/make_regression_checkpoint.py``. Reloading it must give the same actions: a
refactor that changes what a saved policy does (conditioning, sampling, selection, processors,
loading) fails here.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch

ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
# Float rounding of 10 DDIM steps across torch / LeRobot versions and U-Net paths (eager / the TorchScript
# trace used before issue 42): the actions pinned under LeRobot 0.6.1 / torch 2.11 come back within
# 1.3e-5 on LeRobot 0.7.1 / torch 2.15; a changed behaviour moves them by > 1e-2.
ATOL = 5e-5


def _script():
    spec = importlib.util.spec_from_file_location("make_regression_checkpoint", ARTIFACTS / "make_regression_checkpoint.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_saved_checkpoint_reproduces_its_pinned_actions():
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

    script = _script()
    expected = torch.load(script.ARTIFACT_DIR / "expected.pt", weights_only=False)
    policy = GeodiffPolicy.from_pretrained(script.ARTIFACT_DIR)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(script.ARTIFACT_DIR))
    actions = script.select_actions(policy, pre, post, expected["steps"])
    assert actions.shape == expected["actions"].shape == (6, 2, 4)
    torch.testing.assert_close(actions, expected["actions"], rtol=0, atol=ATOL)


def test_a_fresh_policy_from_the_script_matches_the_saved_one():
    """The same construction today gives the same weights and actions (catches init changes)."""
    script = _script()
    expected = torch.load(script.ARTIFACT_DIR / "expected.pt", weights_only=False)
    policy, pre, post = script.make_policy_and_processors()
    torch.testing.assert_close(script.select_actions(policy, pre, post, expected["steps"]), expected["actions"],
                               rtol=0, atol=ATOL)
