"""Numba kernels of the combat env (`envs.combat`).

The whole battle lives in one float64 table `units` with one row per unit (allies first, then
enemies) and one column per field. A plain loop over rows is both the clearest and, compiled by
numba, the fastest form for fights of 5-20 units; numpy over the unit axis would need many tiny
array operations per tick. `cache=True` stores the compiled code next to this file, so only the
first import on a machine pays the compile time.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# --- unit table columns -------------------------------------------------------------------------
# Constant stats, filled once from the unit-type table in combat.py.
(
    HP_MAX,
    SHIELD_MAX,
    ARMOUR,
    DAMAGE,  # damage per hit
    HITS,  # hits per attack (zealot and colossus hit twice)
    BONUS,  # extra damage per hit against BONUS_VS targets
    BONUS_VS,  # 0 nobody, 1 armoured, 2 light
    COOLDOWN,  # seconds between attacks
    SPEED,  # distance per second
    RANGE,  # weapon (or heal) range, edge to edge
    SCAN_RANGE,  # SC2's target acquisition range, edge to edge: max(5, RANGE + 0.5)
    MASK_RANGE,  # SMAC's "shooting range" used for action masks (centre to centre)
    RADIUS,
    AIR,
    HEALER,
    ARMOURED,
    LIGHT,
    HITS_AIR,
    SPLASH,
    TEAM,  # 0 allies, 1 enemies
    TYPE_BIT,  # index into the map's unit-type one-hot, -1 if the map has one type
    # Dynamic state, reset every episode.
    X,
    Y,
    HP,
    SHIELD,
    ENERGY,
    COOLDOWN_LEFT,
    SINCE_HIT,  # seconds since the unit last took damage (shields regenerate after a delay)
    ORDER,
    TARGET,  # unit row of the attack / heal target, -1 if none (and while moving)
    GOAL_X,
    GOAL_Y,
    ALIVE,
    SHOT_AT,  # for pictures: row of the unit that u fired at or healed in this agent step, -1 if none
    N_COLUMNS,
) = range(35)

# Orders. Agents give STOP, MOVE, ATTACK or HEAL every step; the built-in AI keeps ATTACK_MOVE.
STOP, MOVE, ATTACK, HEAL, ATTACK_MOVE = range(5)
BONUS_NONE, BONUS_ARMOURED, BONUS_LIGHT = range(3)
# Outcomes of a step.
RUNNING, WON, LOST, DRAW = range(4)

SIGHT_RANGE = 9.0
MOVE_AMOUNT = 2.0  # a move action heads for a point 2 distance units away (SMAC)
N_ACTIONS_NO_ATTACK = 6
SHIELD_REGEN_RATE = 2.0  # shield per second ...
SHIELD_REGEN_DELAY = 10.0  # ... after this many seconds without damage
HEAL_RATE = 9.0  # hp per second
HP_PER_ENERGY = 3.0
ENERGY_MAX = 200.0
ENERGY_START = 50.0  # a medivac spawns with 50 of its 200 energy (StarCraft II; SMAClite's unit file)
ENERGY_REGEN_RATE = 0.7875
MIN_HP_DAMAGE = 0.5  # SC2: armour never reduces a hit below 0.5
SPLASH_HALF_LENGTH = 1.5  # colossus beam: a segment through the target, perpendicular to the shot
SPLASH_WIDTH = 0.5
ARRIVED = 0.1  # a moving unit this close to its goal becomes idle

# Move actions 2-5: north, south, east, west.
MOVE_DX = np.array([0.0, 0.0, 1.0, -1.0])
MOVE_DY = np.array([1.0, -1.0, 0.0, 0.0])


@njit(cache=True)
def _norm(dx: float, dy: float) -> float:
    # sqrt is several times faster than np.hypot, and these values never overflow.
    return np.sqrt(dx * dx + dy * dy)


@njit(cache=True, inline="always")
def _distance(units: np.ndarray, a: int, b: int) -> float:
    return _norm(units[b, X] - units[a, X], units[b, Y] - units[a, Y])


@njit(cache=True, inline="always")
def _in_weapon_range(units: np.ndarray, a: int, b: int) -> bool:
    gap = _distance(units, a, b) - units[a, RADIUS] - units[b, RADIUS]
    return gap <= units[a, RANGE]


@njit(cache=True, inline="always")
def _can_target(units: np.ndarray, a: int, b: int) -> bool:
    """Can attacker a shoot unit b at all (alive, opposing team, air only for anti-air weapons)?"""
    return (
        units[b, ALIVE] > 0.0
        and units[b, TEAM] != units[a, TEAM]
        and (units[b, AIR] == 0.0 or units[a, HITS_AIR] > 0.0)
    )


@njit(cache=True, inline="always")
def _can_heal(units: np.ndarray, a: int, b: int) -> bool:
    """Medivacs heal live ground team-mates (not other medivacs, not themselves)."""
    return (
        b != a and units[b, ALIVE] > 0.0 and units[b, TEAM] == units[a, TEAM] and units[b, HEALER] == 0.0
    )


@njit(cache=True)
def _move_toward(units: np.ndarray, u: int, gx: float, gy: float, stop_at: float, dt: float) -> None:
    """Move unit u toward (gx, gy) at its speed, stopping `stop_at` short of it."""
    dx = gx - units[u, X]
    dy = gy - units[u, Y]
    dist = _norm(dx, dy)
    step = min(units[u, SPEED] * dt, dist - stop_at)
    if step > 1e-9:
        units[u, X] += dx / dist * step
        units[u, Y] += dy / dist * step


@njit(cache=True)
def _approach(units: np.ndarray, u: int, t: int, dt: float) -> None:
    """Walk toward unit t until it is just inside u's range."""
    stop_at = units[u, RANGE] + units[u, RADIUS] + units[t, RADIUS] - 1e-3
    _move_toward(units, u, units[t, X], units[t, Y], stop_at, dt)


