"""MaMuJoCo vectorised: E copies of a scenario as one SB3 `VecEnv`, with numpy across the envs.

    venv = vec_mamujoco_env("walker3x2", num_envs=16)    # or VecMaMuJoCoEnv([mamujoco_env(...), ...])
    venv.seed(0)                                         # env i is seeded 0 + i at the next reset
    obs = venv.reset()                                   # {"obs" (E, N, D), "state" (E, S), "alive" (E, N)},
                                                         #  ArrayEnv's layout
    obs, rewards, dones, infos = venv.step(actions)      # actions: float (E, N, A), ArrayEnv's padding

It is `DummyVecEnv([lambda: ArrayEnv(MaMuJoCoEnv(...)), ...])` with the same envs and seeds, only with
less Python per step: the observations, rewards, dones and infos (`episode`, `TimeLimit.truncated`,
`terminal_observation`, the single-agent env's own entries) are equal bit for bit, through terminations,
time limits and auto-resets; tests/test_vec_mamujoco.py checks this. What stays per env is the
single-agent gymnasium MuJoCo step (physics, reward, termination) and one concatenation of the MuJoCo
data its observations read. The rest is done for all envs at once: the agents' actions are scattered
into the single-agent actions, and every observation is gathered, clipped and cast from the
concatenated data with `MaMuJoCoEnv`'s own index tables (its module docstring), padded as ArrayEnv pads.
No per-agent dicts are built and no infos are deep-copied: DummyVecEnv deep-copies every info each step,
here only an info value that is not an immutable scalar (Humanoid's tendon arrays) is copied.

The `MaMuJoCoEnv`s given are held for their MuJoCo envs and tables; they are stepped underneath their
PettingZoo API, so their own episode bookkeeping (`agents`, `state()`) goes stale. The env's outputs
are checked as `ArrayEnv` checks them (finite observations, state and rewards). Bad actions raise a
one-line ValueError naming the env and the agent, before any env is stepped. A pickled env continues
exactly where it was (`--resume`).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from envs._checks import EnvOutputError, describe
from envs.array_env import ArrayEnv
from envs.mamujoco import MaMuJoCoEnv, mamujoco_env

# Info values that need no copy (DummyVecEnv deep-copies every info; these copy to themselves).
_IMMUTABLE = frozenset({float, int, bool, str, type(None), np.float64, np.float32, np.int64, np.int32, np.bool_})


class VecMaMuJoCoEnv(VecEnv):
    """`len(envs)` copies of one MaMuJoCo scenario (distinct `MaMuJoCoEnv`s built alike, e.g. by one
    factory), stepped as `DummyVecEnv` of `ArrayEnv`s over them would step them."""

    def __init__(self, envs: Sequence[MaMuJoCoEnv], name: str | None = None):
        envs = list(envs)
        if not envs:
            raise ValueError("VecMaMuJoCoEnv needs at least one env")
        if any(type(env) is not MaMuJoCoEnv for env in envs):
            bad = next(env for env in envs if type(env) is not MaMuJoCoEnv)
            raise ValueError(f"VecMaMuJoCoEnv needs MaMuJoCoEnvs, got {type(bad).__name__}")
        if len({id(env._env) for env in envs}) != len(envs):
            raise ValueError("VecMaMuJoCoEnv needs distinct envs: the same MuJoCo env was given twice")
        template = envs[0]
        tables = ("_idx", "_act_sizes", "_fields", "_use_state", "_max_steps")
        for env in envs[1:]:
            if env.name != template.name or any(
                not np.array_equal(getattr(env, t), getattr(template, t)) for t in tables
            ):
                raise ValueError(f"VecMaMuJoCoEnv needs copies of one scenario: {env.name!r} differs from env 0")
        self.envs = envs
        self.name = name or template.name
        array_env = ArrayEnv(template, name=self.name)  # for the layout: the scripts see ArrayEnv's
        super().__init__(len(envs), array_env.observation_space, array_env.action_space)
        self.metadata = array_env.metadata
        self.possible_agents = list(template.possible_agents)
        n_agents, self._obs_dim = array_env.observation_space["obs"].shape
        self._state_dim = array_env.state_dim
        self._act_dim = array_env.act_dim
        self._max_steps = template._max_steps

        # Actions: single-agent action j is entry act_src[j] of an env's flattened (N, A) action.
        padded = np.concatenate([i * self._act_dim + np.arange(n) for i, n in enumerate(template._act_sizes)])
        owner = np.repeat(np.arange(n_agents), template._act_sizes)
        order = template._act_order
        self._act_src = padded if order is None else padded[order]
        self._act_owner = owner if order is None else owner[order]

        # Sources, one row per env: [state (S) | MuJoCo data fields | 0.0 | 1.0 | non-gather obs].
        # MaMuJoCoEnv's gather reads [state if it uses it | fields | 0.0 | 1.0]: the same up to a shift.
        S = self._state_dim
        n_fields = sum(np.size(getattr(template._env.data, f)) for f in template._fields)
        zero = S + n_fields  # each env writes its row up to here every step; the constants stay
        theirs = template._idx + (0 if template._use_state else S)
        self._slow: list[tuple[Any, slice]] = []  # (obs builder, its columns) of non-gather observations
        column = zero + 2
        for i, builder in template._slow_agents:
            size = len(builder(template._env.data))
            start = template._slices[i].start
            theirs[start : start + size] = np.arange(column, column + size)
            self._slow.append((builder, slice(column, column + size)))
            column += size
        self._sources = np.zeros((self.num_envs, column))
        self._sources[:, zero + 1] = 1.0

        # The gather straight into ArrayEnv's zero-padded (N, D) layout; pads read the 0.0 column.
        D = self._obs_dim
        gather = np.full(n_agents * D, zero, dtype=np.int64)
        low, high = np.full(n_agents * D, -np.inf), np.full(n_agents * D, np.inf)
        for i, s in enumerate(template._slices):
            rows = slice(i * D, i * D + s.stop - s.start)
            gather[rows] = theirs[s]
            if template._clip is not None:
                low[rows], high[rows] = template._clip[0][s], template._clip[1][s]
        self._gather = gather
        self._clip = (low, high) if template._clip is not None else None

        self._steps = np.zeros(self.num_envs, np.int64)
        self._returns = np.zeros(self.num_envs)
        self._actions: np.ndarray | None = None
        self._was_reset = False
        self._bind()

    def _bind(self) -> None:
        """Per env: its single-agent env, and (destination, source) pairs that write its source row
        from the MuJoCo data fields (rebuilt after unpickling: the copies have new MjData buffers)."""
        self._raw = [env._env for env in self.envs]
        S = self._state_dim
        self._copies = []
        for e, env in enumerate(self.envs):
            row, start, pairs = self._sources[e], S, []
            for view in env._sources[:-1]:  # MaMuJoCoEnv's views of the fields, then its constants
                pairs.append((row[start : start + view.size], view))
                start += view.size
            self._copies.append((row[:S], tuple(pairs)))

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("_raw", "_copies")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    # --- VecEnv API -------------------------------------------------------------------------------
    def reset(self) -> dict[str, np.ndarray]:
        """Start a new episode in every env; env i uses seed `self._seeds[i]` if `seed()` set one."""
        for e, raw in enumerate(self._raw):
            state, info = raw.reset(seed=self._seeds[e], options=self._options[e] or None)
            self._write(e, state)
            self.reset_infos[e] = _merged(info)
        self._reset_seeds()
        self._reset_options()
        self._steps[:] = 0
        self._returns[:] = 0.0
        obs, state = self._observe(self._sources)
        self._check(obs, state)
        self._was_reset = True
        return self._output(obs, state)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if not self._was_reset:
            raise ValueError("step() before reset(): call reset() first")
        given, self._actions = self._actions, None
        actions = self._env_actions(given)
        n = len(self.possible_agents)
        copies, slow = self._copies, self._slow
        time_up = (self._steps + 1 >= self._max_steps).tolist()
        rewards, infos, ended, flags = [], [], [], {}
        for e, raw in enumerate(self._raw):
            state, reward, terminated, truncated, info = raw.step(actions[e])
            state_row, pairs = copies[e]
            state_row[...] = state
            for row, view in pairs:
                row[...] = view
            if slow:
                self._write_slow(e)
            rewards.append(float(sum([reward] * n) / n))  # ArrayEnv's team reward, the mean over agents
            info = _merged(info)
            if terminated or truncated or time_up[e]:
                ended.append(e)
                flags[e] = bool(terminated), bool(truncated or time_up[e]) and not terminated
            else:
                info["TimeLimit.truncated"] = False
            infos.append(info)
        self._steps += 1
        reward_array = np.array(rewards)
        if not np.isfinite(reward_array).all():
            e = int(np.flatnonzero(~np.isfinite(reward_array))[0])
            raise self._fail(e, None, f"reward {describe(rewards[e])} is not a finite number")
        self._returns += reward_array
        obs, state = self._observe(self._sources)
        self._check(obs, state)
        dones = np.zeros(self.num_envs, dtype=bool)
        if ended:
            dones[ended] = True
            for e in ended:
                terminated, truncated = flags[e]
                info = infos[e]
                info["episode"] = {"r": float(self._returns[e]), "l": int(self._steps[e])}
                info["TimeLimit.truncated"] = truncated
                alive = np.zeros if terminated else np.ones  # terminated agents are dead in ArrayEnv
                info["terminal_observation"] = {"obs": obs[e].copy(), "state": state[e].copy(),
                                                "alive": alive(n, np.float32)}
                reset_state, reset_info = self._raw[e].reset()
                self._write(e, reset_state)
                self.reset_infos[e] = _merged(reset_info)
            self._steps[ended] = 0
            self._returns[ended] = 0.0
            obs[ended], state[ended] = self._observe(self._sources[ended])
            self._check(obs[ended], state[ended], ended)
        return self._output(obs, state), reward_array.astype(np.float32), dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of each `MaMuJoCoEnv`."""
        return [getattr(self.envs[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise NotImplementedError("VecMaMuJoCoEnv steps its envs itself: build a new one instead of set_attr")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        raise NotImplementedError(
            "VecMaMuJoCoEnv steps its envs underneath their PettingZoo API: use DummyVecEnv for env_method"
        )

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            raise ValueError(f"get_images needs render_mode='rgb_array', the envs have {self.render_mode!r}")
        return [env.render() for env in self.envs]

    # --- helpers ----------------------------------------------------------------------------------
    def _write(self, e: int, state: np.ndarray) -> None:
        """Env e's source row from its MuJoCo data and its single-agent observation `state`."""
        state_row, pairs = self._copies[e]
        state_row[...] = state
        for row, view in pairs:
            row[...] = view
        if self._slow:
            self._write_slow(e)

    def _write_slow(self, e: int) -> None:
        data, row = self._raw[e].data, self._sources[e]
        for builder, columns in self._slow:
            row[columns] = builder(data)

    def _observe(self, sources: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(obs (E', N, D), state (E', S)) float32 of source rows (E', ...)."""
        flat = sources[:, self._gather]
        if self._clip is not None:
            np.clip(flat, *self._clip, out=flat)
        obs = flat.astype(np.float32).reshape(len(sources), -1, self._obs_dim)
        return obs, sources[:, : self._state_dim].astype(np.float32)

    def _output(self, obs: np.ndarray, state: np.ndarray) -> dict[str, np.ndarray]:
        """The observation dict in the space's key order (sorted), as DummyVecEnv gives it; every agent
        is alive (an env whose episode ended is already reset)."""
        values = {"obs": obs, "state": state, "alive": np.ones(obs.shape[:2], np.float32)}
        return {key: values[key] for key in self.observation_space.spaces}

    def _fail(self, e: int, agent: str | None, problem: str) -> EnvOutputError:
        steps = int(self._steps[e])
        where = f"env {self.name!r} (copy {e}), " + ("reset" if steps == 0 else f"step {steps}")
        return EnvOutputError(f"{where}, {'agent ' + repr(agent) + ': ' if agent else ''}{problem}")

    def _check(self, obs: np.ndarray, state: np.ndarray, envs: list[int] | None = None) -> None:
        """ArrayEnv's check of the (float32) observations and state: no NaN or inf."""
        if np.isfinite(obs).all() and np.isfinite(state).all():
            return
        bad_obs = ~np.isfinite(obs).all(axis=2)
        bad_state = ~np.isfinite(state).all(axis=1)
        k = int(np.flatnonzero(bad_obs.any(axis=1) | bad_state)[0])
        e = k if envs is None else envs[k]
        if bad_obs[k].any():
            i = int(np.flatnonzero(bad_obs[k])[0])
            raise self._fail(e, self.possible_agents[i], f"observation contains NaN or inf: {describe(obs[k, i])}")
        raise self._fail(e, None, f"state contains NaN or inf: {describe(state[k])}")

    def _env_actions(self, actions: Any) -> np.ndarray:
        """The single-agent actions, float64 `(E, act)`, from the agents' `(E, N, A)`; bad input raises
        as ArrayEnv would (padding dims are ignored)."""
        try:
            actions = np.asarray(actions)
        except (TypeError, ValueError):  # e.g. a ragged list
            raise ValueError(f"actions {describe(actions)} are not an array") from None
        expected = (self.num_envs, len(self.possible_agents), self._act_dim)
        if actions.shape != expected:
            raise ValueError(f"actions have shape {actions.shape}, expected {expected}")
        if actions.dtype.kind not in "iuf":  # bool, complex, str, object, ...
            raise ValueError(f"actions have dtype {actions.dtype}, expected real numbers")
        env_actions = actions.reshape(self.num_envs, -1)[:, self._act_src].astype(np.float64)
        if not np.isfinite(env_actions).all():
            e, j = np.argwhere(~np.isfinite(env_actions))[0]
            i = self._act_owner[j]
            agent = self.possible_agents[i]
            raise ValueError(f"env {e}, {agent}: action contains NaN or inf: {describe(actions[e, i])}")
        return env_actions


def _merged(info: dict) -> dict:
    """A single-agent env's (fresh) info dict as ArrayEnv merges it and DummyVecEnv deep-copies it: no
    `episode` or action mask of the env's own, no value that changes later."""
    if not _IMMUTABLE.issuperset(map(type, info.values())):
        info = {k: v if type(v) in _IMMUTABLE else copy.deepcopy(v) for k, v in info.items()}
    info.pop("action_mask", None)
    info.pop("episode", None)
    return info


def vec_mamujoco_env(name: str, num_envs: int = 16, **kwargs: Any) -> VecMaMuJoCoEnv:
    """`VecMaMuJoCoEnv([mamujoco_env(name, **kwargs) for each env])`."""
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    return VecMaMuJoCoEnv([mamujoco_env(name, **kwargs) for _ in range(num_envs)])
