"""Tests of the SMAC-like combat env (envs/combat.py)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pettingzoo.test import parallel_api_test, parallel_seed_test

from envs import COMBAT_MAPS, ArrayEnv, make_env
from envs import _combat_kernels as K
from envs.combat import (
    MAPS,
    CombatEnv,
    combat_env,
    focus_fire_policy,
    heuristic_policy,
    random_policy,
    write_gif,
)

# map: (n_agents, n_enemies, n_actions, obs size, state size, episode limit); SMAC's numbers.
SMAC_SIZES = {
    "3m": (3, 3, 9, 30, 48, 60),
    "8m": (8, 8, 14, 80, 168, 120),
    "2s3z": (5, 5, 11, 80, 120, 120),
    "3s5z": (8, 8, 14, 128, 216, 150),
    "1c3s5z": (9, 9, 15, 162, 270, 180),
    "3s5z_vs_3s6z": (8, 9, 15, 136, 230, 170),
    "MMM": (10, 10, 16, 160, 290, 150),
    "MMM2": (10, 12, 18, 176, 322, 180),
}


class LegalSamplingEnv(CombatEnv):
    """PettingZoo's API and seed tests sample actions from `action_space(agent)`, ignoring the
    masks, and our env raises on illegal actions; map each sample onto a legal action
    (deterministically, so the seed test still compares like with like)."""

    def step(self, actions: dict) -> tuple:
        masks = self.action_masks()
        legal_actions = {}
        for agent, action in actions.items():
            legal = np.flatnonzero(masks[self.possible_agents.index(agent)])
            legal_actions[agent] = action if action in legal else legal[action % len(legal)]
        return super().step(legal_actions)


def play(env: CombatEnv, policy, seed: int) -> dict:
    """One episode; returns the final info of an agent."""
    obs, infos = env.reset(seed=seed)
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs, infos))
    return next(iter(infos.values()))


# --- sizes and API ---------------------------------------------------------------------------------
@pytest.mark.parametrize("map_name", list(SMAC_SIZES))
def test_smac_sizes(map_name: str) -> None:
    n_agents, n_enemies, n_actions, obs_size, state_size, limit = SMAC_SIZES[map_name]
    env = make_env(map_name)
    assert isinstance(env, CombatEnv)
    obs, infos = env.reset(seed=0)
    assert env.possible_agents == [f"agent_{i}" for i in range(n_agents)] == list(obs)
    assert env.n_enemies == n_enemies and env.episode_limit == limit
    for agent in env.possible_agents:
        assert env.action_space(agent).n == n_actions
        assert env.observation_space(agent).shape == (obs_size,)
        assert obs[agent].shape == (obs_size,) and obs[agent].dtype == np.float32
        assert infos[agent]["action_mask"].shape == (n_actions,)
    assert env.state().shape == env.state_space.shape == (state_size,)
    assert env.state().dtype == np.float32
    assert len(env.unit_types) == n_agents


def test_every_map_is_tested() -> None:
    assert set(SMAC_SIZES) == set(MAPS) == set(COMBAT_MAPS)


@pytest.mark.parametrize("map_name", list(SMAC_SIZES))
def test_pettingzoo_api_and_seed(map_name: str) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(LegalSamplingEnv(map_name), num_cycles=300)
        parallel_seed_test(lambda: LegalSamplingEnv(map_name))
    messages = [str(w.message) for w in caught if "agent" in str(w.message).lower()]
    assert not messages, messages


def test_seed_fixes_the_episode_and_jitters_the_start() -> None:
    env = combat_env("2s3z")
    policy_seed = 3
    infos = [play(env, random_policy(np.random.default_rng(policy_seed)), seed) for seed in (5, 5)]
    assert infos[0]["episode"] == infos[1]["episode"]
    starts = []
    for seed in (1, 2):
        env.reset(seed=seed)
        starts.append(env._units[:, [K.X, K.Y]].copy())
    assert not np.allclose(starts[0], starts[1])


def test_unit_types_and_type_one_hot() -> None:
    env = combat_env("2s3z")
    obs, _ = env.reset(seed=0)
    assert env.unit_types == ["stalker"] * 2 + ["zealot"] * 3
    own_type = np.stack([obs[a][-2:] for a in env.possible_agents])  # own [hp, shield, stalker, zealot]
    np.testing.assert_array_equal(own_type, [[1, 0], [1, 0], [0, 1], [0, 1], [0, 1]])


def test_custom_map() -> None:
    env = combat_env(allies={"stalker": 1, "medivac": 1}, enemies={"zealot": 2}, episode_limit=7)
    obs, infos = env.reset(seed=0)
    assert env.unit_types == ["stalker", "medivac"]
    # obs: 4 + 2 enemies * (5 + shield + 3 types) + 1 ally * (5 + shield + 3) + (1 + shield + 3)
    assert env.obs_size == 4 + 2 * 9 + 9 + 5 == obs["agent_0"].size
    # state: allies (4 + 1 + 3) * 2 + enemies (3 + 1 + 3) * 2 + last actions 2 * 8
    assert env.state_size == 16 + 14 + 16 == env.state().size
    with pytest.raises(ValueError, match="unknown unit type"):
        combat_env(allies={"dragoon": 1}, enemies={"zealot": 1}, episode_limit=5)
    with pytest.raises(ValueError, match="needs allies"):
        combat_env(allies={"zealot": 1})


# --- episode ends --------------------------------------------------------------------------------
def test_truncation_at_the_limit() -> None:
    env = combat_env(allies={"stalker": 1}, enemies={"stalker": 1}, episode_limit=3)
    env.reset(seed=0)
    for _ in range(3):
        obs, rewards, terms, truncs, infos = env.step({"agent_0": 1})
    assert truncs == {"agent_0": True} and terms == {"agent_0": False}
    assert infos["agent_0"]["battle_won"] is False
    assert infos["agent_0"]["episode"]["l"] == 3
    assert env.agents == []
    with pytest.raises(ValueError, match="reset"):
        env.step({"agent_0": 1})


def test_win_gives_the_full_return() -> None:
    """Three stalkers kill one marine: damage + kill + win bonus sum to the maximum return 20."""
    env = combat_env(allies={"stalker": 3}, enemies={"marine": 1}, episode_limit=100)
    obs, infos = env.reset(seed=0)
    total = 0.0
    while env.agents:
        actions = {}
        for agent in env.agents:
            mask = infos[agent]["action_mask"]
            actions[agent] = 6 if mask[6] else 4  # attack when in range, else walk east
        obs, rewards, terms, truncs, infos = env.step(actions)
        assert len(set(rewards.values())) == 1  # shared team reward
        total += rewards["agent_0"]
    info = infos["agent_0"]
    assert info["battle_won"] is True and all(terms.values())
    assert info["episode"]["r"] == pytest.approx(total) == pytest.approx(20.0)


def test_dead_agent_is_terminated_and_removed() -> None:
    env = combat_env(allies={"marine": 2}, enemies={"stalker": 3}, episode_limit=100)
    obs, infos = env.reset(seed=0)
    while len(env.agents) == 2:
        before = set(env.agents)
        obs, rewards, terms, truncs, infos = env.step({a: 1 for a in env.agents})
        assert set(obs) == set(rewards) == set(terms) == set(infos) == before
    if env.agents:  # one marine died, the other lives on
        dead = (before - set(env.agents)).pop()
        assert terms[dead] and not np.any(obs[dead])
        np.testing.assert_array_equal(infos[dead]["action_mask"], [1] + [0] * 8)
        with pytest.raises(ValueError, match=f"{dead}.*dead"):
            env.step({env.agents[0]: 1, dead: 1})
        env.step({env.agents[0]: 1, dead: 0})  # no-op for the dead is accepted


# --- bad input -----------------------------------------------------------------------------------
def test_bad_input_raises_value_error() -> None:
    with pytest.raises(ValueError, match="unknown combat map 'nope'"):
        combat_env("nope")
    with pytest.raises(ValueError, match="unknown env"):
        make_env("4m")
    env = combat_env("3m")
    _, infos = env.reset(seed=0)
    assert infos["agent_0"]["action_mask"][6] == 0  # enemies start out of range
    ok = {a: 1 for a in env.agents}
    with pytest.raises(ValueError, match=r"action 6 for agent 'agent_0': unavailable"):
        env.step({**ok, "agent_0": 6})
    with pytest.raises(ValueError, match=r"action 0 for agent 'agent_1': no-op is only legal for dead"):
        env.step({**ok, "agent_1": 0})
    with pytest.raises(ValueError, match=r"action 99 for agent 'agent_2': out of range"):
        env.step({**ok, "agent_2": 99})
    with pytest.raises(ValueError, match=r"agent 'agent_2': no action given"):
        env.step({"agent_0": 1, "agent_1": 1})
    with pytest.raises(ValueError, match=r"action 1 for unknown agent 'agent_7'"):
        env.step({**ok, "agent_7": 1})
    with pytest.raises(ValueError, match="unknown agent"):
        env.action_space("enemy_0")
    env.step(ok)  # the failed calls changed nothing


# --- illegal_action="noop": for learners that ignore the masks ------------------------------------
def test_noop_replaces_illegal_actions_and_raise_still_raises() -> None:
    noop, strict = make_env("3m", illegal_action="noop"), combat_env("3m")
    assert (noop.illegal_action, strict.illegal_action) == ("noop", "raise")
    _, infos = noop.reset(seed=0)
    strict.reset(seed=0)
    assert infos["agent_0"]["action_mask"][6] == 0 and infos["agent_0"]["action_mask"][1] == 1
    ok = {a: 1 for a in strict.agents}
    for illegal in ({**ok, "agent_0": 6}, {**ok, "agent_1": 0}):  # an out-of-range attack, a live no-op
        with pytest.raises(ValueError, match="unavailable|no-op is only legal"):
            strict.step(illegal)
        obs, *_ = noop.step(illegal)
        want, *_ = strict.step(ok)  # the same as stop, recorded as stop in the state
        for agent in ok:
            np.testing.assert_array_equal(obs[agent], want[agent])
        np.testing.assert_array_equal(noop.state(), strict.state())
    # Wrong input, not merely masked out, raises in both modes.
    with pytest.raises(ValueError, match="out of range"):
        noop.step({**ok, "agent_2": 99})
    with pytest.raises(ValueError, match="no action given"):
        noop.step({"agent_0": 1, "agent_1": 1})
    with pytest.raises(ValueError, match="unknown agent"):
        noop.step({**ok, "agent_7": 1})
    with pytest.raises(ValueError, match="illegal_action must be"):
        combat_env("3m", illegal_action="stop")


def test_noop_gives_dead_agents_no_op() -> None:
    envs = [combat_env(allies={"marine": 2}, enemies={"stalker": 3}, episode_limit=100, illegal_action=mode)
            for mode in ("noop", "raise")]
    for env in envs:
        env.reset(seed=0)
    while len(envs[1].agents) == 2:
        for env in envs:
            env.step({a: 1 for a in env.agents})
    assert envs[0].agents == envs[1].agents
    if envs[1].agents:  # one marine died, the other lives on
        live, dead = envs[1].agents[0], ({"agent_0", "agent_1"} - set(envs[1].agents)).pop()
        with pytest.raises(ValueError, match=f"{dead}.*dead"):
            envs[1].step({live: 1, dead: 6})
        envs[0].step({live: 1, dead: 6})
        envs[1].step({live: 1, dead: 0})
        np.testing.assert_array_equal(envs[0].state(), envs[1].state())


def _black_death(env):
    """`ss.black_death_v3(env)`, with the end of an episode fixed: SuperSuit <= 3.11.0 ANDs the
    terminations and truncations (fixed upstream by SuperSuit PR #265), so a won, lost or timed-out
    episode never reports done and the vec env's next step finds an env without live agents."""
    from supersuit.multiagent_wrappers.black_death import black_death_par

    class BlackDeath(black_death_par):
        def step(self, actions: dict) -> tuple:
            obs, rewards, terms, truncs, infos = super().step(actions)
            if self.agents and not self.env.agents:  # the episode ended, the wrapper missed it
                terms = truncs = dict.fromkeys(self.agents, True)
                self.agents.clear()
            return obs, rewards, terms, truncs, infos

    return BlackDeath(env)


def test_supersuit_sb3_ppo() -> None:
    """The classic PettingZoo -> SuperSuit -> SB3 pipeline: black death keeps the agent set fixed,
    "noop" lets plain (mask-ignoring) PPO act."""
    import supersuit as ss
    from stable_baselines3 import PPO

    venv = ss.pettingzoo_env_to_vec_env_v1(_black_death(make_env("3m", illegal_action="noop")))
    venv = ss.concat_vec_envs_v1(venv, 2, num_cpus=0, base_class="stable_baselines3")
    assert venv.num_envs == 2 * 3
    # No PPO(seed=...): it calls venv.seed(), which SuperSuit's ConcatVecEnv lacks under SB3 >= 2.
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, device="cpu")
    model.learn(total_timesteps=256)  # two rollouts of 32 steps per env copy: past the 60-step episode limit
    assert model.ep_info_buffer  # episodes ended (our infos carry "episode") and the envs were reset
    venv.close()


