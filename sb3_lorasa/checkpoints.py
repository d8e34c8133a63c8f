"""Checkpoints and safe writes into run folders.

One folder per save, written under a temporary name and renamed (atomic), read back with
`torch.load(weights_only=True)`; the global RNG states they carry; the checks that a checkpoint
fits the actor it is loaded into; `load_actor`, which rebuilds a checkpoint's actor; and `writing`,
which turns a failed write (a full disk, a read-only folder) into a one-line `RunWriteError`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import pickle
import random
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sb3_lorasa.errors import ConfigError
from sb3_lorasa.lora import load_lora_state_dict
from sb3_lorasa.networks import RecurrentActor


class RunWriteError(RuntimeError):
    """The run folder could not be written (a full disk, a read-only or unwritable folder); what was
    saved before is intact."""


BACKBONE_FILE, ADAPTERS_FILE, ENVS_FILE, LATEST_FILE = "backbone.pt", "adapters.pt", "envs.pkl", "latest"


def rng_state() -> dict:
    """The global RNG states as tensors and plain Python data (loadable with `weights_only=True`)."""
    numpy_state = np.random.get_state(legacy=False)
    numpy_state["state"]["key"] = numpy_state["state"]["key"].tolist()
    return {"torch": torch.get_rng_state(), "numpy": numpy_state, "python": random.getstate()}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _free_bytes(path: Path) -> int:
    while not path.exists() and path != path.parent:
        path = path.parent
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return 1 << 62


def write_problem(err: BaseException, path: Path) -> str:
    """Why writing under `path` failed, in a few words. torch.save reports a full disk as a
    RuntimeError ("unexpected pos ..."), so a failure with under 1 MB free reads as one too."""
    code = getattr(err, "errno", None)
    if code == errno.ENOSPC or (code is None and _free_bytes(path) < 1 << 20):
        return "no space left on device"
    if code == errno.EROFS:
        return "read-only file system"
    if code in (errno.EACCES, errno.EPERM):
        return "permission denied"
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__


@contextlib.contextmanager
def writing(what: str, path: Path) -> Iterator[None]:
    """`with writing("the run's logs", run_dir): ...` turns a failed write into a one-line `RunWriteError`."""
    try:
        yield
    except RunWriteError:
        raise
    except (OSError, RuntimeError) as err:
        raise RunWriteError(f"{write_problem(err, path)} while writing {what} in {path}") from None


def save_checkpoint(
    run_dir: Path, step: int, backbone: dict, adapters: dict | None, env_state: Any | None, keep: int = 2
) -> Path:
    """Write `run_dir/checkpoints/step_<step>/` atomically and point `latest` at it.

    `backbone.pt` holds everything but the adapters; `adapters.pt` holds only the adapters
    (`lora_state_dict`), so a fine-tuned policy ships as a small file beside the backbone. Both
    hold only tensors and plain Python data: `load_checkpoint` reads them with `weights_only=True`.
    `envs.pkl` (the envs themselves, for `--resume`) is a pickle. At every moment `latest` names a
    complete folder, so a kill at any point leaves a checkpoint to resume from.
    """
    root = run_dir / "checkpoints"
    final = root / f"step_{step:012d}"
    tmp = None
    try:
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp_"))
        torch.save(backbone, tmp / BACKBONE_FILE)
        if adapters:
            torch.save(adapters, tmp / ADAPTERS_FILE)
        if env_state is not None:
            import cloudpickle  # env objects hold closures that plain pickle refuses

            with open(tmp / ENVS_FILE, "wb") as f:
                cloudpickle.dump(env_state, f)
        if final.exists():  # the same step saved again: `latest` names the complete new copy meanwhile
            atomic_write_text(root / LATEST_FILE, tmp.name)
            shutil.rmtree(final)
            shutil.copytree(tmp, final)
            atomic_write_text(root / LATEST_FILE, final.name)
            shutil.rmtree(tmp)
        else:
            os.replace(tmp, final)
            atomic_write_text(root / LATEST_FILE, final.name)
    except (OSError, RuntimeError) as err:  # a full disk, a read-only folder: keep what `latest` names
        latest = root / LATEST_FILE
        named = latest.read_text().strip() if latest.exists() else None
        for folder in (tmp, final):  # whatever this save left that `latest` does not name
            if folder is not None and folder.name != named:
                shutil.rmtree(folder, ignore_errors=True)
        raise RunWriteError(f"{write_problem(err, root)} while writing checkpoint {final}") from None
    older = sorted(p for p in root.glob("step_*") if p != final)
    for old in [*older[: max(len(older) - (keep - 1), 0)], *root.glob(".tmp_*")]:  # .tmp_*: saves cut short
        shutil.rmtree(old, ignore_errors=True)
    return final


def find_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder from a run dir, its `checkpoints/` dir, or the folder itself."""
    path = Path(path)
    for candidate in (path, path / "checkpoints"):
        if (candidate / BACKBONE_FILE).exists():
            return candidate
        if (candidate / LATEST_FILE).exists():
            found = candidate / (candidate / LATEST_FILE).read_text().strip()
            if (found / BACKBONE_FILE).exists():
                return found
    raise ConfigError(f"no checkpoint found at {str(path)!r} (expected a run dir, or a folder with {BACKBONE_FILE})")


