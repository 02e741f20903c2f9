"""Every patch this package makes to LeRobot or Meta-World, each gated on the versions it was
written for and applied only where it is needed.

========================================== ====================== =============================================
patch                                      applied by             upstream fix that would make it unnecessary
========================================== ====================== =============================================
:func:`patch_dataset_reader_column_queries` ``GeodiffPolicy``     LeRobot's ``DatasetReader._query_hf_dataset``
  (10x faster dataset reads)                 creation (training,   querying one column (``select_columns``)
                                             eval) and unpickled   instead of formatting every column of the
                                             datasets              queried rows
:func:`patch_dataset_reader_frame_cache`   as the column queries  LeRobot caching the decoded, windowed items of
  (items decoded and windowed once)                                a deterministic reader (or a batched
                                                                   ``__getitems__``)
:func:`patch_pretrained_config_checks`      package import        ``PreTrainedConfig.from_pretrained`` naming a
  (named checkpoint-path errors)                                   missing local path / unreadable config.json
:func:`apply_metaworld_patches`             ``metaworld_pc``'s     metaworld > 3.0.0 writing only the weld
  (mocap weld reset on MuJoCo >= 3.3.1)      simulator build       ``eq_data`` entries it knows
========================================== ====================== =============================================

A patch whose target version does not match, or whose target is missing, is not applied and a
warning says so (the unpatched upstream code then runs). ``GEODIFF_NO_LEROBOT_PATCHES=1``
disables the three LeRobot patches, ``GEODIFF_NO_FRAME_CACHE=1`` the frame cache alone. A plain
LeRobot ``diffusion`` training in the same environment imports this plugin (LeRobot imports every
``lerobot_policy_*`` package) but creates no ``GeodiffPolicy``, so its dataset reads are LeRobot's
own unless ``GEODIFF_PATCH_DATASET_READS=1`` asks for both dataset-read patches at the package's
import (the benchmark harness sets it for every training: the items are the same).

Dataset-read patch
------------------
``DatasetReader._query_hf_dataset`` (every ``LeRobotDataset.__getitem__`` with delta timestamps,
i.e. every training batch) indexes ``hf_dataset[key][indices]``. With ``datasets`` 4.x that
formats *all* columns of the queried rows through ``hf_transform_to_torch`` and then keeps one:
for a (512, 3) point cloud the 16-step action query alone converts 16 clouds (46 ms -> 3.6 ms
per item on the 10-demo pick-place dataset, 2 cores; identical tensors). The patch queries a
cached single-column view (``hf_dataset.select_columns([key])``, same format transform) instead;
an error in it falls back to LeRobot's code with a warning (once), and :data:`COLUMN_QUERY_STATS`
counts both paths. lerobot-train's DataLoader workers are *spawned* (fresh interpreters), so
pickled datasets carry a marker whose unpickling applies the patch in the worker too.

Frame cache
-----------
``DatasetReader.get_item`` (the body of ``LeRobotDataset.__getitem__``) keeps, per process and
per reader, a copy of every item it returned, by index, and serves later reads of that index as a
fresh copy (``clone`` of each tensor, so a caller writing into its item changes nothing else). The
first read of each index is LeRobot's own (with the column queries above), so a served item is
LeRobot's item: same keys in the same order, dtypes, windows and ``*_is_pad`` masks. Rules:

- the cache is renewed when the reader's ``hf_dataset`` object or ``delta_indices`` change;
- a reader with image transforms (random augmentations) is never cached; neither is a
  non-integer index (LeRobot's read runs: :data:`FRAME_CACHE_STATS` ``bypass``);
- at most ``GEODIFF_FRAME_CACHE_MB`` (default :data:`FRAME_CACHE_MB` = 1024) MB of tensors per
  process; items past it are read by LeRobot's code every time (``full``, one warning). 0 disables;
  a value that is not a number >= 0 is an error when the patch is applied;
- the cache is never pickled: each spawned DataLoader worker fills its own (with
  ``persistent_workers``, LeRobot's default, it lives for the whole run; without, one epoch);
- an error inside the cache warns once and reads through LeRobot's code.

Per item on the 10-demo pick-place dataset (518 frames, 2 observation steps of 4 keys, 16 actions):
~5 ms through LeRobot's read with the column queries, ~0.1 ms from the cache (8.4 MB for the
whole dataset); a batch of 64 through lerobot-train's DataLoader with 0 workers, preprocessor
included: 0.35 -> 0.008 s (``benchmarks/bench_training_step.py``).

Config-path patch
-----------------
``PreTrainedConfig.from_pretrained`` (what ``lerobot-eval --policy.path=...`` calls first) runs
``checkpoint.check_pretrained_config`` first, so a missing local path or an unreadable
``config.json`` raises an error naming the path and the file instead of a Hub repo-id error or a
bare JSONDecodeError. Valid checkpoints (of any policy type) load exactly as before.

Meta-World weld patch
---------------------
metaworld 3.0.0's ``SawyerMocapBase.reset_mocap_welds`` writes 11 values into each weld
constraint's ``eq_data`` row; MuJoCo >= 3.3.1 rows have 12 entries (3.17 in this venv), so
building any Meta-World env raises a broadcast ``ValueError``. The patch writes the 11 values into
the first 11 slots and leaves the rest at MuJoCo's defaults.
"""

