"""Every patch this package makes to LeRobot or Meta-World, each gated on the versions it was
written for and applied only where it is needed.

=========================================== ====================== ============================================
patch                                       applied by             upstream fix that would make it unnecessary
=========================================== ====================== ============================================
:func:`patch_dataset_reader_frame_cache`    ``GeodiffPolicy``      LeRobot caching the decoded, windowed items of
  (items decoded and windowed once)           creation (training,    a deterministic reader
                                              eval) and unpickled
                                              datasets
:func:`patch_pretrained_config_checks`      package import         ``PreTrainedConfig.from_pretrained`` naming a
  (named checkpoint-path errors)                                   missing local path / unreadable config.json
:func:`patch_checkpoint_validation`         package import         ``validate_checkpoint`` admitting the features
  (lerobot-eval admits GeoDiff's derived                           a policy's own preprocessor derives
  ``observation.geometry``)
:func:`patch_model_card`                    package import         a policy hook in LeRobot's card rendering
  (a GeoDiff checkpoint's Hub card holds                           (``generate_model_card`` is a free function)
  its config, dataset, training length and
  evaluation)
:func:`apply_metaworld_patches`             ``metaworld_pc``'s     metaworld > 3.0.0 writing only the weld
  (mocap weld reset on MuJoCo >= 3.3.1)       simulator build      ``eq_data`` entries it knows
=========================================== ====================== ============================================

A patch whose target version does not match, or whose target is missing, is not applied and a
warning says so (the unpatched upstream code then runs). ``GEODIFF_NO_LEROBOT_PATCHES=1``
disables the four LeRobot patches, ``GEODIFF_NO_FRAME_CACHE=1`` the frame cache alone. A plain
LeRobot ``diffusion`` training in the same environment imports this plugin (LeRobot imports every
``lerobot_policy_*`` package) but creates no ``GeodiffPolicy``, so its dataset reads are LeRobot's
own unless ``GEODIFF_PATCH_DATASET_READS=1`` asks for the frame cache at the package's import (the
benchmark harness sets it for every training: the items are the same).

LeRobot 0.6's single-column dataset query patch is gone: LeRobot 0.7's ``DatasetReader`` reads
each column through its own cached ``select_columns`` view and gathers a batch's rows in one
Arrow read (``get_items``), which is what the patch did.

Frame cache
-----------
``DatasetReader.get_items`` (the body of ``LeRobotDataset.__getitems__``, what the DataLoader
calls with a batch's indices, and of ``__getitem__`` through ``get_item``) keeps, per process and
per reader, a copy of every item it returned, by index, and serves later reads of that index as a
fresh copy (``clone`` of each tensor, so a caller writing into its item changes nothing else). The
indices of a call not yet cached are read in one call of LeRobot's own ``get_items``, so a served
item is LeRobot's item: same keys in the same order, dtypes, windows and ``*_is_pad`` masks. Rules:

- the cache is renewed when the reader's ``hf_dataset`` object or ``delta_indices`` change;
- a reader with image transforms (random augmentations) is never cached; neither is a call with
  a non-integer index (LeRobot's read runs: :data:`FRAME_CACHE_STATS` ``bypass``);
- at most ``GEODIFF_FRAME_CACHE_MB`` (default :data:`FRAME_CACHE_MB` = 1024) MB of tensors per
  process; items past it are read by LeRobot's code every time (``full``, one warning). 0 disables;
  a value that is not a number >= 0 is an error when the patch is applied;
- the cache is never pickled: each spawned DataLoader worker fills its own (with
  ``persistent_workers``, LeRobot's default, it lives for the whole run; without, one epoch);
  lerobot-train's workers are *spawned* (fresh interpreters), so pickled datasets carry a marker
  whose unpickling applies the patch in the worker too;
- an error inside the cache warns once and reads through LeRobot's code.

What it saves is measured by ``benchmarks/bench_training_step.py`` (``no-cache`` against
``cache``, same run; docs/figures).

Config-path patch
-----------------
``PreTrainedConfig.from_pretrained`` (what ``lerobot-eval --policy.path=...`` calls first) runs
``checkpoint.check_pretrained_config`` first, so a missing local path or an unreadable
``config.json`` raises an error naming the path and the file instead of a Hub repo-id error or a
bare JSONDecodeError. Valid checkpoints (of any policy type) load exactly as before.

Checkpoint-validation patch
---------------------------
LeRobot 0.7's ``lerobot-eval`` (and ``lerobot-rollout``) admits a checkpoint only if every one of
its input features comes out of the simulator (after the env preprocessor). A GeoDiff checkpoint
lists ``observation.geometry`` (Sec. III-A's F, stored per frame in its datasets), which GeoDiff's
own preprocessor computes from the cloud at run time (and, for a depth-trained checkpoint, the
cloud from the depth frames). For a ``GeodiffConfig`` the patched ``validate_checkpoint`` admits
the checkpoint on the simulator's features passed through those preprocessor steps'
``transform_features`` as well; every other policy type is checked by LeRobot's code unchanged.
The name is rebound in ``lerobot.envs``, ``lerobot.envs.utils`` and, when already imported,
``lerobot.scripts.lerobot_eval`` and ``lerobot.rollout.context`` (they import it by name before
the plugin loads).

Model-card patch
----------------
LeRobot 0.7 renders the README.md of every pushed policy (``publish_trained_model``, what
``lerobot-train --policy.push_to_hub=true`` calls) with the free function
``lerobot.common.train_utils.generate_model_card``; a policy cannot extend it. The patched function
renders LeRobot's card, then, for a ``GeodiffConfig`` only, adds the sections of
:mod:`lerobot_geodiff.model_card` (config, dataset geometry, training length, evaluation). The name
is rebound in ``lerobot.common.train_utils``, where ``publish_trained_model`` and
``lerobot-convert-dcp`` look it up when they run.

Meta-World weld patch
---------------------
metaworld 3.0.0's ``SawyerMocapBase.reset_mocap_welds`` writes 11 values into each weld
constraint's ``eq_data`` row; MuJoCo >= 3.3.1 rows have 12 entries (3.17 in this venv), so
building any Meta-World env raises a broadcast ``ValueError``. The patch writes the 11 values into
the first 11 slots and leaves the rest at MuJoCo's defaults.
"""

