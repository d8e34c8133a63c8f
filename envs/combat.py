"""A lightweight SMAC-like combat env: a PettingZoo ParallelEnv, simulated by numba kernels.

    env = combat_env("3s5z")                                   # one of MAPS
    env = combat_env(allies={"stalker": 2, "zealot": 1},       # or any unit counts
                     enemies={"zealot": 4}, episode_limit=100)
    envs.register("2s1z_vs_4z", lambda **kw: combat_env(allies=..., enemies=..., episode_limit=100, **kw))
    obs, infos = env.reset(seed=0)
    mask = infos["agent_0"]["action_mask"]                    # int8, 1 = legal
    env.unit_types                                             # ["stalker", "stalker", "zealot"]
    env = combat_env("3m", max_allies=8, max_enemies=8)        # 8m's sizes: padded with absent units

It keeps what makes SMAC a test of heterogeneous roles: unit types (stalker, zealot, colossus,
marine, marauder, medivac) with their hp, shields, armour, damage, bonus damage, cooldowns and
speeds; shields that absorb first and regenerate; zealot double hits; colossus line splash;
medivac healing with energy; ranged vs melee; focus fire. The agent interface is SMAC's: actions
0 no-op (dead agents only), 1 stop, 2-5 move N/S/E/W, 6+k attack enemy k (a medivac's 6+k heals
ally k); SMAC's observation and state layouts and sizes; SMAC's shaped reward scaled so the best
episode return is 20; the per-map episode limit, reported as truncation.

Simplifications (SC2 is far richer): an open square arena without terrain; no projectiles (hits
land at the end of the tick they are fired in); collisions are a pairwise push-apart of ground
units; the colossus beam hits every ground enemy within 0.5 of a 3-unit segment through its
target, perpendicular to the shot; medivacs heal 9 hp/s for 1 energy per 3 hp and spawn with 50
of their 200 energy; zealots, colossi
and marauders cannot shoot air (the medivac). Each army starts as SMAClite lays out SMAC's
maps: a square block of touching units (`square_block`), 14 from the other army's centre
(SMAClite's group centres, beyond sight range), with the types listed first (stalkers, colossi,
medivacs) at the back; the block's y and each unit are jittered by the seed. SMAC's exact layouts
are not known here, and the layout moves the scripted teams' win rates
(benchmarks/combat_calibration.py) by tens of points; docs/envs/combat.md compares the layouts we tried.

The built-in enemy follows SC2's per-unit targeting, as SMAC's maps set it up:
- at reset every enemy gets one attack-move order toward the centre of the allies' start; nothing
  re-issues orders later;
- a unit acquires targets only within its scan range, max(5, weapon range + 0.5), edge to edge
  (a marine 5.5, a stalker 6.5, a colossus 7.5, a zealot 5), not within sight range (9);
- among those, an enemy that is attacking it (targeting it with the unit inside its weapon
  range) comes first (retaliation), then the closest;
- the target sticks until it dies or leaves the unit's weapon range; then the unit acquires
  again (which may pick the same unit, so it chases a target that is still the best choice);
- a unit with no target walks on toward the allies' start;
- enemy medivacs heal the most damaged team-mate in sight and otherwise follow their army.
No team-level coordination, lowest-hp choice or kiting.

Timing, chosen so that neither side is favoured by the simulation itself:
- within a tick (1/22.4 s) units decide and move one after another, and the team that goes first
  alternates from tick to tick; their shots all land at the end of the tick, so a unit killed in
  that tick still fires and the order of acting never gives a team the first volley;
- a unit that walks into weapon range fires in the same tick if its weapon is ready;
- allies get new orders only every 8 ticks (one agent step, as in SMAC) and keep carrying them out
  in between: an attack order walks into range and fires every time the weapon is ready, and a
  move heads 2 units away. An ally that was told to stop, whose target died or whose move ended
  is idle, and an idle SC2 unit is not on hold position: it acquires targets by the enemy's rules
  (within scan range, attackers first, then the closest, kept while in weapon range) and walks
  in to fire, and with nobody in scan range it stands still. The enemy re-decides every tick:
  that is SC2's built-in AI, which reacts every game loop.
- A learner's attack action needs the target within SMAC's shooting range (6, centre to centre,
  7 for the colossus). Scripted teams (`heuristic_policy`, `focus_fire_policy`) instead give
  SMAC's raw attack-unit order through the privileged `CombatEnv.attack_unit`, which any distance
  allows; learners never see it (masks, spaces and observations are unchanged).

PettingZoo conventions: an agent that dies is terminated on that step and leaves `env.agents`;
at the end of an episode (win, loss, draw or time limit) every agent in that step's infos gets
`battle_won` and `episode = {"r": return, "l": length}`. Illegal input raises ValueError;
`illegal_action="noop"` instead replaces unavailable actions (for learners that ignore masks).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from envs import _combat_kernels as K
from envs._checks import as_int, describe


@dataclass(frozen=True)
class UnitType:
    """StarCraft II stats (as SMAClite lists them). Ranges are edge to edge; `mask_range` is
    SMAC's shooting range for action masks (6 for all but the colossus)."""

    hp: float
    shield: float
    armour: float
    damage: float
    hits: int
    cooldown: float  # seconds
    speed: float  # distance per second
    range: float
    radius: float
    bonus: float = 0.0
    bonus_vs: int = K.BONUS_NONE
    armoured: bool = False
    light: bool = False
    air: bool = False
    hits_air: bool = True
    healer: bool = False
    splash: bool = False
    mask_range: float = 6.0


