"""The model card (README.md) of a GeoDiff checkpoint pushed to the Hub.

LeRobot 0.7 renders every pushed policy's card with the free function
``lerobot.common.train_utils.generate_model_card(model_cfg, cfg, dataset_meta)``, called by
``publish_trained_model`` (what ``lerobot-train --policy.push_to_hub=true`` runs); a policy has no
hook of its own. ``patches.patch_model_card`` (applied on import) wraps that function: for a
``GeodiffConfig`` the LeRobot card gets :func:`add_geodiff_sections`, every other policy type's
card is LeRobot's unchanged. The GeoDiff sections hold

- the key fields of the policy config (the full ``config.json`` is uploaded beside the card),
- the dataset: repo id, episodes, frames, tasks (LeRobot's section) and, when the dataset's
  ``meta/geodiff.json`` is readable, the target rule and the geometry it records,
- the training length: steps, batch size, epochs = steps x batch / frames,
- the evaluation figures given for the push (:func:`model_card_evaluation`, Wilson 95 %
  intervals), or a plain statement that none were given.

``lerobot-train`` knows no evaluation at push time, so its card says none was given. To publish an
already trained checkpoint with its figures (lerobot-eval's ``eval_info.json`` or the benchmark
harness's eval records), run this module; the upload is LeRobot's ``publish_trained_model``::

    python -m lerobot_geodiff.model_card outputs/train/<run>/checkpoints/last/pretrained_model \\
        --repo-id ORG/geodiff_pick_place --eval outputs/eval/<run>/eval_info.json
"""

from __future__ import annotations

import argparse
import contextlib
import contextvars
import json
import logging
import re
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

# (setting, successes, episodes): one row of the card's evaluation table.
EvalRow = tuple[str, int, int]

# The policy-config fields the card lists (in this order); the rest are in config.json.
CARD_CONFIG_FIELDS = (
    "prediction_type", "horizon", "n_obs_steps", "n_action_steps",
    "noise_scheduler_type", "num_train_timesteps", "inference_scheduler_type", "num_inference_steps",
    "num_candidates", "alpha", "beta", "max_resamples", "guidance_scale",
    "use_pointcloud", "use_clusters", "use_physics_selection", "use_physics_loss", "use_task_label",
    "use_robot_mask", "down_dims", "pointcloud_num_points", "pointcloud_encoder_dims",
    "pointcloud_feature_dim", "action_space", "kinematics_task", "joint_path", "sigma_s", "d_max", "lambda_phys",
)
# The meta/geodiff.json fields the card lists besides geometry_params (the target rule).
CARD_DATASET_FIELDS = ("generator", "format_version", "sigma_s", "d_max", "action_space", "num_points")
NO_EVALUATION = ("_No evaluation figures were given when this checkpoint was pushed; none are reported. "
                 "`python -m lerobot_geodiff.model_card CHECKPOINT --repo-id ... --eval eval_info.json` "
                 "publishes a checkpoint with its figures._")
# LeRobot 0.7's template: the section whose body (a how-to comment and "no results yet") the
# evaluation block replaces, and the heading the GeoDiff sections go before (both appended at the
# end when the template has no such heading).
_LEROBOT_EVALUATION = re.compile(r"^## Evaluation\n.*?(?=^---$|\Z)", re.MULTILINE | re.DOTALL)
_LEROBOT_GET_STARTED = "## How to Get Started with the Model"

_EVALUATION: contextvars.ContextVar[tuple[EvalRow, ...] | None] = contextvars.ContextVar(
    "geodiff_card_evaluation", default=None)


@contextlib.contextmanager
def card_evaluation(rows: Iterable[EvalRow]) -> Iterator[None]:
    """Cards rendered inside this block (e.g. by ``publish_trained_model``) report ``rows``."""
    token = _EVALUATION.set(tuple(rows))
    try:
        yield
    finally:
        _EVALUATION.reset(token)


def _value(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, tuple):
        value = list(value)
    return json.dumps(value)


def _table(rows: Iterable[tuple[str, Any]], header: tuple[str, str] = ("Field", "Value")) -> list[str]:
    lines = [f"| {header[0]} | {header[1]} |", "| --- | --- |"]
    lines += [f"| {name} | {_value(value)} |" for name, value in rows]
    return lines


