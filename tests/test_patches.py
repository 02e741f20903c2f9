"""The patches of lerobot_geodiff.patches: the frame cache reaches spawned workers and is applied
only for GeoDiff, lerobot-eval's checkpoint validation admits GeoDiff's derived features (and only
GeoDiff's), and each patch is version-gated."""

from __future__ import annotations

import torch

from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_reader import DatasetReader

from lerobot_geodiff import patches

from .synthetic_data import make_synthetic_dataset


def test_patches_can_be_disabled(monkeypatch):
    monkeypatch.setenv("GEODIFF_NO_LEROBOT_PATCHES", "1")
    assert patches.patch_dataset_reader_frame_cache() is False
    assert patches.patch_checkpoint_validation() is False
    assert patches.patch_pretrained_config_checks() is False


def test_spawned_worker_gets_the_patch(tmp_path):
    """lerobot-train spawns DataLoader workers: unpickling a dataset there applies the patch."""
    import pickle
    import subprocess
    import sys

    assert patches.patch_dataset_reads()["frame_cache"]  # what creating a GeodiffPolicy does
    make_synthetic_dataset(tmp_path / "ds", episodes=1, frames=8)
    dataset = LeRobotDataset("local/geodiff_tiny", root=tmp_path / "ds", delta_timestamps={"action": [0, 1 / 80]})
    dataset[0]  # create the reader and its cache in this process
    (tmp_path / "ds.pkl").write_bytes(pickle.dumps(dataset))
    code = (
        "import pickle, sys\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "assert not getattr(DatasetReader.get_items, '_geodiff_patch', False)\n"
        f"ds = pickle.loads(open({str(tmp_path / 'ds.pkl')!r}, 'rb').read())\n"
        "assert DatasetReader.get_items._geodiff_patch\n"
        "print(tuple(ds[0]['action'].shape))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "(2, 4)"


def test_a_plain_diffusion_policy_is_not_patched_and_geodiff_is():
    """Importing the plugin (as lerobot-train does for every lerobot_policy_* package) leaves
    LeRobot's dataset reads alone; creating a GeodiffPolicy installs the frame cache."""
    import subprocess
    import sys

    code = (
        "import lerobot_geodiff\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "from lerobot.configs import FeatureType, PolicyFeature\n"
        "from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig\n"
        "from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy\n"
        "cfg = DiffusionConfig(down_dims=(16, 32), diffusion_step_embed_dim=16, horizon=8, n_action_steps=4,\n"
        "    input_features={'observation.state': PolicyFeature(FeatureType.STATE, (4,)),\n"
        "                    'observation.environment_state': PolicyFeature(FeatureType.ENV, (4,))},\n"
        "    output_features={'action': PolicyFeature(FeatureType.ACTION, (4,))})\n"
        "DiffusionPolicy(cfg)\n"
        "flag = lambda: getattr(DatasetReader.get_items, '_geodiff_patch', False)\n"
        "assert not flag(), 'diffusion got patched'\n"
        "from tests.conftest import make_config, make_stats\n"
        "from lerobot_geodiff.modeling_geodiff import GeodiffPolicy\n"
        "GeodiffPolicy(make_config(), dataset_stats=make_stats())\n"
        "assert flag(), 'geodiff did not patch'\n"
        "print('ok')\n"
    )
    from pathlib import Path

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "ok"


def test_patches_are_gated_on_their_versions_and_warn(monkeypatch, caplog):
    import logging

    from lerobot.configs.policies import PreTrainedConfig
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    real_version = patches._version
    monkeypatch.setattr(patches, "_warned", set())
    monkeypatch.setattr(patches, "_version", lambda name: "9.9.9" if name in ("lerobot", "metaworld") else real_version(name))
    # Undo any earlier application so the gate is what decides.
    monkeypatch.setattr(DatasetReader, "get_items", getattr(DatasetReader.get_items, "__wrapped__", DatasetReader.get_items))
    import lerobot.envs.utils as envs_utils

    validate = envs_utils.validate_checkpoint
    monkeypatch.setattr(envs_utils, "validate_checkpoint", getattr(validate, "__wrapped__", validate))
    welds = SawyerMocapBase.reset_mocap_welds
    monkeypatch.setattr(SawyerMocapBase, "reset_mocap_welds", getattr(welds, "__wrapped__", welds))
    from_pretrained = PreTrainedConfig.__dict__["from_pretrained"].__func__
    monkeypatch.setattr(PreTrainedConfig, "from_pretrained",
                        classmethod(getattr(from_pretrained, "__wrapped__", from_pretrained)))
    with caplog.at_level(logging.WARNING, logger="lerobot_geodiff.patches"):
        assert patches.patch_dataset_reader_frame_cache() is False
        assert patches.patch_pretrained_config_checks() is False
        assert patches.patch_checkpoint_validation() is False
        assert patches.apply_metaworld_patches() is False
    assert not getattr(DatasetReader.get_items, "_geodiff_patch", False)
    assert not getattr(envs_utils.validate_checkpoint, "_geodiff_patch", False)
    assert not getattr(SawyerMocapBase.reset_mocap_welds, "_geodiff_patched", False)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert sum("9.9.9" in w and "not applied" in w for w in warnings) == 4, warnings


def _descriptor(features: dict[str, tuple[int, ...]]):
    """A LeRobot 0.7 EnvDescriptor of float observations ``features`` and a 4-D delta action."""
    from lerobot.sim.types import EnvDescriptor
    from lerobot.utils.feature_spec import FeatureSpec

    return EnvDescriptor(
        sim_type="geodiff_pc", semantics="test", control_mode="delta", fps=80, tasks={"t": [0]}, max_episode_steps=10,
        features=tuple(FeatureSpec(name, shape, "float32", "tensor", semantics="test") for name, shape in features.items()),
        action_feature=FeatureSpec("action", (4,), "float32", names=("x", "y", "z", "g"), semantics="test"),
    )


def test_checkpoint_validation_admits_geodiffs_derived_geometry_only():
    """lerobot-eval 0.7 checks every checkpoint input feature against the simulator's: GeoDiff's
    observation.geometry comes from its own preprocessor (admitted), a missing cloud does not
    (refused), and another policy type is checked by LeRobot's code unchanged."""
    import pytest
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.envs import validate_checkpoint
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from .conftest import make_config

    assert patches.patch_checkpoint_validation()
    config = make_config()
    cloud = tuple(config.input_features["observation.pointcloud"].shape)
    assert "observation.geometry" in config.input_features
    sim = _descriptor({"observation.state": (4,), "observation.pointcloud": cloud})
    validate_checkpoint(sim, config, {})  # admitted: the geometry step declares observation.geometry
    with pytest.raises(ValueError, match="missing from the simulator.*observation.geometry"):
        validate_checkpoint.__wrapped__(sim, config, {})  # LeRobot's own check refuses it
    with pytest.raises(ValueError, match="missing from the simulator.*observation.pointcloud"):
        validate_checkpoint(_descriptor({"observation.state": (4,)}), config, {})
    other = DiffusionConfig(input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,)),
                                            "observation.geometry": PolicyFeature(FeatureType.STATE, (29,))},
                            output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))})
    with pytest.raises(ValueError, match="missing from the simulator.*observation.geometry"):
        validate_checkpoint(sim, other, {})