# --- properties over seeds and random legal play ------------------------------------------------
@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(map_name=st.sampled_from(list(MAPS)), seed=st.integers(0, 2**31 - 1), limit=st.integers(1, 60))
def test_invariants_under_random_legal_play(map_name: str, seed: int, limit: int) -> None:
    env = combat_env(map_name, episode_limit=limit)
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    units = env._units
    dead_rows: dict[int, np.ndarray] = {}
    steps = 0
    while env.agents:
        actions = {a: int(rng.choice(np.flatnonzero(infos[a]["action_mask"]))) for a in env.agents}
        obs, rewards, terms, truncs, infos = env.step(actions)
        steps += 1
        assert steps <= limit
        assert np.all((units[:, K.HP] >= 0) & (units[:, K.HP] <= units[:, K.HP_MAX]))
        assert np.all((units[:, K.SHIELD] >= 0) & (units[:, K.SHIELD] <= units[:, K.SHIELD_MAX]))
        assert np.all((units[:, [K.X, K.Y]] >= 0) & (units[:, [K.X, K.Y]] <= 32))
        for u, row in dead_rows.items():  # dead units never act (nor heal, move or come back)
            np.testing.assert_array_equal(units[u, : K.SHOT_AT], row[: K.SHOT_AT])  # SHOT_AT: the last column
            assert units[u, K.SHOT_AT] in (row[K.SHOT_AT], -1.0)  # a shot of the step it died in, then none
        for u in np.flatnonzero(units[:, K.ALIVE] == 0):
            dead_rows.setdefault(int(u), units[u].copy())
            assert units[u, K.HP] == 0
        masks = env.action_masks()
        dead = units[: env.n_allies, K.ALIVE] == 0
        assert np.all(masks[dead, 0] == 1) and not np.any(masks[dead, 1:])
        assert not np.any(masks[~dead, 0]) and np.all(masks[~dead, 1])
        for agent, o in obs.items():
            assert np.all(np.isfinite(o)) and np.all(np.abs(o) <= 1)
            np.testing.assert_array_equal(infos[agent]["action_mask"], masks[env.possible_agents.index(agent)])
        state = env.state()
        assert np.all(np.isfinite(state)) and np.all(np.abs(state) <= 1)
        assert len(set(rewards.values())) == 1 and next(iter(rewards.values())) >= 0
    info = next(iter(infos.values()))
    assert info["episode"]["l"] == steps
    assert any(truncs.values()) == (steps == limit and not all(terms.values()))


