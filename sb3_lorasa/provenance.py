"""Provenance: what produced a run (the resolved flags, package versions, git commit and hardware),
written to `runs/<name>/metadata.json` and kept in every checkpoint, and the warning when a
checkpoint was written with other package versions.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import torch

from sb3_lorasa.checkpoints import atomic_write_text, writing

VERSIONED_PACKAGES = (
    "torch",
    "numpy",
    "gymnasium",
    "gymnasium-robotics",
    "mujoco",
    "pettingzoo",
    "stable-baselines3",
    "numba",
)
METADATA_FILE = "metadata.json"


def _package_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_state() -> dict:
    """The commit of this source checkout and whether tracked files differ from it (untracked
    files such as run folders do not count); None where there is no git or no repository."""
    root = Path(__file__).resolve().parents[1]

    def git(*cmd: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *cmd], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def cpu_model() -> str:
    """The CPU's model name (`/proc/cpuinfo` on Linux, else what `platform` knows)."""
    model = platform.processor() or "unknown CPU"
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), model)
    return model


def run_metadata(flags: dict, device: torch.device | str) -> dict:
    """The resolved flags, package versions, git commit and hardware (no hostname) of this process.
    One model name can cover CPU generations whose float results differ (AVX2 or AVX-512 kernels), so
    the hardware names torch's vector instruction set beside it."""
    device = torch.device(device)
    hardware = {"cpu": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "device": str(device)}
    if device.type == "cuda":
        hardware["gpu"] = torch.cuda.get_device_name(device)
    return {
        "flags": flags,
        "versions": {"python": platform.python_version(), **{n: _package_version(n) for n in VERSIONED_PACKAGES}},
        "git": _git_state(),
        "hardware": hardware,
    }


def write_metadata(run_dir: Path, metadata: dict, resumed_at: int | None = None) -> Path:
    """`run_dir/metadata.json`; a resumed run adds `metadata_resumed_at_<step>.json` beside it."""
    name = METADATA_FILE if resumed_at is None else f"metadata_resumed_at_{resumed_at}.json"
    path = run_dir / name
    with writing("the run's metadata", run_dir):
        atomic_write_text(path, json.dumps(metadata, indent=2, default=str) + "\n")
    return path


def version_changes(saved: dict, current: dict) -> list[str]:
    """`"<package> <saved> -> <current>"` for each version that differs between two records."""
    saved_versions = saved.get("versions", {})
    return [
        f"{name} {saved_versions.get(name)} -> {version}"
        for name, version in current["versions"].items()
        if saved_versions.get(name) != version
    ]


def warn_version_changes(saved: dict | None, current: dict, what: str) -> None:
    """One line on stderr when a checkpoint was written with other package versions (or records none)."""
    if saved is None:
        print(f"warning: {what} records no versions (written by an older sb3-lorasa)", file=sys.stderr)
    elif changes := version_changes(saved, current):
        print(f"warning: {what} was written with other versions: {', '.join(changes)}", file=sys.stderr)
