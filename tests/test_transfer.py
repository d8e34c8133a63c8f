"""A backbone trained on one combat map, run on a bigger one: the padded layout of the combat env
(`max_allies` / `max_enemies`), the agent id width, and `--pretrained` / `--eval-only` across maps
in both scripts (sb3_lorasa/transfer.py)."""

import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from _scripts import ROOT, last, load_script, quick_args, read_csv
from _tolerance import sum_tolerance

from envs import make_env
from envs.combat import combat_env
from sb3_lorasa.checkpoints import BACKBONE_FILE, find_checkpoint, load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.networks import Critic, RecurrentActor, ValueNormalizer, agent_ids
from sb3_lorasa.transfer import AGENT_BUFFERS, load_pretrained, with_own_agent_buffers
from sb3_lorasa.vec_envs import EnvSpec, make_array_env

mappo = load_script("mappo_lora")
a2po = load_script("a2po_lora")

CAPS = dict(max_allies=8, max_enemies=8)
PADDED = dict(**CAPS, agent_id_width=8)  # the flags that give 3m the sizes of 8m


# --- the padded layout ---------------------------------------------------------------------------
def _sizes(env) -> tuple:
    return env.obs_size, env.state_size, env.n_actions, env.type_names


@pytest.mark.parametrize("small, big", [("3m", "8m"), ("2s3z", "3s5z")])
def test_padded_maps_of_a_family_share_their_sizes(small, big):
    assert _sizes(make_env(small)) != _sizes(make_env(big))
    assert _sizes(make_env(small, **CAPS)) == _sizes(make_env(big, **CAPS)) == _sizes(make_env(big))
    specs = [EnvSpec.of(make_array_env(m, **CAPS)).meta() for m in (small, big)]
    assert [spec.pop("n_agents") for spec in specs] == [len(make_env(small).possible_agents), 8]
    assert specs[0] == specs[1]
    with pytest.raises(ValueError, match="max_allies must be an int >= the map's 8 allies"):
        combat_env("8m", max_allies=3)
    with pytest.raises(ValueError, match="max_enemies"):
        combat_env("3m", max_enemies=True)


def _padded(env, obs: np.ndarray, state: np.ndarray, masks: np.ndarray, caps: tuple[int, int]) -> tuple:
    """What the padded layout must hold, built from the map's own obs `(N, D)`, state and masks `(N, A)`:
    each team's block followed by zeros for the absent units, zero masks for their attacks."""
    n, m = env.n_allies, env.n_enemies
    max_allies, max_enemies = caps
    enemy = 5 + env.enemy_shield_bits + env.type_bits
    ally = 5 + env.ally_shield_bits + env.type_bits
    n_actions = 6 + max_enemies

    def pad(x: np.ndarray, count: int, size: int, padded: int) -> np.ndarray:
        return np.concatenate([x, np.zeros((*x.shape[:-1], (padded - count) * size), x.dtype)], -1)

    split = np.cumsum([4, m * enemy, (n - 1) * ally])
    move, enemies, allies, own = np.split(obs, split, axis=-1)
    new_obs = np.concatenate(
        [move, pad(enemies, m, enemy, max_enemies), pad(allies, n - 1, ally, max_allies - 1), own], -1
    )
    ally_state, enemy_state = 4 + env.ally_shield_bits + env.type_bits, 3 + env.enemy_shield_bits + env.type_bits
    a_part, e_part, actions = np.split(state, np.cumsum([n * ally_state, m * enemy_state]))
    actions = pad(actions.reshape(n, -1), 1, 6 + m, 1)
    actions = np.pad(actions, ((0, max_allies - n), (0, n_actions - actions.shape[1])))
    new_state = np.concatenate(
        [pad(a_part, n, ally_state, max_allies), pad(e_part, m, enemy_state, max_enemies), actions.reshape(-1)]
    )
    return new_obs, new_state, np.pad(masks, ((0, 0), (0, max_enemies - m)))


