"""Numba kernels of the vectorised combat env (`envs.vec_combat`): one call steps every copy.

The copies of a map are stacked on a leading env axis: `units (E, U, N_COLUMNS)`, the per-agent
arrays `(E, N, ...)`. A step runs, for each env in turn, exactly what `CombatEnv.step` and `ArrayEnv`
do: the same kernels of `envs._combat_kernels` (`advance`, `observe`, `fill_state`), the same reward
arithmetic, and, at an episode end, the reset (`place_armies`) and the first observation, all without
leaving compiled code. The tests check that trajectories equal those of `ArrayEnv(CombatEnv)`.

Randomness stays in numpy: each env has its own `np.random.Generator`, and the start-position
jitter of the coming resets is drawn ahead of time into a pool of doubles (`State.noise`), in the
order `CombatEnv.reset` draws it. `rng.uniform(low, high)` is `low + (high - low) * rng.random()`
in numpy, so the kernel reproduces the same positions from the pooled draws.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from envs import _combat_kernels as K


class Config(NamedTuple):
    """The constants of one map (all copies share them)."""

    n_allies: int
    ally_shield_bits: int
    enemy_shield_bits: int
    type_bits: int
    ticks_per_step: int
    dt: float
    width: float
    height: float
    reward_scale: float
    reward_win: float
    episode_limit: int
    replace_illegal: bool  # illegal_action="noop": a masked-out action of a live agent becomes stop
    compensated_sum: bool  # Python >= 3.12's sum() of floats is compensated (see _team_reward)
    # start jitter (see CombatEnv.reset; the positions before jitter come with the stat table)
    army_jitter: float
    unit_jitter: float
    # absent units after each team's real ones (CombatEnv's max_allies / max_enemies; 0 in envs
    # pickled before the padded layout)
    pad_allies: int = 0
    pad_enemies: int = 0


class State(NamedTuple):
    """Everything that changes, one row per env; all of it is pickled with the env."""

    units: np.ndarray  # (E, U, N_COLUMNS) float64, the battle (allies first)
    last_actions: np.ndarray  # (E, N, A) float32, one-hot actions of the last step (in the state)
    masks: np.ndarray  # (E, N, A) int8, the legal actions now (CombatEnv's masks)
    steps: np.ndarray  # (E,) int64, agent steps in this episode
    returns: np.ndarray  # (E,) float64, ArrayEnv's episode return so far
    noise: np.ndarray  # (E, P) float64, pre-drawn uniform [0, 1) doubles for the coming resets
    noise_pos: np.ndarray  # (E,) int64, the next unused entry of noise


class Batch(NamedTuple):
    """What one vector step returns (fresh arrays each step) or the final observations of the
    envs that ended in it (`terminal`, valid in the rows of those envs only)."""

    obs: np.ndarray  # (E, N, D) float32
    state: np.ndarray  # (E, S) float32
    alive: np.ndarray  # (E, N) float32
    action_mask: np.ndarray  # (E, N, A) float32
    rewards: np.ndarray  # (E,) float32
    dones: np.ndarray  # (E,) bool
    truncated: np.ndarray  # (E,) bool: the episode hit its time limit (and was not decided)
    won: np.ndarray  # (E,) bool
    episode_return: np.ndarray  # (E,) float64, of the episode that ended
    episode_length: np.ndarray  # (E,) int64


def noise_per_reset(n_units: int) -> int:
    """Uniform draws one reset takes: per army one for its y shift, two per unit."""
    return 2 + 2 * n_units


@njit(cache=True)
def _jitter(units: np.ndarray, first: int, n: int, c: Config, noise: np.ndarray, k: int) -> int:
    """CombatEnv.reset's start jitter of units first..first+n-1 (their unjittered positions come
    with the stat table), from the draws noise[k:]; returns the next unused index. Same operations
    in the same order as numpy's `uniform`, so the same float64 results."""
    army = -c.army_jitter + (c.army_jitter - -c.army_jitter) * noise[k]
    k += 1
    for u in range(first, first + n):
        units[u, K.Y] = units[u, K.Y] + army
    for u in range(first, first + n):
        units[u, K.X] = units[u, K.X] + (-c.unit_jitter + (c.unit_jitter - -c.unit_jitter) * noise[k])
        units[u, K.Y] = units[u, K.Y] + (-c.unit_jitter + (c.unit_jitter - -c.unit_jitter) * noise[k + 1])
        k += 2
    return k


@njit(cache=True)
def place_armies(units: np.ndarray, stats: np.ndarray, c: Config, noise: np.ndarray, k: int) -> int:
    """CombatEnv.reset's unit table, the stat table (which holds the start state) plus the jitter
    from the draws noise[k:]; returns the next unused index.
    The enemies' goal (the centre of the allies' start) is left to the caller, who computes it with
    numpy's mean as CombatEnv does (numpy sums pairwise, a plain loop would not round the same)."""
    units[:] = stats
    n, n_allies = units.shape[0], c.n_allies
    k = _jitter(units, 0, n_allies, c, noise, k)
    return _jitter(units, n_allies, n - n_allies, c, noise, k)


