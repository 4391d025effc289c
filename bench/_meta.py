"""What every benchmark records beside its numbers: the commit, the machine, the run.

The scripts under bench/ run as ``python bench/<name>.py``, so this module sits on their
``sys.path`` and they ``import _meta``.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
# Tracked sources a measurement depends on; results and docs written by a run do not count.
SOURCES = ("python", "nbf_ext", "csrc", "bench/*.py")


def git_commit() -> str:
    """The commit measured: $NBF_COMMIT when set (the GPU machine gets a copy of the tree
    without its history), else HEAD with "+dirty" when a tracked source differs from it,
    "unknown" without git."""
    commit = os.environ.get("NBF_COMMIT")
    if commit:
        return commit
    try:
        head = subprocess.check_output(["git", "-C", str(ROOT), "rev-parse", "HEAD"],
                                       text=True, stderr=subprocess.DEVNULL).strip()
        dirty = subprocess.check_output(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no", "--",
             *SOURCES], text=True, stderr=subprocess.DEVNULL).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform`` elsewhere)."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_name(device: torch.device | str) -> str:
    """The GPU's name on CUDA, else ``cpu``."""
    device = torch.device(device)
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def machine() -> dict:
    """The host: CPU, cores, OS, Python, and the load average (the machine may be shared)."""
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "load_average_at_end": list(os.getloadavg())}


def run_info(device: torch.device) -> dict:
    """The run: commit, versions, threads, date, the extension, and the GPU or the CPU."""
    import nbf_ext

    info = {"commit": git_commit(), "torch": torch.__version__,
            "python": platform.python_version(), "device": device.type,
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "threads": torch.get_num_threads(), "extension": nbf_ext.has_extension()}
    if device.type == "cuda":
        info["gpu"], info["cuda"] = torch.cuda.get_device_name(device), torch.version.cuda
    else:
        info["cpu"], info["cores"] = cpu_model(), os.cpu_count()
    return info


def write_json(path: str | os.PathLike, report: dict, indent: int = 2) -> Path:
    """Write ``report`` to ``path`` (folders made as needed); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=indent) + "\n")
    return path
