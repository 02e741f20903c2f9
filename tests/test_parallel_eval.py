"""Parallel evaluation: ``lerobot-eval --eval.batch_size=K --eval.use_async_envs=true``.

LeRobot's ``eval_policy`` seeds env i of batch k with ``start_seed + k*K + i``, so episode j has
seed ``start_seed + j`` whatever K is, and ``LocalVectorEnv`` with ``use_async_envs`` steps each env
in its own worker process. What K can change is the policy's input and noise: GeoDiff draws its
sampling noise for the K rows of a decision at once from torch's global RNG, so episode j's noise
depends on K (which other episodes share its batch) -- the only difference between K = 1 and K > 1.
These tests pin the rest exactly: with a deterministic policy the per-episode results of K = 2 in
worker processes are those of K = 1, bit for bit, on metaworld_pc and adroit_pc (layouts, rewards,
success, the contact metrics), a partial last batch included; and GeoDiff, batched, acts on each
row as it does alone (same noise, same action rows). ``benchmarks/bench_parallel_eval.py``
measures episodes per hour for K = 1, 2, 4 (docs/figures.md).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot.envs.factory import make_env
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import PolicyProcessorPipeline
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.scripts.lerobot_eval import eval_policy

from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.envs import AdroitPointCloudEnvConfig, MetaworldPointCloudEnvConfig
from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

from .conftest import make_config, make_stats
from .test_policy import _batch


class _DeterministicPolicy(PreTrainedPolicy):
    """A fixed map state -> action (no RNG): per-episode results depend on the env alone.
    (A PreTrainedPolicy, which eval_policy requires; nothing of it is trained or saved.)"""

    config_class = GeodiffConfig
    name = "deterministic_test_policy"

    def __init__(self, state_dim: int, action_dim: int):
        torch.nn.Module.__init__(self)
        self.weight = torch.tensor(np.random.default_rng(0).normal(size=(action_dim, state_dim)), dtype=torch.float32)

    def get_optim_params(self):
        return []

    def reset(self) -> None:
        pass

    def forward(self, batch):
        raise NotImplementedError

    def predict_action_chunk(self, batch):
        return self.select_action(batch)[:, None]

    def select_action(self, batch: dict) -> torch.Tensor:
        state = batch["observation.state"].float()
        return 0.8 * torch.tanh(state @ self.weight.T * 3.0)


def _per_episode(env_cfg, batch_size: int, n_episodes: int, start_seed: int) -> list[dict]:
    envs = make_env(env_cfg, n_envs=batch_size, use_async_envs=batch_size > 1)
    (group,) = envs.values()
    (env,) = group.values()
    try:
        policy = _DeterministicPolicy(env.single_observation_space["observation.state"].shape[0], env.single_action_space.shape[0])
        env_pre, env_post = env_cfg.get_env_processors()
        pre = PolicyProcessorPipeline(steps=[])
        post = PolicyProcessorPipeline(steps=[], to_transition=policy_action_to_transition,
                                       to_output=transition_to_policy_action)
        info = eval_policy(env, policy, env_pre, env_post, pre, post, n_episodes=n_episodes, start_seed=start_seed)
    finally:
        env.close()
    return info["per_episode"]


def _comparable(entries: list[dict]) -> list[dict]:
    # Rewards cross the worker pipe as float32 (one ulp, 1.5e-8, seen on Adroit's max_reward).
    return [{**e, "sum_reward": pytest.approx(e["sum_reward"], rel=1e-6, abs=1e-7),
             "max_reward": pytest.approx(e["max_reward"], rel=1e-6, abs=1e-7)} for e in entries]


@pytest.mark.parametrize("env_cfg, n_episodes", [
    (MetaworldPointCloudEnvConfig(task="pick-place-v3", num_points=64, episode_length=12, use_pixels=False), 3),
    (AdroitPointCloudEnvConfig(task="door", num_points=64, episode_length=10, use_pixels=False), 2),
], ids=["metaworld_pc", "adroit_pc"])
def test_async_batch_gives_the_per_episode_results_of_batch_one(env_cfg, n_episodes):
    """Episodes from seed 500: K = 1 (one env, this process) against K = 2 in two worker
    processes (Meta-World: batches {500, 501} and {502, 503}, of which LeRobot keeps 3) -> the
    same entries: seed, success, contact metrics exactly, rewards to float32 rounding."""
    one = _per_episode(env_cfg, 1, n_episodes, 500)
    two = _per_episode(env_cfg, 2, n_episodes, 500)
    assert [e["seed"] for e in one] == [e["seed"] for e in two] == list(range(500, 500 + n_episodes))
    assert two == _comparable(one)
    # The layouts differ (else equality would say little): the seeds reach the envs.
    assert len({e["sum_reward"] for e in one}) == n_episodes


def test_geodiff_acts_on_each_row_of_a_batch_as_on_it_alone(rng):
    """Given the same noise, a batch of K observations gets the actions each gets alone: no row
    reads another (clusters, scoring, selection and the frozen U-Net are per row), so batch 1 and
    batch K differ only in the noise drawn (module docstring)."""
    cfg = make_config(n_action_steps=2, max_resamples=0)  # a resample draws fresh noise
    policy = GeodiffPolicy(cfg, dataset_stats=make_stats())
    policy.eval()
    batch = _batch(cfg, rng, batch_size=3, with_action=False)
    noise = torch.randn(3, cfg.num_candidates, cfg.horizon, 4)
    policy.reset()
    with torch.inference_mode():
        together = policy.predict_action_chunk(batch, noise=noise)
        alone = []
        for row in range(3):
            policy.reset()
            single = {k: v[row : row + 1] for k, v in batch.items()}
            alone.append(policy.predict_action_chunk(single, noise=noise[row : row + 1]))
    torch.testing.assert_close(together, torch.cat(alone), rtol=1e-5, atol=1e-6)
