"""The harness's child processes: their environment, their logs and CPU time, and stopping them.

Every training and evaluation command runs through :func:`run_logged` (the local executor and,
on a node, a submitit job alike: ``executors``), with :func:`subprocess_env`'s settings."""

from __future__ import annotations

import os
import resource
import subprocess
import threading
import time
from pathlib import Path

from benchmarks.harness.methods import REPO_ROOT


def subprocess_env(threads: int | None = None) -> dict[str, str]:
    """Offline, headless, passive OpenMP waits (spin-waiting under load makes torch far slower)."""
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    env.update(HF_HUB_OFFLINE="1", OMP_WAIT_POLICY="PASSIVE",
               PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
        env["MKL_NUM_THREADS"] = str(threads)
    return env


def children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


# Children of run_logged still running (trainings side by side), for kill_children.
_LIVE: set[subprocess.Popen] = set()
_LIVE_LOCK = threading.Lock()


def kill_children() -> None:
    """Kill every run_logged child still running (an interrupted train_runs)."""
    with _LIVE_LOCK:
        live = list(_LIVE)
    for proc in live:
        proc.kill()


def run_logged(cmd: list[str], log_path: Path, env: dict[str, str] | None = None, append: bool = False) -> dict:
    """Run ``cmd`` with stdout+stderr into ``log_path``; returns rc, wall_s, cpu_s (children)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    with open(log_path, "a" if append else "w") as log:
        log.write("+ " + " ".join(cmd) + "\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env or subprocess_env(), cwd=REPO_ROOT)
        with _LIVE_LOCK:
            _LIVE.add(proc)
        try:
            # This child's own CPU time (and its reaped children's), also while others run beside it.
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        finally:
            with _LIVE_LOCK:
                _LIVE.discard(proc)
        proc.returncode = os.waitstatus_to_exitcode(status)
    return {"rc": proc.returncode, "wall_s": time.perf_counter() - wall0, "cpu_s": usage.ru_utime + usage.ru_stime}


def log_tail(path: Path, chars: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-chars:]
    except OSError:
        return ""


def threads_per_job(jobs: int) -> int:
    """Threads of each of ``jobs`` processes sharing the cores this process may run on (its
    affinity mask; os.cpu_count ignores it)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, cores // max(1, jobs))