from __future__ import annotations

import copy
import importlib.metadata
import logging
import math
import operator
import os
from collections import Counter

import torch

logger = logging.getLogger(__name__)

_PATCHED_ATTR = "_geodiff_column_query_patch"
# The versions each patch was written and tested for (prefix match on the installed version).
LEROBOT_VERSIONS = ("0.6.",)
METAWORLD_VERSIONS = ("3.0.0",)
# How often the dataset-read patch took its fast path and how often it fell back to LeRobot's code.
COLUMN_QUERY_STATS: Counter = Counter()
# Frame-cache outcomes: "hit" (served from memory), "miss" (read by LeRobot, then kept), "full"
# (read by LeRobot, not kept: over the budget), "bypass" (not cacheable: image transforms, a
# non-integer index, an error in the cache).
FRAME_CACHE_STATS: Counter = Counter()
# Per-process budget of the frame cache in MB (env GEODIFF_FRAME_CACHE_MB overrides; 0 disables).
FRAME_CACHE_MB = 1024
# Reader attributes that hold per-process caches; never pickled (a spawned worker builds its own).
_PER_PROCESS_ATTRS = ("_geodiff_column_views", "_geodiff_frame_cache")
_warned: set[str] = set()


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def _warn_once(key: str, message: str, *args) -> None:
    if key not in _warned:
        _warned.add(key)
        logger.warning(message, *args)


def _lerobot_version_supported(patch: str) -> bool:
    version = _version("lerobot")
    if version is None or not version.startswith(LEROBOT_VERSIONS):
        _warn_once(patch, "lerobot_geodiff: %s was written for lerobot %s, found %s; not applied "
                   "(LeRobot's own code runs).", patch, "/".join(LEROBOT_VERSIONS), version)
        return False
    return True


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
    patch_dataset_reads()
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
        for attr in _PER_PROCESS_ATTRS:  # rebuilt lazily where the object lands
            state.pop(attr, None)
        state["_geodiff_patch_marker"] = _PatchMarker()
        return state

    setattr(__getstate__, _PATCHED_ATTR, True)
    cls.__getstate__ = __getstate__


def _marked_dataset_reader(warn_key: str, what: str):
    """LeRobot's ``DatasetReader`` with the patch marker on its and ``LeRobotDataset``'s pickles,
    or None (warned once, naming ``what`` is not applied) when this LeRobot has none."""
    try:
        from lerobot.datasets import LeRobotDataset
        from lerobot.datasets.dataset_reader import DatasetReader
    except ImportError:
        _warn_once(warn_key, f"lerobot_geodiff: no lerobot.datasets.dataset_reader.DatasetReader; {what} is not applied.")
        return None
    for cls in (LeRobotDataset, DatasetReader):
        _add_marker_to_pickles(cls)
    return DatasetReader