# --- mechanics -----------------------------------------------------------------------------------
def duel(attacker: str, victim: str) -> tuple[CombatEnv, np.ndarray]:
    """A 1v1 env whose unit table the test edits by hand (row 0 ally, row 1 enemy)."""
    env = combat_env(allies={attacker: 1}, enemies={victim: 1}, episode_limit=10)
    env.reset(seed=0)
    return env, env._units


def test_shields_absorb_first_then_armour() -> None:
    _, units = duel("stalker", "zealot")
    K._damage(units, 0, 1)  # 13 damage, all into the zealot's 50 shields
    assert (units[1, K.SHIELD], units[1, K.HP]) == (37, 100)
    units[1, K.SHIELD] = 5
    K._damage(units, 0, 1)  # 5 shield, then 8 - 1 armour to hp
    assert (units[1, K.SHIELD], units[1, K.HP]) == (0, 93)


def test_bonus_damage_and_double_hits() -> None:
    _, units = duel("marauder", "stalker")
    K._fire(units, 0, 1)  # 10 + 10 vs armoured
    assert units[1, K.SHIELD] == 60
    _, units = duel("zealot", "marine")
    K._fire(units, 0, 1)  # two hits of 8, marine has no armour
    assert units[1, K.HP] == 45 - 16


def test_colossus_splash_hits_units_beside_the_target() -> None:
    env = combat_env(allies={"colossus": 1}, enemies={"zealot": 3}, episode_limit=10)
    env.reset(seed=0)
    units = env._units
    units[0, [K.X, K.Y]] = (10, 10)
    units[1:, K.X] = 15
    units[1:, K.Y] = (10, 11, 14)  # target, beside it on the beam line, far away
    K._fire(units, 0, 1)
    lost = 50 - units[1:, K.SHIELD]
    assert lost[0] == lost[1] == 30 and lost[2] == 0  # 2 hits of 10 + 5 vs light


