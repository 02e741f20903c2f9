"""A GeoDiff checkpoint to a hub, at the client boundary (no network): LeRobot 0.7's
``publish_trained_model`` (what ``lerobot-train --policy.push_to_hub=true`` calls) uploads the
model, its processors and the model card through ``huggingface_hub.HfApi``; with an EMA the
averaged weights go to ``main`` and the live ones to a ``live`` branch. The card (README.md)
holds GeoDiff's config, dataset, training length and evaluation (lerobot_geodiff.model_card)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_geodiff.modeling_geodiff import GeodiffPolicy
from lerobot_geodiff.processor_geodiff import make_geodiff_pre_post_processors

from .conftest import make_config, make_stats


def test_publish_uploads_the_averaged_weights_to_main_and_the_live_ones_to_a_branch(monkeypatch, tmp_path):
    import huggingface_hub
    import huggingface_hub.repocard
    from lerobot.common.train_utils import publish_trained_model
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.optim.ema import EMA, WarmupEMAConfig

    uploads: list[dict] = []

    class Commit:  # what HfApi returns: a RepoUrl with repo_id / url, a CommitInfo with repo_url
        repo_url = type("RepoUrl", (), {"url": "https://example.invalid/org/geodiff", "repo_id": "org/geodiff"})()

    def upload_folder(self, **kwargs):
        folder = Path(kwargs["folder_path"])
        files = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
        uploads.append({"revision": kwargs.get("revision"), "repo_id": kwargs["repo_id"], "files": files})
        return Commit()

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", lambda self, *a, **k: Commit.repo_url)
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(huggingface_hub.HfApi, "create_branch", lambda self, *a, **k: None)
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)
    config = make_config(repo_id="org/geodiff", push_to_hub=True)
    policy = GeodiffPolicy(config, dataset_stats=make_stats())
    pre, post = make_geodiff_pre_post_processors(config, make_stats())
    ema = EMA(policy, WarmupEMAConfig())
    with torch.no_grad():
        for average in ema.averages.values():
            average.add_(0.25)
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/x"), policy=config, output_dir=tmp_path / "out")
    live = {k: v.clone() for k, v in policy.state_dict().items()}
    publish_trained_model(cfg, policy, pre, post, None, ema=ema)

    models = [u for u in uploads if "model.safetensors" in u["files"]]
    assert {u["repo_id"] for u in uploads} == {"org/geodiff"}
    assert [u["revision"] for u in models] == [None, "live"]  # main first (EMA), then the live branch
    main, branch = (load_file_bytes(u["files"]["model.safetensors"], tmp_path / f"{i}.safetensors")
                    for i, u in enumerate(models))
    name = next(n for n in ema.averages if n.endswith("final_conv.1.weight"))
    assert torch.equal(main[name], ema.averages[name]) and torch.equal(branch[name], live[name])
    assert any("policy_preprocessor.json" in u["files"] for u in uploads)
    config_json = next(u["files"]["config.json"] for u in models)
    assert b'"type": "geodiff"' in config_json
    assert all(torch.equal(v, live[k]) for k, v in policy.state_dict().items())  # the live weights are back


def load_file_bytes(data: bytes, path: Path) -> dict[str, torch.Tensor]:
    path.write_bytes(data)
    return load_file(path)


# ---------------------------------------------------------------------------------------------
# The model card (README.md) of a pushed GeoDiff checkpoint

def _patch_hub(monkeypatch) -> list[dict]:
    """HfApi's create_repo / upload_folder / create_branch and the card's online validation,
    recorded instead of sent: each upload's repo, revision and files (name -> bytes)."""
    import huggingface_hub
    import huggingface_hub.repocard

    uploads: list[dict] = []

    def repo_url(repo_id: str):
        return type("RepoUrl", (), {"url": f"https://example.invalid/{repo_id}", "repo_id": repo_id})()

    def upload_folder(self, **kwargs):
        folder = Path(kwargs["folder_path"])
        files = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
        uploads.append({"revision": kwargs.get("revision"), "repo_id": kwargs["repo_id"], "files": files})
        return type("CommitInfo", (), {"repo_url": repo_url(kwargs["repo_id"])})()

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", lambda self, repo_id, **k: repo_url(repo_id))
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(huggingface_hub.HfApi, "create_branch", lambda self, *a, **k: None)
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)
    return uploads


