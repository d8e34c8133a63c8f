"""The envs the training scripts run on: one `envs.ArrayEnv` (`make_array_env`), `num_envs` of them
vectorised (`make_vec_env`: the compiled combat twin, the numpy MaMuJoCo twin, SB3's DummyVecEnv or a
watched SubprocVecEnv), snapshots of a vec env for `--resume`, and what the networks need to know about an
env (`EnvSpec`, `to_env_actions`).
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import EzPickle
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv

import envs
from sb3_lorasa.errors import ConfigError


def make_array_env(env_id: str, render_mode: str | None = None, **options: Any) -> envs.ArrayEnv:
    """`envs.ArrayEnv` over `envs.make_env(env_id, **options)`. The actor appends agent ids itself."""
    kwargs: dict[str, Any] = dict(options)
    if render_mode:
        kwargs["render_mode"] = render_mode
    if envs.is_mamujoco(env_id):
        kwargs["agent_id"] = False
    return envs.ArrayEnv(envs.make_env(env_id, **kwargs), name=env_id)


def env_options(env_id: str, max_allies: int | None, max_enemies: int | None) -> dict[str, int]:
    """The env options of the scripts' `--max-allies` / `--max-enemies` (the combat maps' padded
    layout, `envs.combat.CombatEnv`): only the flags given; ConfigError for an env that is not a
    combat map."""
    options = {k: v for k, v in (("max_allies", max_allies), ("max_enemies", max_enemies)) if v is not None}
    if options and env_id not in envs.COMBAT_MAPS:
        raise ConfigError(f"--max-allies / --max-enemies pad a combat map's layout, and {env_id!r} is not one")
    return options


VEC_ENV_KINDS = ("auto", "numba", "numpy", "dummy", "subproc")


def make_vec_env(
    env_id: str,
    num_envs: int,
    seed: int,
    kind: str = "auto",
    env_fns: list[Callable[[], Any]] | None = None,
    options: dict[str, Any] | None = None,
) -> VecEnv:
    """`num_envs` copies of the env (env i seeded `seed + i` at the first reset), made with `options`.

    `kind`: "numba" is `envs.vec_combat.VecCombatEnv` (combat maps only: all copies stepped in one
    compiled call), "numpy" is `envs.vec_mamujoco.VecMaMuJoCoEnv` (MaMuJoCo scenarios only: all
    copies' actions and observations in one numpy call each), both with the same trajectories as
    "dummy"; "dummy" / "subproc" are SB3's DummyVecEnv / SubprocVecEnv of `ArrayEnv`s; "auto" is
    "numba" for combat maps, "numpy" for MaMuJoCo scenarios and "dummy" otherwise.
    """
    if kind not in VEC_ENV_KINDS:
        raise ConfigError(f"unknown vec env kind {kind!r}; known: {', '.join(VEC_ENV_KINDS)}")
    options = options or {}
    if kind in ("auto", "numba") and env_fns is None:
        combat = _combat_env(env_id, options)
        if combat is not None:
            from envs.vec_combat import VecCombatEnv

            vec_env: VecEnv = VecCombatEnv(combat, num_envs)
            vec_env.seed(seed)
            return vec_env
        if kind == "numba":
            raise ConfigError(f"--vec-env numba needs a combat map, and {env_id!r} is not one: use auto or dummy")
    if kind in ("auto", "numpy") and env_fns is None:
        mamujoco = _mamujoco_envs(env_id, num_envs, options)
        if mamujoco is not None:
            from envs.vec_mamujoco import VecMaMuJoCoEnv

            vec_env = VecMaMuJoCoEnv(mamujoco, name=env_id)
            vec_env.seed(seed)
            return vec_env
        if kind == "numpy":
            raise ConfigError(
                f"--vec-env numpy needs a MaMuJoCo scenario, and {env_id!r} is not one: use auto or dummy"
            )
    fns = env_fns or [lambda: make_array_env(env_id, **options) for _ in range(num_envs)]
    vec_env = WatchedSubprocVecEnv(fns) if kind == "subproc" else DummyVecEnv(fns)
    vec_env.seed(seed)
    return vec_env


class WorkerDied(RuntimeError):
    """A `--vec-env subproc` worker process died."""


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


def _combat_env(env_id: str, options: dict[str, Any]) -> Any | None:
    """The PettingZoo env of `env_id` if it is a plain `CombatEnv` (any registered combat map), else
    None: also for a subclass or an instance with a method replaced, which the twin would ignore."""
    if envs.is_mamujoco(env_id):
        return None
    from envs.combat import CombatEnv

    env = envs.make_env(env_id, **options)
    plain = type(env) is CombatEnv and not any(callable(value) for value in vars(env).values())
    return env if plain else None


def _mamujoco_envs(env_id: str, num_envs: int, options: dict[str, Any]) -> list[Any] | None:
    """`num_envs` PettingZoo envs of `env_id`, built as `make_array_env` builds them, if they are plain
    `MaMuJoCoEnv`s (a MaMuJoCo name not overridden by `envs.register`), else None (then one was built)."""
    if not envs.is_mamujoco(env_id):
        return None
    from envs.mamujoco import MaMuJoCoEnv

    first = make_array_env(env_id, **options).env
    if type(first) is not MaMuJoCoEnv or any(callable(value) for value in vars(first).values()):
        return None
    return [first] + [make_array_env(env_id, **options).env for _ in range(num_envs - 1)]


def env_snapshot(vec_env: VecEnv) -> Any | None:
    """What a checkpoint pickles to restore `vec_env` exactly (`--resume`), None where that is not
    possible (SubprocVecEnv: its envs live in other processes; envs that pickle as their constructor
    arguments, see `_pickles_afresh`). Without one, a resumed run starts new episodes."""
    if isinstance(vec_env, DummyVecEnv):
        return None if any(_pickles_afresh(env) for env in vec_env.envs) else vec_env.envs
    from envs.vec_combat import VecCombatEnv

    if isinstance(vec_env, VecCombatEnv):
        return vec_env
    vec_mamujoco = sys.modules.get("envs.vec_mamujoco")  # (not imported: vec_env is not one of its envs)
    return vec_env if vec_mamujoco and isinstance(vec_env, vec_mamujoco.VecMaMuJoCoEnv) else None


def _pickles_afresh(env: Any) -> bool:
    """Whether the PettingZoo env under an `ArrayEnv` pickles as its constructor arguments (gymnasium's
    EzPickle, as PettingZoo's and mpe2's envs do, whose Box2D worlds and pygame surfaces cannot be
    pickled): its copy is a new env that has not been reset, not the episode in progress."""
    inner = getattr(getattr(env, "env", None), "unwrapped", None)
    return isinstance(inner, EzPickle) and type(inner).__getstate__ is EzPickle.__getstate__


def restore_vec_env(snapshot: Any, seed: int) -> VecEnv:
    """The vec env of an `env_snapshot` (a VecCombatEnv or VecMaMuJoCoEnv, or the envs of a DummyVecEnv)."""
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
    type_one_hot: list[str] | None = None  # combat maps: the unit types the features' one-hot stands for

    @classmethod
    def of(cls, env: envs.ArrayEnv) -> EnvSpec:
        obs_space = env.observation_space
        n_agents, obs_dim = obs_space["obs"].shape
        state_dim = obs_space["state"].shape[0]
        types = getattr(env.env, "type_names", None)
        types = None if types is None else list(types)
        if isinstance(env.action_space, spaces.MultiDiscrete):
            return cls(n_agents, obs_dim, state_dim, True, int(env.action_space.nvec.max()), type_one_hot=types)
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
            **({} if self.type_one_hot is None else {"type_one_hot": self.type_one_hot}),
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
