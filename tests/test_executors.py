"""The harness's executors (benchmarks/harness/executors.py): local processes or submitit jobs
(submitit's local executor here; Slurm on a cluster) run the same commands and leave the same
cache, records and report."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.harness.executors import JobResources, LocalExecutor, SubmititExecutor, job_plan, job_resources
from benchmarks.harness.methods import METHODS, REPO_ROOT
from benchmarks.harness.profiles import get_profile
from benchmarks.harness.processes import subprocess_env
from benchmarks.harness.runner import TrainRun, ensure_trained, train_runs

submitit = pytest.importorskip("submitit")  # in the test extra; CI has it

CLI = REPO_ROOT / "benchmarks" / "run_benchmark.py"
# Timing and provenance: what differs between any two runs of the same job, on any executor.
VOLATILE = {"wall_s", "cpu_s", "finished", "load_avg_end", "git", "executor", "cluster", "max_jobs", "slurm",
            "train_jobs", "threads"}


def _fake_train_run(tmp_path: Path, name: str, steps: int = 2) -> TrainRun:
    """A TrainRun whose "lerobot-train" writes the final checkpoint and prints its threads."""
    run_dir = tmp_path / name / "seed0-abc"
    weights = run_dir / "train" / "checkpoints" / f"{steps:06d}" / "pretrained_model" / "model.safetensors"
    script = (f"import os, pathlib; p = pathlib.Path({str(weights)!r}); p.parent.mkdir(parents=True, exist_ok=True); "
              "p.write_bytes(b'w'); print('threads', os.environ.get('OMP_NUM_THREADS'), 'offline', os.environ['HF_HUB_OFFLINE'])")
    return TrainRun(METHODS["geodiff"], "pick-place-v3", 0, steps, "abc", run_dir, [sys.executable, "-c", script])


def test_submitit_job_runs_the_command_with_the_harness_environment(tmp_path):
    executor = SubmititExecutor(tmp_path / "submitit", cluster="local")
    env = subprocess_env(threads=3)
    cmd = [sys.executable, "-c", "import os; print('x', os.environ['OMP_NUM_THREADS'], os.environ['OMP_WAIT_POLICY'])"]
    result = executor.run("probe", cmd, tmp_path / "probe.log", env, JobResources(cpus=3, timeout_min=5))
    assert result["rc"] == 0 and result["wall_s"] > 0 and result["cpu_s"] >= 0 and result["job_id"]
    log = (tmp_path / "probe.log").read_text()
    assert log.startswith("+ ") and "x 3 PASSIVE" in log  # run_logged's log, the overrides applied
    failed = executor.run("fail", [sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "fail.log", env, JobResources())
    assert failed["rc"] == 3  # a failing command is a result (the harness reports it), not a lost job


def test_training_records_are_the_same_on_either_executor(tmp_path):
    """ensure_trained through submitit and through local processes: the same train.json but for
    timing and where it ran; train_runs runs them side by side."""
    profile = get_profile("tiny")
    local_run, submitit_run = _fake_train_run(tmp_path, "local"), _fake_train_run(tmp_path, "submitit")
    executor = SubmititExecutor(tmp_path / "jobs", cluster="local")
    done = train_runs([("a", submitit_run)], profile, lambda msg: None, executor)
    local_record, trained = ensure_trained(local_run, profile, lambda msg: None, executor=LocalExecutor())
    submitit_record, trained_too = done["a"]
    assert trained and trained_too
    assert submitit_record["executor"] == "submitit" and local_record["executor"] == "local"
    strip = {"command", "run_dir"}  # the fake commands name their own directories
    assert ({k: v for k, v in local_record.items() if k not in VOLATILE | strip}
            == {k: v for k, v in submitit_record.items() if k not in VOLATILE | strip})
    assert json.loads(submitit_run.record_path.read_text()) == submitit_record
    # A scheduler's job gets its own cores as threads; locally one run alone keeps torch's default.
    cpus = job_resources(profile, "train").cpus
    assert f"threads {cpus} offline 1" in (submitit_run.run_dir / "train.log").read_text()
    assert "threads None offline 1" in (local_run.run_dir / "train.log").read_text()
    # Cached on the next call, whichever executor asks.
    assert ensure_trained(submitit_run, profile, lambda msg: None, executor=LocalExecutor()) == (submitit_record, False)


def test_paper_plan_counts_the_gpu_jobs():
    """The paper profile's jobs (PAPER_SIZING: 6 trained methods x 13 tasks x 3 seeds = 234 runs;
    7 variants x 13 x 3 = 273 evaluation jobs), one GPU each on CUDA, printed by --plan."""
    plan = job_plan(get_profile("paper"))
    assert (plan["train_jobs"], plan["eval_jobs"], plan["gpu_jobs"]) == (234, 273, 507)
    assert plan["train"] == {"gpus": 1, "cpus": 9, "mem_gb": 32, "timeout_min": 120}
    assert plan["eval"]["gpus"] == 1
    out = subprocess.run([sys.executable, str(CLI), "--profile", "paper", "--executor", "submitit", "--plan"],
                         capture_output=True, text=True, timeout=120, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["train_jobs"] == 234
    assert job_plan(get_profile("tiny"))["gpu_jobs"] == 0  # CPU profiles ask for no GPU


@pytest.mark.slow  # ~3 min on 2 shared cores: the tiny profile end to end through submitit
def test_tiny_profile_through_submitit_then_cached_for_local(tmp_path):
    """run_benchmark.py --executor submitit (local cluster) trains and evaluates the tiny profile;
    the same output with --executor local then finds every run and evaluation cached (the same
    keys) and renders the same report but for its timestamps and costs."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_WAIT_POLICY": "PASSIVE"}
    output = tmp_path / "tiny"

    def cli(*extra: str) -> dict:
        out = subprocess.run([sys.executable, str(CLI), "--profile", "tiny", "--output", str(output), *extra],
                             capture_output=True, text=True, env=env, timeout=900)
        assert out.returncode == 0, f"{out.stdout[-4000:]}\n{out.stderr[-6000:]}"
        return json.loads((output / "last_invocation.json").read_text())

    first = cli("--executor", "submitit", "--cluster", "local")
    assert (first["trained"], first["evaluated"]) == (2, 9)
    assert {json.loads(p.read_text())["executor"] for p in output.rglob("train.json")} == {"submitit"}
    assert list((output / "jobs" / "submitit").iterdir()), "no submitit job files"
    report = json.loads((output / "results.json").read_text())
    second = cli("--executor", "local")
    assert (second["trained"], second["train_cached"], second["evaluated"], second["eval_cached"]) == (0, 2, 0, 9)
    again = json.loads((output / "results.json").read_text())
    assert again["results"] == report["results"] and again["runs"] == report["runs"]
    assert again["evaluations"] == report["evaluations"]
