"""Where a benchmark's run or report was made: the checkout's commit (:func:`git_info`, in every
``train.json``, evaluation job spec and ``results.json``) and the machine (:func:`machine_info`,
in ``results.json``)."""

from __future__ import annotations

import os
import platform
import subprocess
from typing import Any

from benchmarks.harness.methods import REPO_ROOT


def git_info() -> dict[str, Any]:
    """This checkout's commit and how many files differ from it (the provenance of a run or report)."""
    def git(*args):
        try:
            return subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    return {"commit": git("rev-parse", "HEAD"), "dirty_files": len((git("status", "--porcelain") or "").splitlines())}


def machine_info() -> dict[str, Any]:
    """Platform, CPU model and count, Python, torch, CUDA device, lerobot version and the load
    average when the report was rendered (a wall time reads against it)."""
    import torch

    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_avg_at_report": os.getloadavg()[0],
    }
    try:
        import lerobot

        info["lerobot"] = getattr(lerobot, "__version__", None)
    except ImportError:  # pragma: no cover
        pass
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            info["cpu_model"] = names[0]
    except OSError:
        pass
    return info
