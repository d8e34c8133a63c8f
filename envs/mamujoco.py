"""MaMuJoCo scenarios of the paper as fast PettingZoo ParallelEnvs.

    env = mamujoco_env("walker3x2")                 # halfcheetah2x3, ant4x2, walker3x2, humanoid9|8
    env = mamujoco_env("mamujoco:Hopper-3x1")       # any gymnasium-robotics scenario-conf

The factorisation (agents, their joints, what each one observes) is gymnasium-robotics' own
`MultiAgentMujocoEnv`, built once at construction. Stepping bypasses it: gymnasium-robotics assembles
every observation element by element in Python each step (0.5-0.67x of the single-agent env's speed),
while here each observation element is `clip(source[i], lo, hi)` with `i`, `lo`, `hi` found once by
probing gymnasium-robotics' observation builder (`build_obs`) with synthetic MuJoCo data. `source` is
the single-agent observation followed by the MuJoCo data arrays the observations read
(qpos, qvel, cinert, ...), so a step costs one concatenation and one gather. Observations therefore
equal gymnasium-robotics' element for element. Elements that are not a gather (Reacher's sin/cos of a
joint angle) are rebuilt with `build_obs` each step for that agent only.

`state()` is the single-agent observation, as in gymnasium-robotics. For Walker2d this clips qvel to
+-10 while the agents' local observations use the raw qvel (both as gymnasium-robotics does).

Rendering: `render_mode="rgb_array"` renders offscreen with MuJoCo; on a machine without a display
set `MUJOCO_GL=egl` (GPU) or `MUJOCO_GL=osmesa` (CPU, needs libOSMesa) before importing mujoco.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from types import SimpleNamespace
from typing import Any

import farama_notifications
import gymnasium
import mujoco
import numpy as np
from gymnasium.wrappers import TimeLimit


def _drop_adroit_notice() -> None:
    """gymnasium-robotics prints a notice at import that its AdroitHand envs' rewards changed; this
    package uses only its MaMuJoCo envs, so that notice alone is dropped (any other still prints)."""
    notices = farama_notifications.notifications.get("gymnasium_robotics", {})
    for version, text in list(notices.items()):
        if text.startswith("AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1"):
            del notices[version]


_drop_adroit_notice()  # before gymnasium_robotics is first imported

from gymnasium_robotics.envs.multiagent_mujoco.mujoco_multi import MultiAgentMujocoEnv  # noqa: E402
from gymnasium_robotics.envs.multiagent_mujoco.obsk import build_obs, get_parts_and_edges  # noqa: E402
from pettingzoo.utils.env import ParallelEnv  # noqa: E402

from envs._checks import describe  # noqa: E402

# name -> (gymnasium-robotics scenario, agent_conf); walker3x2 is built from a custom factorisation.
SCENARIOS: dict[str, tuple[str, str]] = {
    "halfcheetah2x3": ("HalfCheetah", "2x3"),
    "ant4x2": ("Ant", "4x2"),
    "walker3x2": ("Walker2d", "3x2"),
    "humanoid9|8": ("Humanoid", "9|8"),
    "humanoid9x8": ("Humanoid", "9|8"),
}
# The A2PO/LoRASA Walker 3x2 partition (joint labels of gymnasium-robotics' Walker2d graph).
WALKER_3X2 = (("foot_joint", "leg_joint"), ("thigh_joint", "foot_left_joint"), ("leg_left_joint", "thigh_left_joint"))

# MuJoCo data arrays that gymnasium-robotics' observation builders read.
_DATA_FIELDS = (
    "qpos", "qvel", "qfrc_actuator", "cinert", "cvel", "cfrc_ext", "ten_J", "ten_length", "ten_velocity", "xpos",
)


def walker3x2_factorization() -> dict[str, Any]:
    """`agent_factorization` for Walker2d with the paper's three 2-joint agents."""
    (joints,), edges, globals_ = get_parts_and_edges("Walker2d", None)
    by_label = {node.label: node for node in joints}
    partition = [tuple(by_label[label] for label in agent) for agent in WALKER_3X2]
    return {"partition": partition, "edges": edges, "globals": globals_}