def model_card_evaluation(rows: Sequence[EvalRow]) -> str:
    """The card's evaluation block: a markdown table, one row per (setting, successes, episodes),
    with the success rate and its Wilson score 95 % interval; :data:`NO_EVALUATION` for no rows."""
    if not rows:
        return NO_EVALUATION
    from lerobot_geodiff.evaluation import wilson_interval

    lines = ["Success over the evaluation episodes, with the Wilson score 95 % interval:", "",
             "| Setting | Successes | Episodes | Success rate | 95 % Wilson interval |",
             "| --- | --- | --- | --- | --- |"]
    for setting, successes, episodes in rows:
        low, high = wilson_interval(int(successes), int(episodes))
        rate = f"{100 * successes / episodes:.1f} %" if episodes else "-"
        lines.append(f"| {setting} | {successes} | {episodes} | {rate} | {100 * low:.1f} % to {100 * high:.1f} % |")
    return "\n".join(lines)


def read_evaluation(path: str | Path) -> list[EvalRow]:
    """Evaluation rows from lerobot-eval's ``eval_info.json`` (one per task group, plus ``overall``
    when there are several) or from a benchmark-harness eval record (``runs/.../eval/<variant>/
    *.json``: its ``item`` and ``summary``). ValueError naming the file for anything else."""
    from lerobot_geodiff.dataset_meta import read_json_file

    path = Path(path)
    data = read_json_file(path, "evaluation file")
    if not isinstance(data, dict):
        raise ValueError(f"{path}: an evaluation file must be a JSON object.")
    if isinstance(data.get("item"), dict) and isinstance(data.get("summary"), dict):  # harness record
        item, summary = data["item"], data["summary"]
        seeds = item.get("seeds") or []
        where = f", seeds {min(seeds)}-{max(seeds)}" if seeds else ""
        setting = f"{item.get('task', '?')} {item.get('split', '')}".strip()
        setting += f" ({item.get('variant', '?')}, step {item.get('step', '?')}{where})"
        return [(setting, int(summary["successes"]), int(summary["n_episodes"]))]
    groups = data.get("per_group")
    overall = data.get("overall") or data.get("aggregated")
    if isinstance(overall, dict) and {"n_success", "n_episodes"} <= overall.keys():  # lerobot-eval
        rows = [(f"lerobot-eval {name}", int(g["n_success"]), int(g["n_episodes"]))
                for name, g in (groups or {}).items()]
        if len(rows) != 1:
            rows.append(("lerobot-eval overall", int(overall["n_success"]), int(overall["n_episodes"])))
        return rows
    raise ValueError(f"{path}: neither lerobot-eval's eval_info.json (an 'overall' with n_success and "
                     "n_episodes) nor a benchmark eval record (an 'item' and a 'summary').")


def _config_section(model_cfg) -> list[str]:
    rows = [(f"`{name}`", getattr(model_cfg, name)) for name in CARD_CONFIG_FIELDS if hasattr(model_cfg, name)]
    return ["## GeoDiff", "",
            ("Geometry-conditioned diffusion policy with physics-aware candidate selection; loading it "
             "needs the `lerobot_policy_geodiff` plugin installed."), "",
            "### Configuration", "", "The key fields (all of them: `config.json`):", "", *_table(rows)]


def _dataset_section(cfg, dataset_meta) -> list[str]:
    """The dataset's geometry (repo id, episodes, frames and tasks are LeRobot's "Training Dataset"
    section; without metadata that section is absent, so the repo id is given here)."""
    from lerobot_geodiff.dataset_meta import GEODIFF_META_RELPATH, read_geodiff_meta

    lines = ["### Dataset geometry", ""]
    if dataset_meta is None:
        repo_id = getattr(getattr(cfg, "dataset", None), "repo_id", None)
        if repo_id is None:
            return [*lines, "_The training dataset was not recorded._"]
        return [*lines, f"- **Repository:** `{repo_id}`",
                "- Episodes, frames and geometry: _the dataset's metadata was not available at push time._"]
    try:
        meta = read_geodiff_meta(dataset_meta.root, required=False)
    except ValueError as err:  # a broken meta/geodiff.json must not stop a push
        logger.warning("model card: %s", err)
        meta = None
    if meta is None:
        return [*lines, f"_`{dataset_meta.repo_id}` has no readable `{GEODIFF_META_RELPATH.as_posix()}`._"]
    rows = [(f"`{name}`", meta[name]) for name in CARD_DATASET_FIELDS if name in meta]
    rows += [(f"`geometry_params.{name}`", value) for name, value in (meta.get("geometry_params") or {}).items()]
    return [*lines, (f"Recorded in `{dataset_meta.repo_id}`'s `{GEODIFF_META_RELPATH.as_posix()}` (the target "
                     "rule of `observation.geometry` is `geometry_params`):"), "", *_table(rows)]


