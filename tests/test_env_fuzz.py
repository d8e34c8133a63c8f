"""Fuzzing the env boundary (hypothesis): actions of every wrong type, shape, dtype, NaN/inf and
out-of-range value, on the combat env, on the MaMuJoCo wrappers and through ArrayEnv.

Each bad action gives a one-line ValueError that names the agent at fault (or, with the combat
env's `illegal_action="noop"`, a legal step with the masked-out action replaced). A rejected step
changes nothing: the env's whole state is as it was, and the next legal step equals that of a fresh
env reset with the same seed and given the same legal actions.
"""

from __future__ import annotations

import functools
import math
import pickle
import re

import mujoco
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from envs import ArrayEnv, make_env
from envs.combat import CombatEnv, combat_env
from envs.mamujoco import MaMuJoCoEnv

# Reproducible in CI: the same examples on every run, no example database.
FUZZ = settings(
    max_examples=200, deadline=None, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow]
)
MOVE_EAST = 4


# --- values that are not what an env takes ----------------------------------------------------------
class MultiLineRepr:
    def __repr__(self) -> str:
        return "first line\nsecond line"


class BrokenRepr:
    def __repr__(self) -> str:
        raise RuntimeError("no repr")


def numpy_scalars(dtypes: st.SearchStrategy) -> st.SearchStrategy:
    """numpy scalars of `dtypes`, or 0-d arrays of them."""
    return hnp.arrays(dtypes, ()).flatmap(lambda a: st.sampled_from([a, a[()]]))


# dtypes whose values are neither integers nor real numbers
NOT_REAL_DTYPES = st.one_of(
    hnp.complex_number_dtypes(), hnp.unicode_string_dtypes(max_len=3), hnp.byte_string_dtypes(max_len=3),
    hnp.datetime64_dtypes(), hnp.timedelta64_dtypes(),
)
ODD_OBJECTS = st.one_of(
    st.none(), st.text(max_size=3), st.binary(max_size=3), st.complex_numbers(), st.builds(object),
    st.builds(MultiLineRepr), st.builds(BrokenRepr), st.just(Ellipsis), st.just(slice(1)),
    st.lists(st.integers(0, 3), max_size=3), st.tuples(st.integers(0, 3)),
    st.dictionaries(st.text(max_size=2), st.integers(0, 3), max_size=2),
    hnp.arrays(hnp.integer_dtypes() | hnp.floating_dtypes(), hnp.array_shapes(min_dims=1, max_dims=3, max_side=3)),
    numpy_scalars(NOT_REAL_DTYPES),
)
# Not an action of a Discrete space for the combat env: anything but a Python or numpy int (floats and bools too).
NOT_INTEGERS = st.one_of(
    ODD_OBJECTS, st.booleans(), st.floats(), numpy_scalars(hnp.boolean_dtypes() | hnp.floating_dtypes()),
)
ANY_DTYPE = st.one_of(
    hnp.integer_dtypes(), hnp.floating_dtypes(), hnp.boolean_dtypes(), NOT_REAL_DTYPES, st.just(np.dtype(object))
)
INTEGERS = st.one_of(
    st.integers(-3, 20), st.integers(), st.sampled_from([2**63, 2**64, -(2**63) - 1, 2**100]),
    numpy_scalars(hnp.integer_dtypes()),
)


def assert_rejected(step, action, agent: str | None, also: str = "") -> None:
    """`step(action)` raises a plain one-line ValueError naming `agent` (and containing `also`)."""
    with pytest.raises(ValueError) as err:
        step(action)
    message = str(err.value)
    assert type(err.value) is ValueError, f"{type(err.value).__name__}: {message}"
    assert len(message.splitlines()) == 1, message
    if agent is not None:
        assert re.search(rf"\b{re.escape(agent)}\b", message), message
    assert also in message, message