def parse_name(name: str) -> tuple[str, str]:
    """`"walker3x2"` or `"mamujoco:Hopper-3x1"` -> (scenario, agent_conf)."""
    if name in SCENARIOS:
        return SCENARIOS[name]
    if name.startswith("mamujoco:") and "-" in name:
        scenario, _, conf = name[len("mamujoco:") :].partition("-")
        if scenario and conf:
            return scenario, conf
    raise ValueError(
        f"unknown MaMuJoCo scenario {name!r}; known: {', '.join(SCENARIOS)}, or 'mamujoco:<Scenario>-<conf>' "
        "(e.g. 'mamujoco:Hopper-3x1')"
    )


class _ProbeData:
    """Stand-in for `mujoco.MjData`: the data fields laid out in one flat vector."""

    def __init__(self, flat: np.ndarray, layout: dict[str, tuple[int, tuple[int, ...]]], model: Any):
        for field, (start, shape) in layout.items():
            setattr(self, field, flat[start : start + math.prod(shape)].reshape(shape))
        self._model = model

    def body(self, name: str) -> SimpleNamespace:
        return SimpleNamespace(xpos=self.xpos[self._model.body(name).id])


def _fit_gather(fn, n_src: int, make_data) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Find `idx, lo, hi` with `fn(data) == clip(source[idx], lo, hi)`, or None if there are none.

    Distinct codes in [0.25, 0.75) (inside every clip range seen in MaMuJoCo) tell which source
    element each output copies; shifting them by +-1e6 reveals clip bounds; random data verifies.
    """
    codes = 0.25 + 0.5 * np.arange(n_src) / max(n_src, 1)
    where = {float(c): i for i, c in enumerate(codes)}
    try:
        out = np.asarray(fn(make_data(codes)), dtype=np.float64)
        idx = np.array([where.get(float(v), -1) for v in out], dtype=np.int64)
        if (idx < 0).any():
            return None
        up = np.asarray(fn(make_data(codes + 1e6)), dtype=np.float64)
        down = np.asarray(fn(make_data(codes - 1e6)), dtype=np.float64)
        hi = np.where(up == codes[idx] + 1e6, np.inf, up)
        lo = np.where(down == codes[idx] - 1e6, -np.inf, down)
        rng = np.random.default_rng(0)
        for _ in range(3):
            x = rng.normal(scale=30.0, size=n_src)
            if not np.array_equal(np.asarray(fn(make_data(x)), dtype=np.float64), np.clip(x[idx], lo, hi)):
                return None
    except (ArithmeticError, AttributeError, IndexError, KeyError, TypeError, ValueError):
        return None
    return idx, lo, hi


class MaMuJoCoEnv(ParallelEnv):
    """A gymnasium-robotics MaMuJoCo scenario with observations gathered from precomputed indices.

    Observation of agent i: its local observation (or the global state with `global_state_obs`),
    zero-padded to the largest local observation with `pad_obs`, then a one-hot agent id with
    `agent_id`. All agents get the same team reward. Truncation at the time limit is reported as
    truncation; the final infos hold `infos[agent]["episode"] = {"r": return, "l": length}`.
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "name": "mamujoco", "is_parallelizable": True}
    state_after_episode_end = True  # state() is the last step's single-agent observation (ArrayEnv)

    def __init__(
        self,
        name: str,
        agent_obsk: int = 1,
        agent_id: bool = True,
        global_state_obs: bool | None = None,
        render_mode: str | None = None,
        pad_obs: bool = False,
        **kwargs: Any,
    ):
        scenario, conf = parse_name(name)
        factorization = walker3x2_factorization() if name == "walker3x2" else None
        try:
            ref = MultiAgentMujocoEnv(
                scenario, conf, agent_obsk=agent_obsk, agent_factorization=factorization, render_mode=render_mode,
                **kwargs,
            )
        except (NotImplementedError, KeyError) as err:
            raise ValueError(f"unknown MaMuJoCo scenario {name!r}: {err!r}") from None
        except Exception as err:  # gymnasium-robotics raises a bare Exception for an unknown agent_conf
            if "UNKNOWN" not in str(err):
                raise
            raise ValueError(f"unknown MaMuJoCo scenario {name!r}: {err}") from None
        if global_state_obs is None:
            global_state_obs = scenario == "Humanoid"  # the paper gives Humanoid agents the global state

        self.name = name
        self.render_mode = render_mode
        self.global_state_obs = global_state_obs
        self.possible_agents = list(ref.possible_agents)
        self.agents = list(self.possible_agents)
        self.single_agent_env = ref.single_agent_env
        self._env = ref.single_agent_env.unwrapped  # the wrappers' checks cost ~10% on HalfCheetah
        self._max_steps = _time_limit(ref.single_agent_env) or math.inf
        self.metadata = {**self.metadata, "render_fps": self._env.metadata.get("render_fps")}
        n_agents = len(self.possible_agents)
        n_state = self._env.observation_space.shape[0]

        # Actions: agent i's j-th action goes to global index act_ids of its j-th node.
        sizes = [len(part) for part in ref.agent_action_partitions]
        self._act_sizes = sizes
        act_ids = np.array([node.act_ids for part in ref.agent_action_partitions for node in part], dtype=np.int64)
        self._n_act = self._env.action_space.shape[0]
        assert sorted(act_ids) == list(range(self._n_act)), "each actuator must belong to exactly one agent"
        order = np.argsort(act_ids)  # global action = concatenated agent actions[order]
        self._act_order = None if (order == np.arange(self._n_act)).all() else order
        low, high = self._env.action_space.low, self._env.action_space.high
        self.action_spaces = {
            agent: gymnasium.spaces.Box(low[ids], high[ids], dtype=np.float32)
            for agent, ids in zip(self.possible_agents, np.split(act_ids, np.cumsum(sizes)[:-1]), strict=True)
        }

        # Source vector: [single-agent obs (state), MuJoCo data fields, 0.0, 1.0]. The two constants
        # let one gather also write the zero padding and the one-hot ids.
        data = self._env.data
        layout, start = {}, n_state
        for field in _DATA_FIELDS:
            shape = np.shape(getattr(data, field))
            layout[field] = (start, shape)
            start += math.prod(shape)
        n_src = start
        zero, one = n_src, n_src + 1
        make_data = lambda flat: _ProbeData(np.concatenate([np.zeros(n_state), flat]), layout, self._env.model)  # noqa: E731

        local = []
        self._slow_agents: list[tuple[int, Any]] = []  # (agent index, obs builder) for non-gather observations
        for i in range(n_agents):
            if global_state_obs:
                local.append((np.arange(n_state), np.full(n_state, -np.inf), np.full(n_state, np.inf)))
                continue
            builder = functools.partial(
                build_obs, k_dict=ref.k_dicts[i], local_categories=ref.local_categories,
                global_nodes=ref.mujoco_globals, global_categories=ref.global_categories,
            )
            fit = _fit_gather(builder, n_src - n_state, make_data)
            if fit is None:
                self._slow_agents.append((i, builder))
                size = len(builder(data))
                fit = (np.full(size, zero), np.full(size, -np.inf), np.full(size, np.inf))
            else:
                fit = (fit[0] + n_state, fit[1], fit[2])
            local.append(fit)

        # All observations in one flat vector: agent i owns self._slices[i] = [local | padding | one-hot id].
        width = max(len(idx) for idx, _, _ in local) if pad_obs else 0
        idx_all, lo_all, hi_all, self._slices, offset = [], [], [], [], 0
        for i, (idx, lo, hi) in enumerate(local):
            pad = np.full(max(width - len(idx), 0), zero)
            ids = np.where(np.arange(n_agents) == i, one, zero) if agent_id else np.zeros(0, dtype=np.int64)
            idx_all.append(np.concatenate([idx, pad, ids]))
            n_extra = len(pad) + len(ids)
            lo_all.append(np.concatenate([lo, np.full(n_extra, -np.inf)]))
            hi_all.append(np.concatenate([hi, np.full(n_extra, np.inf)]))
            self._slices.append(slice(offset, offset + len(idx_all[-1])))
            offset += len(idx_all[-1])
        idx = np.concatenate(idx_all).astype(np.int64)
        lo, hi = np.concatenate(lo_all), np.concatenate(hi_all)
        self._clip = (lo, hi) if np.isfinite(lo).any() or np.isfinite(hi).any() else None

        # Concatenate only what some observation reads, and renumber the gather for that.
        used = np.zeros(n_src + 2, dtype=bool)
        used[idx] = True
        self._use_state = bool(used[:n_state].any())
        self._fields = [f for f, (s, shape) in layout.items() if used[s : s + math.prod(shape)].any()]
        kept = [np.arange(n_state)] if self._use_state else []
        kept += [np.arange(layout[f][0], layout[f][0] + math.prod(layout[f][1])) for f in self._fields]
        kept = np.concatenate([*kept, [zero, one]]).astype(np.int64)
        remap = np.full(n_src + 2, -1, dtype=np.int64)
        remap[kept] = np.arange(len(kept))
        self._idx = remap[idx]
        self._refresh_sources()
        sizes = {s.stop - s.start for s in self._slices}
        self._rows = (n_agents, sizes.pop()) if len(sizes) == 1 and not self._slow_agents else None

        self.observation_spaces = {
            agent: gymnasium.spaces.Box(-np.inf, np.inf, (s.stop - s.start,), np.float64)
            for agent, s in zip(self.possible_agents, self._slices, strict=True)
        }
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (n_state,), np.float64)
        self._state = np.zeros(n_state)
        self._steps, self._return = 0, 0.0

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.action_spaces[agent]

    def state(self) -> np.ndarray:
        """The global state: the single-agent observation, shape (S,)."""
        return self._state

    def _observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        parts = self._sources
        src = np.concatenate([state, *parts] if self._use_state else parts)
        flat = src[self._idx]
        if self._clip is not None:
            np.clip(flat, *self._clip, out=flat)
        if self._rows is not None:  # equal sizes: row views are the cheapest split
            return dict(zip(self.possible_agents, flat.reshape(self._rows), strict=True))
        for i, builder in self._slow_agents:
            s = self._slices[i]
            obs = builder(self._env.data)
            flat[s.start : s.start + len(obs)] = obs
        return {agent: flat[s] for agent, s in zip(self.possible_agents, self._slices, strict=True)}

    def _refresh_sources(self) -> None:
        """Cache views of the MuJoCo data fields the observations read (then the two constants)."""
        data = self._env.data
        self._sources = [getattr(data, f).reshape(-1) for f in self._fields] + [np.array([0.0, 1.0])]

    def __getstate__(self) -> dict:
        # gymnasium's MuJoCo envs pickle as their constructor arguments (EzPickle), which rebuilds
        # them at the initial state with a fresh RNG: carry the simulation and the RNG along.
        state = {k: v for k, v in self.__dict__.items() if k != "_sources"}
        state["_physics"] = (self._env.data, self._env.np_random)
        return state

    def __setstate__(self, state: dict) -> None:
        """A copied or unpickled env (deepcopy, `--resume`) continues exactly where the original was,
        and its observations view the new MjData buffers."""
        data, np_random = state.pop("_physics")
        self.__dict__.update(state)
        mujoco.mj_copyData(self._env.data, self._env.model, data)
        self._env.np_random = np_random
        self._refresh_sources()

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self._state, info = self._env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        self._steps, self._return = 0, 0.0
        return self._observe(self._state), {agent: info for agent in self.agents}

    def _global_action(self, actions: dict[str, Any]) -> np.ndarray:
        """Agents' actions -> the single-agent action; ValueError naming the agent on bad input."""
        # The common input (a dict with one float array of the right shape per agent) is joined at
        # once. One dot product is the cheapest finiteness test; it also overflows for finite
        # |a| > 1e154, so a non-finite result only triggers the exact per-agent check.
        agents, sizes = self.possible_agents, self._act_sizes
        common = type(actions) is dict and len(actions) == len(agents)
        parts = [actions.get(agent) for agent in agents] if common else ()
        if parts and all(
            type(a) is np.ndarray and a.dtype.kind == "f" and a.shape == (n,) for a, n in zip(parts, sizes, strict=True)
        ):
            flat = np.concatenate(parts, dtype=np.float64)  # float64 like gymnasium-robotics: same ctrl cost
            if not math.isfinite(flat.dot(flat)):
                flat = np.concatenate(self._checked_actions(actions))
        else:  # lists, int arrays, wrong input
            flat = np.concatenate(self._checked_actions(actions))
        return flat if self._act_order is None else flat[self._act_order]

    def _checked_actions(self, actions: dict[str, Any]) -> list[np.ndarray]:
        """The agents' actions as float64 arrays; ValueError naming the first agent whose action is
        missing, not numeric, misshapen or not finite, or an unknown agent."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict of agent -> action array, got {describe(actions)}")
        for agent in actions:
            if agent not in self.action_spaces:
                known = ", ".join(self.possible_agents)
                raise ValueError(f"action for unknown agent {describe(agent)}; agents are {known}")
        parts = []
        for agent, size in zip(self.possible_agents, self._act_sizes, strict=True):
            if agent not in actions:
                raise ValueError(f"{agent}: no action given")
            try:
                action = np.asarray(actions[agent])
            except (TypeError, ValueError):  # e.g. a ragged list
                action = None
            if action is None or action.dtype.kind not in "iuf":  # bool, complex, str, object, ...
                raise ValueError(f"{agent}: action {describe(actions[agent])} is not numeric")
            if action.shape != (size,):
                raise ValueError(f"{agent}: action has shape {action.shape}, expected ({size},)")
            action = action.astype(np.float64)
            if not np.isfinite(action).all():
                raise ValueError(f"{agent}: action contains NaN or inf: {describe(action)}")
            parts.append(action)
        return parts

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise ValueError("step() called after the episode ended; call reset() first")
        self._state, reward, terminated, truncated, info = self._env.step(self._global_action(actions))
        self._steps += 1
        self._return += reward
        truncated = truncated or self._steps >= self._max_steps
        agents = self.possible_agents
        if terminated or truncated:
            info = {**info, "episode": {"r": float(self._return), "l": self._steps}}
            self.agents = []
        return (
            self._observe(self._state),
            dict.fromkeys(agents, reward),
            dict.fromkeys(agents, terminated),
            dict.fromkeys(agents, truncated),
            dict.fromkeys(agents, info),
        )

    def render(self) -> Any:
        return self._env.render()

    def close(self) -> None:
        self.single_agent_env.close()


def _time_limit(env: gymnasium.Env) -> int | None:
    """The `TimeLimit` wrapper's episode length, if `env` has one (we step the unwrapped env)."""
    while isinstance(env, gymnasium.Wrapper):
        if isinstance(env, TimeLimit):
            return env._max_episode_steps
        env = env.env
    return None


def mamujoco_env(
    name: str,
    agent_obsk: int = 1,
    agent_id: bool = True,
    global_state_obs: bool | None = None,
    render_mode: str | None = None,
    pad_obs: bool = False,
    **kwargs: Any,
) -> MaMuJoCoEnv:
    """Build a MaMuJoCo scenario by name (see the module docstring).

    Args:
        name: "halfcheetah2x3", "ant4x2", "walker3x2", "humanoid9|8" (alias "humanoid9x8"),
            or "mamujoco:<Scenario>-<conf>" for any gymnasium-robotics scenario.
        agent_obsk: graph distance of the joints an agent observes (gymnasium-robotics' agent_obsk).
        agent_id: append a one-hot agent id to each observation.
        global_state_obs: agents observe the global state instead of their local view
            (default: on for Humanoid, as in the paper; off otherwise).
        render_mode: "rgb_array", "depth_array" or "human".
        pad_obs: zero-pad local observations to equal size (before the id), e.g. for SuperSuit.
        kwargs: passed to `gymnasium.make` of the single-agent MuJoCo env (e.g. max_episode_steps).
    """
    return MaMuJoCoEnv(name, agent_obsk, agent_id, global_state_obs, render_mode, pad_obs, **kwargs)
