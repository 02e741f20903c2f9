"""One evaluation job: ``python -m benchmarks.harness.evaluate_job SPEC.json``.

The spec (written by :func:`benchmarks.harness.runner.run_eval_jobs`) lists evaluations of one
run's checkpoints; each runs :func:`lerobot_geodiff.evaluation.evaluate_checkpoint` and is written
to its ``out`` JSON as soon as it finishes (atomically), so a killed job keeps its finished items.
GeoDiff's recorded decisions (``record_selection``) go to a ``-selection.npz`` next to it.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def save_selection(path: Path, record: list[dict]) -> None:
    """Stack one episode's decisions into arrays (executed paths NaN-padded)."""
    if not record or "positions" not in record[0]:
        return
    width = max(len(e["executed"]) for e in record)
    executed = np.full((len(record), width, 3), np.nan)
    for i, entry in enumerate(record):
        executed[i, : len(entry["executed"])] = entry["executed"]
    arrays = {
        "step": np.array([e["step"] for e in record]),
        "ee": np.stack([e["ee"] for e in record]),
        "cloud": np.stack([e["cloud"] for e in record]),
        "positions": np.stack([e["positions"] for e in record]),
        "chosen": np.array([int(e["chosen"]) for e in record]),
        "score": np.stack([e["score"] for e in record]),
        "collides": np.stack([e["collides"] for e in record]),
        "executed": executed,
    }
    if all(e.get("robot_mask") is not None for e in record):
        arrays["robot_mask"] = np.stack([e["robot_mask"] for e in record])
    if all(e.get("gripper_opening") is not None for e in record):
        arrays["gripper_opening"] = np.array([e["gripper_opening"] for e in record])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + f".tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    spec = json.loads(Path(argv[0]).read_text())
    import torch

    import lerobot_geodiff  # noqa: F401
    from benchmarks.harness.paths import portable
    from benchmarks.harness.suites import env_config
    from lerobot_geodiff.evaluation import CollisionCriterion, evaluate_checkpoint, json_ready
    from lerobot_geodiff.geometry import GeometryParams

    if "OMP_NUM_THREADS" in os.environ:
        torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    for item in spec["items"]:
        out = Path(item["out"])
        existing = None
        try:
            existing = json.loads(out.read_text())
        except (OSError, ValueError):
            pass
        if existing and existing.get("key") == item["key"]:
            continue
        criterion_kwargs = dict(item["criterion"])
        criterion_kwargs["geometry_params"] = GeometryParams(**criterion_kwargs["geometry_params"])
        criterion = CollisionCriterion(**criterion_kwargs)
        env_cfg = env_config(item.get("env_type", "metaworld_pc"), item["env_kwargs"])
        usage0 = resource.getrusage(resource.RUSAGE_SELF)
        print(f"evaluating {item['variant']} {item['task']} seed {item['seed']} step {item['step']} "
              f"{item['split']} ({len(item['seeds'])} episodes)", flush=True)
        start = time.perf_counter()
        result = evaluate_checkpoint(
            item["checkpoint"], env_cfg, item["seeds"], sigma_s=item["sigma_s"], criterion=criterion,
            device=spec.get("device", "cpu"), policy_overrides=item["overrides"],
            record_selection_episodes=[0] if item["record_selection"] else [], progress=True,
        )
        usage1 = resource.getrusage(resource.RUSAGE_SELF)
        if item["record_selection"]:
            record = result["episodes"][0].pop("selection_record", None)
            save_selection(out.with_name(out.stem + "-selection.npz"), record or [])
        for episode in result["episodes"]:
            episode.pop("selection_record", None)
        payload = {  # its paths portable: $OUTPUT/runs/... (benchmarks.harness.paths)
            "key": item["key"],
            "item": {**{k: item[k] for k in ("variant", "task", "seed", "step", "final", "split", "seeds", "checkpoint",
                                             "overrides", "env_kwargs", "sigma_s")},
                     "env_type": item.get("env_type", "metaworld_pc")},
            **json_ready(result),
            "git": spec.get("git"),
            "job_wall_s": time.perf_counter() - start,
            "job_cpu_s": (usage1.ru_utime + usage1.ru_stime) - (usage0.ru_utime + usage0.ru_stime),
        }
        tmp = out.with_name(out.name + f".tmp{os.getpid()}")
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps(portable(payload, spec.get("output")), indent=1))
        os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