@njit(cache=True)
def _damage(units: np.ndarray, attacker: int, victim: int) -> None:
    """One hit: shields absorb first, armour then reduces the hp part."""
    amount = units[attacker, DAMAGE]
    bonus_vs = units[attacker, BONUS_VS]
    if (bonus_vs == BONUS_ARMOURED and units[victim, ARMOURED] > 0.0) or (
        bonus_vs == BONUS_LIGHT and units[victim, LIGHT] > 0.0
    ):
        amount += units[attacker, BONUS]
    absorbed = min(units[victim, SHIELD], amount)
    units[victim, SHIELD] -= absorbed
    amount -= absorbed
    if amount > 0.0:
        units[victim, HP] -= max(amount - units[victim, ARMOUR], MIN_HP_DAMAGE)
    units[victim, SINCE_HIT] = 0.0
    if units[victim, HP] <= 0.0:
        units[victim, HP] = 0.0
        units[victim, SHIELD] = 0.0
        units[victim, ALIVE] = 0.0
        units[victim, ORDER] = STOP
        units[victim, TARGET] = -1.0


@njit(cache=True)
def _splash(units: np.ndarray, attacker: int, target: int) -> None:
    """Colossus line splash, simplified: one hit on every other ground enemy within SPLASH_WIDTH of
    a segment through the target, perpendicular to the shot (the real beam sweeps such a line)."""
    dx = units[target, X] - units[attacker, X]
    dy = units[target, Y] - units[attacker, Y]
    norm = _norm(dx, dy)
    if norm < 1e-9:
        return
    px, py = -dy / norm, dx / norm  # unit vector along the beam line
    for v in range(units.shape[0]):
        if v == target or not _can_target(units, attacker, v):
            continue
        rx = units[v, X] - units[target, X]
        ry = units[v, Y] - units[target, Y]
        along = min(max(rx * px + ry * py, -SPLASH_HALF_LENGTH), SPLASH_HALF_LENGTH)
        if _norm(rx - along * px, ry - along * py) <= SPLASH_WIDTH + units[v, RADIUS]:
            _damage(units, attacker, v)