UNIT_TYPES: dict[str, UnitType] = {
    "stalker": UnitType(80, 80, 1, 13, 1, 1.34, 4.13, 6.0, 0.625, bonus=5, bonus_vs=K.BONUS_ARMOURED, armoured=True),
    "zealot": UnitType(100, 50, 1, 8, 2, 0.86, 3.15, 0.1, 0.5, light=True, hits_air=False),
    "colossus": UnitType(
        200, 150, 1, 10, 2, 1.07, 3.15, 7.0, 1.0, bonus=5, bonus_vs=K.BONUS_LIGHT, armoured=True,
        hits_air=False, splash=True, mask_range=7.0,
    ),
    "marine": UnitType(45, 0, 0, 6, 1, 0.61, 3.15, 5.0, 0.375, light=True),
    "marauder": UnitType(
        125, 0, 1, 10, 1, 1.07, 3.15, 6.0, 0.5625, bonus=10, bonus_vs=K.BONUS_ARMOURED, armoured=True,
        hits_air=False,
    ),
    "medivac": UnitType(150, 0, 1, 0, 0, 1.0, 3.5, 4.0, 0.75, armoured=True, air=True, hits_air=False, healer=True),
}


@dataclass(frozen=True)
class CombatMap:
    """Unit counts per team (in agent order) and the episode limit in agent steps."""

    allies: tuple[tuple[str, int], ...]
    enemies: tuple[tuple[str, int], ...]
    episode_limit: int


MAPS: dict[str, CombatMap] = {
    "3m": CombatMap((("marine", 3),), (("marine", 3),), 60),
    "8m": CombatMap((("marine", 8),), (("marine", 8),), 120),
    "2s3z": CombatMap((("stalker", 2), ("zealot", 3)), (("stalker", 2), ("zealot", 3)), 120),
    "3s5z": CombatMap((("stalker", 3), ("zealot", 5)), (("stalker", 3), ("zealot", 5)), 150),
    "1c3s5z": CombatMap(
        (("colossus", 1), ("stalker", 3), ("zealot", 5)), (("colossus", 1), ("stalker", 3), ("zealot", 5)), 180
    ),
    "3s5z_vs_3s6z": CombatMap((("stalker", 3), ("zealot", 5)), (("stalker", 3), ("zealot", 6)), 170),
    "MMM": CombatMap(
        (("medivac", 1), ("marauder", 2), ("marine", 7)), (("medivac", 1), ("marauder", 2), ("marine", 7)), 150
    ),
    "MMM2": CombatMap(
        (("medivac", 1), ("marauder", 2), ("marine", 7)), (("medivac", 1), ("marauder", 3), ("marine", 8)), 180
    ),
}

ARENA_SIZE = 32.0
START_GAP = 14.0  # distance between the two armies' centres at the start (beyond sight range)
UNIT_JITTER = 0.1  # start positions: uniform per-unit jitter in [-0.1, 0.1] on x and y ...
ARMY_JITTER = 1.0  # ... plus a jitter of the whole army's y in [-1, 1]
GAME_SECONDS_PER_STEP = 8 / 22.4  # SMAC: 8 game loops per agent step, 22.4 loops per second
SCAN_RANGE_MIN = 5.0  # SC2's target acquisition range: max(5, weapon range + 0.5), edge to edge
SCAN_RANGE_EXTRA = 0.5
REWARD_DEATH = 10.0
REWARD_WIN = 200.0
MAX_EPISODE_RETURN = 20.0
_STOP = 1  # the stop action (always legal for a live agent)
# Python's and numpy's integer types (not bool): actions that need no closer look
_INT_TYPES = frozenset({int, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64})


def _expand(counts: tuple[tuple[str, int], ...] | dict[str, int], side: str) -> list[str]:
    items = counts.items() if isinstance(counts, dict) else counts
    names: list[str] = []
    for name, count in items:
        if name not in UNIT_TYPES:
            raise ValueError(f"unknown unit type {name!r} for the {side}; known: {', '.join(UNIT_TYPES)}")
        names += [name] * int(count)
    if not names:
        raise ValueError(f"the {side} need at least one unit")
    return names


def _resolve_map(
    map_name: str | None, allies: dict | None, enemies: dict | None, episode_limit: int | None
) -> tuple[str, list[str], list[str], int]:
    """(name, ally types, enemy types, episode limit) of a named map or of custom unit counts."""
    if map_name is not None:
        if map_name not in MAPS:
            raise ValueError(f"unknown combat map {map_name!r}; known: {', '.join(MAPS)}")
        if allies is not None or enemies is not None:
            raise ValueError("give either map_name or allies/enemies, not both")
        spec = MAPS[map_name]
        limit = spec.episode_limit if episode_limit is None else episode_limit
        return map_name, _expand(spec.allies, "allies"), _expand(spec.enemies, "enemies"), int(limit)
    if allies is None or enemies is None or episode_limit is None:
        raise ValueError("a custom map needs allies, enemies and episode_limit")
    return "custom", _expand(allies, "allies"), _expand(enemies, "enemies"), int(episode_limit)


def _cap(cap: int | None, count: int, name: str, side: str) -> int:
    """A padded team size: `cap` (at least the map's `count`), or `count` for None."""
    if cap is None:
        return count
    if isinstance(cap, bool) or not isinstance(cap, (int, np.integer)) or cap < count:
        raise ValueError(f"{name} must be an int >= the map's {count} {side}, got {cap!r}")
    return int(cap)


