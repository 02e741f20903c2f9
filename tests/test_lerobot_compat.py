"""The LeRobot dataset-read patch returns exactly what LeRobot's own code returns."""

from __future__ import annotations

import torch

from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_reader import DatasetReader

from lerobot_geodiff.lerobot_compat import patch_dataset_reader_column_queries

from .synthetic_data import make_synthetic_dataset


def test_patched_query_matches_lerobot(tmp_path, monkeypatch):
    assert patch_dataset_reader_column_queries()  # applied on import; idempotent
    patched = DatasetReader._query_hf_dataset
    original = patched.__wrapped__
    make_synthetic_dataset(tmp_path / "ds", episodes=2, frames=12)
    deltas = {"observation.pointcloud": [-1 / 80, 0], "observation.state": [-1 / 80, 0],
              "action": [i / 80 for i in range(-1, 7)]}
    dataset = LeRobotDataset("local/geodiff_tiny", root=tmp_path / "ds", delta_timestamps=deltas)
    indices = [0, 5, 11, 12, 23]  # episode starts/ends exercise the padding
    fast = [dataset[i] for i in indices]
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
