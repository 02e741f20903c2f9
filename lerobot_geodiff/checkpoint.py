"""Checks of a checkpoint directory before LeRobot reads it (``--policy.path``).

LeRobot treats any path that is not an existing directory as a Hub repo id, so a mistyped local
path fails with a repo-id validation error, and an unreadable ``config.json`` with a bare
JSONDecodeError. :func:`check_pretrained_config` names the path, the file and the problem; it runs
in ``GeodiffPolicy.from_pretrained``, ``evaluation.load_policy`` and (through
``patches``) LeRobot's ``PreTrainedConfig.from_pretrained``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lerobot_geodiff.dataset_meta import read_json_file

CONFIG_NAME = "config.json"
PREPROCESSOR_NAME = "policy_preprocessor.json"
GEOMETRY_STEP_NAME = "geodiff_geometric_features"


def _is_hub_repo_id(name: str) -> bool:
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(name)
    except HFValidationError:
        return False
    return True


def check_pretrained_path(path: str | Path) -> Path | None:
    """The local checkpoint directory, None for a Hub repo id; FileNotFoundError for a missing path
    that can only be local (starts with ``/``, ``.`` or ``~``, has more than one ``/``, or is no
    valid repo id) or that exists but is not a directory."""
    name = str(path)
    local = Path(name).expanduser()
    if local.is_dir():
        return local
    looks_local = name.startswith(("/", ".", "~")) or name.count("/") > 1
    if looks_local or local.exists() or not _is_hub_repo_id(name):
        what = "is not a directory" if local.exists() else "does not exist"
        raise FileNotFoundError(
            f"--policy.path={name}: the local path {local.absolute()} {what} (and it is not a Hub repo id). "
            "Point it at a checkpoint's pretrained_model directory (config.json, model.safetensors), e.g. "
            "outputs/train/<run>/checkpoints/last/pretrained_model."
        )
    return None


def check_pretrained_config(path: str | Path) -> dict[str, Any] | None:
    """The parsed ``config.json`` of a local checkpoint (None for a Hub repo id).

    Raises FileNotFoundError (no such directory / no config.json) or ValueError (unreadable,
    not JSON, not an object, no ``type``), each naming the file.
    """
    directory = check_pretrained_path(path)
    if directory is None:
        return None
    config_file = directory / CONFIG_NAME
    if not config_file.is_file():
        raise FileNotFoundError(f"{config_file} not found: {directory} is not a saved policy (pretrained_model) directory.")
    config = read_json_file(config_file, "policy config")
    if not isinstance(config, dict):
        raise ValueError(f"{config_file}: the policy config must be a JSON object, got {type(config).__name__}.")
    if not isinstance(config.get("type"), str):
        raise ValueError(f"{config_file}: field 'type' (the policy type, e.g. \"geodiff\") is missing or not a string.")
    return config


def saved_geometry_step_config(path: str | Path) -> dict[str, Any] | None:
    """The config of the GeometricFeaturesProcessorStep in a local checkpoint's preprocessor
    (None: not local, no preprocessor file, or no such step)."""
    directory = Path(str(path)).expanduser()
    file = directory / PREPROCESSOR_NAME
    if not file.is_file():
        return None
    pipeline = read_json_file(file, "preprocessor config")
    steps = pipeline.get("steps") if isinstance(pipeline, dict) else None
    if not isinstance(steps, list):
        raise ValueError(f"{file}: field 'steps' must be a list of processor steps.")
    for step in steps:
        if isinstance(step, dict) and step.get("registry_name") == GEOMETRY_STEP_NAME:
            config = step.get("config")
            if not isinstance(config, dict):
                raise ValueError(f"{file}: the {GEOMETRY_STEP_NAME} step has no 'config' object.")
            return config
    return None