def _pushed_card(uploads: list[dict]) -> str:
    cards = [u["files"]["README.md"].decode() for u in uploads if "README.md" in u["files"]]
    assert cards, "no README.md was uploaded"
    return cards[-1]  # the last commit's README.md is the repo's


def _train_setup(tmp_path, **policy_overrides):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    from .synthetic_data import make_synthetic_dataset

    dataset = make_synthetic_dataset(tmp_path / "ds", repo_id="local/geodiff_card", frames=6)  # 2 x 6 frames
    config = make_config(repo_id="org/geodiff", push_to_hub=True, num_candidates=3, num_inference_steps=7,
                         **policy_overrides)
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/geodiff_card", root=str(dataset.root)),
                              policy=config, output_dir=tmp_path / "out", steps=30, batch_size=4)
    return cfg, config, dataset.meta


def test_model_card_evaluation_rows_have_exact_wilson_intervals():
    from lerobot_geodiff.model_card import NO_EVALUATION, model_card_evaluation

    table = model_card_evaluation([("pick-place-v3 heldout", 8, 10), ("soccer-v3 heldout", 0, 20)])
    assert "| pick-place-v3 heldout | 8 | 10 | 80.0 % | 49.0 % to 94.3 % |" in table  # Wilson: 0.4902, 0.9433
    assert "| soccer-v3 heldout | 0 | 20 | 0.0 % | 0.0 % to 16.1 % |" in table  # 1.96^2/(20+1.96^2) = 0.1611
    assert model_card_evaluation([]) == NO_EVALUATION


def test_read_evaluation_from_lerobot_eval_and_from_a_benchmark_record(tmp_path):
    from lerobot_geodiff.model_card import read_evaluation

    eval_info = {"per_task": [], "overall": {"n_success": 11, "n_episodes": 20, "pc_success": 55.0},
                 "per_group": {"metaworld_pc": {"n_success": 11, "n_episodes": 20}}}
    (tmp_path / "eval_info.json").write_text(json.dumps(eval_info))
    assert read_evaluation(tmp_path / "eval_info.json") == [("lerobot-eval metaworld_pc", 11, 20)]
    eval_info["per_group"]["other"] = {"n_success": 0, "n_episodes": 5}
    eval_info["overall"] = {"n_success": 11, "n_episodes": 25}
    (tmp_path / "eval_info.json").write_text(json.dumps(eval_info))
    assert read_evaluation(tmp_path / "eval_info.json")[-1] == ("lerobot-eval overall", 11, 25)
    record = {"item": {"variant": "geodiff", "task": "pick-place-v3", "split": "heldout", "step": 2000,
                       "seeds": list(range(100_000, 100_010))}, "summary": {"n_episodes": 10, "successes": 8}}
    (tmp_path / "record.json").write_text(json.dumps(record))
    assert read_evaluation(tmp_path / "record.json") == [
        ("pick-place-v3 heldout (geodiff, step 2000, seeds 100000-100009)", 8, 10)]
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="bad.json"):
        read_evaluation(tmp_path / "bad.json")