def _load_weights(file: Path, trusted: bool) -> Any:
    """`torch.load(weights_only=True)`: tensors and plain data only, so a crafted file cannot run
    code. `trusted` (your own run, for `--resume`) also reads files of older versions, which pickled
    numpy RNG states."""
    try:
        return torch.load(file, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        if trusted:
            return torch.load(file, map_location="cpu", weights_only=False)
        raise ConfigError(
            f"refused {str(file)!r}: it holds pickled Python objects, which could run code, so it is not "
            "loaded (a checkpoint written by an older sb3-lorasa version is like that: only --resume of "
            "your own run reads it)"
        ) from None


def load_checkpoint(path: str | Path, env_state: bool = False) -> tuple[dict, dict | None, Any | None]:
    """`(backbone, adapters or None, env_state or None)` of the checkpoint at `path`.

    `backbone.pt` and `adapters.pt` are read with `torch.load(weights_only=True)` (a file that
    needs pickle is refused with `ConfigError`), so checkpoints from anyone may be evaluated or
    fine-tuned. Only `env_state=True` (`--resume` of your own run) unpickles `envs.pkl`, which
    can run arbitrary code.
    """
    folder = find_checkpoint(path)
    try:
        backbone = _load_weights(folder / BACKBONE_FILE, env_state)
        adapters = _load_weights(folder / ADAPTERS_FILE, env_state) if (folder / ADAPTERS_FILE).exists() else None
        envs_now = None
        if env_state and (folder / ENVS_FILE).exists():
            with open(folder / ENVS_FILE, "rb") as f:
                envs_now = pickle.load(f)
    except ConfigError:
        raise
    except Exception as err:  # a truncated or foreign file: say which, not a deep trace
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"cannot read checkpoint {str(folder)!r}: {first_line}") from None
    if not isinstance(backbone, dict) or not (adapters is None or isinstance(adapters, dict)):
        raise ConfigError(f"cannot read checkpoint {str(folder)!r}: not a checkpoint of sb3-lorasa")
    return backbone, adapters, envs_now


def load_backbone(actor: torch.nn.Module, weights: dict, what: str) -> None:
    """Load a checkpoint's actor weights (saved without adapters) into `actor`, refusing any
    layout that does not fit (a checkpoint of an older version, say) with one clear error."""
    try:
        result = actor.load_state_dict(weights, strict=False)
    except RuntimeError as err:  # a shape mismatch
        raise ConfigError(f"{what}: the actor weights do not fit this architecture: {err}") from None
    missing = [k for k in result.missing_keys if ".lora_" not in k]
    if missing or result.unexpected_keys:
        raise ConfigError(
            f"{what}: the actor weights do not fit this architecture (missing {missing}, unexpected "
            f"{result.unexpected_keys}); was the checkpoint written by another version?"
        )


# What a checkpoint written before an `arch` key existed was built with.
OLD_ARCH = {"layer_norm": "input-gru", "critic": "mlp"}


def check_compatible(meta: dict, expected: dict, what: str) -> None:
    """Refuse a checkpoint made for another env or architecture, naming the first difference."""
    meta = {**OLD_ARCH, **meta}
    for key, value in expected.items():
        if key in meta and meta[key] != value:
            raise ConfigError(f"{what} does not match: {key} is {meta[key]!r} in the checkpoint, {value!r} here")


def load_actor(checkpoint: str | Path) -> tuple[RecurrentActor, dict]:
    """`(actor, backbone dict)` of a run dir or checkpoint folder of either training script.

    The actor is rebuilt from the checkpoint's `arch` entry (env sizes, width, sharing, SePS
    clusters, agent id width), gets its saved adapters if the run reached phase 2, and is left unmerged, so the
    analyses (`sb3_lorasa.analysis.layer_norms`, `sparsity_comparison`) can see the adapters. Only
    the weights are read (`torch.load(weights_only=True)`, never the pickled envs), so checkpoints
    from anyone are safe.
    Raises `ConfigError` for an unreadable checkpoint or one that needs pickle.
    """
    backbone, adapters, _ = load_checkpoint(checkpoint)
    arch = backbone["arch"]
    actor = RecurrentActor(
        arch["obs_dim"],
        arch["n_agents"],
        arch["action_dim"],
        arch["discrete"],
        arch["hidden_size"],
        arch["sharing"],
        arch.get("clusters"),
        arch.get("squash_actions", True),
        arch.get("agent_id_width"),
        arch.get("layer_norm", "input-gru"),
    )
    if adapters:
        load_lora_state_dict(actor, adapters)
    load_backbone(actor, backbone["actor"], f"checkpoint {str(checkpoint)!r}")
    return actor.eval(), backbone
