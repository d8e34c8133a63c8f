"""The combat env vectorised: E copies of a map stepped by one numba call, as an SB3 `VecEnv`.

    venv = vec_combat_env("3m", num_envs=64)      # or VecCombatEnv(combat_env("3m"), 64)
    venv.seed(0)                                   # env i is seeded 0 + i at the next reset
    obs = venv.reset()                             # {"obs" (E, N, D), "state" (E, S), "alive" (E, N),
                                                   #  "action_mask" (E, N, A)}, ArrayEnv's layout
    obs, rewards, dones, infos = venv.step(actions)   # actions: int (E, N)

It is the same env as `DummyVecEnv([lambda: ArrayEnv(CombatEnv(...)), ...])` with the same seeds, only
faster: the observations, rewards, dones and infos (`episode`, `battle_won`, `TimeLimit.truncated`,
`terminal_observation`) are equal step for step, through auto-resets; tests/test_vec_combat.py checks
this. The PettingZoo `CombatEnv` stays the reference (and what evaluation and pictures use); this
env reuses its kernels (`envs._combat_kernels`) and its unit-stat table, and adds only the loop over
envs, the reset and the ArrayEnv bookkeeping (`envs._vec_combat_kernels`).

Illegal actions raise a one-line ValueError naming the env and the agent, before any env is
stepped; with `illegal_action="noop"` (given to the CombatEnv) masked-out actions become stop.
Dead agents' actions are ignored. A pickled env continues exactly where it was (`--resume`).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from envs import _combat_kernels as K
from envs import _vec_combat_kernels as VK
from envs import combat
from envs.array_env import ArrayEnv
from envs.combat import CombatEnv

RESETS_PER_REFILL = 32  # the noise pool holds the start jitter of this many coming resets per env


class VecCombatEnv(VecEnv):
    """`num_envs` copies of the map of `env` (a `CombatEnv`, which stays untouched as the template:
    map, episode limit, ticks per step, `illegal_action` and the padded layout come from it)."""

    def __init__(self, env: CombatEnv, num_envs: int):
        if type(env) is not CombatEnv:
            raise ValueError(f"VecCombatEnv needs a CombatEnv, got {type(env).__name__}")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.template = env
        self.render_mode = None
        array_env = ArrayEnv(env)  # for the spaces only: the scripts see ArrayEnv's layout
        super().__init__(num_envs, array_env.observation_space, array_env.action_space)
        n, n_units = env.n_allies, env.n_allies + env.n_enemies
        self.possible_agents = list(env.possible_agents)
        self._config = VK.Config(
            n_allies=int(n),
            ally_shield_bits=int(env.ally_shield_bits),
            enemy_shield_bits=int(env.enemy_shield_bits),
            type_bits=int(env.type_bits),
            ticks_per_step=int(env.ticks_per_step),
            dt=float(env._dt),
            width=float(combat.ARENA_SIZE),
            height=float(combat.ARENA_SIZE),
            reward_scale=float(env._reward_scale),
            reward_win=float(combat.REWARD_WIN),
            episode_limit=int(env.episode_limit),
            replace_illegal=env.illegal_action == "noop",
            compensated_sum=sys.version_info >= (3, 12),
            army_jitter=float(combat.ARMY_JITTER),
            unit_jitter=float(combat.UNIT_JITTER),
            pad_allies=int(env.max_allies - env.n_allies),
            pad_enemies=int(env.max_enemies - env.n_enemies),
        )
        self._stats = env._stats.copy()
        self._noise_need = VK.noise_per_reset(n_units)
        pool = self._noise_need * RESETS_PER_REFILL
        A = env.n_actions
        self._state = VK.State(
            units=np.zeros((num_envs, n_units, K.N_COLUMNS)),
            last_actions=np.zeros((num_envs, n, A), np.float32),
            masks=np.zeros((num_envs, n, A), np.int8),
            steps=np.zeros(num_envs, np.int64),
            returns=np.zeros(num_envs),
            noise=np.zeros((num_envs, pool)),
            noise_pos=np.full(num_envs, pool, np.int64),  # empty: filled before the first reset
        )
        self._rngs = [np.random.default_rng() for _ in range(num_envs)]  # as an unseeded CombatEnv
        self._terminal = self._new_batch()
        self._alive = np.zeros((num_envs, n), np.float32)  # of the last observation
        self._actions: np.ndarray | None = None
        self._was_reset = False

    # --- VecEnv API -------------------------------------------------------------------------------
    def reset(self) -> dict[str, np.ndarray]:
        """Start a new episode in every env; env i uses seed `self._seeds[i]` if `seed()` set one."""
        s = self._state
        for e, seed in enumerate(self._seeds):
            if seed is not None:
                self._rngs[e] = np.random.default_rng(seed)
                s.noise_pos[e] = s.noise.shape[1]  # drop what the old generator drew
        self._reset_seeds()
        self._reset_options()
        self._refill_noise()
        out = self._new_batch()
        for e in range(self.num_envs):
            VK.reset_env(s, self._config, self._stats, e, out)
        self._set_goals(range(self.num_envs))
        self._alive = out.alive
        self._was_reset = True
        return self._obs(out)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if not self._was_reset:
            raise ValueError("step() before reset(): call reset() first")
        given, self._actions = np.asarray(self._actions), None
        actions = self._int_actions(given)
        s, c = self._state, self._config
        bad = VK.first_illegal(actions, s, c)
        if bad >= 0:
            e, i = divmod(bad, len(self.possible_agents))
            agent = self.possible_agents[i]
            raise ValueError(f"env {e}, {agent}: action {given[e, i]} is not allowed by its action mask")
        self._refill_noise()
        out, terminal = self._new_batch(), self._terminal
        n_done = VK.step_envs(s, c, self._stats, actions, out, terminal)
        self._alive = out.alive
        infos: list[dict[str, Any]] = [{"TimeLimit.truncated": False} for _ in range(self.num_envs)]
        if n_done:
            ended = np.flatnonzero(out.dones)
            self._set_goals(ended)
            for e in ended.tolist():
                infos[e] = {
                    "battle_won": bool(out.won[e]),
                    "episode": {"r": float(out.episode_return[e]), "l": int(out.episode_length[e])},
                    "TimeLimit.truncated": bool(out.truncated[e]),
                    "terminal_observation": {
                        "obs": terminal.obs[e].copy(),
                        "state": terminal.state[e].copy(),
                        "alive": terminal.alive[e].copy(),
                        "action_mask": terminal.action_mask[e].copy(),
                    },
                }
        return self._obs(out), out.rewards, out.dones, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of the template CombatEnv (the same for every copy), once per env."""
        return [getattr(self.template, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise NotImplementedError("VecCombatEnv copies share one map: build a new one instead of set_attr")

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        raise NotImplementedError("VecCombatEnv has no per-env objects: use the PettingZoo CombatEnv for env_method")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        raise NotImplementedError("VecCombatEnv does not render: render the PettingZoo env (render_mode='rgb_array')")

    # --- helpers ----------------------------------------------------------------------------------
    def _new_batch(self) -> VK.Batch:
        E, (N, D), S = self.num_envs, self.observation_space["obs"].shape, self.observation_space["state"].shape[0]
        A = self._state.masks.shape[2]
        return VK.Batch(
            obs=np.empty((E, N, D), np.float32),
            state=np.empty((E, S), np.float32),
            alive=np.empty((E, N), np.float32),
            action_mask=np.empty((E, N, A), np.float32),
            rewards=np.zeros(E, np.float32),
            dones=np.zeros(E, np.bool_),
            truncated=np.zeros(E, np.bool_),
            won=np.zeros(E, np.bool_),
            episode_return=np.zeros(E),
            episode_length=np.zeros(E, np.int64),
        )

    @staticmethod
    def _obs(out: VK.Batch) -> dict[str, np.ndarray]:
        return {"obs": out.obs, "state": out.state, "alive": out.alive, "action_mask": out.action_mask}

    def _int_actions(self, actions: np.ndarray) -> np.ndarray:
        """int64 `(E, N)`; non-integer values of live agents raise, as ArrayEnv does."""
        expected = (self.num_envs, len(self.possible_agents))
        if actions.shape != expected:
            raise ValueError(f"actions have shape {actions.shape}, expected {expected}: one int per env and agent")
        kind = actions.dtype.kind
        if kind in "iub":
            return actions.astype(np.int64, copy=False)
        if kind != "f":
            raise ValueError(f"actions must be integers, got dtype {actions.dtype}")
        live = self._alive > 0
        with np.errstate(invalid="ignore"):
            bad = live & ~(np.isfinite(actions) & (actions == np.round(actions)))
        if bad.any():
            e, i = np.argwhere(bad)[0]
            raise ValueError(f"env {e}, {self.possible_agents[i]}: action {actions[e, i]} is not an integer")
        return np.where(live, actions, 0).astype(np.int64)

    def _refill_noise(self) -> None:
        """Make sure every env has the draws of one more reset in its pool (from its own generator,
        in order, so the draws are those CombatEnv.reset would make)."""
        s, need = self._state, self._noise_need
        pool = s.noise.shape[1]
        for e in np.flatnonzero(s.noise_pos > pool - need).tolist():
            rest = s.noise[e, s.noise_pos[e]:].copy()
            s.noise[e, : len(rest)] = rest
            s.noise[e, len(rest):] = self._rngs[e].random(pool - len(rest))
            s.noise_pos[e] = 0

    def _set_goals(self, env_indices: Any) -> None:
        """The enemies' attack-move goal, the centre of the allies' start, with numpy's mean as in
        CombatEnv.reset (the kernel leaves it: numpy's pairwise sums round differently)."""
        n = self._config.n_allies
        for e in env_indices:
            units = self._state.units[e]
            units[n:, K.GOAL_X] = units[:n, K.X].mean()
            units[n:, K.GOAL_Y] = units[:n, K.Y].mean()


def vec_combat_env(map_name: str | None = None, num_envs: int = 8, **kwargs: Any) -> VecCombatEnv:
    """`VecCombatEnv(combat_env(map_name, **kwargs), num_envs)`."""
    return VecCombatEnv(combat.combat_env(map_name, **kwargs), num_envs)