from __future__ import annotations

import copy
import importlib
import importlib.metadata
import logging
import math
import operator
import os
from collections import Counter

import torch

logger = logging.getLogger(__name__)

_PATCHED_ATTR = "_geodiff_patch"
# The versions each patch was written and tested for (prefix match on the installed version).
LEROBOT_VERSIONS = ("0.7.",)
METAWORLD_VERSIONS = ("3.0.0",)
# Frame-cache outcomes: "hit" (served from memory), "miss" (read by LeRobot, then kept), "full"
# (read by LeRobot, not kept: over the budget), "bypass" (not cacheable: image transforms, a
# non-integer index, an error in the cache).
FRAME_CACHE_STATS: Counter = Counter()
# Per-process budget of the frame cache in MB (env GEODIFF_FRAME_CACHE_MB overrides; 0 disables).
FRAME_CACHE_MB = 1024
# Reader attributes that hold per-process caches; never pickled (a spawned worker builds its own).
_PER_PROCESS_ATTRS = ("_geodiff_frame_cache",)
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
    original = DatasetReader.get_items
    if getattr(original, _PATCHED_ATTR, False):
        return True

    def get_items(self, indices) -> list[dict]:
        indices = list(indices)
        try:
            keys = [operator.index(i) for i in indices]
        except TypeError:  # not integer indices: LeRobot's read, uncached
            keys = None
        cache = None
        if keys is not None:
            try:
                cache = _frame_cache(self)
            except Exception as err:  # an unexpected reader: LeRobot's read
                _cache_error(err)
        if cache is None:
            FRAME_CACHE_STATS["bypass"] += len(indices)
            return original(self, indices)
        missing = [k for k in dict.fromkeys(keys) if k not in cache.items]
        fresh = dict(zip(missing, original(self, missing), strict=True)) if missing else {}  # LeRobot's read and errors
        try:
            for index, item in fresh.items():
                if cache.store(index, item):
                    FRAME_CACHE_STATS["miss"] += 1
                else:
                    FRAME_CACHE_STATS["full"] += 1
                    _warn_once("cache-full", "lerobot_geodiff: the frame cache is full (%d items, %.0f MB); further "
                               "items are read by LeRobot's code each time (set GEODIFF_FRAME_CACHE_MB to raise it).",
                               len(cache.items), cache.nbytes / 2**20)
            items = []
            for index in keys:
                item = fresh.pop(index, None)  # a fresh item goes out once, as LeRobot returned it
                if item is None:
                    FRAME_CACHE_STATS["hit"] += 1
                    item = _copy_item(cache.items[index])
                items.append(item)
            return items
        except Exception as err:
            FRAME_CACHE_STATS["bypass"] += len(indices)
            _cache_error(err)
            return original(self, indices)

    setattr(get_items, _PATCHED_ATTR, True)
    get_items.__wrapped__ = original
    get_items.__doc__ = original.__doc__
    DatasetReader.get_items = get_items
    return True