@pytest.mark.parametrize("map_name, caps", [("3m", (8, 8)), ("2s3z", (8, 9)), ("MMM", (10, 12)), ("8m", (8, 8))])
def test_padded_layout_is_the_maps_own_with_absent_units_zero(map_name, caps):
    """The same episode on the map's own layout and on the padded one: the padded obs, state and
    masks are the map's own with zeros for the absent units and masked-off attacks on them (8m
    padded to its own counts is 8m)."""
    plain = combat_env(map_name)
    padded = combat_env(map_name, max_allies=caps[0], max_enemies=caps[1])
    rng = np.random.default_rng(0)
    obs, infos = plain.reset(seed=3)
    padded_obs, padded_infos = padded.reset(seed=3)
    steps = 0
    while plain.agents:
        rows = [plain.possible_agents.index(a) for a in plain.agents]
        stack = np.stack([obs[a] for a in plain.agents])
        masks = np.stack([infos[a]["action_mask"] for a in plain.agents])
        want_obs, want_state, want_masks = _padded(plain, stack, plain.state(), masks, caps)
        assert padded.agents == plain.agents and rows == [padded.possible_agents.index(a) for a in padded.agents]
        np.testing.assert_array_equal(np.stack([padded_obs[a] for a in padded.agents]), want_obs)
        np.testing.assert_array_equal(padded.state(), want_state)
        np.testing.assert_array_equal(np.stack([padded_infos[a]["action_mask"] for a in padded.agents]), want_masks)
        actions = {a: int(rng.choice(np.flatnonzero(infos[a]["action_mask"]))) for a in plain.agents}
        obs, rewards, _, _, infos = plain.step(actions)
        padded_obs, padded_rewards, _, _, padded_infos = padded.step(actions)
        assert rewards == padded_rewards
        steps += 1
    assert not padded.agents and steps > 5
    enemy, ally = 5 + plain.enemy_shield_bits + plain.type_bits, 5 + plain.ally_shield_bits + plain.type_bits
    assert padded.obs_size == plain.obs_size + (caps[1] - plain.n_enemies) * enemy + (caps[0] - plain.n_allies) * ally
    with pytest.raises(ValueError, match="unavailable"):  # an attack on an absent enemy is never legal
        padded.reset(seed=0)
        padded.step({a: 6 + caps[1] - 1 for a in padded.agents})


# --- the agent id width --------------------------------------------------------------------------
def test_agent_id_width_pads_or_drops_the_id():
    assert torch.equal(agent_ids(3), torch.eye(3))
    assert torch.equal(agent_ids(3, 8), torch.cat([torch.eye(3), torch.zeros(3, 5)], 1))
    assert agent_ids(3, 0).shape == (3, 0)
    with pytest.raises(ValueError, match="at least the number of agents"):
        agent_ids(3, 2)
    obs = torch.randn(2, 4, 3, 10)  # (T, B, N, D)
    for width, in_size in ((None, 13), (8, 18), (0, 10)):
        actor = RecurrentActor(10, 3, 9, True, id_width=width)
        critic = Critic(20, 3, id_width=width)
        assert actor.fc1.in_features == in_size and critic.net[1].in_features == 20 + in_size - 10
        assert actor(obs, actor.initial_state(4), torch.zeros(2, 4))[0].shape == (2, 4, 3, 9)
        assert critic(torch.randn(5, 20)).shape == (5, 3)
    with pytest.raises(ConfigError, match=r"^--agent-id-width \(3\) must be 0 \(no id\) or at least the env.s 8"):
        mappo.main(mappo.Args(env="8m", agent_id_width=3))


def test_a_ps_actor_runs_on_more_agents_with_the_same_weights():
    """PS weights do not depend on the agent count: with the agent buffers of the bigger actor, its
    first agents act exactly as the smaller one's."""
    torch.manual_seed(0)
    small, big = RecurrentActor(12, 3, 9, True, id_width=8), RecurrentActor(12, 8, 9, True, id_width=8)
    with pytest.raises(RuntimeError, match="size mismatch"):
        big.load_state_dict(small.state_dict())
    big.load_state_dict(with_own_agent_buffers(small.state_dict(), big))
    # In float64, since 8 agents' rows and 3 agents' may add in another order: a step's output adds
    # about 12 + 8 + 4 x 64 terms of size below 10 over the 3 steps.
    small, big, obs = small.double(), big.double(), torch.randn(3, 2, 8, 12, dtype=torch.float64)
    starts = torch.zeros(3, 2, dtype=torch.float64)
    out_big = big(obs, big.initial_state(2).double(), starts)[0]
    out_small = small(obs[:, :, :3], small.initial_state(2).double(), starts)[0]
    tol = sum_tolerance(terms=3 * (12 + 8 + 4 * 64), magnitude=10.0, dtype=torch.float64)
    torch.testing.assert_close(out_big[:, :, :3], out_small, **tol)