def test_medivac_heals_and_spends_energy() -> None:
    env = combat_env(allies={"medivac": 1, "marine": 1}, enemies={"marine": 2}, episode_limit=10)
    env.reset(seed=0)
    units = env._units
    units[1, K.HP] = 20
    units[0, [K.X, K.Y]] = units[1, [K.X, K.Y]] + (1.0, 0.0)
    units[0, K.ORDER], units[0, K.TARGET] = K.HEAL, 1
    K._act(units, 0, 1.0, np.empty((3, 2), np.int64), 0)
    assert units[1, K.HP] == pytest.approx(29) and units[0, K.ENERGY] == pytest.approx(50 - 3)


def test_a_medivac_spawns_with_50_of_its_200_energy_and_stops_healing_when_it_runs_out() -> None:
    env = combat_env(allies={"medivac": 1, "marine": 1}, enemies={"marine": 2}, episode_limit=10)
    env.reset(seed=0)
    units = env._units
    assert units[0, K.ENERGY] == 50 and units[[1, 2, 3], K.ENERGY].tolist() == [0, 0, 0]
    assert env.state()[1] == 50 / 200  # SMAC's state: a medivac's energy in the cooldown column
    units[1, K.HP] = 1
    units[0, [K.X, K.Y]] = units[1, [K.X, K.Y]] + (1.0, 0.0)
    units[0, K.ORDER], units[0, K.TARGET] = K.HEAL, 1
    for _ in range(20):  # 20 s of healing at 9 hp/s would be 180 hp; 50 energy buys 150, less than 44 missing
        K._act(units, 0, 1.0, np.empty((3, 2), np.int64), 0)
    assert units[1, K.HP] == 45 and units[0, K.ENERGY] == pytest.approx(50 - 44 / 3)
    units[1, K.HP], units[0, K.ENERGY] = 1, 1.0  # 1 energy left: 3 hp, then nothing
    for _ in range(3):
        K._act(units, 0, 1.0, np.empty((3, 2), np.int64), 0)
    assert units[1, K.HP] == pytest.approx(4) and units[0, K.ENERGY] == pytest.approx(0)


