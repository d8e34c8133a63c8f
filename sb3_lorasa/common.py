"""Plumbing shared by `algos/mappo_lora.py` and `algos/a2po_lora.py`.

Nothing here is part of the algorithm: vectorised envs, action distributions over the agent axis,
value normalisation, provenance records, atomic and safely loadable checkpoints, deterministic
evaluation and GIF capture.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.metadata
import json
import math
import os
import pickle
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from sb3_contrib.common.maskable.distributions import MaskableCategoricalDistribution
from stable_baselines3.common.distributions import DiagGaussianDistribution, Distribution
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

import envs
from sb3_lorasa.lora import merge_lora
from sb3_lorasa.networks import RecurrentActor


class ConfigError(ValueError):
    """A bad flag, env name or checkpoint: the scripts print it as one line and exit."""


class RunWriteError(RuntimeError):
    """The run folder could not be written (a full disk, a read-only or unwritable folder); what was
    saved before is intact."""


class WorkerDied(RuntimeError):
    """A `--vec-env subproc` worker process died."""


# ----------------------------------------------------------------------------------------------
# Environments
# ----------------------------------------------------------------------------------------------
def make_array_env(env_id: str, render_mode: str | None = None) -> envs.ArrayEnv:
    """`envs.ArrayEnv` over `envs.make_env(env_id)`. The actor appends agent ids itself."""
    kwargs: dict[str, Any] = {"render_mode": render_mode} if render_mode else {}
    if envs.is_mamujoco(env_id):
        kwargs["agent_id"] = False
    return envs.ArrayEnv(envs.make_env(env_id, **kwargs), name=env_id)


VEC_ENV_KINDS = ("auto", "numba", "dummy", "subproc")


def make_vec_env(
    env_id: str, num_envs: int, seed: int, kind: str = "auto", env_fns: list[Callable[[], Any]] | None = None
) -> VecEnv:
    """`num_envs` copies of the env (env i seeded `seed + i` at the first reset).

    `kind`: "numba" is `envs.vec_combat.VecCombatEnv` (combat maps only: all copies stepped in one
    compiled call, the same trajectories as "dummy"); "dummy" / "subproc" are SB3's DummyVecEnv /
    SubprocVecEnv of `ArrayEnv`s; "auto" is "numba" for combat maps and "dummy" otherwise.
    """
    if kind not in VEC_ENV_KINDS:
        raise ConfigError(f"unknown vec env kind {kind!r}; known: {', '.join(VEC_ENV_KINDS)}")
    if kind in ("auto", "numba") and env_fns is None:
        combat = _combat_env(env_id)
        if combat is not None:
            from envs.vec_combat import VecCombatEnv

            vec_env: VecEnv = VecCombatEnv(combat, num_envs)
            vec_env.seed(seed)
            return vec_env
        if kind == "numba":
            raise ConfigError(f"--vec-env numba needs a combat map, and {env_id!r} is not one: use auto or dummy")
    fns = env_fns or [lambda: make_array_env(env_id) for _ in range(num_envs)]
    vec_env = WatchedSubprocVecEnv(fns) if kind == "subproc" else DummyVecEnv(fns)
    vec_env.seed(seed)
    return vec_env


class WatchedSubprocVecEnv(SubprocVecEnv):
    """SB3's SubprocVecEnv that names a dead worker: a worker killed (SIGKILL, out of memory) closes
    its pipe, so the next send or receive fails at once, and that becomes a one-line `WorkerDied`."""

    def _died(self, doing: str) -> WorkerDied:
        dead = []
        for i, process in enumerate(self.processes):
            process.join(timeout=1.0)  # a worker whose pipe closed exits within moments
            if process.exitcode is not None:
                code = process.exitcode
                how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit code {code}"
                dead.append(f"worker {i} (pid {process.pid}, {how})")
        self.closed = True  # nothing left to close cleanly
        for process in self.processes:
            if process.is_alive():
                process.terminate()
        return WorkerDied(f"--vec-env subproc: {', '.join(dead) or 'a worker'} died while {doing}")

    @contextlib.contextmanager
    def _watched(self, doing: str) -> Iterator[None]:
        try:
            yield
        except (BrokenPipeError, ConnectionResetError, EOFError):
            raise self._died(doing) from None

    def step_async(self, actions: np.ndarray) -> None:
        with self._watched("stepping the envs"):
            super().step_async(actions)

    def step_wait(self) -> Any:
        with self._watched("stepping the envs"):
            return super().step_wait()

    def reset(self) -> Any:
        with self._watched("resetting the envs"):
            return super().reset()


def _combat_env(env_id: str) -> Any | None:
    """The PettingZoo env of `env_id` if it is a plain `CombatEnv` (any registered combat map), else
    None: also for a subclass or an instance with a method replaced, which the twin would ignore."""
    if envs.is_mamujoco(env_id):
        return None
    from envs.combat import CombatEnv

    env = envs.make_env(env_id)
    plain = type(env) is CombatEnv and not any(callable(value) for value in vars(env).values())
    return env if plain else None


def env_snapshot(vec_env: VecEnv) -> Any | None:
    """What a checkpoint pickles to restore `vec_env` exactly (`--resume`), None where that is not
    possible (SubprocVecEnv: its envs live in other processes)."""
    if isinstance(vec_env, DummyVecEnv):
        return vec_env.envs
    from envs.vec_combat import VecCombatEnv

    return vec_env if isinstance(vec_env, VecCombatEnv) else None


def restore_vec_env(snapshot: Any, seed: int) -> VecEnv:
    """The vec env of an `env_snapshot` (a VecCombatEnv, or the envs of a DummyVecEnv)."""
    if isinstance(snapshot, VecEnv):
        return snapshot
    return make_vec_env("", len(snapshot), seed, "dummy", env_fns=[lambda e=e: e for e in snapshot])


@dataclass
class EnvSpec:
    """What the networks need to know about an env."""

    n_agents: int
    obs_dim: int
    state_dim: int
    discrete: bool
    action_dim: int  # discrete: number of actions; continuous: action dims per agent
    action_low: np.ndarray = field(default_factory=lambda: np.zeros(0))
    action_high: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def of(cls, env: envs.ArrayEnv) -> EnvSpec:
        obs_space = env.observation_space
        n_agents, obs_dim = obs_space["obs"].shape
        state_dim = obs_space["state"].shape[0]
        if isinstance(env.action_space, spaces.MultiDiscrete):
            return cls(n_agents, obs_dim, state_dim, True, int(env.action_space.nvec.max()))
        return cls(
            n_agents, obs_dim, state_dim, False, env.action_space.shape[1], env.action_space.low, env.action_space.high
        )

    def agent_action_space(self) -> spaces.Space:
        if self.discrete:
            return spaces.Discrete(self.action_dim)
        return spaces.Box(-np.inf, np.inf, (self.action_dim,), np.float32)

    def meta(self) -> dict:
        return {
            "n_agents": self.n_agents,
            "obs_dim": self.obs_dim,
            "state_dim": self.state_dim,
            "discrete": self.discrete,
            "action_dim": self.action_dim,
        }


def to_env_actions(actions: torch.Tensor, spec: EnvSpec, squash: bool = False) -> np.ndarray:
    """Policy actions `(E, N, ...)` -> what `ArrayEnv.step` takes.

    Continuous actions are the Gaussian samples `u`: with `squash`, `tanh(u)` rescaled from
    (-1, 1) to the env's bounds; otherwise `u` clipped to the bounds.
    """
    actions = actions.cpu().numpy()
    if spec.discrete:
        return actions.astype(np.int64)
    if squash:
        return spec.action_low + (np.tanh(actions) + 1.0) * 0.5 * (spec.action_high - spec.action_low)
    return np.clip(actions, spec.action_low, spec.action_high)


# ----------------------------------------------------------------------------------------------
# Action distributions over (..., N, A)
# ----------------------------------------------------------------------------------------------
def action_distribution(
    out: torch.Tensor, log_std: torch.Tensor | None, action_masks: torch.Tensor | None
) -> Distribution:
    """SB3 distribution over the flattened leading axes (SB3's distributions expect `(batch, A)`).

    Discrete: sb3-contrib's masked categorical (unavailable actions get no probability in
    sampling, log-prob and entropy). Continuous: SB3's diagonal Gaussian. Reshape log-probs and
    entropies back with `.reshape(out.shape[:-1])`.
    """
    flat = out.reshape(-1, out.shape[-1])
    if log_std is None:
        dist = MaskableCategoricalDistribution(out.shape[-1]).proba_distribution(flat)
        if action_masks is not None:
            dist.apply_masking(action_masks.reshape(flat.shape) > 0)
        return dist
    return DiagGaussianDistribution(out.shape[-1]).proba_distribution(flat, log_std.reshape(flat.shape))


def sample_actions(
    out: torch.Tensor, log_std: torch.Tensor | None, action_masks: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """`(actions, log_probs)` sampled from `action_distribution(out, log_std, action_masks)`, for the rollout.

    The same arithmetic and the same random draws as the SB3 / sb3-contrib objects (so the same
    actions for the same seed, tests/test_fast_paths.py), without building distribution objects
    at every step. Shapes: out `(..., A)`; actions `(...)` discrete, `(..., A)` continuous; log_probs `(...)`.
    """
    if log_std is None:
        logits = _masked_log_softmax(out, action_masks)
        flat = logits.reshape(-1, logits.shape[-1])
        actions = torch.multinomial(flat.softmax(-1), 1, True).T.reshape(out.shape[:-1])
        return actions, logits.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    std = torch.ones_like(out) * log_std.exp()  # torch's Normal.rsample, as SB3
    actions = out + torch.empty(out.shape, dtype=out.dtype, device=out.device).normal_() * std
    return actions, _gaussian_log_prob(actions, out, std)


def action_log_probs(
    out: torch.Tensor,
    log_std: torch.Tensor | None,
    action_masks: torch.Tensor | None,
    actions: torch.Tensor,
    per_dim: bool = False,
) -> torch.Tensor:
    """`action_distribution(out, log_std, action_masks).log_prob(actions)` (the same arithmetic, so the
    same values: tests/test_fast_paths.py) without distribution objects, in the shape `out.shape[:-1]`.
    `per_dim` (continuous actions): one log-prob per action dim, shape `out.shape`, that sum to it."""
    if log_std is None:
        return _masked_log_softmax(out, action_masks).gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    return _gaussian_log_prob(actions, out, torch.ones_like(out) * log_std.exp(), per_dim)


def _masked_log_softmax(out: torch.Tensor, action_masks: torch.Tensor | None) -> torch.Tensor:
    """sb3-contrib's masked logits: normalised, masked with -1e8 (or not) and normalised again."""
    logits = out - out.logsumexp(dim=-1, keepdim=True)
    if action_masks is not None:
        logits = torch.where(action_masks > 0, logits, torch.tensor(-1e8, dtype=logits.dtype, device=logits.device))
    return logits - logits.logsumexp(dim=-1, keepdim=True)


