"""Where the harness runs its jobs (``run_benchmark.py --executor=...``).

Every training run is one ``lerobot-train`` command and every evaluation job one ``python -m
benchmarks.harness.evaluate_job SPEC.json`` command; the harness decides what to run (the cache),
hands each command to an executor, waits for it and writes the records itself (``train.json``
after the checkpoint exists; an evaluation's JSON is written by the job, key-checked here). So
the cache, the records and the report are the same whichever executor ran the commands; only
where they ran and how many at a time differ.

- ``local`` (default): child processes of the harness, ``train_jobs`` / ``eval_jobs`` at a
  time, the usable cores shared among them (what the harness always did); on CUDA each job sees
  one of the visible GPUs (``CUDA_VISIBLE_DEVICES``, :class:`GpuPool`), so ``--device=cuda``
  jobs side by side spread over the GPUs instead of all landing on cuda:0.
- ``submitit``: each command is a submitit job: a Slurm job (``--cluster=slurm``, what a lab's
  cluster runs; resources from :func:`job_resources`), or submitit's local executor
  (``--cluster=local``: a process per job on this machine, what the tests run). Up to
  ``max_jobs`` are in flight; the scheduler queues them. The nodes must see this checkout, its
  venv and ``--output`` at the same paths (a shared filesystem); a job gets this machine's
  harness settings (``HF_HUB_OFFLINE``, ``OMP_NUM_THREADS``, ``PYTHONPATH`` ...) on top of the
  node's own environment (its ``CUDA_VISIBLE_DEVICES`` stays the scheduler's: Slurm gives each
  job the GPU it allocated; submitit's local executor, which would give every job GPU 0, gets
  each job's GPU from the :class:`GpuPool` as ``visible_gpus``).

Why submitit: it is a small pure-Python dependency (``pip install .[cluster]``), talks to
Slurm (the scheduler most labs' GPU clusters run) through ``sbatch`` / ``sacct`` with no daemon to
start, and its local executor runs the same code path on one machine, so it is testable here.
Ray would need a running Ray cluster (or ``ray.init`` on each machine) and its own object store
for what are independent shell commands.
"""

from __future__ import annotations

import os
import threading
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

EXECUTORS = ("local", "submitit")


@dataclass(frozen=True)
class JobResources:
    """What one job asks the scheduler for (the local executor uses ``cpus`` only, as threads)."""

    gpus: int = 0
    cpus: int = 1
    mem_gb: int = 8
    timeout_min: int = 120

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def job_resources(profile: Any, kind: str) -> JobResources:
    """Resources of a ``kind`` ("train" / "eval") job of ``profile``: one GPU per job where the
    profile runs on CUDA (a training run is ~10-15 GPU-min, an evaluation job 60-240 episodes
    of CPU-bound rollouts: one GPU each keeps them independent; ``PAPER_SIZING``); training gets
    its dataloader workers + 1 cores, an evaluation job 2 (its torch threads); the job's ``cuda`` is
    the GPU its executor gives it (``CUDA_VISIBLE_DEVICES``: :class:`GpuPool` here, the scheduler
    on Slurm), never every job cuda:0; timeouts with ~4x
    margin over the paper profile's estimates (a timed-out training resumes from its last
    checkpoint on the next invocation, a timed-out evaluation job keeps its finished items)."""
    gpus = 1 if str(profile.device).startswith("cuda") else 0
    if kind == "train":
        return JobResources(gpus=gpus, cpus=max(1, int(profile.num_workers)) + 1, mem_gb=32 if gpus else 16, timeout_min=120)
    if kind == "eval":
        return JobResources(gpus=gpus, cpus=2, mem_gb=16, timeout_min=240)
    raise ValueError(f"unknown job kind {kind!r} (train / eval)")


def visible_gpus() -> list[str]:
    """The GPUs this process may hand to its jobs, as ``CUDA_VISIBLE_DEVICES`` names them: the
    entries of this process's ``CUDA_VISIBLE_DEVICES`` where it is set (as many as torch counts),
    else ``0 .. torch.cuda.device_count() - 1``; none without CUDA."""
    try:
        import torch

        count = int(torch.cuda.device_count())
    except Exception:  # noqa: BLE001 - no torch / no driver: no GPU to hand out
        count = 0
    listed = os.environ.get("CUDA_VISIBLE_DEVICES")
    if listed is not None:
        return [d.strip() for d in listed.split(",") if d.strip()][:count]
    return [str(i) for i in range(count)]


