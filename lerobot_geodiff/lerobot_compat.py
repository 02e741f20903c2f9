"""Small, output-preserving fixes to LeRobot 0.6 internals, applied when the plugin is imported.

1. :func:`patch_dataset_reader_column_queries` (below): a 10x faster dataset read.
2. :func:`patch_pretrained_config_checks`: ``PreTrainedConfig.from_pretrained`` (what
   ``lerobot-eval --policy.path=...`` calls first) runs ``checkpoint.check_pretrained_config``
   before LeRobot's code, so a missing local path or an unreadable ``config.json`` raises an
   error naming the path and the file instead of a Hub repo-id error or a bare JSONDecodeError.
   Valid checkpoints load exactly as before.

``DatasetReader._query_hf_dataset`` (used by every ``LeRobotDataset.__getitem__`` with delta
timestamps, i.e. every training batch) indexes ``hf_dataset[key][indices]``. With
``datasets`` 4.x that formats *all* columns of the queried rows through LeRobot's
``hf_transform_to_torch`` (Python lists -> tensors) and then keeps one: for a dataset with a
(512, 3) point cloud, the 16-step action query alone converts 16 point clouds. Measured on the
10-demo pick-place dataset (2 shared cores): 46 ms -> 3.6 ms per item for the four delta keys,
identical tensors; unpatched, CPU training was data-bound at about 1 s per batch-64 step.

The patch queries a cached single-column view (``hf_dataset.select_columns([key])``, same
format transform) instead. Any failure falls back to LeRobot's original code. Set
``GEODIFF_NO_LEROBOT_PATCHES=1`` to disable it.

lerobot-train's DataLoader workers are *spawned* (fresh interpreters that never import the
plugin), so pickled datasets carry a marker whose unpickling imports this module and applies the
patch in the worker too.
"""

from __future__ import annotations

import logging
import os

import torch

logger = logging.getLogger(__name__)

_PATCHED_ATTR = "_geodiff_column_query_patch"


def _column_view(reader, key: str):
    """A single-column view of ``reader.hf_dataset``, cached per (dataset object, key)."""
    cache = reader.__dict__.setdefault("_geodiff_column_views", {})
    dataset = reader.hf_dataset
    entry = cache.get(key)
    if entry is None or entry[0] is not dataset:
        entry = (dataset, dataset.select_columns([key]))
        cache[key] = entry
    return entry[1]


class _PatchMarker:
    """Travels inside pickled LeRobot datasets; unpickling it applies the patch (spawned workers)."""

    def __reduce__(self):
        return (_restore_marker, ())


def _restore_marker() -> _PatchMarker:
    patch_dataset_reader_column_queries()
    return _PatchMarker()


def _add_marker_to_pickles(cls) -> None:
    if getattr(cls.__getstate__, _PATCHED_ATTR, False):
        return
    original_getstate = cls.__getstate__

    def __getstate__(self):
        state = original_getstate(self)
        if not isinstance(state, dict):  # slots or custom state: leave LeRobot's pickling alone
            return state
        state = dict(state)
        state.pop("_geodiff_column_views", None)  # rebuilt lazily where the object lands
        state["_geodiff_patch_marker"] = _PatchMarker()
        return state

    setattr(__getstate__, _PATCHED_ATTR, True)
    cls.__getstate__ = __getstate__


def patch_dataset_reader_column_queries() -> bool:
    """Install the single-column query on ``lerobot.datasets.dataset_reader.DatasetReader``.

    Returns True when the patch is active (idempotent), False when disabled or not applicable.
    """
    if os.environ.get("GEODIFF_NO_LEROBOT_PATCHES"):
        return False
    try:
        from lerobot.datasets import LeRobotDataset
        from lerobot.datasets.dataset_reader import DatasetReader
    except ImportError:  # another LeRobot layout: nothing to patch
        return False
    for cls in (LeRobotDataset, DatasetReader):
        _add_marker_to_pickles(cls)
    original = DatasetReader._query_hf_dataset
    if getattr(original, _PATCHED_ATTR, False):
        return True

    def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
        try:
            result: dict = {}
            for key, q_idx in query_indices.items():
                if key in self._meta.video_keys:
                    continue
                relative_indices = (
                    q_idx
                    if self._absolute_to_relative_idx is None
                    else [self._absolute_to_relative_idx[idx] for idx in q_idx]
                )
                result[key] = torch.stack(_column_view(self, key)[relative_indices][key])
            return result
        except Exception:  # keep LeRobot's behaviour (and its errors) on anything unexpected
            logger.debug("geodiff column-query patch fell back to LeRobot's query", exc_info=True)
            return original(self, query_indices)

    setattr(_query_hf_dataset, _PATCHED_ATTR, True)
    _query_hf_dataset.__wrapped__ = original
    DatasetReader._query_hf_dataset = _query_hf_dataset
    return True


def patch_pretrained_config_checks() -> bool:
    """Wrap ``PreTrainedConfig.from_pretrained`` with ``checkpoint.check_pretrained_config``
    (item 2 of the module docstring). Idempotent; False when disabled or not applicable."""
    if os.environ.get("GEODIFF_NO_LEROBOT_PATCHES"):
        return False
    try:
        from lerobot.configs.policies import PreTrainedConfig
    except ImportError:
        return False
    original = PreTrainedConfig.__dict__.get("from_pretrained")
    if not isinstance(original, classmethod):
        return False
    func = original.__func__
    if getattr(func, _PATCHED_ATTR, False):
        return True

    def from_pretrained(cls, pretrained_name_or_path, *args, **kwargs):
        from lerobot_geodiff.checkpoint import check_pretrained_config

        check_pretrained_config(pretrained_name_or_path)
        return func(cls, pretrained_name_or_path, *args, **kwargs)

    setattr(from_pretrained, _PATCHED_ATTR, True)
    from_pretrained.__wrapped__ = func
    from_pretrained.__doc__ = func.__doc__
    PreTrainedConfig.from_pretrained = classmethod(from_pretrained)
    return True