def square_block(radius: np.ndarray, x: float, y: float, facing: float) -> np.ndarray:
    """An army's start positions `(n, 2)` around (x, y), facing +x (facing=1) or -x (-1), as
    SMAClite lays out SMAC's maps: a square block of touching units, ceil(sqrt(n)) per column
    (spaced by the largest unit). Units fill it in the map's order from the back, so the types
    listed first (stalkers, colossi, medivacs) stand behind the others; each column is centred."""
    n = len(radius)
    side = math.ceil(math.sqrt(n))
    n_cols = math.ceil(n / side)
    size = 2.0 * float(radius.max())
    xy = np.empty((n, 2))
    for i in range(n):
        k = n - 1 - i  # place in the block counted from the front
        col, row = divmod(k, side)
        in_col = min(side, n - col * side)
        xy[i] = (x + facing * (0.5 * (n_cols - 1) - col) * size, y + (row - 0.5 * (in_col - 1)) * size)
    return xy


class CombatEnv(ParallelEnv):
    """SMAC-like battle of the allies (the agents) against the built-in AI's enemies, on a map
    of MAPS or (map_name=None) on unit counts such as
    `allies={"stalker": 2, "zealot": 3}, enemies={"zealot": 5}, episode_limit=120`.
    `ticks_per_step` game ticks simulate one agent step (8 / 22.4 s of game time).

    `illegal_action` says what `step` does with an action the masks rule out: "raise" (the
    default) raises ValueError; "noop" replaces an unavailable action of a live agent (a
    masked-out move or attack, or no-op) by stop (1) and any other action of a dead agent by
    no-op (0), and steps on. "noop" is meant for learners that ignore the masks, such as plain SB3 PPO
    through SuperSuit (with `black_death_v3`, which keeps the agent set fixed); the policy then
    learns that such actions do nothing. Input that is wrong rather than merely masked out
    still raises in both modes: unknown agents, actions that are not Python or numpy ints (a
    float or a bool is not one) or are out of range, and a missing action for a live agent.
    A rejected step changes nothing.

    `max_allies` / `max_enemies` (None: the map's own counts, SMAC's layout) pad the layout to that
    many allies / enemies, so that maps of one family share their sizes (3m and 8m, or 2s3z and
    3s5z, padded to 8 and 8): each team's block of the observation and of the state gets absent
    units after the real ones, all zeros as SMAC writes an unseen unit, the state's last actions
    get zero rows for the absent allies, and the action space gets the attack actions of the
    absent enemies, always masked off. Agents are still the map's real allies. The unit-type
    one-hot keeps the map's own types (`type_names`, in the order of its bits): two maps' features
    mean the same only where their type sets are the same (the training scripts record the types
    and refuse a checkpoint of other ones)."""

    metadata = {"name": "combat_v0", "render_modes": ["rgb_array"], "render_fps": 8}
    state_after_episode_end = True  # state() reads the units, which stay as the last step left them (ArrayEnv)

    def __init__(
        self,
        map_name: str | None = None,
        *,
        allies: dict[str, int] | None = None,
        enemies: dict[str, int] | None = None,
        episode_limit: int | None = None,
        render_mode: str | None = None,
        ticks_per_step: int = 8,
        illegal_action: Literal["raise", "noop"] = "raise",
        max_allies: int | None = None,
        max_enemies: int | None = None,
    ) -> None:
        map_name, allies, enemies, episode_limit = _resolve_map(map_name, allies, enemies, episode_limit)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if episode_limit < 1 or ticks_per_step < 1:
            raise ValueError(f"episode_limit and ticks_per_step must be >= 1, got {episode_limit}, {ticks_per_step}")
        if illegal_action not in ("raise", "noop"):
            raise ValueError(f"illegal_action must be 'raise' or 'noop', got {illegal_action!r}")
        self.illegal_action = illegal_action
        self._replace_illegal = illegal_action == "noop"
        self.map_name = map_name
        self.render_mode = render_mode
        self.episode_limit = int(episode_limit)
        self.ticks_per_step = int(ticks_per_step)
        self.unit_types = list(allies)  # ally (agent) unit type names, in agent order
        self.enemy_unit_types = list(enemies)
        self.n_allies, self.n_enemies = len(allies), len(enemies)
        self.max_allies = _cap(max_allies, self.n_allies, "max_allies", "allies")
        self.max_enemies = _cap(max_enemies, self.n_enemies, "max_enemies", "enemies")
        self.n_actions = K.N_ACTIONS_NO_ATTACK + self.max_enemies
        if any(UNIT_TYPES[t].healer for t in allies) and self.n_allies > self.n_enemies:
            raise ValueError("a medivac heals ally k with action 6+k, so there may be no more allies than enemies")
        self.possible_agents = [f"agent_{i}" for i in range(self.n_allies)]
        self.agents: list[str] = []
        self._rows: list[int] = []  # unit rows of self.agents
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}

        # SMAC's feature sizes: one-hot unit types only when the map has more than one type,
        # a shield feature only for a team with shields (Protoss).
        map_types = sorted(set(allies) | set(enemies))  # SMAC numbers types alphabetically
        self.type_names = map_types  # what the type one-hot's bits stand for (none with one type)
        self.type_bits = len(map_types) if len(map_types) > 1 else 0
        self.ally_shield_bits = int(any(UNIT_TYPES[t].shield > 0 for t in allies))
        self.enemy_shield_bits = int(any(UNIT_TYPES[t].shield > 0 for t in enemies))
        enemy_feats = 5 + self.enemy_shield_bits + self.type_bits
        ally_feats = 5 + self.ally_shield_bits + self.type_bits
        own_feats = 1 + self.ally_shield_bits + self.type_bits
        self.obs_size = 4 + self.max_enemies * enemy_feats + (self.max_allies - 1) * ally_feats + own_feats
        self.state_size = (
            self.max_allies * (4 + self.ally_shield_bits + self.type_bits)
            + self.max_enemies * (3 + self.enemy_shield_bits + self.type_bits)
            + self.max_allies * self.n_actions
        )
        self.state_space = spaces.Box(-1.0, 1.0, (self.state_size,), np.float32)
        self._obs_space = spaces.Box(-1.0, 1.0, (self.obs_size,), np.float32)
        self._action_space = spaces.Discrete(self.n_actions)

        self._stats = self._stat_table(allies + enemies, map_types)
        self._set_start_state()
        self._units = np.zeros((self.n_allies + self.n_enemies, K.N_COLUMNS))
        self._last_actions = np.zeros((self.n_allies, self.n_actions), np.float32)
        self._masks = np.zeros((self.n_allies, self.n_actions), np.int8)
        self._raw_orders: dict[int, int] = {}  # agent index -> attack (heal) action, see attack_unit
        enemy_value = sum(UNIT_TYPES[t].hp + UNIT_TYPES[t].shield + REWARD_DEATH for t in enemies)
        self._reward_scale = MAX_EPISODE_RETURN / (enemy_value + REWARD_WIN)
        self._dt = GAME_SECONDS_PER_STEP / self.ticks_per_step
        self._rng = np.random.default_rng()
        self._steps = 0
        self._return = 0.0
        self._result = K.RUNNING  # outcome of the last step, for the picture's caption
        self._view: tuple | None = None  # the picture's view of this episode (fit_view)

    # --- spaces -----------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        """The same Box object for every agent (PettingZoo checks identity)."""
        self._check_agent(agent)
        return self._obs_space

    def action_space(self, agent: str) -> spaces.Discrete:
        """The same Discrete(n_actions) object for every agent."""
        self._check_agent(agent)
        return self._action_space

    def _check_agent(self, agent: str) -> None:
        if agent not in self._index:
            first, last = self.possible_agents[0], self.possible_agents[-1]
            raise ValueError(f"unknown agent {agent!r}; agents are {first}..{last}")

    # --- episode ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Place both armies (start positions jittered by the seed) and return (obs, infos)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        units = self._units
        units[:] = self._stats
        for army in (units[: self.n_allies], units[self.n_allies :]):
            army[:, K.Y] += self._rng.uniform(-ARMY_JITTER, ARMY_JITTER)
            army[:, K.X:K.Y + 1] += self._rng.uniform(-UNIT_JITTER, UNIT_JITTER, (len(army), 2))
        enemies = units[self.n_allies:]
        enemies[:, K.GOAL_X] = units[: self.n_allies, K.X].mean()
        enemies[:, K.GOAL_Y] = units[: self.n_allies, K.Y].mean()
        self._last_actions[:] = 0.0
        self._raw_orders.clear()
        self._steps = 0
        self._return = 0.0
        self._result = K.RUNNING
        self._view = None
        self._set_live(list(range(self.n_allies)))
        obs, masks = self._observe()
        infos = {agent: {"action_mask": masks[i]} for i, agent in enumerate(self.agents)}
        return {agent: obs[i] for i, agent in enumerate(self.agents)}, infos

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Apply one action per live agent, run the game for `ticks_per_step` ticks."""
        if not self.agents:
            raise ValueError("step() called with no live agents: the episode is over, call reset()")
        acts = self._parse_actions(actions)
        self._raw_orders.clear()
        reward, result = K.advance(
            self._units, acts, self.ticks_per_step, self._dt, ARENA_SIZE, ARENA_SIZE, self._last_actions
        )
        if result == K.WON:
            reward += REWARD_WIN
        reward *= self._reward_scale
        self._steps += 1
        self._return += reward
        self._result = result
        obs, masks = self._observe()

        # The returned dicts cover the agents alive before this step (PettingZoo convention).
        # Plain lists and comprehensions: iterating numpy arrays here costs more than the kernels.
        agents, rows = self.agents, self._rows
        alive_rows = self._units[: self.n_allies, K.ALIVE].tolist()
        alive = [alive_rows[row] > 0.0 for row in rows]
        ended = result != K.RUNNING
        truncated = not ended and self._steps >= self.episode_limit
        rewards = dict.fromkeys(agents, reward)
        if ended:
            terminations = dict.fromkeys(agents, True)
        else:
            terminations = {agent: not live for agent, live in zip(agents, alive, strict=True)}
        if truncated:  # agents that died on the last step were terminated, not truncated
            truncations = dict(zip(agents, alive, strict=True))
        else:
            truncations = dict.fromkeys(agents, False)
        infos = {agent: {"action_mask": masks[row]} for agent, row in zip(agents, rows, strict=True)}
        observations = {agent: obs[row] for agent, row in zip(agents, rows, strict=True)}
        if ended or truncated:
            episode = {"r": self._return, "l": self._steps}
            for info in infos.values():
                info["battle_won"] = result == K.WON
                info["episode"] = episode
            self._set_live([])
        elif not all(alive):
            self._set_live([row for row, live in zip(rows, alive, strict=True) if live])
        return observations, rewards, terminations, truncations, infos

    def _set_live(self, rows: list[int]) -> None:
        self._rows = rows
        self.agents = [self.possible_agents[row] for row in rows]

    def state(self) -> np.ndarray:
        """SMAC's global state, float32 of shape (state_size,)."""
        state = np.empty(self.state_size, np.float32)
        K.fill_state(
            self._units, self.n_allies, self.ally_shield_bits, self.enemy_shield_bits, self.type_bits,
            self.max_allies - self.n_allies, self.max_enemies - self.n_enemies,
            ARENA_SIZE, ARENA_SIZE, self._last_actions, state,
        )
        return state

    def action_masks(self) -> np.ndarray:
        """Legal actions of all agents, dead ones included (only no-op), int8 (n_allies, n_actions)."""
        return self._masks.copy()

    def attack_unit(self, agent: str, target: int) -> int:
        """Privileged, for scripted teams only: SC2's raw "attack unit" order, which SMAC's
        heuristic gives. Returns the action 6 + target and makes it legal for `agent` in the next
        `step()` even if the target is out of range: the unit then walks toward the target and
        fires the moment it is in weapon range, within that step's game ticks (a medivac's
        target is ally `target`, which it flies to and heals). Our action set, like SMAC's for
        learners, only attacks targets already in range, so a team limited to it gives away the
        first volley to an enemy that walks in and shoots.

        Learners never see this: the action masks in infos, `action_masks()`, the spaces and the
        observations are unchanged, and `ArrayEnv` and the training scripts never call it. The
        permission lasts for the next `step()` only, and `reset()` drops it. The order is recorded
        as action 6 + target in the state's last actions, as SMAC records its heuristic's."""
        i = self._index.get(agent, -1)
        if agent not in self.agents:
            raise ValueError(f"attack_unit: {agent!r} is not a live agent")
        units, n = self._units, self.n_allies
        if units[i, K.HEALER] > 0:
            ok = 0 <= target < n and target != i and units[target, K.ALIVE] > 0 and units[target, K.HEALER] == 0
            what = "a live ally it can heal"
        else:
            ok = 0 <= target < self.n_enemies and units[n + target, K.ALIVE] > 0 and (
                units[n + target, K.AIR] == 0 or units[i, K.HITS_AIR] > 0
            )
            what = "a live enemy it can hit"
        if not ok:
            raise ValueError(f"attack_unit: target {target!r} of {agent!r} is not {what}")
        action = K.N_ACTIONS_NO_ATTACK + int(target)
        self._raw_orders[i] = action
        return action

    def close(self) -> None:
        pass

    # --- helpers ----------------------------------------------------------------------------------
    def _observe(self) -> tuple[np.ndarray, np.ndarray]:
        """Fresh obs and mask arrays (callers may keep them), masks also kept for validation."""
        masks = np.empty((self.n_allies, self.n_actions), np.int8)
        obs = np.empty((self.n_allies, self.obs_size), np.float32)
        K.observe(
            self._units, self.n_allies, self.ally_shield_bits, self.enemy_shield_bits, self.type_bits,
            self.max_allies - self.n_allies, self.max_enemies - self.n_enemies,
            ARENA_SIZE, ARENA_SIZE, masks, obs,
        )
        self._masks = masks
        return obs, masks

    def _parse_actions(self, actions: dict[str, int]) -> np.ndarray:
        """Actions of all agents as an int64 array (dead agents: no-op); raise on illegal input
        (with illegal_action="noop": replace masked-out actions, raise on the rest). Nothing is
        changed before the input is known to be good, so a rejected step leaves the env as it was."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict of agent -> int, got {describe(actions)}")
        if actions.keys() - self.agents:
            for agent, action in actions.items():
                if agent not in self._index:
                    raise ValueError(f"action {describe(action)} for unknown agent {describe(agent)}")
        values = [actions.get(agent, 0) for agent in self.possible_agents]
        n_actions = self.n_actions
        if not all(type(a) in _INT_TYPES and 0 <= a < n_actions for a in values):  # rarely: check one by one
            values = [self._int_action(agent, a) for agent, a in zip(self.possible_agents, values, strict=True)]
        acts = np.array(values, dtype=np.int64)
        masks = self._masks
        if self._raw_orders:  # scripted teams only (attack_unit): those orders ignore the range
            masks = masks.copy()
            for i, action in self._raw_orders.items():
                masks[i, action] = 1
        bad = K.first_illegal(acts, masks)
        if bad >= 0 and self._replace_illegal:  # off the hot path: only when some action is illegal
            bad = self._replace_masked(acts, actions, masks)
        if bad >= 0:
            agent, action = self.possible_agents[bad], acts[bad]
            if agent in self.agents and agent not in actions:
                reason = "no action given for a live agent"
            elif masks[bad, 0]:
                reason = "the agent is dead, only no-op (0) is legal"
            elif action == 0:
                reason = "no-op is only legal for dead agents"
            else:
                reason = f"unavailable (legal: {np.flatnonzero(masks[bad]).tolist()})"
            raise ValueError(f"action {action} for agent {agent!r}: {reason}")
        return acts

    def _int_action(self, agent: str, action: Any) -> int:
        """One agent's action as an int in range, else ValueError (in both illegal_action modes)."""
        value = as_int(action)
        if value is None:
            raise ValueError(f"action {describe(action)} for agent {agent!r}: not an integer")
        if not 0 <= value < self.n_actions:
            raise ValueError(f"action {value} for agent {agent!r}: out of range 0..{self.n_actions - 1}")
        return value

    def _replace_masked(self, acts: np.ndarray, actions: dict[str, int], masks: np.ndarray) -> int:
        """illegal_action="noop": in place, a masked-out action becomes stop (live agent) or no-op
        (dead agent). Returns the first live agent without an action (acts is then half done), -1
        if none."""
        for i, agent in enumerate(self.possible_agents):
            if masks[i, acts[i]] == 0:
                if masks[i, 0] == 0 and agent not in actions:
                    return i
                acts[i] = 0 if masks[i, 0] else _STOP
        return -1

    def _set_start_state(self) -> None:
        """A battle's start lives in the stat table, so that a reset is a copy of it plus the jitter
        (the vectorised env resets from the same table): the positions before jitter, full hp,
        shields, a medivac's energy at spawn, no target, and the enemies' attack-move order."""
        n, stats = self.n_allies, self._stats
        ally_x = 0.5 * (ARENA_SIZE - START_GAP)
        stats[:n, K.X:K.Y + 1] = square_block(stats[:n, K.RADIUS], ally_x, 0.5 * ARENA_SIZE, 1.0)
        stats[n:, K.X:K.Y + 1] = square_block(stats[n:, K.RADIUS], ally_x + START_GAP, 0.5 * ARENA_SIZE, -1.0)
        stats[:, K.HP] = stats[:, K.HP_MAX]
        stats[:, K.SHIELD] = stats[:, K.SHIELD_MAX]
        stats[:, K.ENERGY] = np.where(stats[:, K.HEALER] > 0, K.ENERGY_START, 0.0)
        stats[:, K.ALIVE] = 1.0
        stats[:, K.TARGET] = -1.0
        stats[:, K.SHOT_AT] = -1.0
        stats[:n, K.ORDER] = K.STOP
        stats[n:, K.ORDER] = K.ATTACK_MOVE

    def _stat_table(self, names: list[str], map_types: list[str]) -> np.ndarray:
        table = np.zeros((len(names), K.N_COLUMNS))
        for u, name in enumerate(names):
            t = UNIT_TYPES[name]
            row = table[u]
            row[K.HP_MAX], row[K.SHIELD_MAX], row[K.ARMOUR] = t.hp, t.shield, t.armour
            row[K.DAMAGE], row[K.HITS], row[K.COOLDOWN] = t.damage, t.hits, t.cooldown
            row[K.BONUS], row[K.BONUS_VS] = t.bonus, t.bonus_vs
            row[K.SPEED], row[K.RANGE], row[K.MASK_RANGE], row[K.RADIUS] = t.speed, t.range, t.mask_range, t.radius
            row[K.SCAN_RANGE] = max(SCAN_RANGE_MIN, t.range + SCAN_RANGE_EXTRA)
            row[K.AIR], row[K.HEALER], row[K.HITS_AIR], row[K.SPLASH] = t.air, t.healer, t.hits_air, t.splash
            row[K.ARMOURED], row[K.LIGHT] = t.armoured, t.light
            row[K.TEAM] = u >= self.n_allies
            row[K.TYPE_BIT] = map_types.index(name) if self.type_bits else -1
        return table

    # --- rendering --------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        """An RGB frame (uint8, H x W x 3) of the fight, zoomed to the units (see `render_frame`).

        The view is fitted to the units at the first frame of an episode and only ever grows, so
        the camera holds still; every frame of an episode has the same size."""
        if self.render_mode is None:
            return None
        self._view = fit_view(self._units, self._view)
        outcome = {K.WON: "won", K.LOST: "lost", K.DRAW: "draw"}.get(self._result, "")
        if not outcome and self._steps >= self.episode_limit:
            outcome = "time limit"
        caption = f"{self.map_name}   step {self._steps}/{self.episode_limit}   return {self._return:.2f}"
        return render_frame(
            self._units, self.unit_types + self.enemy_unit_types, self.n_allies, self._view, caption, outcome
        )

    def __setstate__(self, state: dict) -> None:
        """Envs pickled before the SHOT_AT column (an older `--resume`) get it, so the kernels,
        which do not check bounds, never index past a row."""
        self.__dict__.update(state)
        self.__dict__.setdefault("_result", K.RUNNING)
        self.__dict__.setdefault("_view", None)
        self.__dict__.setdefault("max_allies", self.n_allies)  # pickled before the padded layout
        self.__dict__.setdefault("max_enemies", self.n_enemies)
        self.__dict__.setdefault("type_names", sorted(set(self.unit_types) | set(self.enemy_unit_types)))
        for name in ("_units", "_stats"):
            table = getattr(self, name)
            if table.shape[1] < K.N_COLUMNS:
                pad = np.full((table.shape[0], K.N_COLUMNS - table.shape[1]), -1.0)
                setattr(self, name, np.concatenate([table, pad], axis=1))
        if not self._stats[:, K.ALIVE].any():  # pickled before the start state joined the table
            self._set_start_state()


# --- drawing (Pillow, which imageio depends on) --------------------------------------------------
_TEAM_COLOURS = ((40, 110, 230), (220, 60, 50))
_SHOT_COLOURS = ((30, 80, 200), (200, 40, 30))
_HEAL_COLOUR = (20, 170, 60)
_TYPE_LETTERS = {"stalker": "S", "zealot": "Z", "colossus": "C", "marine": "M", "marauder": "R", "medivac": "V"}
VIEW_MARGIN = 2.5  # arena units around the units' bounding box
VIEW_MIN_WIDTH = 12.0
FRAME_WIDTH = 640  # pixels; the height follows the view's aspect, 0.5 to 1 of the width
CAPTION_HEIGHT = 26


def fit_view(units: np.ndarray, view: tuple | None = None, margin: float = VIEW_MARGIN) -> tuple:
    """`(x0, y0, width, height)` in arena units: the live units' bounding box plus `margin`,
    widened to an aspect between 1:2 and 1:1. A given `view` is only grown (keeping its aspect)
    to take in units that left it, so the picture does not jump as units move and die."""
    live = units[units[:, K.ALIVE] > 0][:, [K.X, K.Y]]
    if live.size == 0:
        return view if view is not None else (0.0, 0.0, ARENA_SIZE, ARENA_SIZE)
    lo, hi = live.min(0) - margin, live.max(0) + margin
    if view is not None:
        lo = np.minimum(lo, [view[0], view[1]])
        hi = np.maximum(hi, [view[0] + view[2], view[1] + view[3]])
    size = hi - lo
    aspect = view[3] / view[2] if view is not None else float(np.clip(size[1] / max(size[0], 1e-9), 0.5, 1.0))
    width = max(size[0], size[1] / aspect, VIEW_MIN_WIDTH)
    height = width * aspect
    centre = 0.5 * (lo + hi)
    return float(centre[0] - 0.5 * width), float(centre[1] - 0.5 * height), float(width), float(height)


@functools.lru_cache(maxsize=8)
def _font(size: int) -> Any:
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def render_frame(
    units: np.ndarray,
    type_names: list[str],
    n_allies: int,
    view: tuple | None = None,
    caption: str = "",
    outcome: str = "",
    width: int = FRAME_WIDTH,
) -> np.ndarray:
    """Draw the unit table (see `_combat_kernels`) within `view` (`fit_view`; None: the whole arena)
    as an RGB frame, y axis pointing up, with `caption` and `outcome` in a strip at the top.

    Allies blue, enemies red, each with its type's letter (S stalker, Z zealot, C colossus, M marine,
    R marauder, V medivac); above each unit its shield (cyan) and hp (green) bars; a line from
    each unit to the unit it fired at in the last step (a green line ending in "+" for a heal);
    grey crosses where units died."""
    from PIL import Image, ImageDraw

    x0, y0, view_w, view_h = view if view is not None else (0.0, 0.0, ARENA_SIZE, ARENA_SIZE)
    scale = width / view_w
    height = int(round(view_h * scale))
    image = Image.new("RGB", (width, height + CAPTION_HEIGHT), (242, 242, 236))
    draw = ImageDraw.Draw(image)

    def pixel(u: int) -> tuple[float, float]:
        return (units[u, K.X] - x0) * scale, CAPTION_HEIGHT + (y0 + view_h - units[u, K.Y]) * scale

    grid = 2.0  # faint lines every 2 arena units, so movement shows against a still camera
    for gx in np.arange(np.ceil(x0 / grid) * grid, x0 + view_w, grid):
        draw.line([((gx - x0) * scale, CAPTION_HEIGHT), ((gx - x0) * scale, height + CAPTION_HEIGHT)], (225, 225, 218))
    for gy in np.arange(np.ceil(y0 / grid) * grid, y0 + view_h, grid):
        py = CAPTION_HEIGHT + (y0 + view_h - gy) * scale
        draw.line([(0, py), (width, py)], (225, 225, 218))

    radius = [max(units[u, K.RADIUS] * scale, 10.0) for u in range(units.shape[0])]
    for u in np.flatnonzero(units[:, K.ALIVE] == 0):
        cx, cy, r = *pixel(u), 0.5 * radius[u]
        draw.line([(cx - r, cy - r), (cx + r, cy + r)], (150, 150, 150), 3)
        draw.line([(cx - r, cy + r), (cx + r, cy - r)], (150, 150, 150), 3)
    for u in np.flatnonzero(units[:, K.SHOT_AT] >= 0):
        t = int(units[u, K.SHOT_AT])
        (ax, ay), (tx, ty) = pixel(u), pixel(t)
        if units[u, K.HEALER] > 0:
            draw.line([(ax, ay), (tx, ty)], _HEAL_COLOUR, 3)
            px, py, arm = tx + radius[t] + 6, ty - radius[t] - 6, 6
            draw.line([(px - arm, py), (px + arm, py)], _HEAL_COLOUR, 4)
            draw.line([(px, py - arm), (px, py + arm)], _HEAL_COLOUR, 4)
        else:
            draw.line([(ax, ay), (tx, ty)], _SHOT_COLOURS[int(u >= n_allies)], 3)
            dx, dy = ax - tx, ay - ty
            edge = radius[t] / max(np.hypot(dx, dy), 1e-9)  # the hit, on the target's rim
            hx, hy = tx + dx * edge, ty + dy * edge
            draw.ellipse([hx - 4, hy - 4, hx + 4, hy + 4], fill=(255, 200, 0))
    for u in np.flatnonzero(units[:, K.ALIVE] > 0):
        (cx, cy), r = pixel(u), radius[u]
        draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=_TEAM_COLOURS[int(u >= n_allies)], outline=(20, 20, 20))
        letter = _TYPE_LETTERS[type_names[u]]
        draw.text((cx, cy), letter, fill=(255, 255, 255), font=_font(int(1.1 * r) + 2), anchor="mm")
        bar_w = max(2 * r, 28.0)
        bx, by = cx - 0.5 * bar_w, cy - r - 9
        bars = [(units[u, K.HP] / units[u, K.HP_MAX], (40, 180, 40))]
        if units[u, K.SHIELD_MAX] > 0:
            bars.append((units[u, K.SHIELD] / units[u, K.SHIELD_MAX], (30, 190, 230)))
        for frac, colour in bars:
            draw.rectangle([bx, by, bx + bar_w, by + 5], fill=(70, 70, 70), outline=(20, 20, 20))
            if frac > 0:
                draw.rectangle([bx + 1, by + 1, bx + 1 + (bar_w - 2) * frac, by + 4], fill=colour)
            by -= 7

    draw.rectangle([0, 0, width, CAPTION_HEIGHT - 1], fill=(35, 35, 40))
    draw.text((8, CAPTION_HEIGHT // 2), caption, fill=(255, 255, 255), font=_font(15), anchor="lm")
    colour = {"won": (90, 220, 90), "lost": (250, 90, 80)}.get(outcome, (220, 220, 220))
    draw.text((width - 8, CAPTION_HEIGHT // 2), outcome, fill=colour, font=_font(15), anchor="rm")
    return np.asarray(image)


def write_gif(
    env: CombatEnv,
    policy: Callable[[dict, dict], dict],
    path: str,
    seed: int | None = None,
    fps: int = 8,
) -> int:
    """Play one episode with `policy(obs, infos) -> actions` and write it as a GIF; returns the
    number of frames. `env` needs render_mode="rgb_array"."""
    import imageio.v2 as imageio

    if env.render_mode != "rgb_array":
        raise ValueError(f"write_gif needs an env made with render_mode='rgb_array', got {env.render_mode!r}")
    obs, infos = env.reset(seed=seed)
    frames = [env.render()]
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs, infos))
        frames.append(env.render())
    imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    return len(frames)


# --- scripted policies (baselines, tests, GIFs) -------------------------------------------------
def random_policy(rng: np.random.Generator) -> Callable[[dict, dict], dict]:
    """Uniformly random legal actions."""

    def act(obs: dict, infos: dict) -> dict:
        return {agent: int(rng.choice(np.flatnonzero(info["action_mask"]))) for agent, info in infos.items()
                if agent in obs and info["action_mask"][0] == 0}

    return act


def _can_hit(units: np.ndarray, i: int, v: int) -> bool:
    """Can unit i attack unit v (alive; air only for anti-air weapons: a marauder skips medivacs)?"""
    return units[v, K.ALIVE] > 0 and (units[v, K.AIR] == 0 or units[i, K.HITS_AIR] > 0)


def _nearest(units: np.ndarray, i: int, rows: np.ndarray) -> int:
    """The row of `rows` nearest to unit i, -1 if rows is empty."""
    if not len(rows):
        return -1
    gaps = units[rows][:, [K.X, K.Y]] - units[i, [K.X, K.Y]]
    return int(rows[np.argmin(np.einsum("ij,ij->i", gaps, gaps))])


def heuristic_policy(env: CombatEnv) -> Callable[[dict, dict], dict]:
    """SMAC's scripted team (`heuristic_ai=True` in oxwhirl/smac): each agent attacks the live
    enemy nearest to itself over the whole map and keeps it until it dies (a unit that cannot hit
    air, such as a marauder, skips the medivac); a medivac heals the nearest damaged ally until it
    is full or dead, and otherwise waits. Targets out of range are attacked with SMAC's raw
    attack-unit order (`CombatEnv.attack_unit`), so the unit walks in and fires at once. Reads the
    unit table (a privileged script, not a learner); targets are forgotten at each episode start."""
    targets: dict[str, int] = {}  # agent -> unit row of its target

    def act(obs: dict, infos: dict) -> dict:
        if env._steps == 0:
            targets.clear()
        units, n = env._units, env.n_allies
        actions = {}
        for agent in obs:
            if infos[agent]["action_mask"][0]:  # dead this step
                continue
            i = env._index[agent]
            t = targets.get(agent, -1)
            if units[i, K.HEALER] > 0:
                if t < 0 or units[t, K.ALIVE] == 0 or units[t, K.HP] >= units[t, K.HP_MAX]:
                    alive, healer = units[:n, K.ALIVE] > 0, units[:n, K.HEALER] > 0
                    hurt = alive & ~healer & (units[:n, K.HP] < units[:n, K.HP_MAX])
                    t = _nearest(units, i, np.flatnonzero(hurt))
                action = env.attack_unit(agent, t) if t >= 0 else _STOP
            else:
                if t < 0 or units[t, K.ALIVE] == 0:
                    t = _nearest(units, i, np.array([v for v in range(n, len(units)) if _can_hit(units, i, v)], int))
                action = env.attack_unit(agent, t - n) if t >= 0 else _STOP
            targets[agent] = t
            actions[agent] = action
        return actions

    return act


def focus_fire_policy(env: CombatEnv) -> Callable[[dict, dict], dict]:
    """Scripted team that focuses its fire: everyone attacks the same enemy, the live one nearest
    to the team's centre, kept until it dies (units that cannot hit it attack the enemy nearest to
    themselves); a medivac heals the most damaged ally. Uses the raw attack-unit order
    (`CombatEnv.attack_unit`) like `heuristic_policy`. Reads the unit table (a privileged script)."""
    focus = [-1]  # unit row of the focus target

    def act(obs: dict, infos: dict) -> dict:
        units, n = env._units, env.n_allies
        if env._steps == 0 or (focus[0] >= 0 and units[focus[0], K.ALIVE] == 0):
            focus[0] = -1
        allies = units[:n]
        centre = allies[allies[:, K.ALIVE] > 0][:, [K.X, K.Y]].mean(axis=0)
        enemies = n + np.flatnonzero(units[n:, K.ALIVE] > 0)
        if focus[0] < 0 and len(enemies):
            gaps = units[enemies][:, [K.X, K.Y]] - centre
            focus[0] = int(enemies[np.argmin(np.einsum("ij,ij->i", gaps, gaps))])
        actions = {}
        for agent in obs:
            if infos[agent]["action_mask"][0]:  # dead this step
                continue
            i = env._index[agent]
            if units[i, K.HEALER] > 0:
                alive, healer = allies[:, K.ALIVE] > 0, allies[:, K.HEALER] > 0
                hurt = np.flatnonzero(alive & ~healer & (allies[:, K.HP] < allies[:, K.HP_MAX]))
                t = int(hurt[np.argmin(allies[hurt, K.HP] / allies[hurt, K.HP_MAX])]) if len(hurt) else -1
                actions[agent] = env.attack_unit(agent, t) if t >= 0 else _STOP
                continue
            t = focus[0]
            if t < 0 or not _can_hit(units, i, t):
                t = _nearest(units, i, np.array([v for v in enemies if _can_hit(units, i, v)], int))
            actions[agent] = env.attack_unit(agent, t - n) if t >= 0 else _STOP
        return actions

    return act


def combat_env(map_name: str | None = None, **kwargs: Any) -> CombatEnv:
    """The PettingZoo factory: `combat_env("3s5z")`, or see CombatEnv for custom unit counts."""
    return CombatEnv(map_name, **kwargs)
