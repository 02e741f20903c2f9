"""Paths in the records, portable: no record holds a machine's absolute path.

A record (``train.json``, an evaluation's JSON, the final ``train_config.json``: :mod:`.records`)
names a path relative to where it is read, by the first of these that holds it:

- ``$OUTPUT/<rel>``: under the benchmark's ``--output`` (the folder the record lies in, its
  ``runs/`` and ``datasets/``); a path outside every root below is written relative to it too
  (``$OUTPUT/../other/runs/...``: a run reused from a sibling output);
- ``<rel>``: under the checkout (``configs/policy/geodiff.json``, ``.venv/bin/lerobot-train``),
  relative to the repository root, where the harness runs every command;
- ``$VIRTUAL_ENV/<rel>``: under the Python environment (``sys.prefix``) outside the checkout.

``$OUTPUT`` and ``$VIRTUAL_ENV`` read as shell variables, so a recorded command runs again from
the repository root with ``OUTPUT`` set. A flag's value (``--output_dir=/abs/...``) is rewritten
like a bare path. Records written before (absolute paths) are read as they are
(:func:`resolve_path` takes both forms); :func:`portable_record` rewrites one
(``python -m benchmarks.harness.records DIR``).
"""

from __future__ import annotations

import os
import re
import sys
from collections import Counter
from pathlib import Path
from typing import Any

from benchmarks.harness.methods import REPO_ROOT

OUTPUT = "$OUTPUT"
ENV = "$VIRTUAL_ENV"
_FLAG = re.compile(r"^(--[\w.\-]+=)(.*)$", re.S)


def _under(path: str, root: str) -> str | None:
    """``path`` relative to ``root`` ("" for root itself), or None when it is not under it."""
    root = root.rstrip("/") or "/"
    if path == root:
        return ""
    if path.startswith(root if root == "/" else root + "/"):
        return path[len(root) + (0 if root == "/" else 1):]
    return None


def portable_path(path: str, output: str | Path | None, checkouts: tuple[str | Path, ...] = (REPO_ROOT,)) -> str:
    """One absolute ``path`` in its portable form (module docstring); a relative one unchanged.
    ``checkouts``: the repository roots a path may lie under (the records of another machine name
    its own); ``output``: None leaves a path outside the checkouts and the environment absolute."""
    if not path.startswith("/"):
        return path
    norm = os.path.normpath(path)
    if output is not None and (rel := _under(norm, os.path.normpath(str(output)))) is not None:
        return f"{OUTPUT}/{rel}" if rel else OUTPUT
    for checkout in checkouts:
        if (rel := _under(norm, os.path.normpath(str(checkout)))) is not None:
            return rel or "."
    if (rel := _under(norm, os.path.normpath(sys.prefix))) is not None:
        return f"{ENV}/{rel}" if rel else ENV
    if output is None:
        return path
    return f"{OUTPUT}/{os.path.relpath(norm, os.path.normpath(str(output)))}"


def _portable_str(value: str, output, checkouts) -> str:
    flag = _FLAG.match(value)
    if flag and flag.group(2).startswith("/"):
        return flag.group(1) + portable_path(flag.group(2), output, checkouts)
    return portable_path(value, output, checkouts)


def portable(value: Any, output: str | Path | None, checkouts: tuple[str | Path, ...] = (REPO_ROOT,)) -> Any:
    """``value`` (JSON: dicts, lists, strings, numbers) with every absolute path in its portable form."""
    if isinstance(value, dict):
        return {k: portable(v, output, checkouts) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable(v, output, checkouts) for v in value]
    if isinstance(value, Path):
        value = str(value)
    if isinstance(value, str):
        return _portable_str(value, output, checkouts)
    return value


def resolve_path(value: str, output: str | Path | None) -> Path:
    """The path a recorded ``value`` names on this machine: ``$OUTPUT/...`` under ``output``,
    ``$VIRTUAL_ENV/...`` under ``sys.prefix``, a relative one under the checkout, an absolute
    one (a record of the earlier form) as it is."""
    for placeholder, root in ((OUTPUT, output), (ENV, sys.prefix)):
        if value == placeholder or value.startswith(placeholder + "/"):
            if root is None:
                raise ValueError(f"{value!r} names the output folder; pass it")
            return Path(os.path.normpath(os.path.join(str(root), value[len(placeholder) + 1:])))
    return Path(value) if value.startswith("/") else REPO_ROOT / value


