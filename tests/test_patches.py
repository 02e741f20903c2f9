"""The patches of lerobot_geodiff.patches: the dataset-read fast path returns exactly what LeRobot's own
code returns (and really ran), it is applied only for GeoDiff, and each patch is version-gated."""

from __future__ import annotations

import torch

from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_reader import DatasetReader

from lerobot_geodiff import patches
from lerobot_geodiff.patches import COLUMN_QUERY_STATS, patch_dataset_reader_column_queries

from .synthetic_data import make_synthetic_dataset


def test_patched_query_matches_lerobot(tmp_path, monkeypatch):
    assert patch_dataset_reader_column_queries()  # idempotent
    patched = DatasetReader._query_hf_dataset
    original = patched.__wrapped__
    # Every read below must run the query (the frame cache, if applied, would serve the second read).
    monkeypatch.setattr(DatasetReader, "get_item", getattr(DatasetReader.get_item, "__wrapped__", DatasetReader.get_item))
    make_synthetic_dataset(tmp_path / "ds", episodes=2, frames=12)
    deltas = {"observation.pointcloud": [-1 / 80, 0], "observation.state": [-1 / 80, 0],
              "action": [i / 80 for i in range(-1, 7)]}
    dataset = LeRobotDataset("local/geodiff_tiny", root=tmp_path / "ds", delta_timestamps=deltas)
    indices = [0, 5, 11, 12, 23]  # episode starts/ends exercise the padding
    before = dict(COLUMN_QUERY_STATS)
    fast = [dataset[i] for i in indices]
    # The fast path ran for every item and never fell back (a fallback would make the equality below trivial).
    assert COLUMN_QUERY_STATS["fast"] - before.get("fast", 0) == len(indices)
    assert COLUMN_QUERY_STATS["fallback"] == before.get("fallback", 0)
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", original)
    slow = [dataset[i] for i in indices]
    for a, b in zip(fast, slow, strict=True):
        assert a.keys() == b.keys()
        for key, value in a.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, b[key]), key
            else:
                assert value == b[key], key


def test_patch_can_be_disabled(monkeypatch):
    monkeypatch.setenv("GEODIFF_NO_LEROBOT_PATCHES", "1")
    assert patch_dataset_reader_column_queries() is False


def test_spawned_worker_gets_the_patch(tmp_path):
    """lerobot-train spawns DataLoader workers: unpickling a dataset there applies the patch."""
    import pickle
    import subprocess
    import sys

    assert patch_dataset_reader_column_queries()  # what creating a GeodiffPolicy does
    make_synthetic_dataset(tmp_path / "ds", episodes=1, frames=8)
    dataset = LeRobotDataset("local/geodiff_tiny", root=tmp_path / "ds", delta_timestamps={"action": [0, 1 / 80]})
    dataset[0]  # create the reader and its column views in this process
    (tmp_path / "ds.pkl").write_bytes(pickle.dumps(dataset))
    code = (
        "import pickle, sys\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "assert not getattr(DatasetReader._query_hf_dataset, '_geodiff_column_query_patch', False)\n"
        f"ds = pickle.loads(open({str(tmp_path / 'ds.pkl')!r}, 'rb').read())\n"
        "assert DatasetReader._query_hf_dataset._geodiff_column_query_patch\n"
        "print(tuple(ds[0]['action'].shape))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "(2, 4)"


def test_a_plain_diffusion_policy_is_not_patched_and_geodiff_is():
    """Importing the plugin (as lerobot-train does for every lerobot_policy_* package) leaves
    LeRobot's dataset reads alone; creating a GeodiffPolicy installs the fast path and the frame cache."""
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
        "flag = lambda: [getattr(f, '_geodiff_column_query_patch', False)\n"
        "                for f in (DatasetReader._query_hf_dataset, DatasetReader.get_item)]\n"
        "assert flag() == [False, False], 'diffusion got patched'\n"
        "from tests.conftest import make_config, make_stats\n"
        "from lerobot_geodiff.modeling_geodiff import GeodiffPolicy\n"
        "GeodiffPolicy(make_config(), dataset_stats=make_stats())\n"
        "assert flag() == [True, True], 'geodiff did not patch'\n"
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
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset",
                        getattr(DatasetReader._query_hf_dataset, "__wrapped__", DatasetReader._query_hf_dataset))
    monkeypatch.setattr(DatasetReader, "get_item", getattr(DatasetReader.get_item, "__wrapped__", DatasetReader.get_item))
    welds = SawyerMocapBase.reset_mocap_welds
    monkeypatch.setattr(SawyerMocapBase, "reset_mocap_welds", getattr(welds, "__wrapped__", welds))
    from_pretrained = PreTrainedConfig.__dict__["from_pretrained"].__func__
    monkeypatch.setattr(PreTrainedConfig, "from_pretrained",
                        classmethod(getattr(from_pretrained, "__wrapped__", from_pretrained)))
    with caplog.at_level(logging.WARNING, logger="lerobot_geodiff.patches"):
        assert patch_dataset_reader_column_queries() is False
        assert patches.patch_dataset_reader_frame_cache() is False
        assert patches.patch_pretrained_config_checks() is False
        assert patches.apply_metaworld_patches() is False
    assert not getattr(DatasetReader._query_hf_dataset, "_geodiff_column_query_patch", False)
    assert not getattr(DatasetReader.get_item, "_geodiff_column_query_patch", False)
    assert not getattr(SawyerMocapBase.reset_mocap_welds, "_geodiff_patched", False)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert sum("9.9.9" in w and "not applied" in w for w in warnings) == 4, warnings


def test_a_failing_fast_path_warns_and_falls_back(tmp_path, monkeypatch, caplog):
    import logging

    assert patch_dataset_reader_column_queries()
    make_synthetic_dataset(tmp_path / "ds", episodes=1, frames=8)
    dataset = LeRobotDataset("local/geodiff_tiny", root=tmp_path / "ds", delta_timestamps={"action": [0, 1 / 80]})

    def broken(reader, key):
        raise KeyError(key)

    monkeypatch.setattr(patches, "_column_view", broken)
    monkeypatch.setattr(patches, "_warned", set())
    before = COLUMN_QUERY_STATS["fallback"]
    with caplog.at_level(logging.WARNING, logger="lerobot_geodiff.patches"):
        item = dataset[0]
    assert tuple(item["action"].shape) == (2, 4)
    assert COLUMN_QUERY_STATS["fallback"] == before + 1
    assert any("fell back" in r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