def patch_dataset_reader_column_queries() -> bool:
    """Install the single-column query on ``lerobot.datasets.dataset_reader.DatasetReader``.

    Returns True when the patch is active (idempotent), False when disabled or not applicable.
    """
    if os.environ.get("GEODIFF_NO_LEROBOT_PATCHES") or not _lerobot_version_supported("the dataset-read patch"):
        return False
    DatasetReader = _marked_dataset_reader("reader", "the dataset-read patch")
    if DatasetReader is None:
        return False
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
        except Exception as err:  # keep LeRobot's behaviour (and its errors) on anything unexpected
            COLUMN_QUERY_STATS["fallback"] += 1
            _warn_once("fallback", "lerobot_geodiff: the dataset-read patch fell back to LeRobot's query "
                       "(%s: %s); reads are correct but slower.", type(err).__name__, err)
            return original(self, query_indices)
        COLUMN_QUERY_STATS["fast"] += 1
        return result

    setattr(_query_hf_dataset, _PATCHED_ATTR, True)
    _query_hf_dataset.__wrapped__ = original
    DatasetReader._query_hf_dataset = _query_hf_dataset
    return True


def _frame_cache_budget_bytes() -> int:
    raw = os.environ.get("GEODIFF_FRAME_CACHE_MB")
    if raw is None:
        return FRAME_CACHE_MB * 2**20
    try:
        megabytes = float(raw)
    except ValueError:
        megabytes = math.nan
    if not (math.isfinite(megabytes) and megabytes >= 0):
        raise ValueError(f"GEODIFF_FRAME_CACHE_MB must be a number of MB >= 0 (0 disables the frame cache), got {raw!r}.")
    return int(megabytes * 2**20)


class _FrameCache:
    """The items one reader returned, by index, for the hf_dataset and delta_indices they came from."""

    def __init__(self, reader, budget: int):
        self.dataset = reader.hf_dataset
        self.delta_indices = copy.deepcopy(reader.delta_indices)
        self.budget = budget
        self.nbytes = 0
        self.items: dict[int, dict] = {}

    def valid_for(self, reader) -> bool:
        return reader.hf_dataset is self.dataset and reader.delta_indices == self.delta_indices

    def store(self, index: int, item: dict) -> bool:
        kept = _copy_item(item)
        size = sum(v.numel() * v.element_size() for v in kept.values() if isinstance(v, torch.Tensor))
        if self.nbytes + size > self.budget:
            return False
        self.items[index] = kept
        self.nbytes += size
        return True


def _copy_item(item: dict) -> dict:
    """A copy whose tensors share no memory with ``item``'s (callers may write into what they get)."""
    return {k: v.clone() if isinstance(v, torch.Tensor) else copy.copy(v) for k, v in item.items()}


def _frame_cache(reader) -> _FrameCache | None:
    """``reader``'s frame cache (created or renewed here), or None where items must not be cached."""
    if reader._image_transforms is not None:  # random augmentations: every read must run them
        return None
    cache = reader.__dict__.get("_geodiff_frame_cache")
    if cache is None or not cache.valid_for(reader):
        budget = _frame_cache_budget_bytes()
        if budget == 0:
            return None
        cache = _FrameCache(reader, budget)
        reader.__dict__["_geodiff_frame_cache"] = cache
    return cache


def _cache_error(err: Exception) -> None:
    _warn_once("cache-error", "lerobot_geodiff: the frame cache is bypassed (%s: %s); reads are LeRobot's own "
               "(correct, slower).", type(err).__name__, err)


