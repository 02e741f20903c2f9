"""The harness's one JSON reader: :func:`read_json`. Its files are written whole or not at all
(``lerobot_geodiff.dataset_meta.write_json_atomic``), so a file that is missing or does not parse
is one that is not there yet."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json(path: Path) -> Any | None:
    """The JSON in ``path``, or None when it cannot be read or parsed."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
