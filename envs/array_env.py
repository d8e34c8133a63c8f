"""`ArrayEnv`: any PettingZoo ParallelEnv as one Gymnasium env of per-agent arrays, for SB3 vec envs.

    env = ArrayEnv(make_env("3s5z"))
    venv = SubprocVecEnv([lambda: ArrayEnv(make_env("3s5z")) for _ in range(8)])
    obs = venv.reset()          # {"obs": (E, N, D), "state": (E, S), "alive": (E, N), "action_mask": (E, N, A)}

Agents that die stay in the arrays (zero observation, alive 0, only the no-op action 0 allowed), so
shapes never change and SB3's auto-reset, `terminal_observation` and `TimeLimit.truncated` work as
for any single-agent env.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv
from pettingzoo.utils.wrappers import BaseParallelWrapper

from envs._checks import EnvOutputError, as_int, describe

_NO_INFO: dict = {}  # stands in for a missing agent info (never written to)
_MISSING = object()


def _flattener(space: spaces.Space) -> tuple[int, Callable[[Any], np.ndarray]]:
    """(flat size, obs -> flat float array) for one agent's observation space."""
    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape)), np.ravel
    return spaces.flatdim(space), lambda obs: spaces.flatten(space, obs)


class ArrayEnv(gymnasium.Env):
    """A ParallelEnv with a fixed `possible_agents` list as one Gymnasium env.

    Observation (a `spaces.Dict`):
        obs (N, D) float32: each agent's observation, flattened and zero-padded to the largest D.
        state (S,) float32: `parallel_env.state()` if it has one, else the concatenated `obs`.
        alive (N,) float32: 1 while the agent acts, 0 once it has terminated or left.
        action_mask (N, A) float32, discrete actions only: `infos[agent]["action_mask"]` when the env
            gives one, else every action of that agent; a dead agent may only take the no-op 0.
    Action: `(N, act_dim)` floats (padded to the largest act dim; padded dims are ignored), or
        `(N,)` ints for discrete action spaces. Actions of dead agents are not passed on.
    Reward: the team reward, the mean over the agents that reported one this step. The first step
        whose agents' rewards differ warns once (competing teams all maximise that one mean).
    terminated: every live agent terminated (or none is left); truncated: any truncation otherwise.
    Episode end: once a step ends the episode, nothing but reset() is asked of the env (PettingZoo
        promises nothing about an env whose agents are all done; multiwalker's state() then crashes).
        The terminal observation is the one that step returned; the terminal state is the last state
        the env gave, the one before that step, unless the env says its state() stays valid after the
        last step with the attribute `state_after_episode_end = True` (the built-in envs do).
    Info: the agents' infos merged into one dict, plus `episode = {"r", "l"}` at the episode end and
        `battle_won` if any agent reported it.
    Illegal input raises a one-line ValueError: about the whole array for a wrong shape (or a
    continuous action that is not real numbers), else naming the first live agent at fault: a
    discrete action that is not an integer (NaN, 1.5, 1j, "1"; bools count as 0 and 1) or is
    masked out, a continuous one with NaN/inf. An env that replaces masked-out actions itself
    (`illegal_action == "noop"`, as the combat env offers) gets them passed through; wrong input
    still raises. The env checkers step unmasked random actions, so they pass where every action
    is legal or where the env replaces illegal ones.
    Every reset() and step() returns fresh arrays, so callers (vec envs, replay buffers) may keep them.

    The env's outputs are checked at this boundary (`check_outputs`, on by default; about 3 us, 4-6% of a
    MaMuJoCo ArrayEnv step, benchmarks/env_speed.py): each live agent's observation has its space's size,
    real numbers and no NaN/inf; so has the state; rewards are finite; every live agent has its
    terminated and truncated flags and does not vanish from the observations without one; an action
    mask has at most the agent's number of actions (a shorter one is zero-padded) and allows one. A failure raises
    `EnvOutputError`, one line naming the env (`name`), the step since reset, the agent and the fault.
    So does, whatever `check_outputs`, an env this package cannot train on: one whose observations or
    state are images (a uint8 Box of 3 or more dims: the networks are MLPs over flat vectors; the
    message names the SuperSuit wrappers and `without_state` that fix it), one that reports an agent
    not in `possible_agents`, and one where an agent joins after reset().
    """

    def __init__(self, parallel_env: ParallelEnv, name: str | None = None, check_outputs: bool = True):
        self.env = parallel_env
        self.name = name or type(parallel_env).__name__
        self.check_outputs = check_outputs
        self.agents: list[str] = list(parallel_env.possible_agents)
        self.n_agents = len(self.agents)
        self.render_mode = getattr(parallel_env, "render_mode", None)
        self.metadata = {
            "render_modes": list(parallel_env.metadata.get("render_modes", [])),
            "render_fps": parallel_env.metadata.get("render_fps"),
        }

        self._agent_set = frozenset(self.agents)
        _reject_images(parallel_env, self.name)
        flat = [_flattener(parallel_env.observation_space(agent)) for agent in self.agents]
        self._obs_sizes = [size for size, _ in flat]
        self._flatten = [fn for _, fn in flat]
        self.obs_dim = max(self._obs_sizes)
        # Per agent: (name, where its row goes in the obs array, whether it may be assigned as is,
        # flattener). For Box spaces (np.ravel) a direct assignment that succeeds writes the same
        # values as the flattened one would: anything that broadcasts to (size,) ravels to (size,) or (1,).
        self._obs_fills = [
            (agent, i if size == self.obs_dim else (i, slice(0, size)), fn is np.ravel, fn)
            for i, (agent, (size, fn)) in enumerate(zip(self.agents, flat, strict=True))
        ]

        act_spaces = [parallel_env.action_space(agent) for agent in self.agents]
        self.discrete = all(isinstance(s, spaces.Discrete) for s in act_spaces)
        if self.discrete:
            if any(s.start != 0 for s in act_spaces):
                raise ValueError("ArrayEnv needs Discrete action spaces that start at 0")
            self._n_actions = np.array([int(s.n) for s in act_spaces])
            self.n_actions = int(self._n_actions.max())
            self.action_space = spaces.MultiDiscrete([self.n_actions] * self.n_agents)
            # Without a mask from the env an agent may take any of its own actions.
            self._default_mask = (np.arange(self.n_actions) < self._n_actions[:, None]).astype(np.float32)
            self._dead_mask = np.zeros(self.n_actions, dtype=np.float32)  # a dead agent may only no-op
            self._dead_mask[0] = 1.0
            self._dead_masks = np.tile(self._dead_mask, (self.n_agents, 1))
            # With an env that replaces masked-out actions, validate against each agent's own actions only.
            self._pass_masked = getattr(parallel_env, "illegal_action", "raise") == "noop"
            self._mask = self._mask_flat = np.zeros((0,), dtype=np.float32)  # set by every _observation()
        elif all(isinstance(s, spaces.Box) and len(s.shape) == 1 for s in act_spaces):
            self._act_dims = [s.shape[0] for s in act_spaces]
            self.act_dim = max(self._act_dims)
            # Where each agent's action is in the action array (a row, or the first dims of one).
            self._act_keys = [i if d == self.act_dim else (i, slice(0, d)) for i, d in enumerate(self._act_dims)]
            low = -np.ones((self.n_agents, self.act_dim), dtype=np.float32)
            high = np.ones((self.n_agents, self.act_dim), dtype=np.float32)
            for i, s in enumerate(act_spaces):
                low[i, : s.shape[0]], high[i, : s.shape[0]] = s.low, s.high
            self.action_space = spaces.Box(low, high, dtype=np.float32)
        else:
            raise ValueError("ArrayEnv needs all agents' action spaces to be Discrete or all to be 1-D Box")

        self._has_state = _has_state(parallel_env)
        self._state_after_end = bool(getattr(parallel_env, "state_after_episode_end", False))
        self._last_state = np.zeros(0, dtype=np.float32)  # the last state the env gave (see "Episode end")
        self._rewards_differ = False  # warned about agents with different rewards
        if self._has_state:
            state_space = getattr(parallel_env, "state_space", None)
            if state_space is not None:
                self.state_dim = spaces.flatdim(state_space)
            else:  # a state() without a state_space: measure it once
                parallel_env.reset()
                self.state_dim = int(np.size(parallel_env.state()))
        else:
            self.state_dim = self.n_agents * self.obs_dim

        obs_spaces = {
            "obs": spaces.Box(-np.inf, np.inf, (self.n_agents, self.obs_dim), np.float32),
            "state": spaces.Box(-np.inf, np.inf, (self.state_dim,), np.float32),
            "alive": spaces.Box(0.0, 1.0, (self.n_agents,), np.float32),
        }
        if self.discrete:
            obs_spaces["action_mask"] = spaces.Box(0.0, 1.0, (self.n_agents, self.n_actions), np.float32)
        self.observation_space = spaces.Dict(obs_spaces)

        self._set_live([])  # no agent acts before reset()
        self._reset_agents = self._live_set  # the agents there at reset()
        self._episode_return, self._episode_length = 0.0, 0

    def _fail(self, agent: str | None, problem: str) -> EnvOutputError:
        where = f"env {self.name!r}, " + ("reset" if self._episode_length == 0 else f"step {self._episode_length}")
        return EnvOutputError(f"{where}, {'agent ' + repr(agent) + ': ' if agent else ''}{problem}")

    def _set_live(self, live: list[int]) -> None:
        """The agents that act from now on (indices), and what step() needs about them."""
        agents = self.agents
        self._live = live
        self._live_agents = [agents[i] for i in live]
        self._live_set = frozenset(self._live_agents)
        self._live_obs_fills = [self._obs_fills[i] for i in live]
        self._alive = np.zeros(self.n_agents, dtype=np.float32)
        self._alive[live] = 1.0
        if self.discrete:  # (index, name, offset of its row in the flat mask, its default mask row)
            n = self.n_actions
            self._live_masks = [(i, agents[i], i * n, self._default_mask[i]) for i in live]
        else:
            self._live_actions = [(agents[i], self._act_keys[i]) for i in live]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        obs, infos = self.env.reset(seed=seed, options=options)
        self._episode_return, self._episode_length = 0.0, 0
        if not obs.keys() <= self._agent_set:
            raise self._joined(obs, self._agent_set)
        self._set_live([i for i, agent in enumerate(self.agents) if agent in obs])
        self._reset_agents = self._live_set
        return self._observation(obs, infos, self._live_obs_fills, False), self._merge_infos(infos)

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        live, live_agents, obs_fills = self._live, self._live_agents, self._live_obs_fills
        obs, rewards, terminations, truncations, infos = self.env.step(self._agent_actions(action))
        self._episode_length += 1
        # More observers than agents that acted: one that is done may come back (it stays dead), no
        # other may join.
        if len(obs) > len(live) and not obs.keys() <= self._reset_agents:
            raise self._joined(obs, self._reset_agents)
        if self.check_outputs:
            self._check_step(obs, rewards, terminations, truncations)
        if not self._rewards_differ and rewards and min(rewards.values()) != max(rewards.values()):
            self._warn_rewards_differ()

        reward = float(sum(rewards.values()) / len(rewards)) if rewards else 0.0
        any_truncated = any(truncations.values())
        any_terminated = any(terminations.values())
        # all live agents terminated (with no termination reported at all: only if none is live)
        all_terminated = all([terminations.get(agent, False) for agent in live_agents]) if any_terminated else not live
        terminated = all_terminated or (not self.env.agents and not any_truncated)
        truncated = any_truncated and not terminated
        # An agent keeps acting while it has an observation and did not terminate (truncation ends
        # the episode for everyone, but the final observation is still a live one).
        if any_terminated or not obs.keys() >= self._live_set:
            still = [
                i for i, agent in zip(live, live_agents, strict=True)
                if agent in obs and not terminations.get(agent, False)
            ]
            if len(still) != len(live):
                self._set_live(still)
        self._episode_return += reward

        info = self._merge_infos(infos)
        if terminated or truncated:
            info["episode"] = {"r": self._episode_return, "l": self._episode_length}
        return self._observation(obs, infos, obs_fills, terminated or truncated), reward, terminated, truncated, info

    def _joined(self, obs: dict, allowed: frozenset) -> EnvOutputError:
        """The error for the observation of an agent not in `allowed`."""
        agent = next(a for a in obs if a not in allowed)
        problem = "is not in possible_agents" if agent not in self._agent_set else "joined after reset()"
        return self._fail(agent, f"{problem}; this package trains a fixed team of agents: list every agent in "
                                 "possible_agents and have each observe from reset() on (a no-op until it joins)")

    def _warn_rewards_differ(self) -> None:
        # One message per env name, from one place (step), so Python's default filter shows it once
        # however many ArrayEnvs of that env there are (training's, evaluation's).
        self._rewards_differ = True
        warnings.warn(
            f"env {self.name!r} gives its agents different rewards: every agent is trained on the team reward, "
            "their mean, which is right for a team with local reward terms and wrong for competing teams "
            "(docs/envs/custom.md)",
            UserWarning,
            stacklevel=2,
        )

    def _check_step(self, obs: dict, rewards: dict, terminations: dict, truncations: dict) -> None:
        """The flags and rewards of a step (observations are checked as they are filled in)."""
        for agent in self._live_agents:
            if agent not in obs and not (terminations.get(agent) or truncations.get(agent)):
                raise self._fail(agent, "vanished from the observations without terminating or truncating")
            if agent not in terminations or agent not in truncations:
                reported = (("terminated", terminations), ("truncated", truncations))
                flags = [name for name, d in reported if agent not in d]
                raise self._fail(agent, f"no {' and no '.join(flags)} flag for an agent that acted")
        if not math.isfinite(sum(rewards.values())):
            agent, value = next((a, r) for a, r in rewards.items() if not math.isfinite(r))
            raise self._fail(agent, f"reward {describe(value)} is not a finite number")

    def _bad_obs(self, x: Any, size: int) -> str | None:
        """What is wrong with the dtype or size of one agent's observation, or None (NaN and inf are
        found once for all agents, in the filled array)."""
        array = x if type(x) is np.ndarray else np.asarray(x)
        if array.dtype.kind not in "biuf":
            return f"observation has dtype {array.dtype}, expected real numbers"
        if array.size != size:
            return f"observation has shape {array.shape}, expected {size} values"
        return None

    def _observation(self, obs: dict, infos: dict, obs_fills: list[tuple], ended: bool) -> dict[str, np.ndarray]:
        """Fresh arrays for this step (callers may keep them); `obs_fills` are those of the agents
        that acted, whose (final) obs are reported. Once the episode `ended`, the env is not asked
        for its state (see the class docstring)."""
        # One buffer holds the observations and the state, so one call finds a NaN or inf in either.
        n_obs = self.n_agents * self.obs_dim
        values = np.zeros(n_obs + (self.state_dim if self._has_state else 0), dtype=np.float32)
        obs_array = values[:n_obs].reshape(self.n_agents, self.obs_dim)
        get = obs.get
        check = self.check_outputs
        for agent, key, direct, flatten in obs_fills:
            x = get(agent, _MISSING)
            if x is not _MISSING:
                if check and direct and (problem := self._bad_obs(x, obs_array[key].size)):
                    raise self._fail(agent, problem)
                if direct:
                    try:
                        obs_array[key] = x
                        continue
                    except Exception:  # e.g. a (size, 1) array: flatten it as below
                        pass
                try:
                    obs_array[key] = flatten(x)
                except Exception as err:
                    if not check:
                        raise
                    raise self._fail(agent, f"observation {describe(x)} does not fit its space: {err}") from None
        if self._has_state and ended and not self._state_after_end:
            state = values[n_obs:]
            state[:] = self._last_state
        elif self._has_state:
            raw_state = self.env.state()
            if np.size(raw_state) != self.state_dim:
                raise self._fail(None, f"state has {np.size(raw_state)} values, expected {self.state_dim}")
            state = values[n_obs:]
            try:
                state[:] = np.ravel(raw_state)
            except (TypeError, ValueError):
                raise self._fail(None, f"state {describe(raw_state)} is not an array of real numbers") from None
            self._last_state = state
        else:
            state = obs_array.reshape(-1)
        if check and not np.isfinite(values).all():
            bad_rows = np.flatnonzero(~np.isfinite(obs_array).all(1))
            if len(bad_rows):
                i = int(bad_rows[0])
                raise self._fail(self.agents[i], f"observation contains NaN or inf: {describe(obs_array[i])}")
            raise self._fail(None, f"state contains NaN or inf: {describe(state)}")
        out = {"obs": obs_array, "state": state, "alive": self._alive.copy()}
        if self.discrete:
            # Dead agents: only the no-op; live ones: their mask from the infos (zero-padded), else
            # every action of their own.
            mask = self._dead_masks.copy()
            n_actions = self.n_actions
            for i, agent, _, default in self._live_masks:
                agent_mask = infos.get(agent, _NO_INFO).get("action_mask")
                if agent_mask is None:
                    mask[i] = default
                    continue
                if check:
                    self._check_mask(i, agent, agent_mask)
                if len(agent_mask) == n_actions:  # the whole row: same as zeroing it, then filling
                    mask[i] = agent_mask
                else:
                    mask[i] = 0.0
                    mask[i, : len(agent_mask)] = agent_mask
            out["action_mask"] = mask
            self._mask = self._default_mask if self._pass_masked else mask
            self._mask_flat = self._mask.reshape(-1)  # a view: validation sees the array the caller got
        return out

    def _check_mask(self, i: int, agent: str, agent_mask: Any) -> None:
        shape, n = np.shape(agent_mask), int(self._n_actions[i])
        if len(shape) != 1 or shape[0] > n:  # a shorter mask is padded: the missing actions are not allowed
            raise self._fail(agent, f"action mask has shape {shape}, expected ({n},): one entry per action")
        if not np.any(agent_mask):
            raise self._fail(agent, "action mask allows no action")

    def _agent_actions(self, action: np.ndarray) -> dict[str, Any]:
        """Validate the array action and split it into the live agents' actions."""
        try:
            action = np.asarray(action)
        except (TypeError, ValueError):  # e.g. a ragged list
            raise ValueError(f"action {describe(action)} is not an array") from None
        if self.discrete:
            if action.shape != (self.n_agents,):
                raise ValueError(f"action has shape {action.shape}, expected ({self.n_agents},): one int per agent")
            actions = self._legal_actions(action)
            if actions is not None:
                return actions
            if action.dtype.kind == "b":  # bools are 0 and 1, as gymnasium's MultiDiscrete takes them
                action = action.astype(np.int64)
            actions = {}  # something is wrong (or an unusual dtype): check agent by agent
            for i in self._live:
                agent, a = self.agents[i], as_int(action[i], floats=True)
                if a is None:  # NaN, 1.5, True, 1j, "1", None, ...
                    raise ValueError(f"{agent}: action {describe(action[i])} is not an integer")
                if not 0 <= a < self.n_actions or self._mask[i, a] == 0:
                    raise ValueError(f"{agent}: action {a} is not allowed by its action mask")
                actions[agent] = a
            return actions
        if action.shape != (self.n_agents, self.act_dim):
            raise ValueError(f"action has shape {action.shape}, expected ({self.n_agents}, {self.act_dim})")
        if action.dtype.kind not in "iuf":  # bool, complex, str, object, ...
            raise ValueError(f"action has dtype {action.dtype}, expected real numbers")
        actions = {agent: action[key] for agent, key in self._live_actions}
        if not np.isfinite(action).all():  # NaN in padding or in dead agents' rows is fine
            for agent, a in actions.items():
                if not np.isfinite(a).all():
                    raise ValueError(f"{agent}: action contains NaN or inf: {describe(a)}")
        return actions

    def _legal_actions(self, action: np.ndarray) -> dict[str, int] | None:
        """The live agents' actions as ints when every one is legal, else None (the caller then
        finds the first bad one). Only int and float arrays; plain Python, no per-agent numpy calls."""
        kind = action.dtype.kind
        if kind not in "iuf":
            return None
        values = action.tolist()
        mask_at = self._mask_flat.item
        n_actions = self.n_actions
        actions = {}
        for i, agent, offset, _ in self._live_masks:
            a = values[i]
            if not 0 <= a < n_actions:  # (range first: NaN and inf fail it, so int() is safe)
                return None
            a_int = int(a)
            if a_int != a or mask_at(offset + a_int) == 0:
                return None
            actions[agent] = a_int
        return actions

    def _merge_infos(self, infos: dict) -> dict[str, Any]:
        """The agents' infos in one flat dict (masks are in the observation, episode stats are ours)."""
        merged: dict[str, Any] = {}
        for value in infos.values():
            if isinstance(value, dict):
                merged.update(value)
        merged.pop("action_mask", None)
        merged.pop("episode", None)
        return merged

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def _is_image(space: spaces.Space) -> bool:
    return isinstance(space, spaces.Box) and space.dtype == np.uint8 and len(space.shape) >= 3


