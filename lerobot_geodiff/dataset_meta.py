"""The owner of a dataset's ``meta/geodiff.json``: its path, version, schema, reader and writer.

The generators build a :class:`GeodiffMeta` and write it with :func:`write_geodiff_meta`
(validated, atomic); every reader of the file (policy creation in ``dataset_config.resolve_physics_constants``, the
generators' ``load_geodiff_meta``, the benchmark harness) goes through :func:`read_geodiff_meta`,
so a broken file fails at the first read with the file and the field named, not later (e.g. a
``sigma_s`` of NaN copied into a policy config after the config's own checks ran).

Schema: the top level is a JSON object. Every key below is optional (the generators write all of
them, hand-made datasets may write a subset); a present key must have the listed type. Unknown
keys are kept unchecked.

==================== ===============================================================
key                  type
==================== ===============================================================
format_version       int >= 1
generator            str
sigma_s, d_max       finite number > 0, or null (eqs. 8-9; null = not recorded)
action_space         one of ``configuration_geodiff.ACTION_SPACES``
action_scale         finite number > 0 (metres per unit delta action), or null (joint actions)
num_points, fps      int >= 1 / finite number > 0
geometry_params      object; keys are ``geometry.GeometryParams`` fields, values pass its checks
kinematics           object; ``task``, if present, a str (the Adroit FK hand model)
env, physics,        object
selection, seeds,
dataset,
generation_signature,
depth_cloud
tasks                object of objects (per-task reports)
episodes             list of objects
==================== ===============================================================
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

GEODIFF_META_RELPATH = Path("meta") / "geodiff.json"
# Version the generators write (3: target rule with robot mask, gripper opening, support planes
# and fixture parts; 2: robot self-filter mask recorded; 1: without it).
GEODIFF_META_FORMAT_VERSION = 3
# ``geometry_params`` fields a generator of format_version < 3 did not write, with the values that
# reproduce the rule its observation.geometry was computed with (read fills them in, so the
# policy's geometry check names what to set, or that the dataset needs rebuilding). A hand-made
# file without format_version is read as written (absent fields: not recorded).
LEGACY_GEOMETRY_PARAMS = {
    "use_robot_mask": False, "support_plane_max_z": -1.0, "fixture_part_radius": 0.0, "gripper_state_index": None,
}

_OBJECT_FIELDS = ("env", "physics", "selection", "seeds", "dataset", "generation_signature", "depth_cloud")


class GeodiffMetaError(ValueError):
    """A ``meta/geodiff.json`` that is not valid JSON or does not follow the schema."""


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _problem(key: str, value: Any) -> str | None:
    """What is wrong with ``value`` for the top-level ``key`` (None: fine or unchecked)."""
    from lerobot_geodiff.physics import ACTION_SPACES

    if key == "format_version":
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            return "must be an int >= 1"
    elif key == "generator":
        if not isinstance(value, str):
            return "must be a string"
    elif key in ("sigma_s", "d_max"):
        if value is not None and not (_is_number(value) and math.isfinite(value) and value > 0):
            return "must be a finite number > 0 (or null)"
    elif key == "action_space":
        if value not in ACTION_SPACES:
            return f"must be one of {list(ACTION_SPACES)}"
    elif key == "action_scale":
        if value is not None and not (_is_number(value) and math.isfinite(value) and value > 0):
            return "must be a finite number > 0 (or null: joint actions)"
    elif key == "fps":
        if not (_is_number(value) and math.isfinite(value) and value > 0):
            return "must be a finite number > 0"
    elif key == "num_points":
        if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
            return "must be an int >= 1"
    elif key == "geometry_params":
        return _geometry_params_problem(value)
    elif key == "kinematics":
        if not isinstance(value, dict):
            return "must be an object"
        if "task" in value and not isinstance(value["task"], str):
            return "field 'task' must be a string"
    elif key in _OBJECT_FIELDS:
        if not isinstance(value, dict):
            return "must be an object"
    elif key == "tasks":
        if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
            return "must be an object of objects (one per task)"
    elif key == "episodes":
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            return "must be a list of objects (one per episode)"
    return None


def _geometry_params_problem(value: Any) -> str | None:
    from lerobot_geodiff.geometry import GeometryParams

    if not isinstance(value, dict):
        return "must be an object of GeometryParams fields"
    known = {f.name for f in dataclasses.fields(GeometryParams)}
    unknown = sorted(set(value) - known)
    if unknown:
        return f"has unknown GeometryParams fields {unknown} (known: {sorted(known)})"
    try:
        GeometryParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
    except (TypeError, ValueError) as err:
        return f"is invalid: {err}"
    return None


def validate_geodiff_meta(meta: Any, source: str | Path = GEODIFF_META_RELPATH) -> dict[str, Any]:
    """``meta`` if it follows the schema (module docstring); GeodiffMetaError naming ``source``
    and the field otherwise."""
    if not isinstance(meta, dict):
        raise GeodiffMetaError(f"{source}: the top level must be a JSON object, got {type(meta).__name__}.")
    for key, value in meta.items():
        problem = _problem(key, value)
        if problem:
            raise GeodiffMetaError(f"{source}: field {key!r} {problem}; got {value!r}.")
    return meta


def read_geodiff_meta(root: str | Path, *, required: bool = True) -> dict[str, Any] | None:
    """The validated ``<root>/meta/geodiff.json``.

    Args:
        root: the dataset root (the directory holding ``meta/``).
        required: when the file is absent, raise FileNotFoundError (True) or return None (False).

    Raises:
        FileNotFoundError: no such file and ``required``.
        GeodiffMetaError: unreadable, empty, not JSON, or against the schema; the message names
            the file and the field.
    """
    path = Path(root) / GEODIFF_META_RELPATH
    if not path.is_file():
        if not required:
            return None
        raise FileNotFoundError(
            f"{path} not found: {root} was not written by lerobot_geodiff.data (or is incomplete)."
        )
    meta = validate_geodiff_meta(read_json_file(path, "file", GeodiffMetaError, "; regenerate the dataset"), path)
    written_before = isinstance(meta.get("format_version"), int) and meta["format_version"] < 3
    if written_before and isinstance(meta.get("geometry_params"), dict):
        meta["geometry_params"] = {**LEGACY_GEOMETRY_PARAMS, **meta["geometry_params"]}
    return meta


def read_json_file(path: Path, what: str, error: type[ValueError] = ValueError, remedy: str = "") -> Any:
    """JSON of ``path``; ``error`` (a ValueError) naming the file and ``what`` it holds for an
    unreadable, empty (white space only) or invalid one, ``remedy`` appended to the empty one's
    message. The one reader of the package's own JSON files (``meta/geodiff.json``, a
    checkpoint's ``config.json`` and preprocessor)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: the {what} cannot be read ({err}).") from err
    if not text.strip():
        raise error(f"{path}: the {what} is empty{remedy}.")
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise error(f"{path}: the {what} is not valid JSON ({err}).") from err