def test_shields_regenerate_after_ten_seconds() -> None:
    _, units = duel("stalker", "stalker")
    units[0, K.SHIELD] = 10
    units[0, K.SINCE_HIT] = 0
    K._regenerate(units, 0, 9.0)
    assert units[0, K.SHIELD] == 10
    K._regenerate(units, 0, 1.0)
    assert units[0, K.SHIELD] == 12


# --- the built-in enemy's targeting (SC2's per-unit rules) ---------------------------------------
def skirmish(n_allies: int = 2) -> tuple[CombatEnv, np.ndarray]:
    """Marines: allies in rows 0..n_allies-1, one enemy (row n_allies) at (16, 16) whose
    attack-move goal lies far to the south, so its walk never brings it toward the allies."""
    env = combat_env(allies={"marine": n_allies}, enemies={"marine": 1}, episode_limit=10)
    env.reset(seed=0)
    units = env._units
    e = n_allies
    units[e, [K.X, K.Y]] = (16.0, 16.0)
    units[e, [K.GOAL_X, K.GOAL_Y]] = (16.0, 0.0)
    units[:e, K.Y] = 16.0
    units[:e, K.X] = 0.0
    return env, units


def place(units: np.ndarray, ally: int, gap: float) -> None:
    """Put ally `ally` west of the enemy (the last row), `gap` apart edge to edge."""
    e = units.shape[0] - 1
    units[ally, K.X] = units[e, K.X] - gap - units[ally, K.RADIUS] - units[e, K.RADIUS]
    units[ally, K.Y] = units[e, K.Y]


def enemy_tick(units: np.ndarray) -> int:
    """One tick of the enemy's own logic; returns the row it targets."""
    e = units.shape[0] - 1
    K._act(units, e, 1 / 22.4, np.empty((units.shape[0], 2), np.int64), 0)
    return int(units[e, K.TARGET])