def _reject_images(env: ParallelEnv, name: str) -> None:
    """EnvOutputError, one line, for an env whose observations or state are images, saying what to do."""
    agent = next((a for a in env.possible_agents if _is_image(env.observation_space(a))), None)
    state_space = getattr(env, "state_space", None) if _has_state(env) else None
    state_is_image = state_space is not None and _is_image(state_space)
    if agent is None and not state_is_image:
        return
    fixes = []
    if agent is not None:
        shape = env.observation_space(agent).shape
        what = f"agent {agent!r} observes images of shape {shape} ({math.prod(shape):,} inputs)"
        fixes.append("shrink and flatten them with SuperSuit in your factory: supersuit.color_reduction_v0(env, "
                     "'full'), resize_v1(env, 40, 24), dtype_v0(env, numpy.float32), normalize_obs_v0(env), "
                     "flatten_v0(env)")
    else:
        what = f"its state() is an image of shape {state_space.shape} ({math.prod(state_space.shape):,} inputs)"
    if state_is_image:
        fixes.append("wrap it in envs.without_state(env) so the critic sees the agents' observations instead of "
                     "the image state()")
    raise EnvOutputError(f"env {name!r}: {what}, and this package's networks are MLPs over flat vectors: "
                         f"{'; '.join(fixes)} (docs/envs/custom.md, 'Pixel observations')")


class _WithoutState(BaseParallelWrapper):
    state = ParallelEnv.state  # the base one: ArrayEnv sees no state()


def without_state(env: ParallelEnv) -> ParallelEnv:
    """`env` with no state(): ArrayEnv then gives the critic the agents' observations, concatenated.
    For an env whose state() is an image, once its observations have been made small."""
    return _WithoutState(env)


def _has_state(env: ParallelEnv) -> bool:
    """Whether the env overrides ParallelEnv.state() (the base one raises NotImplementedError)."""
    state = getattr(type(env), "state", None)
    return state is not None and state is not ParallelEnv.state