def _gaussian_log_prob(
    actions: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, per_dim: bool = False
) -> torch.Tensor:
    """torch's Normal.log_prob, summed over the action dims as SB3 does (unless `per_dim`)."""
    log_probs = -((actions - mean) ** 2) / (2 * std**2) - std.log() - math.log(math.sqrt(2 * math.pi))
    return log_probs if per_dim else log_probs.sum(-1)


def flat_actions(actions: torch.Tensor, discrete: bool) -> torch.Tensor:
    """Actions `(..., N, A)` / `(..., N)` -> the `(batch, ...)` layout SB3's `log_prob` takes."""
    return actions.reshape(-1) if discrete else actions.reshape(-1, actions.shape[-1])


# ----------------------------------------------------------------------------------------------
# Value normalisation (MAPPO's ValueNorm, on SB3's RunningMeanStd)
# ----------------------------------------------------------------------------------------------
class ValueNormalizer:
    """The critic predicts normalised values; returns are normalised for its loss."""

    def __init__(self) -> None:
        self.stats = RunningMeanStd(shape=())

    def update(self, returns: np.ndarray) -> None:
        self.stats.update(returns.reshape(-1))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - float(self.stats.mean)) / float(np.sqrt(self.stats.var + 1e-8))

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * float(np.sqrt(self.stats.var + 1e-8)) + float(self.stats.mean)

    def state_dict(self) -> dict:
        return {"mean": float(self.stats.mean), "var": float(self.stats.var), "count": float(self.stats.count)}

    def load_state_dict(self, state: dict) -> None:
        self.stats.mean, self.stats.var, self.stats.count = (
            np.float64(state["mean"]),
            np.float64(state["var"]),
            float(state["count"]),
        )