def test_enemy_acquires_only_within_scan_range() -> None:
    env, units = skirmish(1)
    assert units[1, K.SCAN_RANGE] == 5.5 and units[1, K.ORDER] == K.ATTACK_MOVE  # max(5, 5 + 0.5)
    place(units, 0, 7.0)  # inside sight range (9), outside scan range
    before = units[1, [K.X, K.Y]].copy()
    assert enemy_tick(units) == -1
    assert units[1, K.Y] < before[1] and units[1, K.X] == before[0]  # walked on toward its goal
    place(units, 0, 5.45)
    assert enemy_tick(units) == 0
    stalker = combat_env("2s3z")._stats
    assert stalker[0, K.SCAN_RANGE] == 6.5 and stalker[2, K.SCAN_RANGE] == 5.0  # stalker, zealot


def test_enemy_retaliates_first_then_takes_the_closest() -> None:
    env, units = skirmish(2)
    place(units, 0, 2.0)  # closest, not attacking
    place(units, 1, 4.5)  # farther, attacking the enemy from inside its weapon range
    units[0, K.Y] += 0.5
    units[1, K.ORDER], units[1, K.TARGET] = K.ATTACK, 2
    assert enemy_tick(units) == 1
    units[2, K.TARGET] = -1
    units[1, K.ORDER], units[1, K.TARGET] = K.STOP, -1  # no longer attacking
    assert enemy_tick(units) == 0
    # An attacker outside the scan range is not acquired.
    units[2, K.TARGET] = -1
    place(units, 1, 6.0)
    units[1, K.RANGE] = 6.5
    units[1, K.ORDER], units[1, K.TARGET] = K.ATTACK, 2
    assert enemy_tick(units) == 0


def test_enemy_target_sticks_until_it_dies_or_leaves_weapon_range() -> None:
    env, units = skirmish(2)
    place(units, 1, 4.0)
    assert enemy_tick(units) == 1
    place(units, 0, 1.0)  # a closer ally appears: the enemy keeps shooting its target
    units[0, K.Y] += 0.5
    assert enemy_tick(units) == 1
    place(units, 1, 5.2)  # out of weapon range (5), still within scan range: acquire again
    assert enemy_tick(units) == 0
    place(units, 1, 4.0)
    units[0, K.ALIVE] = 0.0  # the target died
    assert enemy_tick(units) == 1


def test_idle_ally_acquires_within_scan_range_and_walks_in() -> None:
    """A stopped (idle) ally behaves as an SC2 idle unit: it acquires within its scan range and
    walks into weapon range to fire, and stands still while nobody is in scan range."""
    env, units = skirmish(1)
    units[1, K.ORDER] = K.STOP  # the enemy stands still
    units[0, K.ORDER], units[0, K.TARGET] = K.STOP, -1
    place(units, 0, 6.0)  # beyond the marine's scan range (5.5)
    before = units[0, [K.X, K.Y]].copy()
    K._act(units, 0, 1 / 22.4, np.empty((2, 2), np.int64), 0)
    assert units[0, K.TARGET] == -1 and (units[0, [K.X, K.Y]] == before).all()
    place(units, 0, 5.3)  # inside scan range, outside weapon range (5)
    shots = np.empty((2, 2), np.int64)
    n_shots, ticks = 0, 0
    while n_shots == 0:
        n_shots = K._act(units, 0, 1 / 22.4, shots, 0)
        ticks += 1
    assert units[0, K.TARGET] == 1 and ticks == 3  # walked 0.3 in at 0.14 per tick, then fired
    assert units[0, K.X] > before[0] and tuple(shots[0]) == (0, 1)


def test_shots_of_a_tick_land_together() -> None:
    """Two marines in range of each other with 6 hp left: each shot kills, and both fire (a draw)
    whichever team acts first in the tick (allies in tick 0, the enemy in tick 1)."""
    for ready_in_tick in (0, 1):
        env, units = skirmish(1)
        place(units, 0, 4.0)
        units[:, K.HP] = 6.0
        units[:, K.COOLDOWN_LEFT] = (ready_in_tick + 0.5) / 22.4
        units[0, K.ORDER] = K.STOP
        K.simulate(units, 1, 2, 1 / 22.4, 32.0, 32.0)
        assert units[:, K.ALIVE].tolist() == [0.0, 0.0]
        assert K.outcome(units, 1) == K.DRAW