@njit(cache=True)
def _fire(units: np.ndarray, u: int, t: int) -> None:
    """The hits of one attack of u on t (and their splash); hits on a unit already dead are lost."""
    for _ in range(int(units[u, HITS])):
        if units[t, ALIVE] > 0.0:
            _damage(units, u, t)
        if units[u, SPLASH] > 0.0:
            _splash(units, u, t)


@njit(cache=True)
def _engage(units: np.ndarray, u: int, t: int, dt: float, shots: np.ndarray, n_shots: int) -> int:
    """Walk toward t until it is in weapon range; shoot when it is in range and the weapon is ready,
    in the tick the unit arrives too. A shot is only recorded here (it lands at the end of the
    tick, see `simulate`). Returns the new number of recorded shots."""
    if not _in_weapon_range(units, u, t):
        _approach(units, u, t, dt)
    if units[u, COOLDOWN_LEFT] <= 0.0 and _in_weapon_range(units, u, t):
        return _record_shot(units, u, t, shots, n_shots)
    return n_shots


@njit(cache=True, inline="always")
def _record_shot(units: np.ndarray, u: int, t: int, shots: np.ndarray, n_shots: int) -> int:
    units[u, COOLDOWN_LEFT] = units[u, COOLDOWN]
    units[u, SHOT_AT] = t
    shots[n_shots, 0] = u
    shots[n_shots, 1] = t
    return n_shots + 1


@njit(cache=True)
def _heal_or_approach(units: np.ndarray, u: int, t: int, dt: float) -> None:
    if _in_weapon_range(units, u, t):
        amount = min(HEAL_RATE * dt, units[t, HP_MAX] - units[t, HP], units[u, ENERGY] * HP_PER_ENERGY)
        if amount > 0.0:
            units[t, HP] += amount
            units[u, ENERGY] -= amount / HP_PER_ENERGY
            units[u, SHOT_AT] = t
    else:
        _approach(units, u, t, dt)


@njit(cache=True, inline="always")
def _is_attacking(units: np.ndarray, v: int, u: int) -> bool:
    """Is unit v attacking unit u: targeting it (attack, attack-move or idle auto-attack; moving
    units and healers have no enemy target) with u inside v's weapon range?"""
    return int(units[v, TARGET]) == u and units[v, HEALER] == 0.0 and _in_weapon_range(units, v, u)


@njit(cache=True)
def _acquire(units: np.ndarray, u: int) -> int:
    """SC2's target acquisition for an attack-moving unit, among the enemies within u's scan range
    (edge to edge): the closest one that is attacking u (retaliation), else the closest; -1 if
    there is none."""
    attacker, attacker_dist = -1, np.inf
    best, best_dist = -1, np.inf
    for v in range(units.shape[0]):
        if not _can_target(units, u, v):
            continue
        d = _distance(units, u, v)
        if d - units[u, RADIUS] - units[v, RADIUS] > units[u, SCAN_RANGE]:
            continue
        if d < attacker_dist and _is_attacking(units, v, u):
            attacker, attacker_dist = v, d
        elif d < best_dist:
            best, best_dist = v, d
    return attacker if attacker >= 0 else best


@njit(cache=True)
def _most_damaged_mate(units: np.ndarray, u: int, max_dist: float) -> int:
    """The live team-mate with the lowest hp fraction below 1 within max_dist, or -1."""
    best, best_frac = -1, 1.0
    for v in range(units.shape[0]):
        if not _can_heal(units, u, v) or _distance(units, u, v) > max_dist:
            continue
        frac = units[v, HP] / units[v, HP_MAX]
        if frac < best_frac:
            best, best_frac = v, frac
    return best


@njit(cache=True)
def _act_healer(units: np.ndarray, u: int, dt: float) -> None:
    order = units[u, ORDER]
    if order == HEAL:
        t = int(units[u, TARGET])
        if _can_heal(units, u, t):
            _heal_or_approach(units, u, t, dt)
        return
    if order == ATTACK_MOVE:
        t = _most_damaged_mate(units, u, SIGHT_RANGE)
        if t >= 0:
            _heal_or_approach(units, u, t, dt)
            return
        # Nobody to heal: follow the centroid of the live team-mates, a little behind them.
        cx, cy, n = 0.0, 0.0, 0
        for v in range(units.shape[0]):
            if _can_heal(units, u, v):
                cx += units[v, X]
                cy += units[v, Y]
                n += 1
        if n > 0:
            _move_toward(units, u, cx / n, cy / n, 1.5, dt)
        return
    # An idle medivac heals whoever needs it within range without moving.
    t = _most_damaged_mate(units, u, units[u, RANGE] + units[u, RADIUS])
    if t >= 0:
        _heal_or_approach(units, u, t, dt)


