"""The code paths a GPU takes, run on the CPU: autocast, the meta device and a mocked device.

No GPU is needed: CPU autocast (bf16 / fp16) runs the mixed-precision arithmetic, the meta device
catches a tensor created on the wrong device (it mixes with nothing but meta tensors), and the
lazy report / counters are checked for host copies during a decision."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

from .conftest import make_config, make_stats
from .test_policy import _batch


@pytest.fixture
def policy():
    policy = GeodiffPolicy(make_config(), dataset_stats=make_stats())
    return policy


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_training_step_under_cpu_autocast(policy, dtype):
    batch = _batch(policy.config, np.random.default_rng(0), batch_size=4)
    policy.train()
    with torch.autocast("cpu", dtype=dtype):
        loss, logs = policy.forward(batch)
    loss.backward()
    assert torch.isfinite(loss) and all(np.isfinite(v) for v in logs.values())
    grads = [p.grad for p in policy.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_decision_under_cpu_autocast(policy):
    batch = _batch(policy.config, np.random.default_rng(1), batch_size=2, with_action=False)
    policy.eval()
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        actions = policy.predict_action_chunk(batch)
    assert actions.shape == (2, policy.config.n_action_steps, 4) and torch.isfinite(actions).all()


def test_caller_noise_follows_the_model_device(policy):
    """Noise made on the CPU for a model on another device (meta here) is moved to it."""
    model = policy.diffusion.to("meta")
    cfg = model.config
    cond = torch.empty(3, model.unet.down_modules[0][0].cond_encoder[-1].in_features - cfg.diffusion_step_embed_dim,
                       device="meta")
    noise = torch.randn(3, cfg.horizon, 4)  # CPU
    with torch.no_grad():
        sample = model.conditional_sample(3, global_cond=cond, noise=noise)
    assert sample.device.type == "meta" and sample.shape == (3, cfg.horizon, 4)
    assert model.goal_point_offset(sample).device.type == "meta"


def test_a_decision_copies_nothing_to_the_host_until_read(policy, monkeypatch):
    """The report stays on the model's device and the counters add up there; reading
    ``last_selection`` / ``selection_stats`` copies them once."""
    batch = _batch(policy.config, np.random.default_rng(2), batch_size=2, with_action=False)
    policy.eval()
    copies = []
    original = torch.Tensor.cpu
    monkeypatch.setattr(torch.Tensor, "cpu", lambda self, *a, **k: copies.append(1) or original(self, *a, **k))
    with torch.inference_mode():
        policy.predict_action_chunk(batch)
        policy.predict_action_chunk(batch)
    assert copies == []
    report = policy.last_selection
    assert copies and report["candidates"].device.type == "cpu" and report["chosen"].shape == (2,)
    assert policy.selection_stats["decisions"] == 4
    assert policy.last_selection is report  # copied once
