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


def _mock_gpus(monkeypatch, count: int, visible: str | None = None) -> None:
    """torch sees ``count`` GPUs (there is none here); ``visible``: this process's CUDA_VISIBLE_DEVICES."""
    import torch

    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
    if visible is None:
        monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    else:
        monkeypatch.setenv("CUDA_VISIBLE_DEVICES", visible)


_PRINT_GPU = [sys.executable, "-c", "import os; print('gpu', repr(os.environ.get('CUDA_VISIBLE_DEVICES')))"]


def test_gpu_pool_spreads_jobs_over_the_visible_gpus(monkeypatch):
    """Jobs one after another go round-robin over torch's GPUs, jobs side by side each get a GPU
    of their own while there are enough (then the least used), and the GPUs are the ones this
    process's CUDA_VISIBLE_DEVICES names; no CUDA: no GPU handed out."""
    from benchmarks.harness.executors import GpuPool, visible_gpus

    _mock_gpus(monkeypatch, 3)
    assert visible_gpus() == ["0", "1", "2"]
    pool = GpuPool()
    order = []
    for _ in range(4):
        with pool.lease(1) as gpus:
            order.append(gpus)
    assert order == [["0"], ["1"], ["2"], ["0"]]
    with pool.lease(1) as a, pool.lease(1) as b, pool.lease(1) as c, pool.lease(1) as d:
        assert sorted(a + b + c) == ["0", "1", "2"] and d in (a, b, c)
    with pool.lease(2) as two:
        assert len(set(two)) == 2
    with pool.lease(0) as none:
        assert none is None

    _mock_gpus(monkeypatch, 2, visible="4,6")
    assert visible_gpus() == ["4", "6"]
    _mock_gpus(monkeypatch, 0)
    with GpuPool().lease(1) as gpus:
        assert gpus is None


def test_local_executor_runs_each_cuda_job_on_its_own_gpu(monkeypatch, tmp_path):
    """The paper profile (device cuda) asks one GPU per job; the local executor sets each job's
    CUDA_VISIBLE_DEVICES to the next GPU (its ``cuda`` is that GPU, not everyone's cuda:0), side
    by side as in run_eval_jobs; a CPU job's environment is left alone."""
    from benchmarks.harness.executors import LocalExecutor, job_resources
    from benchmarks.harness.runner import run_pooled

    _mock_gpus(monkeypatch, 2, visible="3,5")
    resources = job_resources(get_profile("paper"), "eval")
    assert resources.gpus == 1
    executor = LocalExecutor()
    env = subprocess_env()
    results = [executor.run(f"j{i}", _PRINT_GPU, tmp_path / f"j{i}.log", env, resources) for i in range(3)]
    assert [r["gpus"] for r in results] == [["3"], ["5"], ["3"]]
    assert ["gpu '3'" in (tmp_path / f"j{i}.log").read_text() for i in range(3)] == [True, False, True]
    assert "gpu '5'" in (tmp_path / "j1.log").read_text()

    # Two jobs side by side (the evaluation pool): a GPU each.
    slow = [sys.executable, "-c", "import os, time; time.sleep(1.5); print('gpu', os.environ['CUDA_VISIBLE_DEVICES'])"]
    calls = [(executor.run, (f"p{i}", slow, tmp_path / f"p{i}.log", env, resources)) for i in range(2)]
    futures = run_pooled(calls, 2, executor)
    assert sorted(g for f in futures for g in f.result()["gpus"]) == ["3", "5"]

    cpu = executor.run("cpu", _PRINT_GPU, tmp_path / "cpu.log", env, job_resources(get_profile("tiny"), "eval"))
    assert "gpus" not in cpu and "gpu '3,5'" in (tmp_path / "cpu.log").read_text()


def test_submitit_local_jobs_get_the_pools_gpus(monkeypatch, tmp_path):
    """submitit's local cluster gives every job GPUs 0..n-1 by itself (all on GPU 0); the
    executor passes each job its GPU (``visible_gpus``); a Slurm job's are the scheduler's."""
    _mock_gpus(monkeypatch, 2)
    executor = SubmititExecutor(tmp_path / "submitit", cluster="local")
    resources = JobResources(gpus=1, timeout_min=5)
    assert executor._executor("x", resources, ["1"]).parameters["visible_gpus"] == (1,)

    # On Slurm (no srun here: a stand-in job) the pool hands out nothing: the allocation is Slurm's.
    class _Job:
        job_id = "42"

        def result(self):
            return {"rc": 0, "wall_s": 0.0, "cpu_s": 0.0}

    asked = []

    class _Slurm:
        def submit(self, *args):
            return _Job()

    monkeypatch.setattr(executor, "resolved_cluster", lambda: "slurm")
    monkeypatch.setattr(executor, "_executor", lambda name, res, gpus=None: asked.append(gpus) or _Slurm())
    assert "gpus" not in executor.run("s", _PRINT_GPU, tmp_path / "s.log", subprocess_env(), resources)
    assert asked == [None]


@pytest.mark.slow
def test_submitit_local_jobs_run_on_their_pools_gpu(monkeypatch, tmp_path):
    """Two real submitit local jobs, one after the other: each sees its own GPU (38 s: slow)."""
    _mock_gpus(monkeypatch, 2)
    executor = SubmititExecutor(tmp_path / "submitit", cluster="local")
    resources = JobResources(gpus=1, timeout_min=5)
    results = [executor.run(f"g{i}", _PRINT_GPU, tmp_path / f"g{i}.log", subprocess_env(), resources) for i in range(2)]
    assert [r["gpus"] for r in results] == [["0"], ["1"]]
    assert "gpu '0'" in (tmp_path / "g0.log").read_text() and "gpu '1'" in (tmp_path / "g1.log").read_text()
