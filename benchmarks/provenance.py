"""Where a benchmark record came from: the checkout's commit and the machine that ran it,
shared by every script that writes a record (``study.py``, ``imagination_throughput.py``).

Examples:
    >>> info = machine("cpu")
    >>> info["summary"] == f"{info['cpu_count']} CPU cores" and "torch" in info
    True
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

__all__ = ["git_commit", "machine"]


def git_commit() -> str:
    """``HEAD``'s commit of this checkout, ``-dirty`` when tracked files differ from it;
    ``unknown (not a git checkout)`` outside one."""
    def git(*args):
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)

    try:
        head = git("rev-parse", "HEAD")
    except OSError:
        return "unknown (not a git checkout)"
    if head.returncode:
        return "unknown (not a git checkout)"
    dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    return head.stdout.strip() + ("-dirty" if dirty else "")


def machine(device: str = "cpu") -> dict:
    """Platform, Python, processor, CPU cores, torch and, on CUDA, the GPU's name; ``summary``
    says it in a few words (the report's tables quote it)."""
    import torch

    cores = os.cpu_count()
    info = {"platform": platform.platform(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine(), "cpu_count": cores, "torch": torch.__version__,
            "summary": f"{cores} CPU cores"}
    if device.startswith("cuda"):
        info["gpu"] = info["summary"] = torch.cuda.get_device_name(torch.device(device))
    return info