def resolve(value: Any, output: str | Path | None) -> Any:
    """``value`` with every ``$OUTPUT`` / ``$VIRTUAL_ENV`` path (bare or a flag's value) made
    absolute again (relative checkout paths are left: nothing tells them from other strings)."""
    if isinstance(value, dict):
        return {k: resolve(v, output) for k, v in value.items()}
    if isinstance(value, list):
        return [resolve(v, output) for v in value]
    if isinstance(value, str):
        flag = _FLAG.match(value)
        head, tail = (flag.group(1), flag.group(2)) if flag else ("", value)
        if tail.split("/", 1)[0] in (OUTPUT, ENV):
            return head + str(resolve_path(tail, output))
    return value


def absolute_paths(value: Any) -> list[str]:
    """Every string of ``value`` that is (or ends in, as a flag's value) an absolute path."""
    if isinstance(value, dict):
        return [p for v in value.values() for p in absolute_paths(v)]
    if isinstance(value, list):
        return [p for v in value for p in absolute_paths(v)]
    if isinstance(value, str):
        flag = _FLAG.match(value)
        if value.startswith("/") or (flag and flag.group(2).startswith("/")):
            return [value]
    return []


# ---------------------------------------------------------------------------------------------
# records of the earlier form (absolute paths of the machine that wrote them)


# A path in an output's layout: <output>/runs/<task>/<method>/seed<s>-<key>[/...] or <output>/datasets/<name>[/...].
_OUTPUT_LAYOUT = re.compile(r"^(/.*)/(?:runs/[^/]+/[^/]+/seed\d+-[^/]+|datasets/[^/]+)(?:/|$)")


def recorded_output(value: Any, skip: frozenset[str] = frozenset({"reused_from"})) -> str | None:
    """The output folder a record of the earlier form was written in, read from its own absolute
    paths: the prefix before a run directory (``runs/<task>/<method>/seed<s>-<key>``) or a
    dataset (``datasets/<name>``), the most common one; None when it names none. ``skip``: keys
    whose paths may name another output (a reused run's source)."""
    found: Counter[str] = Counter()

    def visit(v: Any) -> None:
        if isinstance(v, dict):
            for k, item in v.items():
                if k not in skip:
                    visit(item)
        elif isinstance(v, list):
            for item in v:
                visit(item)
        elif isinstance(v, str):
            flag = _FLAG.match(v)
            path = flag.group(2) if flag else v
            if path.startswith("/") and (match := _OUTPUT_LAYOUT.match(os.path.normpath(path))):
                found[match.group(1)] += 1

    visit(value)
    return found.most_common(1)[0][0] if found else None


def recorded_checkouts(value: Any) -> tuple[str, ...]:
    """The checkout roots a record's ``--config_path=<root>/configs/...`` flags name."""
    roots = set()
    for path in absolute_paths(value):
        flag = _FLAG.match(path)
        if flag and flag.group(1) == "--config_path=" and "/configs/" in flag.group(2):
            roots.add(flag.group(2).rsplit("/configs/", 1)[0])
    return tuple(sorted(roots))


def portable_record(value: Any, output: str | Path | None = None, home: str | None = None) -> Any:
    """A record's JSON ``value`` in the portable form. Its output
    folder is ``home`` where given, else ``output`` where its paths lie under it (a live output),
    else the one its own paths name (:func:`recorded_output`: records exported by an earlier
    harness, on another machine); its checkouts are this one and the ones its ``--config_path``
    names. Portable already: unchanged."""
    if not absolute_paths(value):
        return value
    if home is None and output is not None:
        home = str(output) if any(_under(os.path.normpath(_FLAG.sub(r"\2", p)), os.path.normpath(str(output)))
                                  is not None for p in absolute_paths(value)) else None
    home = home or recorded_output(value) or (None if output is None else str(output))
    return portable(value, home, (REPO_ROOT, *recorded_checkouts(value)))


__all__ = ["OUTPUT", "ENV", "portable_path", "portable", "resolve_path", "resolve", "absolute_paths",
           "recorded_output", "recorded_checkouts", "portable_record"]