def test_pushed_card_holds_config_dataset_training_length_and_evaluation(monkeypatch, tmp_path):
    """What lerobot-train --policy.push_to_hub=true uploads (publish_trained_model, the hub client
    patched): README.md holds the key config values, the dataset (repo id, frames, geometry of
    meta/geodiff.json), steps and epochs (30 x 4 / 12 frames = 10), and the evaluation row given."""
    from lerobot.common.train_utils import publish_trained_model

    from lerobot_geodiff.model_card import card_evaluation

    uploads = _patch_hub(monkeypatch)
    cfg, config, meta = _train_setup(tmp_path)
    policy = GeodiffPolicy(config, dataset_stats=make_stats())
    pre, post = make_geodiff_pre_post_processors(config, make_stats())
    with card_evaluation([("pick-place-v3 heldout", 8, 10)]):
        publish_trained_model(cfg, policy, pre, post, meta)
    card = _pushed_card(uploads)
    for row in ("| `prediction_type` | sample |", "| `horizon` | 8 |", "| `n_action_steps` | 4 |",
                "| `num_candidates` | 3 |", "| `inference_scheduler_type` | DDIM |", "| `num_inference_steps` | 7 |",
                "| `use_physics_selection` | true |", "| `use_clusters` | true |", "| `down_dims` | [16, 32] |",
                "| `pointcloud_encoder_dims` | [16, 32] |"):
        assert row in card, row
    assert "- **Repository:** [local/geodiff_card]" in card and "- **Frames:** 12" in card  # LeRobot's section
    assert '- **Task(s):** "pick the puck"' in card
    assert "| `sigma_s` | 0.002 |" in card and "| `geometry_params.eps` | 0.05 |" in card  # meta/geodiff.json
    assert "- **Training length:** 30 steps x batch 4 = 120 samples over 12 frames: 10.00 epochs" in card
    assert "| pick-place-v3 heldout | 8 | 10 | 80.0 % | 49.0 % to 94.3 % |" in card
    assert "No evaluation" not in card
    assert card.startswith("---\n") and "library_name: lerobot" in card  # LeRobot's card data kept
    assert {"config.json", "train_config.json"} <= {n for u in uploads for n in u["files"]}


def test_pushed_card_without_evaluation_says_none_was_given(monkeypatch, tmp_path):
    from lerobot.common.train_utils import publish_trained_model

    from lerobot_geodiff.model_card import NO_EVALUATION

    uploads = _patch_hub(monkeypatch)
    cfg, config, _ = _train_setup(tmp_path)
    publish_trained_model(cfg, GeodiffPolicy(config, dataset_stats=make_stats()), None, None, None)
    card = _pushed_card(uploads)
    assert NO_EVALUATION in card and "Wilson interval |" not in card
    assert "- **Repository:** `local/geodiff_card`" in card  # from the train config, no metadata
    assert "- **Training length:** 30 steps x batch 4 = 120 samples (epochs unknown" in card


def test_model_card_cli_pushes_a_trained_checkpoint_with_its_evaluation(monkeypatch, tmp_path):
    """python -m lerobot_geodiff.model_card CHECKPOINT --repo-id ... --eval eval_info.json: the
    checkpoint directory lerobot-train writes, published by LeRobot's publish_trained_model."""
    from lerobot_geodiff import model_card

    uploads = _patch_hub(monkeypatch)
    cfg, config, _ = _train_setup(tmp_path)
    checkpoint = tmp_path / "pretrained_model"
    GeodiffPolicy(config, dataset_stats=make_stats()).save_pretrained(checkpoint)
    for processor in make_geodiff_pre_post_processors(config, make_stats()):
        processor.save_pretrained(checkpoint)
    cfg.save_pretrained(checkpoint)
    (tmp_path / "eval_info.json").write_text(json.dumps(
        {"overall": {"n_success": 8, "n_episodes": 10}, "per_group": {"metaworld_pc": {"n_success": 8, "n_episodes": 10}}}))
    model_card.main([str(checkpoint), "--repo-id", "org/geodiff_card", "--eval", str(tmp_path / "eval_info.json")])
    assert {u["repo_id"] for u in uploads} == {"org/geodiff_card"}
    files = {n for u in uploads for n in u["files"]}
    assert {"model.safetensors", "config.json", "policy_preprocessor.json", "train_config.json", "README.md"} <= files
    card = _pushed_card(uploads)
    assert "| lerobot-eval metaworld_pc | 8 | 10 | 80.0 % | 49.0 % to 94.3 % |" in card
    assert "- **Frames:** 12" in card and "over 12 frames: 10.00 epochs" in card


def test_card_of_other_policies_and_disabled_patch_is_lerobots(monkeypatch):
    import huggingface_hub.repocard
    from lerobot.common import train_utils
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_geodiff import patches

    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)
    assert patches.patch_model_card() and getattr(train_utils.generate_model_card, "_geodiff_patch", False)
    original = train_utils.generate_model_card.__wrapped__
    diffusion = DiffusionConfig()
    assert str(train_utils.generate_model_card(diffusion)) == str(original(diffusion))
    assert "## GeoDiff" in str(train_utils.generate_model_card(make_config()))
    monkeypatch.setenv("GEODIFF_NO_LEROBOT_PATCHES", "1")
    assert patches.patch_model_card() is False