def write_json_atomic(path: str | Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON through a per-process temporary file and an atomic
    rename: the file exists complete or not at all (a killed writer leaves the previous version,
    concurrent writers do not share a temporary file). Non-JSON values are written with ``str``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=2, default=str))
    os.replace(tmp, path)


@dataclasses.dataclass
class GeodiffMeta:
    """The fields every generator writes (schema: module docstring); ``extra`` holds the
    suite's own top-level keys (Adroit: ``kinematics``, ``state_names``, ``expert``)."""

    generator: str
    generation_signature: dict
    env: dict
    num_points: int
    camera: str
    fps: float
    action_space: str
    action_scale: float | None
    physics: dict
    geometry_params: dict
    selection: dict
    seeds: dict
    tasks: dict
    episodes: list
    dataset: dict
    extra: dict = dataclasses.field(default_factory=dict)
    format_version: int = GEODIFF_META_FORMAT_VERSION

    def to_dict(self) -> dict[str, Any]:
        """The JSON object, in the generators' key order; sigma_s / d_max from ``physics``."""
        out: dict[str, Any] = {"format_version": self.format_version}
        for f in dataclasses.fields(self):
            if f.name in ("format_version", "extra"):
                continue
            if f.name == "physics":
                out.update(self.extra)  # suite keys before the physics constants, as before
                out["sigma_s"], out["d_max"] = self.physics["sigma_s"], self.physics["d_max"]
            out[f.name] = getattr(self, f.name)
        return out


def write_geodiff_meta(root: str | Path, meta: GeodiffMeta | dict[str, Any]) -> Path:
    """Validate ``meta`` against the schema and write ``<root>/meta/geodiff.json`` atomically."""
    payload = meta.to_dict() if isinstance(meta, GeodiffMeta) else meta
    path = Path(root) / GEODIFF_META_RELPATH
    validate_geodiff_meta(json.loads(json.dumps(payload)), path)
    write_json_atomic(path, payload)
    return path