def patch_dataset_reads() -> dict[str, bool]:
    """The dataset-read patches (what a ``GeodiffPolicy`` and a spawned DataLoader worker apply)."""
    return {"frame_cache": patch_dataset_reader_frame_cache()}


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


# Modules that bind ``validate_checkpoint`` by name (``from lerobot.envs import validate_checkpoint``).
_VALIDATE_CHECKPOINT_MODULES = ("lerobot.envs.utils", "lerobot.envs", "lerobot.scripts.lerobot_eval",
                                "lerobot.rollout.context")


def _patch_target(module_name: str, attr: str, warn_key: str, what: str):
    """(module, its ``attr``) for a LeRobot patch to wrap, or None when the LeRobot patches are off
    (``GEODIFF_NO_LEROBOT_PATCHES``), this LeRobot's version is not the one patched, or the module
    or the attribute is missing (warned once under ``warn_key``, naming ``what`` is not applied)."""
    if os.environ.get("GEODIFF_NO_LEROBOT_PATCHES") or not _lerobot_version_supported(what):
        return None
    try:
        module = importlib.import_module(module_name)
    except ImportError:
        _warn_once(warn_key, f"lerobot_geodiff: no {module_name}; {what} is not applied.")
        return None
    original = getattr(module, attr, None)
    if original is None:
        _warn_once(warn_key, f"lerobot_geodiff: no {module_name}.{attr}; {what} is not applied.")
        return None
    return module, original


def patch_checkpoint_validation() -> bool:
    """Wrap LeRobot 0.7's ``validate_checkpoint`` so a GeoDiff checkpoint is admitted on the
    features its own preprocessor derives (module docstring). Idempotent; False when disabled or
    not applicable."""
    import sys

    target = _patch_target("lerobot.envs.utils", "validate_checkpoint", "validate", "the checkpoint-validation patch")
    if target is None:
        return False
    original = target[1]
    if not getattr(original, _PATCHED_ATTR, False):

        def validate_checkpoint(descriptor, config, rename_map, *, env_preprocessor=None, env_postprocessor=None):
            from lerobot_geodiff.configuration_geodiff import GeodiffConfig

            if isinstance(config, GeodiffConfig):
                from lerobot.processor import PolicyProcessorPipeline

                from lerobot_geodiff.processor_geodiff import depth_step, geometry_step

                steps = list(env_preprocessor.steps) if env_preprocessor is not None else []
                if config.use_pointcloud and config.depth_keys:
                    steps.append(depth_step(config))
                if config.needs_geometry:
                    steps.append(geometry_step(config))
                env_preprocessor = PolicyProcessorPipeline(steps=steps)
            return original(descriptor, config, rename_map, env_preprocessor=env_preprocessor,
                            env_postprocessor=env_postprocessor)

        setattr(validate_checkpoint, _PATCHED_ATTR, True)
        validate_checkpoint.__wrapped__ = original
        validate_checkpoint.__doc__ = original.__doc__
        patched = validate_checkpoint
    else:
        patched, original = original, original.__wrapped__
    for name in _VALIDATE_CHECKPOINT_MODULES:
        module = sys.modules.get(name)
        if module is not None and getattr(module, "validate_checkpoint", None) is original:
            module.validate_checkpoint = patched
    return True


def patch_model_card() -> bool:
    """Wrap LeRobot 0.7's ``train_utils.generate_model_card`` so a GeoDiff card gets
    :func:`lerobot_geodiff.model_card.add_geodiff_sections` (module docstring). Idempotent; False
    when disabled or not applicable."""
    target = _patch_target("lerobot.common.train_utils", "generate_model_card", "model_card", "the model-card patch")
    if target is None:
        return False
    train_utils, original = target
    if getattr(original, _PATCHED_ATTR, False):
        return True

    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        from lerobot_geodiff.configuration_geodiff import GeodiffConfig

        card = original(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        if isinstance(model_cfg, GeodiffConfig):
            from lerobot_geodiff.model_card import add_geodiff_sections

            add_geodiff_sections(card, model_cfg, cfg, dataset_meta)
        return card

    setattr(generate_model_card, _PATCHED_ATTR, True)
    generate_model_card.__wrapped__ = original
    generate_model_card.__doc__ = original.__doc__
    train_utils.generate_model_card = generate_model_card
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