@njit(cache=True)
def _act(units: np.ndarray, u: int, dt: float, shots: np.ndarray, n_shots: int) -> int:
    """One tick of unit u carrying out its order; shots go to `shots` (see `_engage`).
    Returns the new number of recorded shots."""
    order = units[u, ORDER]
    if order == MOVE:
        _move_toward(units, u, units[u, GOAL_X], units[u, GOAL_Y], 0.0, dt)
        if _norm(units[u, GOAL_X] - units[u, X], units[u, GOAL_Y] - units[u, Y]) < ARRIVED:
            units[u, ORDER] = STOP  # arrived: idle, so it auto-attacks from the next tick on
        return n_shots
    if units[u, HEALER] > 0.0:
        _act_healer(units, u, dt)
        return n_shots
    if order == ATTACK:
        t = int(units[u, TARGET])
        if units[t, ALIVE] > 0.0:
            return _engage(units, u, t, dt, shots, n_shots)
        units[u, ORDER] = STOP  # target died: idle and auto-attack, as after a stop
        units[u, TARGET] = -1.0
    elif order == ATTACK_MOVE:
        # SC2's per-unit targeting: keep the target while it lives and stays in weapon range,
        # otherwise acquire again (attackers first, then the closest within scan range; this may
        # pick the same unit, so a unit chases a target that is still the best choice).
        t = int(units[u, TARGET])
        if t < 0 or not _can_target(units, u, t) or not _in_weapon_range(units, u, t):
            t = _acquire(units, u)
            units[u, TARGET] = t
        if t >= 0:
            return _engage(units, u, t, dt, shots, n_shots)
        _move_toward(units, u, units[u, GOAL_X], units[u, GOAL_Y], 0.0, dt)
        return n_shots
    # STOP (idle): SC2's idle units acquire like attack-moving ones (attackers first, then the
    # closest within scan range, kept while in weapon range) and walk in to fire; with nobody in
    # scan range they stand still.
    t = int(units[u, TARGET])
    if t < 0 or not _can_target(units, u, t) or not _in_weapon_range(units, u, t):
        t = _acquire(units, u)
        units[u, TARGET] = t
    if t >= 0:
        return _engage(units, u, t, dt, shots, n_shots)
    return n_shots


@njit(cache=True)
def _regenerate(units: np.ndarray, u: int, dt: float) -> None:
    units[u, COOLDOWN_LEFT] = max(units[u, COOLDOWN_LEFT] - dt, 0.0)
    units[u, SINCE_HIT] += dt
    if units[u, SINCE_HIT] >= SHIELD_REGEN_DELAY:
        units[u, SHIELD] = min(units[u, SHIELD] + SHIELD_REGEN_RATE * dt, units[u, SHIELD_MAX])
    if units[u, HEALER] > 0.0:
        units[u, ENERGY] = min(units[u, ENERGY] + ENERGY_REGEN_RATE * dt, ENERGY_MAX)


@njit(cache=True)
def _separate(units: np.ndarray, width: float, height: float) -> None:
    """Push overlapping ground units apart (half the overlap each) and keep everyone in the arena.
    One pass per tick is enough: leftover overlap is removed over the next ticks."""
    n = units.shape[0]
    for a in range(n):
        if units[a, ALIVE] == 0.0 or units[a, AIR] > 0.0:
            continue
        for b in range(a + 1, n):
            if units[b, ALIVE] == 0.0 or units[b, AIR] > 0.0:
                continue
            dx = units[b, X] - units[a, X]
            dy = units[b, Y] - units[a, Y]
            touch = units[a, RADIUS] + units[b, RADIUS]
            if dx * dx + dy * dy >= touch * touch:
                continue
            dist = _norm(dx, dy)
            overlap = touch - dist
            if dist < 1e-9:  # same spot: split along x, deterministically
                dx, dy, dist = 1.0, 0.0, 1.0
            push = 0.5 * overlap / dist
            units[a, X] -= dx * push
            units[a, Y] -= dy * push
            units[b, X] += dx * push
            units[b, Y] += dy * push
    for u in range(n):
        units[u, X] = min(max(units[u, X], 0.0), width)
        units[u, Y] = min(max(units[u, Y], 0.0), height)


