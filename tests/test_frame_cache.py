"""The frame cache of lerobot_geodiff.patches: every item it serves equals LeRobot's own
``DatasetReader.get_items`` (keys in order, dtypes, values, the ``*_is_pad`` masks at episode
boundaries), callers get copies, the cache follows the reader's windows, respects its budget and
image transforms, and reaches spawned DataLoader workers."""

from __future__ import annotations

import logging
import os
import pickle
import subprocess
import sys

import pytest
import torch

from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_reader import DatasetReader

from lerobot_geodiff import patches
from lerobot_geodiff.patches import FRAME_CACHE_STATS, patch_dataset_reads

from .synthetic_data import make_synthetic_dataset

FPS = 80
OBS = [-1 / FPS, 0]
DELTAS = {"observation.pointcloud": OBS, "observation.state": OBS, "observation.geometry": OBS,
          "action": [i / FPS for i in range(-1, 7)]}
EPISODE_FRAMES = 12


@pytest.fixture
def dataset(tmp_path):
    assert patch_dataset_reads() == {"frame_cache": True}
    make_synthetic_dataset(tmp_path / "ds", episodes=2, frames=EPISODE_FRAMES)
    return LeRobotDataset("local/geodiff_tiny", root=tmp_path / "ds", delta_timestamps=DELTAS)


def lerobot_item(dataset, idx, monkeypatch) -> dict:
    """LeRobot's own read, without the cache."""
    return DatasetReader.get_items.__wrapped__(dataset.reader, [idx])[0]