# --- the scripts across maps ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def source_3m(tmp_path_factory):
    """A tiny PS run on 3m with the sizes of 8m."""
    folder = tmp_path_factory.mktemp("source")
    return mappo.main(quick_args(mappo, folder, "3m", "ps-3m", total_timesteps=400, **PADDED))


def _same_backbone(source: dict, other: dict) -> None:
    for key, value in source.items():
        if not key.endswith(AGENT_BUFFERS):
            assert torch.equal(value, other[key]), key


def test_pretrained_on_a_bigger_map_starts_from_the_shared_policy(tmp_path, source_3m):
    run = mappo.main(
        quick_args(mappo, tmp_path, "8m", "lora-8m", total_timesteps=400, rank=4, pretrained=str(source_3m), **PADDED)
    )
    rows = read_csv(run)
    assert last(rows, "lora/switch_max_output_diff") < 1e-5
    assert {int(float(r["phase"])) for r in rows} == {2}
    source, (backbone, adapters, _) = load_checkpoint(source_3m)[0], load_checkpoint(run)
    assert backbone["arch"]["env"] == "8m" and backbone["arch"]["n_agents"] == 8
    assert backbone["actor"]["agent_ids"].shape == (8, 8)
    _same_backbone(source["actor"], backbone["actor"])  # frozen in phase 2
    for entry in adapters.values():  # one adapter per agent of 8m, and they trained
        assert entry["lora_A"].shape[0] == 8 and (entry["lora_B"] @ entry["lora_A"]).abs().max() > 0


def test_rank_0_pretrained_fine_tunes_every_weight(tmp_path, source_3m):
    """--rank 0 --pretrained: phase 1 from the PS weights, all of them trained (a tiny learning rate
    keeps them within 1e-5 of where they started)."""
    run = mappo.main(quick_args(mappo, tmp_path, "8m", "ft-8m", total_timesteps=200, learning_rate=1e-7,
                                pretrained=str(source_3m), **PADDED))
    rows = read_csv(run)
    assert {int(float(r["phase"])) for r in rows} == {1} and "lora/switch_max_output_diff" not in rows[0]
    source, backbone = load_checkpoint(source_3m)[0], load_checkpoint(run)[0]
    assert last(rows, "params/actor_trainable") == last(read_csv(source_3m), "params/actor_trainable")
    changed = 0
    for key, value in source["actor"].items():
        if not key.endswith(AGENT_BUFFERS):
            # Not a rounding tolerance: a bound on how far training can move a weight, since an Adam step
            # moves each entry by at most about lr = 1e-7, and this run takes fewer than 100 steps.
            torch.testing.assert_close(backbone["actor"][key], value, atol=1e-5, rtol=0)
            changed += not torch.equal(backbone["actor"][key], value)
    assert changed == len([k for k in source["actor"] if not k.endswith(AGENT_BUFFERS)])


@pytest.mark.parametrize("mode", ["transfer", "fresh"])
def test_pretrained_critic_transfer_or_fresh(source_3m, mode):
    checkpoint = load_checkpoint(source_3m)[0]
    args = mappo.Args(env="8m", **PADDED)
    spec = EnvSpec.of(make_array_env("8m", **CAPS))
    actor, critic, norm = mappo.make_actor(spec, args, "cpu"), Critic(spec.state_dim, 8, id_width=8), ValueNormalizer()
    optimizer = torch.optim.Adam(critic.parameters())
    before = {k: v.clone() for k, v in critic.state_dict().items()}
    load_pretrained(checkpoint, mappo.architecture(spec, args, None), "test", actor, critic, norm, optimizer, mode)
    _same_backbone(checkpoint["actor"], actor.state_dict())
    loaded = checkpoint["critic"] if mode == "transfer" else before
    _same_backbone(loaded, critic.state_dict())
    assert (norm.state_dict() == checkpoint["value_norm"]) == (mode == "transfer")
    assert bool(optimizer.state_dict()["state"]) == (mode == "transfer")