class GpuPool:
    """The GPUs an executor's jobs run on: each job leases the ``n`` GPUs that the fewest running
    jobs use, then the ones leased least often, then the lowest (so jobs one after another go
    round-robin, and up to one job per GPU runs side by side alone on it). ``gpus``: the GPU names
    (None: :func:`visible_gpus`, read at the first lease)."""

    def __init__(self, gpus: list[str] | None = None):
        self._gpus = None if gpus is None else [str(g) for g in gpus]
        self._busy: Counter[str] = Counter()
        self._leased: Counter[str] = Counter()
        self._lock = threading.Lock()

    @property
    def gpus(self) -> list[str]:
        with self._lock:
            if self._gpus is None:
                self._gpus = visible_gpus()
            return list(self._gpus)

    @contextmanager
    def lease(self, n: int) -> Iterator[list[str] | None]:
        """The GPUs of one job while it runs (None: no GPU asked for, or none visible)."""
        gpus = self.gpus if n > 0 else []
        if not gpus:
            yield None
            return
        with self._lock:
            order = sorted(range(len(gpus)), key=lambda i: (self._busy[gpus[i]], self._leased[gpus[i]], i))
            chosen = [gpus[i] for i in sorted(order[: min(n, len(gpus))])]
            for g in chosen:
                self._busy[g] += 1
                self._leased[g] += 1
        try:
            yield chosen
        finally:
            with self._lock:
                for g in chosen:
                    self._busy[g] -= 1


def env_overrides(env: dict[str, str]) -> dict[str, str]:
    """The entries of ``env`` that differ from this process's environment: what a job on another
    machine gets on top of that machine's own environment."""
    return {k: v for k, v in env.items() if os.environ.get(k) != v}


def run_command(cmd: list[str], log_path: str, overrides: dict[str, str], append: bool = False) -> dict:
    """Run ``cmd`` where the job landed (:func:`benchmarks.harness.processes.run_logged`: output into
    ``log_path``, rc / wall_s / cpu_s of the command), with ``overrides`` on this node's environment."""
    from benchmarks.harness.processes import run_logged

    return run_logged(cmd, Path(log_path), env={**os.environ, **overrides}, append=append)


class LocalExecutor:
    """Child processes of the harness (``processes.run_logged``); a job that asks for GPUs
    (:func:`job_resources`: ``--device=cuda``) sees the ones ``gpus`` leases it as its
    ``CUDA_VISIBLE_DEVICES`` (its ``cuda`` is then that GPU)."""

    name = "local"

    def __init__(self, gpus: GpuPool | None = None):
        self.gpus = gpus or GpuPool()

    def parallel(self, local_jobs: int, pending: int) -> int:
        return min(local_jobs, pending)

    def threads(self, jobs: int, resources: JobResources) -> int | None:
        """Torch threads of a job among ``jobs`` side by side (None: torch's default, one job)."""
        from benchmarks.harness.processes import threads_per_job

        return None if jobs <= 1 else threads_per_job(jobs)

    def run(self, name: str, cmd: list[str], log_path: Path, env: dict[str, str], resources: JobResources,
            append: bool = False) -> dict:
        from benchmarks.harness.processes import run_logged

        with self.gpus.lease(resources.gpus) as gpus:
            if gpus is not None:
                env = {**env, "CUDA_VISIBLE_DEVICES": ",".join(gpus)}
            result = run_logged(cmd, log_path, env=env, append=append)
        return result if gpus is None else {**result, "gpus": gpus}

    def cancel_all(self) -> None:
        from benchmarks.harness.processes import kill_children

        kill_children()

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name}