@njit(cache=True)
def outcome(units: np.ndarray, n_allies: int) -> int:
    """SMAC's rule: a team with only medivacs left has lost."""
    allies_fight, enemies_fight = False, False
    for u in range(units.shape[0]):
        if units[u, ALIVE] > 0.0 and units[u, HEALER] == 0.0:
            if u < n_allies:
                allies_fight = True
            else:
                enemies_fight = True
    if allies_fight and not enemies_fight:
        return WON
    if enemies_fight and not allies_fight:
        return LOST
    if not allies_fight and not enemies_fight:
        return DRAW
    return RUNNING


@njit(cache=True)
def first_illegal(actions: np.ndarray, masks: np.ndarray) -> int:
    """Index of the first agent whose action is out of range or masked out, -1 if all are legal."""
    for i in range(actions.shape[0]):
        a = actions[i]
        if a < 0 or a >= masks.shape[1] or masks[i, a] == 0:
            return i
    return -1


@njit(cache=True)
def give_orders(
    units: np.ndarray, actions: np.ndarray, width: float, height: float, last_actions: np.ndarray
) -> None:
    """Turn the agents' (legal) actions into orders for the ally rows; record them one-hot."""
    last_actions[:] = 0.0
    for i in range(actions.shape[0]):
        a = actions[i]
        last_actions[i, a] = 1.0
        if units[i, ALIVE] == 0.0 or a == 0:
            continue
        if a == 1:
            units[i, ORDER] = STOP
            units[i, TARGET] = -1.0
        elif a < N_ACTIONS_NO_ATTACK:
            units[i, ORDER] = MOVE
            units[i, TARGET] = -1.0
            units[i, GOAL_X] = min(max(units[i, X] + MOVE_AMOUNT * MOVE_DX[a - 2], 0.0), width)
            units[i, GOAL_Y] = min(max(units[i, Y] + MOVE_AMOUNT * MOVE_DY[a - 2], 0.0), height)
        elif units[i, HEALER] > 0.0:
            units[i, ORDER] = HEAL
            units[i, TARGET] = a - N_ACTIONS_NO_ATTACK
        else:
            units[i, ORDER] = ATTACK
            units[i, TARGET] = actions.shape[0] + a - N_ACTIONS_NO_ATTACK


@njit(cache=True)
def simulate(units: np.ndarray, n_allies: int, n_ticks: int, dt: float, width: float, height: float) -> float:
    """Run n_ticks game ticks (or until one side is beaten). Returns SMAC's unscaled reward: damage
    dealt to enemies (hp + shield, healing counts against it) + 10 per enemy killed, as abs()."""
    n = units.shape[0]
    before = np.empty(n - n_allies)
    for e in range(n - n_allies):
        before[e] = units[n_allies + e, HP] + units[n_allies + e, SHIELD]
    was_alive = units[n_allies:, ALIVE].copy()
    units[:, SHOT_AT] = -1.0
    shots = np.empty((n, 2), np.int64)
    for tick in range(n_ticks):
        # Units decide and move one after the other, and the team that goes first alternates;
        # their shots land together at the end of the tick, so a unit killed in this tick still
        # fires and neither team gets the first volley from the order of acting.
        start = 0 if tick % 2 == 0 else n_allies
        n_shots = 0
        for k in range(n):
            u = (start + k) % n
            if units[u, ALIVE] > 0.0:
                _regenerate(units, u, dt)
                n_shots = _act(units, u, dt, shots, n_shots)
        for k in range(n_shots):
            _fire(units, shots[k, 0], shots[k, 1])
        _separate(units, width, height)
        if outcome(units, n_allies) != RUNNING:
            break
    reward = 0.0
    for e in range(n - n_allies):
        if was_alive[e] == 0.0:
            continue
        u = n_allies + e
        if units[u, ALIVE] == 0.0:
            reward += before[e] + 10.0
        else:
            reward += before[e] - units[u, HP] - units[u, SHIELD]
    return abs(reward)