def test_incompatible_transfer_is_one_line_error(tmp_path, source_3m):
    plain = mappo.main(quick_args(mappo, tmp_path, "3m", "plain-3m", total_timesteps=200))
    cmd = [sys.executable, str(ROOT / "algos" / "mappo_lora.py"), "--env", "8m", "--rank", "4", "--pretrained",
           str(plain), "--runs-dir", str(tmp_path), "--no-progress-bar"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode != 0
    assert done.stderr.strip().splitlines() == [
        f"error: --pretrained {plain} (trained on 3m) does not fit 8m: obs_dim is 30 there, 80 here; give both "
        "maps the same sizes with --max-allies / --max-enemies / --agent-id-width"
    ]
    with pytest.raises(ConfigError, match="agent_id_width is 8 there, 9 here"):
        mappo.main(quick_args(mappo, tmp_path, "8m", "x", rank=4, pretrained=str(source_3m), **CAPS, agent_id_width=9))
    with pytest.raises(ConfigError, match="only with --sharing ps"):
        mappo.main(quick_args(mappo, tmp_path, "8m", "x", pretrained=str(source_3m), sharing="nps", **PADDED))
    with pytest.raises(ConfigError, match="'walker3x2' is not one"):
        mappo.main(quick_args(mappo, tmp_path, "walker3x2", "x", max_allies=4))


def test_eval_only_on_another_map(tmp_path, source_3m, capsys):
    mappo.main(mappo.Args(eval_only=True, checkpoint=str(source_3m), env="8m", eval_episodes=1))
    assert capsys.readouterr().out.startswith("eval (8m, ps, step 400): episodic_return ")
    mappo.main(mappo.Args(eval_only=True, checkpoint=str(source_3m), eval_episodes=1))  # its own map, padded
    assert capsys.readouterr().out.startswith("eval (3m, ps, step 400)")
    with pytest.raises(ConfigError, match="obs_dim is 80 there, 128 here"):
        mappo.main(mappo.Args(eval_only=True, checkpoint=str(source_3m), env="3s5z"))
    # --env is honoured whatever its value, the scripts' default training env included
    with pytest.raises(ConfigError, match="'walker3x2' is not one"):
        mappo.main(mappo.Args(eval_only=True, checkpoint=str(source_3m), env="walker3x2"))


def test_a2po_pretrained_and_eval_across_maps(tmp_path, capsys):
    source = a2po.main(quick_args(a2po, tmp_path, "3m", "a2po-3m", total_timesteps=200, **PADDED))
    run = a2po.main(quick_args(a2po, tmp_path, "8m", "a2po-8m", total_timesteps=200, rank=4, pretrained=str(source),
                               **PADDED))
    assert last(read_csv(run), "lora/switch_max_output_diff") < 1e-5
    _same_backbone(load_checkpoint(source)[0]["actor"], load_checkpoint(run)[0]["actor"])
    capsys.readouterr()
    a2po.main(a2po.Args(eval_only=True, checkpoint=str(source), env="8m", eval_episodes=1))
    assert capsys.readouterr().out.startswith("eval (8m, ps, step 200)")
    with pytest.raises(ConfigError, match=r"trained by algos/a2po_lora.py .*python algos/a2po_lora.py --eval-only"):
        mappo.main(mappo.Args(eval_only=True, checkpoint=str(source)))  # was a TypeError from Args(**flags)


def test_checkpoints_before_the_id_width_load_and_resume(tmp_path, source_3m):
    """A checkpoint without the new fields (agent_id_width, max_allies, ...) resumes, evaluates and
    starts phase 2 as before; across maps its id width counts as its agent count."""
    run = mappo.main(quick_args(mappo, tmp_path, "3m", "old", total_timesteps=200))
    folder = find_checkpoint(run)
    backbone = torch.load(folder / BACKBONE_FILE, weights_only=True)
    del backbone["arch"]["agent_id_width"], backbone["arch"]["type_one_hot"]
    for key in ("agent_id_width", "max_allies", "max_enemies", "pretrained_critic"):
        del backbone["args"][key]
    torch.save(backbone, folder / BACKBONE_FILE)
    resumed = mappo.main(quick_args(mappo, tmp_path, "3m", "x", total_timesteps=400, resume=str(run)))
    assert load_checkpoint(resumed)[0]["global_step"] == 400
    mappo.main(mappo.Args(eval_only=True, checkpoint=str(folder), eval_episodes=1))
    lora = mappo.main(quick_args(mappo, tmp_path, "3m", "lora", total_timesteps=200, rank=2, pretrained=str(folder)))
    assert last(read_csv(lora), "lora/switch_max_output_diff") < 1e-5
    padded = tmp_path / "padded"
    shutil.copytree(find_checkpoint(source_3m), padded)
    backbone = torch.load(padded / BACKBONE_FILE, weights_only=True)
    del backbone["arch"]["agent_id_width"]
    torch.save(backbone, padded / BACKBONE_FILE)
    with pytest.raises(ConfigError, match="agent_id_width is 3 there, 8 here"):
        mappo.main(quick_args(mappo, tmp_path, "8m", "y", rank=2, pretrained=str(padded), **CAPS))


def test_transfer_benchmark_plan(tmp_path):
    """benchmarks/transfer.py --plan: every run of the pairs and seeds, none started."""
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "transfer.py"), "--plan", "--runs-dir",
                           str(tmp_path)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "54 runs, 0 done; to do:" and "  8m__mappo__ps+lora-from-3m__1__200k" in lines
    assert "  8m__mappo__ps+lora-fresh-critic-noid-from-3m__1__200k" in lines
    assert "  3m__mappo__ps-noid__1__200k" in lines
    assert "  3s5z__mappo__zero-shot-from-2s3z__3.json" in lines and lines[-1].endswith("h on 2 workers")
    rows = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "transfer.py"), "--plan", "--runs-dir",
                           str(tmp_path), "--rows", "zero-shot, no id", "ps (scratch)"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    names = rows.stdout.splitlines()[1:-1]  # per pair and seed: the no-id source, its zero-shot eval, scratch
    assert rows.stdout.startswith("18 runs, 0 done") and len(names) == 18, rows.stdout + rows.stderr
    assert "  3m__mappo__ps-noid__1__200k" in names and "  8m__mappo__ps__1__200k" in names
    assert not any("lora" in name or "zero-shot-from" in name for name in names)
    assert not any(tmp_path.iterdir())


