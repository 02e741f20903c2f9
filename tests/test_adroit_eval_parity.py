"""Eval/dataset parity on Adroit (issue 44): the observation a policy gets in ``lerobot-eval`` is the
dataset's frame, at every step of a replayed demo.

A tiny MPPI door demo (the tiny-adroit planner: 8 samples, horizon 8, no retries, no success
required; 1 episode of 10 steps, 128-point clouds from 64 x 64 depth) is recorded with the
project's generator, which renders frame t from the saved MuJoCo state before action t
(``set_physics_state``: ``mj_setState`` + ``mj_forward``). The evaluation env is built the way
``lerobot-eval`` builds it (``make_env`` on an ``adroit_pc`` config with the dataset's env
settings, ``prepare_canonical_observation`` on its observations), reset with the episode's layout
seed from ``meta/geodiff.json``, and driven with the dataset's actions. At every step the state,
the cloud and its robot mask are bit-identical to the frame, and so are the reward and the
success flag; the geometry features the policy's preprocessor computes from the env's cloud
(``GeometricFeaturesProcessorStep``, the dataset's clustering parameters) equal the recorded
``observation.geometry`` to float32 round-off (1e-6; the recorder uses the numpy
``geometric_feature_vector``, the processor the batched torch one).

Without the ``mj_forward`` in ``AdroitPointCloudEnv.step`` the palm (``agent_pos[:3]``) and the
geom poses behind the robot mask lag ``qpos`` by one 2 ms substep and the state differs from
step 1 on (checked by reverting it).
"""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import prepare_canonical_observation

import lerobot_geodiff  # noqa: F401  (registers the env type)
from lerobot_geodiff.data.adroit_dataset import (
    AdroitDemoConfig,
    generate_adroit_dataset,
)
from lerobot_geodiff.data.adroit_expert import MPPIConfig
from lerobot_geodiff.data.generator import load_geodiff_meta
from lerobot_geodiff.features import (
    OBS_GEOMETRY,
    OBS_POINTCLOUD,
    OBS_POINTCLOUD_ROBOT_MASK,
)
from lerobot_geodiff.processor_geodiff import GeometricFeaturesProcessorStep

REPO_ID = "local/adroit_parity_door"
STEPS = 10


@pytest.fixture(scope="module")
def parity_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("adroit_parity") / "door"
    generate_adroit_dataset(AdroitDemoConfig(
        task="door", output=root, repo_id=REPO_ID, episodes_per_task=1, candidate_factor=1, max_steps=STEPS,
        expert_retries=0, mppi=MPPIConfig(num_samples=8, horizon=8), require_success=False,
        num_points=128, depth_size=64, show_progress=False,
    ))
    return root


def test_eval_observations_equal_the_dataset_frames_on_a_replayed_demo(parity_dataset):
    meta = load_geodiff_meta(parity_dataset)
    (episode,) = meta["episodes"]
    env_meta = meta["env"]
    assert env_meta["type"] == "adroit_pc"
    settings = {key: env_meta[key] for key in ("num_points", "camera_names", "depth_height", "depth_width",
                                                "geometry_obs", "episode_length", "terminate_on_success")}
    config = make_env_config("adroit_pc", task=env_meta["task"], video=False, **settings)

    table = LeRobotDataset(REPO_ID, root=parity_dataset).hf_dataset.with_format("numpy")[:]
    rows = np.asarray(table["episode_index"]).reshape(-1) == episode["episode_index"]
    frames = {key: np.asarray(table[key])[rows] for key in
              ("observation.state", OBS_POINTCLOUD, OBS_POINTCLOUD_ROBOT_MASK, OBS_GEOMETRY, "action",
               "next.reward", "next.success")}
    length = len(frames["action"])
    assert length == episode["length"] == STEPS

    geometry_step = GeometricFeaturesProcessorStep(geometry_params=meta["geometry_params"])
    vec_env = make_env(config, n_envs=1)[env_meta["task"]][0]
    try:
        observation, _ = vec_env.reset(seed=[int(episode["seed"])])
        for t in range(length):
            batch = geometry_step.observation(prepare_canonical_observation(observation))
            for key in ("observation.state", OBS_POINTCLOUD, OBS_POINTCLOUD_ROBOT_MASK):
                got, want = batch[key][0].numpy(), frames[key][t]
                assert got.dtype == want.dtype and got.shape == want.shape, (t, key)
                # Bit-identical: the same float32 numbers.
                np.testing.assert_array_equal(got, want, err_msg=f"step {t}: {key}")
            np.testing.assert_allclose(batch[OBS_GEOMETRY][0].numpy(), frames[OBS_GEOMETRY][t], rtol=0, atol=1e-6,
                                       err_msg=f"step {t}: {OBS_GEOMETRY}")
            observation, reward, terminated, truncated, info = vec_env.step(frames["action"][t][None])
            assert np.float32(reward[0]) == frames["next.reward"][t].item(), t
            assert bool(info["is_success"][0]) == bool(frames["next.success"][t].item()), t
            if t + 1 < length:
                assert not (terminated[0] or truncated[0]), t
    finally:
        vec_env.close()
    assert torch.is_tensor(batch["observation.state"])  # the canonical (policy-side) batch was compared