# --- the privileged raw attack order of scripted teams ---------------------------------------------
def test_attack_unit_walks_in_and_fires_beyond_the_masks() -> None:
    env = combat_env("3m")
    obs, infos = env.reset(seed=0)
    masks_before = env.action_masks()
    assert not masks_before[:, 6:].any()  # the enemies start out of range
    ok = {a: 1 for a in env.agents}
    with pytest.raises(ValueError, match="unavailable"):
        env.step({**ok, "agent_0": 6})
    hp = env._units[3, K.HP]
    steps = 0
    while env._units[3, K.HP] == hp:
        action = env.attack_unit("agent_0", 0)
        assert action == 6
        obs, _, _, _, infos = env.step({**ok, "agent_0": action})
        steps += 1
        assert env.state()[-3 * 9 + 6] == 1  # recorded as attack enemy 0, as SMAC does
    assert 2 <= steps <= 6  # walked about 8 units at 3.15/s and fired
    with pytest.raises(ValueError, match="is not a live enemy"):
        env.attack_unit("agent_0", 7)


def test_attack_unit_is_invisible_to_learners_and_lasts_one_step() -> None:
    env, twin = combat_env("3m"), combat_env("3m")
    obs, infos = env.reset(seed=1)
    twin_obs, twin_infos = twin.reset(seed=1)
    masks = {a: infos[a]["action_mask"].copy() for a in env.agents}
    env.attack_unit("agent_0", 1)
    for agent in env.agents:  # masks handed out, the mask table and observations are untouched
        np.testing.assert_array_equal(infos[agent]["action_mask"], masks[agent])
        np.testing.assert_array_equal(obs[agent], twin_obs[agent])
    np.testing.assert_array_equal(env.action_masks(), twin.action_masks())
    assert env.action_space("agent_0") == twin.action_space("agent_0")
    assert not hasattr(ArrayEnv(env), "attack_unit")
    env.step({a: 1 for a in env.agents})  # the permission is spent on this step (it stopped)
    with pytest.raises(ValueError, match="unavailable"):
        env.step({a: 1 if a != "agent_0" else 7 for a in env.agents})
    env.attack_unit("agent_0", 1)
    env.reset(seed=1)  # reset drops it too
    with pytest.raises(ValueError, match="unavailable"):
        env.step({a: 1 if a != "agent_0" else 7 for a in env.agents})


def test_attack_unit_checks_its_target() -> None:
    env = combat_env("MMM")
    env.reset(seed=0)
    assert env.unit_types[0] == "medivac" and env.unit_types[1] == "marauder"
    assert env.enemy_unit_types[0] == "medivac"
    with pytest.raises(ValueError, match="not a live enemy it can hit"):
        env.attack_unit("agent_1", 0)  # a marauder cannot shoot the medivac
    env.attack_unit("agent_3", 0)  # a marine can
    with pytest.raises(ValueError, match="not a live ally it can heal"):
        env.attack_unit("agent_0", 0)  # a medivac does not heal itself
    assert env.attack_unit("agent_0", 5) == 11


# --- scripted teams ------------------------------------------------------------------------------
def attack_targets(actions: dict) -> dict:
    return {agent: a - 6 for agent, a in actions.items() if a >= 6}


def test_heuristic_attacks_the_nearest_enemy_and_keeps_it_until_it_dies() -> None:
    env = combat_env("8m")
    obs, infos = env.reset(seed=2)
    policy = heuristic_policy(env)
    units, n = env._units, env.n_allies
    actions = policy(obs, infos)
    targets = attack_targets(actions)
    assert len(targets) == 8 and not env.action_masks()[:, 6:].any()  # attack orders out of range
    for agent, k in targets.items():  # the nearest enemy over the whole map
        i = env._index[agent]
        dist = np.linalg.norm(units[n:, [K.X, K.Y]] - units[i, [K.X, K.Y]], axis=1)
        assert k == int(np.argmin(dist))
    switches = 0
    while True:
        obs, _, _, _, infos = env.step(actions)
        if not env.agents:
            break
        actions = policy(obs, infos)
        for agent, k in attack_targets(actions).items():
            if k != targets[agent]:
                assert units[n + targets[agent], K.ALIVE] == 0  # switched only after a kill
                switches += 1
            targets[agent] = k
    assert switches > 0