def test_transfer_benchmark_table_figure_and_check(tmp_path):
    """The results of benchmarks/transfer.py from a record: steps to 0.8 over the seeds that reached
    it, P(row > scratch), zero-shot as one eval; --check catches an edited table."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import transfer as bench

    def entry(row, seed, wins, params):
        steps = [0] if row == "zero-shot" else [10_000 * (i + 1) for i in range(len(wins))]
        return {"a": "3m", "b": "8m", "row": row, "seed": seed, "steps": steps, "win_rate": wins,
                "params": params, "eval_interval": 10_000}

    entries = []
    for seed in (1, 2, 3):
        entries.append(entry("ps (scratch)", seed, [0.0, 0.2, 0.5, 0.7, 0.9 if seed < 3 else 0.7], 40_000))
        entries.append(entry("zero-shot", seed, [0.1 * seed], 0))
        entries.append(entry("ps+lora, fresh critic", seed, [0.5, 0.85, 0.9, 0.95, 1.0], 4_000))
    bench.write(entries, 200, tmp_path)
    rows = {line.split(" | ")[1]: line.split(" | ") for line in (tmp_path / "table.md").read_text().splitlines()[2:]}
    assert rows["ps (scratch)"][5] == "50k (2/3)" and rows["ps+lora, fresh critic"][5] == "20k (3/3)"
    assert rows["ps+lora, fresh critic"][4].startswith("1.00 [") and rows["ps (scratch)"][4] == ""
    assert rows["zero-shot"][5] == "never (0/3)" and rows["zero-shot"][3].startswith("0.20 [")
    assert rows["ps+lora, fresh critic"][6] == "4000 |" and (tmp_path / "curves.png").stat().st_size > 0
    check = [sys.executable, str(ROOT / "benchmarks" / "transfer.py"), "--check", "--out", str(tmp_path)]
    assert subprocess.run(check, capture_output=True, cwd=ROOT).returncode == 0
    (tmp_path / "table.md").write_text("edited\n")
    stale = subprocess.run(check, capture_output=True, text=True, cwd=ROOT)
    assert stale.returncode == 1 and "table.md is stale" in stale.stdout