@njit(cache=True)
def first_illegal(actions: np.ndarray, s: State, c: Config) -> int:
    """`e * N + i` of the first live agent whose action is out of range or (unless replaced) masked
    out, -1 if there is none. Dead agents' actions are ignored, as ArrayEnv ignores them."""
    n_envs, n_agents = actions.shape
    n_actions = s.masks.shape[2]
    for e in range(n_envs):
        for i in range(n_agents):
            if s.units[e, i, K.ALIVE] == 0.0:
                continue
            a = actions[e, i]
            if a < 0 or a >= n_actions or (not c.replace_illegal and s.masks[e, i, a] == 0):
                return e * n_agents + i
    return -1


@njit(cache=True)
def _team_reward(reward: float, n: int, compensated: bool) -> float:
    """ArrayEnv's team reward, `sum(rewards.values()) / len(rewards)`, for n agents that all got
    `reward`, with the rounding of Python's sum() (Neumaier-compensated from Python 3.12 on)."""
    total, c = reward, 0.0
    for _ in range(n - 1):
        t = total + reward
        if compensated:
            if abs(total) >= abs(reward):
                c += (total - t) + reward
            else:
                c += (reward - t) + total
        total = t
    if compensated and c != 0.0 and np.isfinite(c):
        total += c
    return total / n


@njit(cache=True)
def _observe(s: State, c: Config, e: int, out: Batch, ended: bool) -> None:
    """ArrayEnv's observation of env e: obs, state, alive and float masks (after a win, loss or
    draw no agent acts any more: alive 0, only the no-op)."""
    units = s.units[e]
    K.observe(
        units, c.n_allies, c.ally_shield_bits, c.enemy_shield_bits, c.type_bits, c.pad_allies, c.pad_enemies,
        c.width, c.height, s.masks[e], out.obs[e],
    )
    K.fill_state(
        units, c.n_allies, c.ally_shield_bits, c.enemy_shield_bits, c.type_bits, c.pad_allies, c.pad_enemies,
        c.width, c.height, s.last_actions[e], out.state[e],
    )
    for i in range(c.n_allies):
        live = not ended and units[i, K.ALIVE] > 0.0
        out.alive[e, i] = 1.0 if live else 0.0
        if live:
            for a in range(s.masks.shape[2]):
                out.action_mask[e, i, a] = s.masks[e, i, a]
        else:
            out.action_mask[e, i, :] = 0.0
            out.action_mask[e, i, 0] = 1.0


@njit(cache=True)
def _copy_row(src: Batch, dst: Batch, e: int) -> None:
    dst.obs[e] = src.obs[e]
    dst.state[e] = src.state[e]
    dst.alive[e] = src.alive[e]
    dst.action_mask[e] = src.action_mask[e]


@njit(cache=True)
def reset_env(s: State, c: Config, stats: np.ndarray, e: int, out: Batch) -> None:
    """Start a new episode in env e (but for the enemies' goal, see place_armies) and write its
    first observation into out's row e."""
    s.noise_pos[e] = place_armies(s.units[e], stats, c, s.noise[e], s.noise_pos[e])
    s.last_actions[e] = 0.0
    s.steps[e] = 0
    s.returns[e] = 0.0
    _observe(s, c, e, out, False)


@njit(cache=True)
def step_envs(s: State, c: Config, stats: np.ndarray, actions: np.ndarray, out: Batch, terminal: Batch) -> int:
    """One agent step of every env for int64 `actions (E, N)` that `first_illegal` accepted.
    An env whose episode ends is reset at once (its final observation goes to `terminal`).
    Returns the number of envs that were reset; the caller sets their enemies' goals."""
    n_envs, n_agents = actions.shape
    acts = np.empty(n_agents, np.int64)
    n_done = 0
    for e in range(n_envs):
        units = s.units[e]
        n_live = 0
        for i in range(n_agents):
            if units[i, K.ALIVE] > 0.0:
                a = actions[e, i]
                if s.masks[e, i, a] == 0:  # only with replace_illegal (first_illegal let it pass)
                    a = 1  # stop
                acts[i] = a
                n_live += 1
            else:
                acts[i] = 0
        reward, result = K.advance(units, acts, c.ticks_per_step, c.dt, c.width, c.height, s.last_actions[e])
        if result == K.WON:
            reward += c.reward_win
        reward = _team_reward(reward * c.reward_scale, n_live, c.compensated_sum)
        s.steps[e] += 1
        s.returns[e] += reward
        ended = result != K.RUNNING
        truncated = not ended and s.steps[e] >= c.episode_limit
        out.rewards[e] = reward
        out.dones[e] = ended or truncated
        out.truncated[e] = truncated
        out.won[e] = result == K.WON
        _observe(s, c, e, out, ended)
        if ended or truncated:
            out.episode_return[e] = s.returns[e]
            out.episode_length[e] = s.steps[e]
            _copy_row(out, terminal, e)
            reset_env(s, c, stats, e, out)
            n_done += 1
    return n_done