def test_heuristic_medivac_heals_the_nearest_damaged_ally_and_marauders_skip_medivacs() -> None:
    env = combat_env("MMM")
    obs, infos = env.reset(seed=0)
    policy = heuristic_policy(env)
    actions = policy(obs, infos)
    assert actions["agent_0"] == 1  # nobody is hurt yet: the medivac waits
    obs, _, _, _, infos = env.step(actions)  # mid-episode from here on (the armies are still apart)
    units = env._units
    units[5, K.HP] = 10.0
    units[7, K.HP] = 20.0
    units[7, [K.X, K.Y]] = units[0, [K.X, K.Y]] + (0.5, 0.0)  # the nearer damaged ally
    assert policy(obs, infos)["agent_0"] == 6 + 7
    units[5, [K.X, K.Y]] = units[0, [K.X, K.Y]] + (0.0, 0.3)  # now 5 is nearer, but 7 is kept ...
    assert policy(obs, infos)["agent_0"] == 6 + 7
    units[7, K.HP] = units[7, K.HP_MAX]  # ... until it is full
    assert policy(obs, infos)["agent_0"] == 6 + 5
    obs, infos = env.reset(seed=1)
    units[10, [K.X, K.Y]] = units[1, [K.X, K.Y]] + (1.0, 0.0)  # the enemy medivac beside a marauder
    actions = policy(obs, infos)
    assert actions["agent_1"] not in (1, 6)  # attacks someone, not the nearest unit (the medivac)
    for seed in range(3):
        obs, infos = env.reset(seed=seed)
        while env.agents:
            actions = policy(obs, infos)
            assert 6 not in (actions.get("agent_1"), actions.get("agent_2"))
            obs, _, _, _, infos = env.step(actions)


def test_scripted_teams_are_deterministic_per_seed() -> None:
    for make in (heuristic_policy, focus_fire_policy):
        env = combat_env("2s3z")
        runs = []
        for seed in (4, 4, 5):
            info = play(env, make(env), seed)
            runs.append((info["episode"]["r"], info["episode"]["l"], env._units.copy()))
        assert runs[0][:2] == runs[1][:2]
        np.testing.assert_array_equal(runs[0][2], runs[1][2])
        assert not np.array_equal(runs[0][2], runs[2][2])  # another seed, another battle


@pytest.mark.parametrize("map_name", ["3m", "2s3z"])
def test_scripted_teams_beat_random(map_name: str) -> None:
    n = 40
    env = combat_env(map_name)
    rng = np.random.default_rng(0)
    rand = np.mean([play(env, random_policy(rng), seed)["battle_won"] for seed in range(n)])
    for make in (heuristic_policy, focus_fire_policy):
        scripted = np.mean([play(env, make(env), seed)["battle_won"] for seed in range(n)])
        print(f"{map_name}: {make.__name__} wins {scripted:.0%}, random wins {rand:.0%} of {n}")
        assert scripted >= rand + 0.3


def test_focus_fire_beats_the_heuristic_on_3m() -> None:
    """SMAC's docs call focus fire a winning strategy on the mirror maps."""
    n = 200  # measured 46% and 55% (benchmarks/combat_calibration.py)
    env = combat_env("3m")
    rates = [np.mean([play(env, make(env), seed)["battle_won"] for seed in range(n)])
             for make in (heuristic_policy, focus_fire_policy)]
    assert rates[1] >= rates[0] + 0.05


def test_wilson_interval() -> None:
    from benchmarks.combat_calibration import wilson_interval

    low, high = wilson_interval(100, 200)
    assert (round(low, 3), round(high, 3)) == (0.431, 0.569)
    assert wilson_interval(0, 200)[0] == 0.0 and round(wilson_interval(0, 200)[1], 3) == 0.019


def test_render_and_gif(tmp_path) -> None:
    env = combat_env("MMM", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[1] == 640 and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)[::7]}
    assert (40, 110, 230) in colours and (220, 60, 50) in colours  # both teams drawn
    assert combat_env("3m").render() is None
    path = tmp_path / "3m.gif"
    env = combat_env("3m", render_mode="rgb_array")
    n_frames = write_gif(env, focus_fire_policy(env), str(path), seed=0)
    assert path.stat().st_size > 0 and n_frames >= 2
