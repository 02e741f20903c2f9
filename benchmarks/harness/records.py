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

Paths in the records are portable (:mod:`.paths`): ``$OUTPUT/runs/...`` for the output's own
files, ``configs/...`` for the checkout's; the harness writes its records so, and a copy writes
``train_config.json`` (lerobot-train's, with absolute paths) and any record of an earlier harness
so too. Two files are the same record when their portable forms are equal (a part exported
before and one exported now agree). ``python -m benchmarks.harness.records DIR...`` rewrites
records of the earlier form in place.

A training run known only by its record has no weights: the report reads it, and rerunning its
part trains nothing while every evaluation the profile plans for it is in the records; one that is
not (a new variant or more episodes) has no weights to run on, so the ``train`` stage trains the
run again (an ``eval``-only stage counts it as not trained).
"""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from pathlib import Path
from typing import Any

from benchmarks.harness.jsonio import read_json
from benchmarks.harness.paths import portable_record, recorded_output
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


def _home(root: Path, rel: Path, value: Any) -> str | None:
    """The output a reused run's ``train.json`` of the earlier form was written in: its paths
    (the command, ``reused_from``) name the source's output, its evaluations (same run
    directory) the output it was reused in. None for every other record."""
    if not (isinstance(value, dict) and str(value.get("reused_from", "")).startswith("/")):
        return None
    run = rel.parent
    homes = Counter(home for p in sorted((root / run).glob("eval/*/*.json"))
                    if (home := recorded_output(read_json(p) or {})))
    return homes.most_common(1)[0][0] if homes else None


def _dumps_like(text: str, value: Any) -> str:
    """``value`` as JSON laid out like ``text`` (its indent and final newline)."""
    lines = text.split("\n", 2)
    indent = len(m.group(1)) if len(lines) > 1 and (m := re.match(r"^( +)", lines[1])) else None
    return json.dumps(value, indent=indent) + ("\n" if text.endswith("\n") else "")


def portable_bytes(root: Path, rel: Path) -> bytes:
    """The record ``root / rel`` with its paths portable (:mod:`.paths`): its bytes where they are
    already (or it is no JSON), else its JSON rewritten in its own layout."""
    path = Path(root) / rel
    data = path.read_bytes()
    if path.suffix != ".json":
        return data
    try:
        text = data.decode()
        value = json.loads(text)
    except ValueError:
        return data
    new = portable_record(value, root, _home(Path(root), Path(rel), value))
    return data if new == value else _dumps_like(text, new).encode()


def copy_records(src: Path, dest: Path) -> list[Path]:
    """Copy ``src``'s record files into ``dest`` where ``dest`` lacks them, their paths portable;
    returns those copied.

    A file present in both must be the same record (same bytes once both are portable): two parts
    that disagree about a record are an error (ValueError naming the file), never silently merged."""
    src, dest = Path(src), Path(dest)
    if not src.is_dir():
        raise ValueError(f"no records directory {src}")
    copied = []
    for rel in record_files(src):
        target = dest / rel
        data = portable_bytes(src, rel)
        if target.exists():
            if target.read_bytes() != data and portable_bytes(dest, rel) != data:
                raise ValueError(f"record {rel} differs between {src} and {dest}; remove one of them first")
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(target)
        copied.append(rel)
    return copied


def make_portable(root: Path) -> list[Path]:
    """Rewrite the records under ``root`` (an output or a records directory) whose paths are
    absolute (an earlier harness's) in the portable form, in place; returns those rewritten. The
    run keys and every other value stay as they are."""
    root = Path(root)
    # All read before any is written: a reused run's train.json is placed by its evaluations.
    rewritten = {rel: data for rel in record_files(root) if (data := portable_bytes(root, rel)) != (root / rel).read_bytes()}
    for rel, data in rewritten.items():
        tmp = (root / rel).with_name(rel.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(root / rel)
    return list(rewritten)


__all__ = ["PATTERNS", "record_files", "copy_records", "portable_bytes", "make_portable"]


if __name__ == "__main__":  # python -m benchmarks.harness.records DIR...: rewrite records of the earlier form
    for directory in sys.argv[1:]:
        print(f"{directory}: {len(make_portable(Path(directory)))} record file(s) made portable")
