"""A benchmark's records: the small files its report is rendered from, without weights or data.

A profile run in parts on machines that do not keep ``--output`` between sessions (or on several
machines) pools its parts through the records: ``--export-records DIR`` copies them out of the
output after a part, ``--import-records DIR`` copies them into a fresh output before the next
(missing files only; a file that is already there is never overwritten), and ``--stages report``
renders every part. What a record holds, relative to the output:

- ``datasets/<name>/**/meta/{info,geodiff,expert_smoothness}.json``: frame counts, kept seeds,
  geometry, the generation signature (the training key includes it), the demos' smoothness;
- ``runs/<task>/<method>/seed<s>-<key>/train.json``: the training record (its key, command, cost);
- ``.../train/checkpoints/<final>/pretrained_model/{config,train_config}.json``: the settings;
- ``.../eval/<variant>/*.json`` and ``*-selection.npz``: every evaluation with its episodes.

A training run known only by its record has no weights: the report reads it, and rerunning its
part trains nothing while every evaluation the profile plans for it is in the records; one that is
not (a new variant or more episodes) has no weights to run on, so the ``train`` stage trains the
run again (an ``eval``-only stage counts it as not trained).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from benchmarks.harness.jsonio import read_json
from benchmarks.harness.runner import checkpoint_dir
from lerobot_geodiff.data.generator import WORK_SUFFIX

PATTERNS = (
    *(f"datasets/{level}meta/{name}.json" for level in ("*/", "*/*/") for name in ("info", "geodiff", "expert_smoothness")),
    "runs/*/*/*/train.json",
    "runs/*/*/*/eval/*/*.json",
    "runs/*/*/*/eval/*/*-selection.npz",
)


def record_files(output: Path) -> list[Path]:
    """The record files under ``output`` (relative paths), each training run's final settings
    included."""
    output = Path(output)
    # A generation in progress (or killed) assembles its dataset in <name>.geodiff-work: not a record.
    found = {p.relative_to(output) for pattern in PATTERNS for p in output.glob(pattern)
             if p.is_file() and not any(part.endswith(WORK_SUFFIX) for part in p.relative_to(output).parts)}
    for train_json in output.glob("runs/*/*/*/train.json"):
        record = read_json(train_json) or {}
        if not record.get("checkpoints"):
            continue
        final = checkpoint_dir(train_json.parent / "train", record["checkpoints"][-1], record["steps"],
                               ema=record.get("ema") is not None)
        for name in ("config.json", "train_config.json"):
            if (final / name).is_file():
                found.add((final / name).relative_to(output))
    return sorted(found)


def copy_records(src: Path, dest: Path) -> list[Path]:
    """Copy ``src``'s record files into ``dest`` where ``dest`` lacks them; returns those copied.

    A file present in both must be identical (same bytes): two parts that disagree about a record
    are an error (ValueError naming the file), never silently merged."""
    src, dest = Path(src), Path(dest)
    if not src.is_dir():
        raise ValueError(f"no records directory {src}")
    copied = []
    for rel in record_files(src):
        target = dest / rel
        if target.exists():
            if target.read_bytes() != (src / rel).read_bytes():
                raise ValueError(f"record {rel} differs between {src} and {dest}; remove one of them first")
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        shutil.copyfile(src / rel, tmp)
        tmp.replace(target)
        copied.append(rel)
    return copied


__all__ = ["PATTERNS", "record_files", "copy_records"]