# ----------------------------------------------------------------------------------------------
# Provenance: what produced a run (runs/<name>/metadata.json, and the same record in checkpoints)
# ----------------------------------------------------------------------------------------------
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


def run_metadata(flags: dict, device: torch.device | str) -> dict:
    """The resolved flags, package versions, git commit and hardware (no hostname) of this process."""
    device = torch.device(device)
    hardware = {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(), "device": str(device)}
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
        _atomic_write_text(path, json.dumps(metadata, indent=2, default=str) + "\n")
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


# ----------------------------------------------------------------------------------------------
# Checkpoints: one folder per save, written under a temporary name and renamed (atomic)
# ----------------------------------------------------------------------------------------------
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


def _atomic_write_text(path: Path, text: str) -> None:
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
            _atomic_write_text(root / LATEST_FILE, tmp.name)
            shutil.rmtree(final)
            shutil.copytree(tmp, final)
            _atomic_write_text(root / LATEST_FILE, final.name)
            shutil.rmtree(tmp)
        else:
            os.replace(tmp, final)
            _atomic_write_text(root / LATEST_FILE, final.name)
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


def check_compatible(meta: dict, expected: dict, what: str) -> None:
    """Refuse a checkpoint made for another env or architecture, naming the first difference."""
    for key, value in expected.items():
        if key in meta and meta[key] != value:
            raise ConfigError(f"{what} does not match: {key} is {meta[key]!r} in the checkpoint, {value!r} here")