def assert_same(a, b) -> None:
    """Equal step results: the same keys in the same order, equal arrays of the same dtype."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b)
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, (tuple, list)):
        assert type(a) is type(b) and len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b or (a != a and b != b), (a, b)  # (NaN equals NaN)


def snapshot(env) -> bytes:
    """Everything a step may change, as bytes. MaMuJoCo: the wrapper, the physics (MuJoCo's full
    integration state, not its wall-clock timers) and the RNG."""
    if isinstance(env, ArrayEnv):
        return pickle.dumps(({k: v for k, v in vars(env).items() if k != "env"}, snapshot(env.env)))
    if isinstance(env, MaMuJoCoEnv):
        inner, spec = env._env, mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(inner.model, spec))
        mujoco.mj_getState(inner.model, inner.data, physics, spec)
        wrapper = {k: v for k, v in vars(env).items() if k not in ("_env", "single_agent_env", "_sources")}
        return pickle.dumps((wrapper, physics, inner.np_random.bit_generator.state))
    return pickle.dumps(env)


def inner(env):
    """The PettingZoo env (ArrayEnv's own state holds a set, whose pickle may differ between
    two equal envs, so two envs are compared by their inner envs)."""
    return env.env if isinstance(env, ArrayEnv) else env


def episode_over(env) -> bool:
    return not inner(env).agents


def check_accepted(env, fresh, action, fresh_action) -> None:
    """`action` steps `env` as `fresh_action` steps `fresh`, and leaves it in the same state."""
    assert_same(env.step(action), fresh.step(fresh_action))
    assert snapshot(inner(env)) == snapshot(inner(fresh))


def check_rejected(env, fresh, action, agent: str | None, next_action, also: str = "") -> None:
    """`action` is rejected and changes nothing; then `next_action` (a function of the env) steps
    `env` exactly as it steps `fresh`, which had the same history without the rejected step."""
    before = snapshot(env)
    assert_rejected(env.step, action, agent, also)
    assert snapshot(env) == before
    if episode_over(fresh):  # a step must keep raising
        assert_rejected(env.step, next_action(env), None)
        return
    check_accepted(env, fresh, next_action(fresh), next_action(fresh))


# --- the combat env ---------------------------------------------------------------------------------
COMBAT_MAPS = {
    # allies die within a few steps, so dead agents get actions too
    "marines_vs_stalkers": dict(allies={"marine": 3}, enemies={"stalker": 3}, episode_limit=40),
    "MMM": dict(map_name="MMM"),  # ten agents, a medivac (heal actions), 16 actions
}


@functools.cache
def combat_pair(name: str, mode: str) -> tuple[CombatEnv, CombatEnv]:
    """Two envs made alike: one gets the bad actions, the other only the legal ones."""
    return tuple(combat_env(**COMBAT_MAPS[name], illegal_action=mode) for _ in range(2))


def legal_actions(env: CombatEnv) -> dict[str, int]:
    """A fixed legal policy: attack (heal) the first target in range, else move east, else stop."""
    masks, actions = env.action_masks(), {}
    for agent in env.agents:
        legal = np.flatnonzero(masks[env.possible_agents.index(agent)])
        attacks = legal[legal >= 6]
        actions[agent] = int(attacks[0]) if len(attacks) else (MOVE_EAST if MOVE_EAST in legal else 1)
    return actions


def play_combat(env: CombatEnv, fresh: CombatEnv, seed: int, steps: int) -> None:
    """Reset both with `seed` and step both `steps` times with the legal policy (fewer if at most
    one agent is left, so that the episode usually goes on)."""
    for e in (env, fresh):
        e.reset(seed=seed)
    for _ in range(steps):
        if len(fresh.agents) < 2:
            break
        actions = legal_actions(fresh)
        assert_same(env.step(actions), fresh.step(actions))


combat_args = dict(
    name=st.sampled_from(list(COMBAT_MAPS)), mode=st.sampled_from(["raise", "noop"]),
    seed=st.integers(0, 3), warmup=st.integers(0, 25),
)


@FUZZ
@given(**combat_args, who=st.integers(0, 99), value=st.one_of(
    NOT_INTEGERS.map(lambda v: (v, False)), INTEGERS.map(lambda v: (v, True))
))
def test_combat_action_values(name: str, mode: str, seed: int, warmup: int, who: int, value: tuple) -> None:
    """One agent (live or dead) gets any value; the others act legally."""
    value, is_int = value
    env, fresh = combat_pair(name, mode)
    play_combat(env, fresh, seed, warmup)
    if not env.agents:
        check_rejected(env, fresh, {}, None, legal_actions)
        return
    i = who % env.n_allies
    agent, mask = env.possible_agents[i], env.action_masks()[i]
    actions = {**legal_actions(env), agent: value}
    if is_int and 0 <= int(value) < env.n_actions and (mask[int(value)] or mode == "noop"):
        # legal, or masked out and replaced: stop for a live agent, no-op for a dead one
        replaced = int(value) if mask[int(value)] else (0 if mask[0] else 1)
        check_accepted(env, fresh, actions, {**actions, agent: replaced})
    else:
        check_rejected(env, fresh, actions, agent, legal_actions)


@FUZZ
@given(**combat_args, data=st.data())
def test_combat_action_dicts(name: str, mode: str, seed: int, warmup: int, data: st.DataObject) -> None:
    """A live agent without an action, an unknown agent, or not a dict at all."""
    env, fresh = combat_pair(name, mode)
    play_combat(env, fresh, seed, warmup)
    if not env.agents:
        check_rejected(env, fresh, legal_actions(env), None, legal_actions)
        return
    legal = legal_actions(env)
    kind = data.draw(st.sampled_from(["missing", "unknown", "container"]))
    if kind == "missing":
        agent = data.draw(st.sampled_from(env.agents))
        bad = {a: action for a, action in legal.items() if a != agent}
        check_rejected(env, fresh, bad, agent, legal_actions, "no action given")
    elif kind == "unknown":
        key = data.draw(st.one_of(
            st.sampled_from(["agent_99", "enemy_0", "Agent_0", " agent_0", "agent_-1", f"agent_{env.n_allies}"]),
            st.text(max_size=8).filter(lambda k: k not in env.possible_agents),
            st.integers(), st.none(), st.tuples(st.integers()), st.builds(MultiLineRepr),
        ))
        bad = {**legal, key: data.draw(st.integers(0, 3) | NOT_INTEGERS)}
        check_rejected(env, fresh, bad, None, legal_actions, "unknown agent")
    else:
        bad = data.draw(st.one_of(
            st.none(), st.text(max_size=3), st.lists(st.integers(0, 5), max_size=4),
            st.just(list(legal.values())), st.just(list(legal.items())), st.just(tuple(legal.values())),
            st.just(np.ones(env.n_allies, np.int64)), st.builds(object),
        ))
        check_rejected(env, fresh, bad, None, legal_actions, "dict")


@FUZZ
@given(name=st.sampled_from(list(COMBAT_MAPS)), seed=st.integers(0, 3), warmup=st.integers(0, 25), data=st.data())
def test_combat_noop_replaces_any_masked_action(name: str, seed: int, warmup: int, data: st.DataObject) -> None:
    """With illegal_action="noop" every in-range action of every agent (dead ones optional) steps
    as the strict env steps with the masked-out ones replaced by stop (live) or no-op (dead)."""
    noop, reference = combat_pair(name, "noop")[0], combat_pair(name, "raise")[1]
    play_combat(noop, reference, seed, warmup)
    if not noop.agents:
        return
    masks = noop.action_masks()
    actions, replaced = {}, {}
    for i, agent in enumerate(noop.possible_agents):
        if agent in noop.agents or data.draw(st.booleans(), label=f"{agent} dead, acts"):
            a = data.draw(st.integers(0, noop.n_actions - 1), label=agent)
            actions[agent], replaced[agent] = a, a if masks[i, a] else (0 if masks[i, 0] else 1)
    assert_same(noop.step(actions), reference.step(replaced))
    np.testing.assert_array_equal(noop.state(), reference.state())


# --- ArrayEnv over the combat env --------------------------------------------------------------------
@functools.cache
def array_combat_pair(name: str, mode: str) -> tuple[ArrayEnv, ArrayEnv]:
    return tuple(ArrayEnv(combat_env(**COMBAT_MAPS[name], illegal_action=mode)) for _ in range(2))


def legal_array(env: ArrayEnv) -> np.ndarray:
    """The legal policy of `legal_actions` as an int64 array (dead agents: 0)."""
    actions = legal_actions(env.env)
    return np.array([actions.get(agent, 0) for agent in env.agents], dtype=np.int64)


def play_array(env: ArrayEnv, fresh: ArrayEnv, seed: int, steps: int) -> None:
    """`play_combat` through ArrayEnv."""
    for e in (env, fresh):
        e.reset(seed=seed)
    for _ in range(steps):
        if len(fresh.env.agents) < 2:
            break
        action = legal_array(fresh)
        assert_same(env.step(action), fresh.step(action))


def object_array(values: list) -> np.ndarray:
    array = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        array[i] = v
    return array


@FUZZ
@given(**combat_args, data=st.data())
def test_array_env_discrete_actions(name: str, mode: str, seed: int, warmup: int, data: st.DataObject) -> None:
    """Any entry for one agent (live or dead), any dtype, any shape, not an array."""
    env, fresh = array_combat_pair(name, mode)
    play_array(env, fresh, seed, warmup)
    if episode_over(fresh):
        check_rejected(env, fresh, legal_array(env), None, legal_array)
        return
    legal, n = legal_array(env), env.n_agents
    live = [agent in env.env.agents for agent in env.agents]
    mask = env.env.action_masks()
    kind = data.draw(st.sampled_from(["entry", "float entry", "int entry", "dtype", "shape", "container"]))
    if kind in ("entry", "float entry", "int entry"):
        i = data.draw(st.integers(0, n - 1))
        if kind == "entry":  # anything at all, in an object array
            value, as_int = data.draw(st.one_of(
                INTEGERS.map(lambda v: (v, int(v))),
                st.integers(-3, 20).map(lambda k: (float(k), k)),  # floats with an integer value are fine
                st.one_of(ODD_OBJECTS, st.booleans(), st.floats().filter(lambda x: not x.is_integer())).map(
                    lambda v: (v, None)
                ),
            ))
            action = object_array([*legal[:i], value, *legal[i + 1:]])
        elif kind == "float entry":  # NaN, inf, 1.5 or 3.0 in a float array
            value = data.draw(st.floats() | st.integers(-3, 20).map(float))
            action, as_int = legal.astype(np.float64), int(value) if value.is_integer() else None
            action[i] = value
        else:
            value = data.draw(st.integers(-5, 25))
            action, as_int = legal.copy(), value
            action[i] = value
        if not live[i]:  # a dead agent's entry is not passed on
            check_accepted(env, fresh, action, legal)
        elif as_int is None or not 0 <= as_int < env.n_actions or (not mask[i, as_int] and mode == "raise"):
            check_rejected(env, fresh, action, env.agents[i], legal_array)
        else:  # legal, or masked out and replaced by stop
            replaced = legal.copy()
            replaced[i] = as_int if mask[i, as_int] else 1
            check_accepted(env, fresh, action, replaced)
    elif kind == "dtype":
        dtype = data.draw(ANY_DTYPE)
        action = legal.astype(dtype)
        if dtype.kind in "cUSMm":  # not integers: the first live agent is named
            check_rejected(env, fresh, action, env.agents[live.index(True)], legal_array)
        else:  # bools count as 0 and 1: stop for the live agents here
            check_accepted(env, fresh, action, legal.astype(dtype).astype(np.int64) if dtype.kind == "b" else legal)
    elif kind == "shape":
        shape = data.draw(hnp.array_shapes(min_dims=0, max_dims=3, max_side=n + 1).filter(lambda s: s != (n,)))
        check_rejected(env, fresh, np.ones(shape, np.int64), None, legal_array, "shape")
    else:
        bad = data.draw(st.one_of(
            st.none(), st.text(max_size=3), st.builds(object),
            st.dictionaries(st.sampled_from(env.agents), st.integers(0, 3)),
            st.just([*legal[:-1].tolist(), [1, 1]]),  # ragged
            st.lists(st.integers(0, 3), max_size=n + 2).filter(lambda a: len(a) != n),
        ))
        check_rejected(env, fresh, bad, None, legal_array)


# --- the MaMuJoCo wrappers ----------------------------------------------------------------------------
MAMUJOCO = ["halfcheetah2x3", "ant4x2"]  # ant4x2's agents' actuators are not in global order


@functools.cache
def mamujoco_pair(name: str) -> tuple[MaMuJoCoEnv, MaMuJoCoEnv]:
    return tuple(make_env(name) for _ in range(2))


def legal_continuous(env: MaMuJoCoEnv) -> dict[str, np.ndarray]:
    """Float32 actions in [-1, 1] fixed by the step count (the same for env and fresh)."""
    rng = np.random.default_rng(env._steps)
    return {agent: rng.uniform(-1, 1, env.action_space(agent).shape).astype(np.float32) for agent in env.agents}


def play_mamujoco(env: MaMuJoCoEnv, fresh: MaMuJoCoEnv, seed: int, steps: int) -> None:
    for e in (env, fresh):
        e.reset(seed=seed)
    for _ in range(steps):
        if not fresh.agents:
            break
        actions = legal_continuous(fresh)
        assert_same(env.step(actions), fresh.step(actions))


def with_nan(size: int) -> st.SearchStrategy:
    """A float array of the right size with one NaN or inf."""
    def put(args: tuple) -> np.ndarray:
        array, where, bad = args
        array[where] = bad
        return array

    return st.tuples(
        hnp.arrays(hnp.floating_dtypes(), (size,), elements=st.floats(-1, 1, width=16)),
        st.integers(0, size - 1), st.sampled_from([math.nan, math.inf, -math.inf]),
    ).map(put)


def bad_continuous(size: int) -> st.SearchStrategy:
    """One agent's action that is wrong: NaN/inf, a wrong shape, not real numbers, not an array."""
    return st.one_of(
        with_nan(size),
        hnp.arrays(
            hnp.floating_dtypes() | hnp.integer_dtypes(),
            hnp.array_shapes(min_dims=0, max_dims=3, max_side=4).filter(lambda s: s != (size,)),
        ),
        hnp.arrays(NOT_REAL_DTYPES | hnp.boolean_dtypes(), (size,)),
        st.just(np.zeros(size, dtype=object)), st.lists(st.text(max_size=2), min_size=size, max_size=size),
        st.just([[0.0], *[0.0] * (size - 1)]),  # ragged
        st.lists(st.floats(-1, 1), max_size=size + 2).filter(lambda a: len(a) != size),
        st.none(), st.floats(), st.integers(), st.booleans(), st.text(max_size=3), st.builds(object),
        st.builds(MultiLineRepr), st.dictionaries(st.text(max_size=2), st.floats(), max_size=2),
    )