def patch_dataset_reader_frame_cache() -> bool:
    """Install the in-memory frame cache on ``DatasetReader.get_item`` (module docstring).

    Returns True when the patch is active (idempotent), False when disabled or not applicable.
    """
    if (os.environ.get("GEODIFF_NO_LEROBOT_PATCHES") or os.environ.get("GEODIFF_NO_FRAME_CACHE")
            or not _lerobot_version_supported("the frame cache")):
        return False
    _frame_cache_budget_bytes()  # a malformed GEODIFF_FRAME_CACHE_MB is an error at the start, not a silent bypass
    DatasetReader = _marked_dataset_reader("reader-cache", "the frame cache")
    if DatasetReader is None:
        return False
    original = DatasetReader.get_item
    if getattr(original, _PATCHED_ATTR, False):
        return True

    def get_item(self, idx) -> dict:
        cache = None
        try:
            index = operator.index(idx)
        except TypeError:  # not an integer index: LeRobot's read, uncached
            index = None
        if index is not None:
            try:
                cache = _frame_cache(self)
            except Exception as err:  # an unexpected reader: LeRobot's read
                _cache_error(err)
        if cache is None:
            FRAME_CACHE_STATS["bypass"] += 1
            return original(self, idx)
        kept = cache.items.get(index)
        if kept is not None:
            FRAME_CACHE_STATS["hit"] += 1
            return _copy_item(kept)
        item = original(self, idx)  # LeRobot's read (and its errors for a bad index)
        try:
            stored = cache.store(index, item)
        except Exception as err:
            FRAME_CACHE_STATS["bypass"] += 1
            _cache_error(err)
            return item
        if stored:
            FRAME_CACHE_STATS["miss"] += 1
        else:
            FRAME_CACHE_STATS["full"] += 1
            _warn_once("cache-full", "lerobot_geodiff: the frame cache is full (%d items, %.0f MB); further "
                       "items are read by LeRobot's code each time (set GEODIFF_FRAME_CACHE_MB to raise it).",
                       len(cache.items), cache.nbytes / 2**20)
        return item

    setattr(get_item, _PATCHED_ATTR, True)
    get_item.__wrapped__ = original
    get_item.__doc__ = original.__doc__
    DatasetReader.get_item = get_item
    return True


def patch_dataset_reads() -> dict[str, bool]:
    """Both dataset-read patches (what a ``GeodiffPolicy`` and a spawned DataLoader worker apply)."""
    return {"column_queries": patch_dataset_reader_column_queries(),
            "frame_cache": patch_dataset_reader_frame_cache()}


def patch_pretrained_config_checks() -> bool:
    """Wrap ``PreTrainedConfig.from_pretrained`` with ``checkpoint.check_pretrained_config``
    (module docstring). Idempotent; False when disabled or not applicable."""
    if os.environ.get("GEODIFF_NO_LEROBOT_PATCHES") or not _lerobot_version_supported("the config-path patch"):
        return False
    from lerobot.configs.policies import PreTrainedConfig

    original = PreTrainedConfig.__dict__.get("from_pretrained")
    if not isinstance(original, classmethod):
        _warn_once("from_pretrained", "lerobot_geodiff: PreTrainedConfig.from_pretrained is not a "
                   "classmethod; the config-path patch is not applied.")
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


# ---------------------------------------------------------------------------------------------------
# metaworld 3.0.0 x MuJoCo >= 3.3.1

# metaworld 3.0.0's own weld row: anchor (3), relative pose (position 3, quaternion 4), torquescale.
_METAWORLD_WELD_EQ_DATA = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0)


def _reset_mocap_welds(self) -> None:
    """Meta-World's weld reset, writing only the 11 values it knows (anchor, relpose, torquescale)."""
    import mujoco

    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i, : len(_METAWORLD_WELD_EQ_DATA)] = _METAWORLD_WELD_EQ_DATA
    mujoco.mj_forward(self.model, self.data)


def apply_metaworld_patches() -> bool:
    """Install the weld-reset fix on metaworld 3.0.0 (module docstring). Idempotent; True when
    active. Another metaworld version: not applied, with a warning."""
    from metaworld.sawyer_xyz_env import SawyerMocapBase

    if getattr(SawyerMocapBase.reset_mocap_welds, "_geodiff_patched", False):
        return True
    version = _version("metaworld")
    if version not in METAWORLD_VERSIONS:
        _warn_once("metaworld", "lerobot_geodiff: the mocap-weld patch was written for metaworld %s, "
                   "found %s; not applied.", "/".join(METAWORLD_VERSIONS), version)
        return False
    _reset_mocap_welds._geodiff_patched = True  # type: ignore[attr-defined]
    _reset_mocap_welds.__wrapped__ = SawyerMocapBase.reset_mocap_welds  # type: ignore[attr-defined]
    SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds
    return True