def stop_hint(run_dir: Path, script: str) -> str:
    """What a stopped run tells its user last: its last complete checkpoint and how to resume."""
    try:
        folder = find_checkpoint(run_dir)
    except ConfigError:
        return f"stopped before the first checkpoint of {run_dir}: nothing to resume, start the run again"
    return f"the last complete checkpoint is {folder}; resume with: python {script} --resume {run_dir}"


class GracefulInterrupt:
    """Within `with`: the first Ctrl-C sets `requested` (the loop saves and stops at the end of the
    iteration); a second Ctrl-C raises KeyboardInterrupt at once. An error that stops the loop
    leaves with `stop_hint` set (see `run_cli`), when the `with` was given the run folder."""

    def __init__(self, run_dir: Path | None = None, script: str = "") -> None:
        self.run_dir, self.script = run_dir, script

    def __enter__(self) -> GracefulInterrupt:
        self.requested = False
        self.previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)
        print("\nCtrl-C: saving a checkpoint after this iteration (Ctrl-C again to quit at once)", flush=True)

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        signal.signal(signal.SIGINT, self.previous)
        if isinstance(exc, Exception) and self.run_dir is not None:
            exc.stop_hint = stop_hint(self.run_dir, self.script)


def run_cli(main: Callable[[Any], Any], args: Any, one_line: tuple[type[BaseException], ...] = ()) -> None:
    """Run a script's `main(args)` from the command line. `ConfigError`, `RunWriteError`, `WorkerDied`,
    `envs.EnvOutputError` and the `one_line` types end it in one `error:` line; anything else (a user
    env raising, say) with its traceback. Either way the last line says where to resume from."""
    try:
        main(args)
    except (ConfigError, RunWriteError, WorkerDied, envs.EnvOutputError, *one_line) as err:
        hint = getattr(err, "stop_hint", None)
        sys.exit(f"error: {err}" + (f"\n{hint}" if hint else ""))
    except Exception as err:
        traceback.print_exc()
        if hint := getattr(err, "stop_hint", None):
            print(hint, file=sys.stderr)
        sys.exit(1)


# ----------------------------------------------------------------------------------------------
# Evaluation with adapters merged into per-agent weights (paper Algorithm 3)
# ----------------------------------------------------------------------------------------------
@torch.no_grad()
def policy_step(
    policy: RecurrentActor, obs: dict, hidden: torch.Tensor, start: torch.Tensor, spec: EnvSpec, deterministic: bool
) -> tuple[np.ndarray, torch.Tensor]:
    """One step of a single (non-vectorised) `ArrayEnv`: `(env action, next hidden state)`."""
    x = torch.as_tensor(obs["obs"], device=hidden.device)[None, None]
    out, log_std, hidden = policy(x, hidden, start)
    masks = torch.as_tensor(obs["action_mask"], device=hidden.device) if spec.discrete else None
    action = action_distribution(out, log_std, masks).get_actions(deterministic=deterministic)
    action = action.reshape(spec.n_agents) if spec.discrete else action.reshape(spec.n_agents, -1)
    return to_env_actions(action, spec, policy.squash), hidden


@torch.no_grad()
def evaluate(
    actor: RecurrentActor,
    env: envs.ArrayEnv,
    spec: EnvSpec,
    episodes: int,
    seed: int,
    device: torch.device | str = "cpu",
    frames: list | None = None,
) -> dict[str, float]:
    """Deterministic episodes (argmax / mean action) with the merged actor.

    Returns the mean episodic return and, for envs that report `battle_won`, the win rate. Appends
    `env.render()` frames to `frames` when given.
    """
    policy = merge_lora(actor).eval()
    returns, wins = [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        hidden = policy.initial_state(1, device)
        start = torch.ones(1, 1, device=device)
        done, info = False, {}
        while not done:
            if frames is not None:
                frames.append(env.render())
            action, hidden = policy_step(policy, obs, hidden, start, spec, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            start = torch.zeros(1, 1, device=device)
        returns.append(info["episode"]["r"])
        if "battle_won" in info:
            wins.append(float(info["battle_won"]))
    result = {"episodic_return": float(np.mean(returns))}
    if wins:
        result["win_rate"] = float(np.mean(wins))
    return result


def write_gif(frames: list[np.ndarray], path: str | Path, fps: int = 15) -> Path:
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    return path