def _training_section(cfg, dataset_meta) -> list[str]:
    lines = ["### Training length", ""]
    if cfg is None:
        return [*lines, "_The training config was not recorded._"]
    frames = dataset_meta.total_frames if dataset_meta is not None else None
    samples = cfg.steps * cfg.batch_size
    if frames:
        length = f"{cfg.steps} steps x batch {cfg.batch_size} = {samples} samples over {frames} frames: " \
                 f"{samples / frames:.2f} epochs"
    else:
        length = f"{cfg.steps} steps x batch {cfg.batch_size} = {samples} samples (epochs unknown: the " \
                 "dataset's frame count was not available at push time)"
    ema = getattr(getattr(cfg, "ema", None), "type", None)
    return [*lines, f"- **Training length:** {length}",
            f"- **EMA of the weights in training:** {ema or 'off'}"]


def add_geodiff_sections(card, model_cfg, cfg=None, dataset_meta=None,
                         evaluation: Sequence[EvalRow] | None = None) -> None:
    """Add the GeoDiff sections (module docstring) to LeRobot's ``card`` in place. ``evaluation``
    None: the rows of the enclosing :func:`card_evaluation` block, if any."""
    if evaluation is None:
        evaluation = _EVALUATION.get() or ()
    sections = "\n".join([*_config_section(model_cfg), "", *_dataset_section(cfg, dataset_meta), "",
                          *_training_section(cfg, dataset_meta)]) + "\n\n"
    evaluation_block = model_card_evaluation(evaluation)
    text = card.text
    if _LEROBOT_GET_STARTED in text:
        text = text.replace(_LEROBOT_GET_STARTED, sections + "---\n\n" + _LEROBOT_GET_STARTED, 1)
    else:
        text = text.rstrip("\n") + "\n\n" + sections
    evaluation_section = "## Evaluation\n\n" + evaluation_block + "\n\n"
    text, found = _LEROBOT_EVALUATION.subn(lambda _: evaluation_section, text, count=1)
    if not found:
        text = text.rstrip("\n") + "\n\n" + evaluation_section
    card.text = text


def _dataset_meta(cfg):
    """The training dataset's LeRobotDatasetMetadata (local root, else LeRobot's cache/Hub), or
    None with a warning."""
    from lerobot.datasets import LeRobotDatasetMetadata

    dataset = getattr(cfg, "dataset", None)
    if dataset is None or not dataset.repo_id:
        return None
    try:
        return LeRobotDatasetMetadata(dataset.repo_id, root=dataset.root, revision=dataset.revision)
    except Exception as err:  # noqa: BLE001 - the card then says the metadata was not available
        logger.warning("model card: no metadata for dataset %s (root %s): %s", dataset.repo_id, dataset.root, err)
        return None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path,
                        help="a pretrained_model (or pretrained_model_ema) directory written by lerobot-train")
    parser.add_argument("--repo-id", required=True, help="the Hub model repo, e.g. ORG/geodiff_pick_place")
    parser.add_argument("--eval", type=Path, action="append", default=[], metavar="FILE",
                        help="lerobot-eval's eval_info.json or a benchmark eval record (repeatable)")
    parser.add_argument("--private", action="store_true", help="create the repo private")
    args = parser.parse_args(argv)

    from lerobot.common.train_utils import publish_trained_model
    from lerobot.configs.train import TRAIN_CONFIG_NAME, TrainPipelineConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_geodiff.checkpoint import check_pretrained_config
    from lerobot_geodiff.modeling_geodiff import GeodiffPolicy

    check_pretrained_config(args.checkpoint.absolute())
    if not (args.checkpoint / TRAIN_CONFIG_NAME).is_file():
        parser.error(f"{args.checkpoint / TRAIN_CONFIG_NAME} not found: the card needs lerobot-train's training config.")
    rows = [row for file in args.eval for row in read_evaluation(file)]  # before any upload
    cfg = TrainPipelineConfig.from_pretrained(args.checkpoint)
    policy = GeodiffPolicy.from_pretrained(args.checkpoint)
    for config in (policy.config, cfg.policy):
        if config is not None:
            config.repo_id, config.private, config.push_to_hub = args.repo_id, args.private or None, True
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=args.checkpoint)
    with card_evaluation(rows):
        publish_trained_model(cfg, policy, preprocessor, postprocessor, _dataset_meta(cfg))


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    main()