def good_continuous(size: int) -> st.SearchStrategy:
    """One agent's action that is fine: any real dtype, a list, out of the Box's range but finite."""
    return st.one_of(
        hnp.arrays(hnp.floating_dtypes(), (size,), elements=st.floats(-1000, 1000, width=16)),
        hnp.arrays(hnp.integer_dtypes(sizes=(8, 16)), (size,), elements=st.integers(0, 5)),
        st.lists(st.floats(-2, 2), min_size=size, max_size=size),
    )


@FUZZ
@given(name=st.sampled_from(MAMUJOCO), seed=st.integers(0, 3), warmup=st.integers(0, 3), data=st.data())
def test_mamujoco_actions(name: str, seed: int, warmup: int, data: st.DataObject) -> None:
    """One agent's action wrong or merely unusual, an agent missing or unknown, not a dict."""
    env, fresh = mamujoco_pair(name)
    play_mamujoco(env, fresh, seed, warmup)
    legal = legal_continuous(env)
    if episode_over(env):  # (the ant fell)
        check_rejected(env, fresh, legal, None, legal_continuous)
        return
    agent = data.draw(st.sampled_from(env.possible_agents))
    size = env.action_space(agent).shape[0]
    kind = data.draw(st.sampled_from(["bad", "good", "missing", "unknown", "container"]))
    if kind == "bad":
        check_rejected(env, fresh, {**legal, agent: data.draw(bad_continuous(size))}, agent, legal_continuous)
    elif kind == "good":
        value = data.draw(good_continuous(size))
        check_accepted(env, fresh, {**legal, agent: value}, {**legal, agent: np.asarray(value, np.float64)})
    elif kind == "missing":
        bad = {a: action for a, action in legal.items() if a != agent}
        check_rejected(env, fresh, bad, agent, legal_continuous, "no action given")
    elif kind == "unknown":
        key = data.draw(st.sampled_from(["agent_9", "Agent_0", "agent_0 ", None, 0, ("agent_0",)]))
        check_rejected(env, fresh, {**legal, key: legal[agent]}, None, legal_continuous, "unknown agent")
    else:
        bad = data.draw(st.one_of(
            st.none(), st.text(max_size=3), st.just(list(legal.values())), st.just(list(legal.items())),
            st.just(np.zeros((len(legal), size))), st.builds(object),
        ))
        check_rejected(env, fresh, bad, None, legal_continuous, "dict")