class SubmititExecutor:
    """Each command a submitit job (module docstring). ``folder``: submitit's job files (pickles,
    its own logs; the command's log is the harness's as with ``local``); ``cluster``: "slurm",
    "local" or None (submitit's choice: Slurm where ``sbatch`` is found, else local);
    ``slurm``: extra ``slurm_*`` parameters (partition, account, qos, ...) without the prefix."""

    name = "submitit"

    def __init__(self, folder: Path, cluster: str | None = None, max_jobs: int = 256,
                 slurm: dict[str, Any] | None = None, poll_s: float = 1.0, gpus: GpuPool | None = None):
        try:
            import submitit
        except ImportError as err:  # the optional extra
            raise ImportError("--executor=submitit needs submitit: pip install -e '.[cluster]'") from err
        self._submitit = submitit
        # The job unpickles run_command from this checkout: its processes (submitit's local ones,
        # or Slurm's, which get this environment with sbatch's default --export=ALL) import it.
        from benchmarks.harness.methods import REPO_ROOT

        paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        if str(REPO_ROOT) not in paths:
            os.environ["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), *paths])
        self.folder = Path(folder)
        self.cluster = cluster
        self.max_jobs = max(1, int(max_jobs))
        self.slurm = dict(slurm or {})
        self.poll_s = poll_s
        self.gpus = gpus or GpuPool()  # submitit's local cluster only (Slurm allocates its own)
        self._live: set[Any] = set()
        self._lock = threading.Lock()

    def parallel(self, local_jobs: int, pending: int) -> int:
        return min(self.max_jobs, pending)

    def threads(self, jobs: int, resources: JobResources) -> int | None:
        return resources.cpus  # each job has its own cores

    def resolved_cluster(self) -> str:
        """The cluster jobs go to: ``cluster``, or submitit's choice (Slurm where ``sbatch`` is found)."""
        return self.cluster or self._submitit.AutoExecutor.which()

    def _executor(self, name: str, resources: JobResources, gpus: list[str] | None = None):
        """A submitit executor for one job; ``gpus``: the GPUs a local-cluster job sees (the pool's)."""
        params: dict[str, Any] = dict(name=name, timeout_min=resources.timeout_min, cpus_per_task=resources.cpus,
                                      mem_gb=resources.mem_gb, nodes=1, tasks_per_node=1)
        if resources.gpus:
            params["gpus_per_node"] = resources.gpus
        if self.resolved_cluster() == "local":
            # submitit's local executor itself: AutoExecutor does not pass ``visible_gpus`` on, and
            # without it every job sees GPUs 0..gpus_per_node-1 (all of them GPU 0).
            executor = self._submitit.LocalExecutor(folder=self.folder)
            if gpus and all(g.isdigit() for g in gpus):
                params["visible_gpus"] = tuple(int(g) for g in gpus)
        else:
            executor = self._submitit.AutoExecutor(folder=self.folder, cluster=self.cluster)
            params.update({f"slurm_{k}": v for k, v in self.slurm.items()})
        executor.update_parameters(**params)
        return executor

    def run(self, name: str, cmd: list[str], log_path: Path, env: dict[str, str], resources: JobResources,
            append: bool = False) -> dict:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        # On submitit's local cluster each job gets the pool's GPUs; Slurm sets CUDA_VISIBLE_DEVICES
        # to the GPUs it allocated.
        local = self.resolved_cluster() == "local"
        with self.gpus.lease(resources.gpus) if local else nullcontext(None) as gpus:
            job = self._executor(name, resources, gpus).submit(run_command, cmd, str(log_path), env_overrides(env), append)
            with self._lock:
                self._live.add(job)
            try:
                # submitit's result() polls the scheduler; a job that died (timeout, preemption, node
                # failure) raises here with its stderr, as a failed command does locally.
                result = job.result()
            finally:
                with self._lock:
                    self._live.discard(job)
        return {**result, "job_id": str(job.job_id), **({"gpus": gpus} if gpus is not None else {})}

    def cancel_all(self) -> None:
        with self._lock:
            live = list(self._live)
        for job in live:
            try:
                job.cancel(check=False)
            except Exception:  # noqa: BLE001 - best effort on interrupt
                pass

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "cluster": self.cluster or "auto", "max_jobs": self.max_jobs, "slurm": self.slurm}


def make_executor(name: str, output: Path, cluster: str | None = None, max_jobs: int = 256,
                  slurm: dict[str, Any] | None = None):
    if name == "local":
        return LocalExecutor()
    if name == "submitit":
        return SubmititExecutor(Path(output) / "jobs" / "submitit", cluster=cluster, max_jobs=max_jobs, slurm=slurm)
    raise ValueError(f"unknown executor {name!r}; executors: {', '.join(EXECUTORS)}")


def job_plan(profile: Any) -> dict[str, Any]:
    """How many training and evaluation jobs ``profile`` hands to an executor (everything uncached,
    as on a fresh --output) and what each asks for; the same loops as ``runner.run_benchmark``."""
    from benchmarks.harness.methods import get_methods, trained_methods

    methods = get_methods(profile.methods)
    train = 0
    for task in profile.tasks:
        for method in trained_methods(methods):
            if any(profile.runs_on(m.key, task) for m in methods if m.train_key == method.key):
                train += len(profile.seeds_for(task, method.key))
    evals = sum(len(profile.seeds_for(task, m.key)) for task in profile.tasks for m in methods if profile.runs_on(m.key, task))
    plan = {"train_jobs": train, "eval_jobs": evals,
            "train": job_resources(profile, "train").to_dict(), "eval": job_resources(profile, "eval").to_dict()}
    plan["gpu_jobs"] = train * int(plan["train"]["gpus"] > 0) + evals * int(plan["eval"]["gpus"] > 0)
    return plan