@njit(cache=True)
def fill_masks(units: np.ndarray, n_allies: int, width: float, height: float, masks: np.ndarray) -> None:
    """SMAC's available actions: no-op only when dead; stop always; a move if the point 1 unit
    away is inside the arena; attack (heal) a live target within the mask range."""
    masks[:] = 0
    for i in range(n_allies):
        if units[i, ALIVE] == 0.0:
            masks[i, 0] = 1
            continue
        masks[i, 1] = 1
        masks[i, 2] = units[i, Y] + 1.0 <= height
        masks[i, 3] = units[i, Y] - 1.0 >= 0.0
        masks[i, 4] = units[i, X] + 1.0 <= width
        masks[i, 5] = units[i, X] - 1.0 >= 0.0
        reach = units[i, MASK_RANGE]
        if units[i, HEALER] > 0.0:
            for k in range(n_allies):
                if _can_heal(units, i, k) and _distance(units, i, k) <= reach:
                    masks[i, N_ACTIONS_NO_ATTACK + k] = 1
        else:
            for k in range(units.shape[0] - n_allies):
                t = n_allies + k
                if _can_target(units, i, t) and _distance(units, i, t) <= reach:
                    masks[i, N_ACTIONS_NO_ATTACK + k] = 1


@njit(cache=True, inline="always")
def _shield_type_feats(units: np.ndarray, u: int, out: np.ndarray, k: int, shield_bits: int, type_bits: int) -> int:
    """Write [(shield frac), (type one-hot)] at out[k:]; return the next free index."""
    if shield_bits:
        if units[u, SHIELD_MAX] > 0.0:
            out[k] = units[u, SHIELD] / units[u, SHIELD_MAX]
        k += 1
    if type_bits:
        out[k + int(units[u, TYPE_BIT])] = 1.0
        k += type_bits
    return k


@njit(cache=True, inline="always")
def _unit_feats(units: np.ndarray, u: int, out: np.ndarray, k: int, shield_bits: int, type_bits: int) -> int:
    """Write [hp frac, (shield frac), (type one-hot)] at out[k:]; return the next free index."""
    out[k] = units[u, HP] / units[u, HP_MAX]
    return _shield_type_feats(units, u, out, k + 1, shield_bits, type_bits)


@njit(cache=True)
def fill_obs(
    units: np.ndarray, n_allies: int, ally_shield: int, enemy_shield: int, type_bits: int,
    pad_allies: int, pad_enemies: int, masks: np.ndarray, obs: np.ndarray,
) -> None:
    """SMAC's per-agent observation (dead agents and units out of sight are zeros):
    4 move bits | per enemy [attackable, dist, dx, dy, hp, (shield), (type)] |
    per other ally [visible, dist, dx, dy, hp, (shield), (type)] | own [hp, (shield), (type)].
    Distances and offsets are divided by the sight range. `pad_enemies` and `pad_allies` absent
    units (all zeros, as an unseen unit) follow each team's block (`CombatEnv`'s max_enemies / max_allies)."""
    obs[:] = 0.0
    n_enemies = units.shape[0] - n_allies
    enemy_size = 5 + enemy_shield + type_bits
    ally_size = 5 + ally_shield + type_bits
    for i in range(n_allies):
        if units[i, ALIVE] == 0.0:
            continue
        row = obs[i]
        for m in range(4):
            row[m] = masks[i, 2 + m]
        healer = units[i, HEALER] > 0.0
        k = 4
        for e in range(n_enemies):
            u = n_allies + e
            dist = _distance(units, i, u)
            if units[u, ALIVE] > 0.0 and dist < SIGHT_RANGE:
                # A medivac cannot attack; SMAC would copy its heal bit here, we write 0.
                row[k] = 0.0 if healer else masks[i, N_ACTIONS_NO_ATTACK + e]
                row[k + 1] = dist / SIGHT_RANGE
                row[k + 2] = (units[u, X] - units[i, X]) / SIGHT_RANGE
                row[k + 3] = (units[u, Y] - units[i, Y]) / SIGHT_RANGE
                _unit_feats(units, u, row, k + 4, enemy_shield, type_bits)
            k += enemy_size
        k += pad_enemies * enemy_size
        for j in range(n_allies):
            if j == i:
                continue
            dist = _distance(units, i, j)
            if units[j, ALIVE] > 0.0 and dist < SIGHT_RANGE:
                row[k] = 1.0
                row[k + 1] = dist / SIGHT_RANGE
                row[k + 2] = (units[j, X] - units[i, X]) / SIGHT_RANGE
                row[k + 3] = (units[j, Y] - units[i, Y]) / SIGHT_RANGE
                _unit_feats(units, j, row, k + 4, ally_shield, type_bits)
            k += ally_size
        k += pad_allies * ally_size
        _unit_feats(units, i, row, k, ally_shield, type_bits)