# --- ArrayEnv over MaMuJoCo -----------------------------------------------------------------------------
@functools.cache
def array_mamujoco_pair() -> tuple[ArrayEnv, ArrayEnv]:
    return tuple(ArrayEnv(make_env("halfcheetah2x3")) for _ in range(2))


def legal_box(env: ArrayEnv) -> np.ndarray:
    return np.stack(list(legal_continuous(env.env).values()))


@FUZZ
@given(seed=st.integers(0, 3), warmup=st.integers(0, 3), data=st.data())
def test_array_env_continuous_actions(seed: int, warmup: int, data: st.DataObject) -> None:
    """NaN/inf for one agent, any dtype, any shape, not an array."""
    env, fresh = array_mamujoco_pair()
    for e in (env, fresh):
        e.reset(seed=seed)
    for _ in range(warmup):
        action = legal_box(fresh)
        assert_same(env.step(action), fresh.step(action))
    legal, (n, dim) = legal_box(env), env.action_space.shape
    kind = data.draw(st.sampled_from(["nan", "dtype", "shape", "container"]))
    if kind == "nan":
        i, j = data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, dim - 1))
        action = legal.copy()
        action[i, j] = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
        check_rejected(env, fresh, action, env.agents[i], legal_box, "NaN")
    elif kind == "dtype":
        dtype = data.draw(ANY_DTYPE)
        action = np.ones((n, dim), dtype)
        if dtype.kind in "iuf":  # real numbers are fine
            check_accepted(env, fresh, action, np.ones((n, dim), np.float32))
        else:
            check_rejected(env, fresh, action, None, legal_box, "dtype")
    elif kind == "shape":
        shape = data.draw(hnp.array_shapes(min_dims=0, max_dims=3, max_side=4).filter(lambda s: s != (n, dim)))
        check_rejected(env, fresh, np.zeros(shape, np.float32), None, legal_box, "shape")
    else:
        bad = data.draw(st.one_of(
            st.none(), st.text(max_size=3), st.builds(object), st.just([[0.0] * dim, [0.0]]),  # ragged
            st.just({agent: np.zeros(dim) for agent in env.agents}),
        ))
        check_rejected(env, fresh, bad, None, legal_box)
