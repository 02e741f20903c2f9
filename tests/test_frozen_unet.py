"""The frozen TorchScript U-Net of CPU sampling (``GeodiffConfig.frozen_inference_unet``).

It must sample what the eager U-Net samples (to 5e-5 normalized action units, float rounding), be
the module actually called, be traced again when the weights change, and stay out of the state
dict, training and autograd.
"""

from __future__ import annotations

import copy

import torch

from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

from .conftest import make_config, make_stats

TOLERANCE = 5e-5  # normalized action units after 10 DDIM steps (float rounding; a stale trace: > 0.1)


def _model(**overrides):
    policy = GeodiffPolicy(make_config(**overrides), dataset_stats=make_stats())
    policy.eval()
    return policy, policy.diffusion


def _sample(model, frozen: bool, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    model.config.frozen_inference_unet = frozen
    with torch.inference_mode():  # as lerobot-eval's rollout
        return model.conditional_sample(noise.shape[0], global_cond=cond, noise=noise.clone())


def _inputs(model, batch_size: int = 5):
    generator = torch.Generator().manual_seed(0)
    cfg = model.config
    noise = torch.randn(batch_size, cfg.horizon, cfg.action_feature.shape[0], generator=generator)
    cond_dim = model.unet.down_modules[0][0].cond_encoder[-1].in_features - cfg.diffusion_step_embed_dim
    return noise, torch.randn(batch_size, cond_dim, generator=generator)


def test_frozen_unet_samples_what_the_eager_unet_samples_and_is_called():
    policy, model = _model()
    noise, cond = _inputs(model)
    eager = _sample(model, False, noise, cond)
    assert model._frozen_unet.module is None
    frozen = _sample(model, True, noise, cond)
    assert isinstance(model._frozen_unet.module, torch.jit.ScriptModule)
    assert (frozen - eager).abs().max() <= TOLERANCE
    # One trace serves other batch sizes (resampled rows, several envs).
    assert (_sample(model, True, noise[:2], cond[:2]) - _sample(model, False, noise[:2], cond[:2])).abs().max() <= TOLERANCE
    assert not any("frozen" in key for key in policy.state_dict())
    assert copy.deepcopy(policy).diffusion._frozen_unet.module is None


def test_frozen_unet_is_traced_again_after_a_weight_change():
    _, model = _model()
    noise, cond = _inputs(model)
    before = _sample(model, True, noise, cond)
    traced = model._frozen_unet.module
    with torch.no_grad():
        model.unet.final_conv[-1].weight.add_(0.5)  # an optimizer step does the same, in place
    eager = _sample(model, False, noise, cond)
    after = _sample(model, True, noise, cond)
    assert (eager - before).abs().max() > 0.1  # the change matters...
    assert (after - eager).abs().max() <= TOLERANCE  # ...and the frozen path follows it
    assert model._frozen_unet.module is not traced


def test_training_and_autograd_use_the_eager_unet():
    policy, model = _model()
    noise, cond = _inputs(model)
    timestep = torch.zeros(noise.shape[0], dtype=torch.long)
    with torch.no_grad():
        assert model._sampling_unet(noise, timestep, cond) is not model.unet  # eval, no autograd: frozen
    assert model._sampling_unet(noise, timestep, cond) is model.unet  # autograd on
    policy.train()
    with torch.no_grad():
        assert model._sampling_unet(noise, timestep, cond) is model.unet
    policy.eval()
    model.config.frozen_inference_unet = False
    with torch.no_grad():
        assert model._sampling_unet(noise, timestep, cond) is model.unet


def test_ema_swaps_are_followed_by_the_frozen_unet():
    """LeRobot 0.7's EMA (``lerobot.optim.ema.EMA.average_parameters``, what lerobot-train's
    in-training evaluation and its ``pretrained_model_ema`` save use) copies the averages into the
    live parameters and back: the frozen path must sample the averaged weights inside and the live
    ones after (a stale trace would roll out the live weights while claiming the average)."""
    from lerobot.optim.ema import EMA, WarmupEMAConfig

    policy, model = _model()
    noise, cond = _inputs(model)
    live = _sample(model, True, noise, cond)
    ema = EMA(policy, WarmupEMAConfig())
    with torch.no_grad():
        for name, average in ema.averages.items():
            if name.startswith("diffusion.unet.final_conv"):
                average.add_(0.5)  # an average far from the live weights
    with ema.average_parameters(policy):
        averaged_frozen = _sample(model, True, noise, cond)
        averaged_eager = _sample(model, False, noise, cond)
    assert (averaged_eager - live).abs().max() > 0.1  # the averages matter...
    assert (averaged_frozen - averaged_eager).abs().max() <= TOLERANCE  # ...and the frozen path samples them
    assert (_sample(model, True, noise, cond) - live).abs().max() <= TOLERANCE  # live weights again after