@njit(cache=True)
def fill_state(
    units: np.ndarray, n_allies: int, ally_shield: int, enemy_shield: int, type_bits: int,
    pad_allies: int, pad_enemies: int, width: float, height: float, last_actions: np.ndarray, state: np.ndarray,
) -> None:
    """SMAC's global state (dead units are zeros): per ally [hp, cooldown (medivac: energy),
    x, y, (shield), (type)] | per enemy [hp, x, y, (shield), (type)] | last actions one-hot.
    Positions are relative to the arena centre and divided by the arena size. `pad_allies` and
    `pad_enemies` absent units (zeros) follow each team's block, and the absent allies' last
    actions (zeros) follow those of the allies."""
    state[:] = 0.0
    cx, cy = 0.5 * width, 0.5 * height
    k = 0
    for u in range(units.shape[0]):
        ally = u < n_allies
        if u == n_allies:
            k += pad_allies * (4 + ally_shield + type_bits)
        shield_bits = ally_shield if ally else enemy_shield
        if units[u, ALIVE] > 0.0:
            state[k] = units[u, HP] / units[u, HP_MAX]
            k += 1
            if ally:
                if units[u, HEALER] > 0.0:
                    state[k] = units[u, ENERGY] / ENERGY_MAX
                else:
                    state[k] = units[u, COOLDOWN_LEFT] / units[u, COOLDOWN]
                k += 1
            state[k] = (units[u, X] - cx) / width
            state[k + 1] = (units[u, Y] - cy) / height
            k = _shield_type_feats(units, u, state, k + 2, shield_bits, type_bits)
        else:
            k += (4 if ally else 3) + shield_bits + type_bits
    k += pad_enemies * (3 + enemy_shield + type_bits)
    n_actions = last_actions.shape[1]
    for i in range(n_allies):
        for a in range(n_actions):
            state[k] = last_actions[i, a]
            k += 1


@njit(cache=True)
def advance(
    units: np.ndarray, actions: np.ndarray, n_ticks: int, dt: float, width: float, height: float,
    last_actions: np.ndarray,
) -> tuple[float, int]:
    """One agent step for legal `actions`: (unscaled reward without the win bonus, outcome)."""
    n_allies = actions.shape[0]
    give_orders(units, actions, width, height, last_actions)
    reward = simulate(units, n_allies, n_ticks, dt, width, height)
    return reward, outcome(units, n_allies)


@njit(cache=True)
def observe(
    units: np.ndarray, n_allies: int, ally_shield: int, enemy_shield: int, type_bits: int,
    pad_allies: int, pad_enemies: int, width: float, height: float, masks: np.ndarray, obs: np.ndarray,
) -> None:
    """Fill the action masks (the attack actions of absent enemies stay 0), then the observations
    (which include the attack bits)."""
    fill_masks(units, n_allies, width, height, masks)
    fill_obs(units, n_allies, ally_shield, enemy_shield, type_bits, pad_allies, pad_enemies, masks, obs)
