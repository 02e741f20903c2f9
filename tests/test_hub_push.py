"""A GeoDiff checkpoint to a hub, at the client boundary (no network): LeRobot 0.7's
``publish_trained_model`` (what ``lerobot-train --policy.push_to_hub=true`` calls) uploads the
model, its processors and the model card through ``huggingface_hub.HfApi``; with an EMA the
averaged weights go to ``main`` and the live ones to a ``live`` branch."""

from __future__ import annotations

from pathlib import Path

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