def assert_same_item(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == b[key].dtype and value.shape == b[key].shape, key
            assert torch.equal(value, b[key]), key
        else:
            assert type(value) is type(b[key]) and value == b[key], key


def test_cached_items_equal_lerobot_reads(dataset, monkeypatch):
    n = len(dataset)
    before = dict(FRAME_CACHE_STATS)
    first = [dataset[i] for i in range(n)]  # read by LeRobot's code, kept
    second = [dataset[i] for i in range(n)]  # served from memory
    assert FRAME_CACHE_STATS["miss"] - before.get("miss", 0) == n
    assert FRAME_CACHE_STATS["hit"] - before.get("hit", 0) == n
    for i in range(n):
        reference = lerobot_item(dataset, i, monkeypatch)
        assert_same_item(first[i], reference)
        assert_same_item(second[i], reference)
    # The boundaries really were exercised: the first frame pads its past, the last its future.
    start, end = second[EPISODE_FRAMES], second[EPISODE_FRAMES - 1]
    assert start["observation.state_is_pad"].tolist() == [True, False]
    assert start["action_is_pad"].tolist() == [True] + [False] * 7
    assert end["action_is_pad"].tolist() == [False, False] + [True] * 6
    assert torch.equal(end["action"][2:], end["action"][1].expand(6, 4))  # clamped to the last frame


def test_batched_reads_mix_cached_and_fresh_items(dataset, monkeypatch):
    """The DataLoader's ``__getitems__``: a batch with cached, new and repeated indices reads only
    the new ones, once, through LeRobot's batched read, and returns every item in order."""
    dataset[2]
    calls = []
    query = DatasetReader._query_hf_dataset

    def spy(reader, query_indices_per_item):
        calls.append(len(query_indices_per_item))
        return query(reader, query_indices_per_item)

    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", spy)
    before = dict(FRAME_CACHE_STATS)
    batch = dataset.__getitems__([7, 2, 7, 13])
    assert calls == [2]  # one batched LeRobot read of the two new indices
    assert FRAME_CACHE_STATS["miss"] - before.get("miss", 0) == 2
    assert FRAME_CACHE_STATS["hit"] - before.get("hit", 0) == 2  # 2 from memory, the second 7 a copy
    for item, index in zip(batch, [7, 2, 7, 13], strict=True):
        assert_same_item(item, lerobot_item(dataset, index, monkeypatch))
    assert batch[0]["action"].data_ptr() != batch[2]["action"].data_ptr()


def test_served_items_are_copies(dataset, monkeypatch):
    item = dataset[5]
    item["action"] += 1.0
    item["observation.state_is_pad"][:] = True
    item["task"] = "changed"
    again = dataset[5]
    assert FRAME_CACHE_STATS["hit"] > 0
    again["observation.pointcloud"].zero_()
    assert_same_item(dataset[5], lerobot_item(dataset, 5, monkeypatch))


def test_cache_follows_the_readers_windows(dataset, monkeypatch):
    dataset[3]
    dataset[3]
    reader = dataset.reader
    reader.delta_indices = {**reader.delta_indices, "action": list(range(0, 4))}
    item = dataset[3]
    assert item["action"].shape == (4, 4)
    assert_same_item(item, lerobot_item(dataset, 3, monkeypatch))
    # A reloaded hf_dataset also renews it.
    reader.hf_dataset = reader._load_hf_dataset()
    assert_same_item(dataset[3], lerobot_item(dataset, 3, monkeypatch))


def test_image_transforms_bypass_the_cache(dataset):
    """Transforms may be random (augmentations): every read must run them."""
    dataset[2]
    before = dict(FRAME_CACHE_STATS)
    dataset.reader.set_image_transforms(lambda image: image)
    dataset[2]
    dataset.reader.clear_image_transforms()
    assert FRAME_CACHE_STATS["bypass"] == before.get("bypass", 0) + 1
    assert FRAME_CACHE_STATS["hit"] == before.get("hit", 0)
    dataset[2]
    assert FRAME_CACHE_STATS["hit"] == before.get("hit", 0) + 1


def test_budget_full_zero_and_invalid(dataset, monkeypatch, caplog):
    monkeypatch.setattr(patches, "_warned", set())
    monkeypatch.setenv("GEODIFF_FRAME_CACHE_MB", "0.01")  # 10 kB: a few items of this dataset
    dataset.reader.__dict__.pop("_geodiff_frame_cache", None)
    before = dict(FRAME_CACHE_STATS)
    with caplog.at_level(logging.WARNING, logger="lerobot_geodiff.patches"):
        items = [dataset[i] for i in range(len(dataset))]
    kept = dataset.reader._geodiff_frame_cache
    assert 0 < len(kept.items) < len(dataset) and kept.nbytes <= 0.01 * 2**20
    assert FRAME_CACHE_STATS["full"] - before.get("full", 0) == len(dataset) - len(kept.items)
    assert any("frame cache is full" in r.getMessage() for r in caplog.records)
    for i in (0, len(dataset) - 1):
        assert_same_item(items[i], lerobot_item(dataset, i, monkeypatch))
        assert_same_item(dataset[i], items[i])

    monkeypatch.setenv("GEODIFF_FRAME_CACHE_MB", "0")
    dataset.reader.__dict__.pop("_geodiff_frame_cache", None)
    before = FRAME_CACHE_STATS["bypass"]
    dataset[0]
    assert FRAME_CACHE_STATS["bypass"] == before + 1 and "_geodiff_frame_cache" not in dataset.reader.__dict__

    monkeypatch.setenv("GEODIFF_FRAME_CACHE_MB", "lots")
    with pytest.raises(ValueError, match="GEODIFF_FRAME_CACHE_MB"):
        patch_dataset_reads()


def test_a_failing_cache_warns_and_reads_through_lerobot(dataset, monkeypatch, caplog):
    def broken(reader):
        raise RuntimeError("boom")

    monkeypatch.setattr(patches, "_frame_cache", broken)
    monkeypatch.setattr(patches, "_warned", set())
    before = FRAME_CACHE_STATS["bypass"]
    with caplog.at_level(logging.WARNING, logger="lerobot_geodiff.patches"):
        item = dataset[4]
    assert FRAME_CACHE_STATS["bypass"] == before + 1
    assert_same_item(item, lerobot_item(dataset, 4, monkeypatch))
    assert any("frame cache is bypassed" in r.getMessage() for r in caplog.records)


def test_can_be_disabled(monkeypatch):
    monkeypatch.setenv("GEODIFF_NO_FRAME_CACHE", "1")
    assert patches.patch_dataset_reader_frame_cache() is False
    monkeypatch.delenv("GEODIFF_NO_FRAME_CACHE")
    monkeypatch.setenv("GEODIFF_NO_LEROBOT_PATCHES", "1")
    assert patch_dataset_reads() == {"frame_cache": False}


def test_pickles_carry_no_cache_and_spawned_workers_build_one(dataset, tmp_path):
    """lerobot-train's workers are spawned: the unpickled dataset applies the patch there and
    starts with an empty cache (the parent's cache is not pickled)."""
    for i in range(len(dataset)):
        dataset[i]
    assert len(dataset.reader._geodiff_frame_cache.items) == len(dataset)
    blob = pickle.dumps(dataset)
    assert b"_geodiff_frame_cache" not in blob
    (tmp_path / "ds.pkl").write_bytes(blob)
    code = (
        "import pickle\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "from lerobot_geodiff.patches import FRAME_CACHE_STATS\n"
        "assert not getattr(DatasetReader.get_items, '_geodiff_patch', False)\n"
        f"ds = pickle.loads(open({str(tmp_path / 'ds.pkl')!r}, 'rb').read())\n"
        "assert DatasetReader.get_items._geodiff_patch\n"
        "assert '_geodiff_frame_cache' not in ds.reader.__dict__\n"
        "a = ds[3]; b = ds[3]\n"
        "assert all(a[k].equal(b[k]) for k in a if k != 'task')\n"
        "print(FRAME_CACHE_STATS['miss'], FRAME_CACHE_STATS['hit'])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "1 1"


@pytest.mark.parametrize("flag, patched", [(None, False), ("1", True)])
def test_import_applies_read_patches_only_when_asked(flag, patched):
    """A plain LeRobot training imports the plugin; GEODIFF_PATCH_DATASET_READS=1 (the harness's
    baselines) makes that import install both dataset-read patches, and nothing else does."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEODIFF_")}
    if flag is not None:
        env["GEODIFF_PATCH_DATASET_READS"] = flag
    code = ("import lerobot_geodiff\n"
            "from lerobot.datasets.dataset_reader import DatasetReader as R\n"
            f"print(getattr(R.get_items, {patches._PATCHED_ATTR!r}, False))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == [str(patched)]
