"""The phase-2 options beyond the paper (sb3_lorasa/beyond.py): --lora-bias, --lora-critic, --alternate.

For each: the policy and the values are unchanged at the switch, merged equals unmerged (float64),
only the parameters the option names train, counts follow r (d + k) per layer per agent (deltas
count their size), checkpoints round-trip, a resumed run equals a straight one bit for bit, and a
checkpoint made with other options is refused in one line.
"""

import copy
import subprocess
import sys
from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch
from _scripts import ROOT, last, load_script, quick_args, read_csv
from _tolerance import sum_tolerance

from sb3_lorasa.beyond import (
    CriticAdapters,
    add_critic_lora,
    alternate_block,
    check_options,
    phase2_actor_optimizer,
)
from sb3_lorasa.checkpoints import load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.lora import (
    AgentLayerNorm,
    add_lora,
    agent_layers,
    count_parameters,
    load_lora_state_dict,
    lora_parameters,
    lora_state_dict,
    merge_lora,
)
from sb3_lorasa.networks import Critic, RecurrentActor, full_rank_layers

N, OBS, ACT, HIDDEN, RANK, STATE = 3, 7, 2, 16, 8, 9
F64 = torch.float64
# Algebra in float64: an actor output over 4 steps adds about 4 (OBS + 4 x 16) terms of size below 10
# (as tests/test_phase2.py); a critic value adds (STATE + N) + 16 + 16 terms of size below 10.
ACTOR_TOL = sum_tolerance(terms=4 * (OBS + 4 * HIDDEN), magnitude=10.0, dtype=F64)
CRITIC_TOL = sum_tolerance(terms=STATE + N + 2 * HIDDEN, magnitude=10.0, dtype=F64)
PHASE2 = [("peft", "none"), ("authors", "narrow")]


def make_actor(discrete: bool = False) -> RecurrentActor:
    torch.manual_seed(0)
    return RecurrentActor(OBS, N, 5 if discrete else ACT, discrete=discrete, hidden_size=HIDDEN)


def biased_actor(init: str, full: str, discrete: bool = False) -> RecurrentActor:
    actor = make_actor(discrete)
    add_lora(actor, RANK, None, None, init, full_rank_layers(actor, RANK, full, None), bias=True)
    return actor


def actor_inputs(dtype: torch.dtype = torch.float32):
    torch.manual_seed(1)
    obs = torch.randn(4, 5, N, OBS, dtype=dtype)
    starts = torch.zeros(4, 5, dtype=dtype)
    starts[2, 1] = 1.0
    return obs, torch.randn(5, N, HIDDEN, dtype=dtype), starts


def perturb(params) -> None:
    with torch.no_grad():
        for p in params:
            p.normal_(std=0.3)


def options(**overrides) -> SimpleNamespace:
    """The flags the phase-2 helpers read, as the scripts resolve them."""
    base = dict(rank=RANK, lora_alpha=float(RANK), lora_init="authors", lora_full_rank="narrow",
                lora_learning_rate=1e-2, alternate=0, lora_bias=False, lora_critic="none", lora_target_rank=0)
    return SimpleNamespace(**{**base, **overrides})


def make_critic() -> Critic:
    torch.manual_seed(2)
    return Critic(STATE, N, HIDDEN)


def adapted_critic(mode: str = "trained", init: str = "authors", full: str = "narrow"):
    critic = make_critic()
    optimizer = torch.optim.Adam(critic.parameters(), lr=1e-2, eps=1e-5)
    add_critic_lora(critic, optimizer, options(lora_critic=mode, lora_init=init, lora_full_rank=full))
    return critic, optimizer


def states(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    torch.manual_seed(3)
    return torch.randn(6, 5, STATE, dtype=dtype)


# ---- --lora-bias ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("init, full", PHASE2)
@pytest.mark.parametrize("discrete", [False, True])
def test_bias_deltas_leave_the_policy_unchanged_and_merge(init, full, discrete):
    actor = make_actor(discrete).to(F64)
    obs, h0, starts = actor_inputs(F64)
    with torch.no_grad():
        before = actor(obs, h0, starts)
        add_lora(actor, RANK, None, None, init, full_rank_layers(actor, RANK, full, None), bias=True)
        after = actor(obs, h0, starts)
    for a, b in zip(after, before, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b, **ACTOR_TOL)
    perturb(lora_parameters(actor))
    unmerged_train = actor(obs, h0, starts)  # under autograd: the (T, B, N) layout
    merged = merge_lora(actor)
    assert all(isinstance(m, AgentLayerNorm) and m.weight.shape == (N, m.normalized_shape[0])
               for m in (merged.obs_norm, merged.gru_norm))
    assert not any(layer.adapted for layer in agent_layers(merged).values())
    with torch.no_grad():  # outside autograd both run agent-major
        unmerged, merged_out = actor(obs, h0, starts), merged(obs, h0, starts)
    for a, b, c in zip(merged_out, unmerged, unmerged_train, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b, **ACTOR_TOL)
            torch.testing.assert_close(a, c.detach(), **ACTOR_TOL)
    agents = torch.tensor([2, 0])  # A2PO's turn: a subset of columns gets exactly its columns' weights
    with torch.no_grad():
        part = actor(obs[:, :, agents], h0[:, agents], starts, agents)
    columns = (unmerged[0][:, :, agents], None if unmerged[1] is None else unmerged[1][:, :, agents],
               unmerged[2][:, agents])  # outputs (T, B, N, ...), hidden state (B, N, H)
    for a, b in zip(part, columns, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b, **ACTOR_TOL)


def test_bias_deltas_train_only_themselves_and_only_from_their_agent():
    actor = biased_actor("authors", "narrow")
    names = {name for name, p in actor.named_parameters() if p.requires_grad}
    layers_with_bias = [n for n, layer in agent_layers(actor).items() if layer.bias is not None]
    expected = {f"{n}.lora_delta" if n.startswith("head") else f"{n}.lora_{x}" for n in agent_layers(actor)
                for x in ("A", "B")} | {f"{n}.lora_bias" for n in layers_with_bias}
    expected |= {f"{norm}.lora_{x}" for norm in ("obs_norm", "gru_norm") for x in ("weight", "bias")}
    assert names == expected
    before = copy.deepcopy(actor.state_dict())
    optimizer = torch.optim.Adam(lora_parameters(actor), lr=1e-2)
    out, log_std, _ = actor(*actor_inputs())
    (out[..., 0, :].pow(2).sum() + log_std[..., 0, :].sum()).backward()  # agent 0's outputs only
    for name, p in actor.named_parameters():
        if p.requires_grad:
            assert torch.all(p.grad[1:] == 0), name  # agents 1 and 2 get nothing from agent 0's loss
        else:
            assert p.grad is None, name
    assert actor.obs_norm.lora_weight.grad[0].abs().max() > 0 and actor.fc1.lora_bias.grad[0].abs().max() > 0
    optimizer.step()
    after = actor.state_dict()
    for key, value in before.items():
        if key.rsplit(".", 1)[-1] not in {"lora_A", "lora_B", "lora_delta", "lora_bias", "lora_weight"}:
            assert torch.equal(value, after[key]), key  # the backbone did not move
    assert not torch.equal(before["fc1.lora_bias"], after["fc1.lora_bias"])


def test_bias_delta_counts_what_it_stores():
    plain, biased = make_actor(True), make_actor(True)
    add_lora(plain, RANK)
    add_lora(biased, RANK, bias=True)
    outs = sum(layer.out_features for layer in agent_layers(biased).values())  # every layer has a bias
    norms = 2 * (OBS + N) + 2 * HIDDEN  # weight and bias deltas of obs_norm (obs + one-hot id) and gru_norm
    lora = sum(RANK * (layer.in_features + layer.out_features) for layer in agent_layers(plain).values())
    assert count_parameters(plain, trainable_only=True) == N * lora
    assert count_parameters(biased, trainable_only=True) == N * (lora + outs + norms)


def test_bias_deltas_round_trip_and_mismatches_are_one_line_errors():
    actor = biased_actor("authors", "narrow")
    perturb(lora_parameters(actor))
    state = lora_state_dict(actor)
    assert set(state["fc1"]) == {"lora_A", "lora_B", "alpha", "bias_delta"}
    assert set(state["head.mean"]) == {"delta", "bias_delta"} and "bias_delta" not in state["head.std_logit"]
    assert set(state["obs_norm"]) == {"weight_delta", "bias_delta"}
    fresh = load_lora_state_dict(make_actor(), state)
    with torch.no_grad():
        for a, b in zip(fresh(*actor_inputs()), actor(*actor_inputs()), strict=True):
            assert torch.equal(a, b)
    assert count_parameters(fresh, trainable_only=True) == count_parameters(actor, trainable_only=True)

    plain = make_actor()
    add_lora(plain, RANK, None, None, "authors", full_rank_layers(plain, RANK, "narrow", None))
    messages = []
    for module, file in ((plain, state), (biased_actor("authors", "narrow"), lora_state_dict(plain))):
        with pytest.raises(ValueError) as err:
            load_lora_state_dict(module, file)
        messages.append(str(err.value))
    assert "LayerNorm deltas (--lora-bias) mismatch" in messages[0]
    assert "LayerNorm deltas (--lora-bias) mismatch" in messages[1]
    no_norms = {k: v for k, v in state.items() if not k.endswith("norm")}
    with pytest.raises(ValueError, match="layer 'fc1': the file has a per-agent bias delta \\(--lora-bias\\), the "
                                         "module none"):
        load_lora_state_dict(plain, no_norms)
    assert all("\n" not in m for m in messages)


# ---- --lora-critic --------------------------------------------------------------------------------------


def per_agent_reference(critic: Critic, state: torch.Tensor) -> torch.Tensor:
    """The merged critic: for each agent a plain `Critic` whose layers hold that agent's weights."""
    columns = []
    for i in range(N):
        plain = copy.deepcopy(critic)
        plain.lora = None
        with torch.no_grad():
            for name, adapter in critic.lora.layers.items():
                plain.net[int(name)].weight.copy_(adapter.agent_weight(critic.net[int(name)].weight)[i])
            columns.append(plain(state)[..., i])
    return torch.stack(columns, -1)


@pytest.mark.parametrize("init, full", PHASE2)
def test_critic_adapters_leave_the_values_unchanged_and_merge(init, full):
    critic = make_critic().to(F64)
    state = states(F64)
    with torch.no_grad():
        before = critic(state)
        add_critic_lora(critic, torch.optim.Adam(critic.parameters()), options(lora_critic="trained",
                                                                              lora_init=init, lora_full_rank=full))
        after = critic(state)
    torch.testing.assert_close(after, before, **CRITIC_TOL)
    assert isinstance(critic.lora, CriticAdapters)
    assert (critic.lora.layers["5"].lora_delta is not None) == (full == "narrow")  # 16 -> 1: a narrow layer
    perturb(critic.lora.parameters())
    with torch.no_grad():
        values = critic(state)
        torch.testing.assert_close(values, per_agent_reference(critic, state), **CRITIC_TOL)
        agents = torch.tensor([2, 0])
        torch.testing.assert_close(critic(state, agents), values[..., agents], **CRITIC_TOL)


@pytest.mark.parametrize("mode", ["frozen", "trained"])
def test_critic_modes_train_what_they_name(mode):
    critic, optimizer = adapted_critic(mode)
    own = [p for name, p in critic.named_parameters() if not name.startswith("lora.")]
    adapters = list(critic.lora.parameters())
    assert all(p.requires_grad for p in adapters)
    assert all(p.requires_grad == (mode == "trained") for p in own)
    assert [g["lr"] for g in optimizer.param_groups] == [1e-2, 1e-2] and optimizer.param_groups[1]["params"] == adapters
    before = copy.deepcopy(critic.state_dict())
    optimizer.zero_grad()
    critic(states())[..., 0].pow(2).sum().backward()  # agent 0's values only
    for p in adapters:
        assert torch.all(p.grad[1:] == 0)
    optimizer.step()
    after = critic.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    adapter_keys = {k for k in before if k.startswith("lora.")}
    assert moved & adapter_keys
    own_keys = set(before) - adapter_keys - {"agent_ids"}
    assert (moved & own_keys == own_keys) if mode == "trained" else not moved & own_keys


def test_critic_adapter_counts_and_round_trip():
    counts = {}
    for full in ("none", "narrow"):
        critic, _ = adapted_critic("frozen", full=full)
        counts[full] = count_parameters(critic, trainable_only=True)
    layers = [(STATE + N, HIDDEN), (HIDDEN, HIDDEN), (HIDDEN, 1)]
    assert counts["none"] == N * sum(RANK * (d + k) for d, k in layers)
    assert counts["narrow"] == N * (sum(RANK * (d + k) for d, k in layers[:2]) + HIDDEN * 1)
    critic, _ = adapted_critic("trained")
    perturb(critic.lora.parameters())
    fresh, _ = adapted_critic("trained")  # as --resume builds it before loading the checkpoint
    fresh.load_state_dict(critic.state_dict())
    with torch.no_grad():
        assert torch.equal(fresh(states()), critic(states()))


# ---- --alternate ----------------------------------------------------------------------------------------


def test_alternate_blocks_train_one_set_each_and_keep_the_others_adam_state():
    actor = make_actor()
    phase1 = torch.optim.Adam(actor.parameters(), lr=1e-2, eps=1e-5)

    def step(optimizer) -> None:
        optimizer.zero_grad()
        out, log_std, _ = actor(*actor_inputs())
        (out.pow(2).sum() + log_std.sum()).backward()
        optimizer.step()

    step(phase1)  # phase 1: the backbone has Adam state
    add_lora(actor, RANK, None, None, "peft", [], bias=True)
    optimizer = phase2_actor_optimizer(actor, phase1, options(alternate=2))
    assert optimizer is phase1 and [g["lr"] for g in optimizer.param_groups] == [1e-2, 1e-2]
    adapters = lora_parameters(actor)
    backbone = [p for p in actor.parameters() if all(p is not q for q in adapters)]
    assert optimizer.param_groups[0]["params"] == backbone and optimizer.param_groups[1]["params"] == adapters
    for n in range(6):  # blocks of 2: adapters, adapters, backbone, backbone, adapters, adapters
        trains_backbone = alternate_block(actor, n, 2)
        assert trains_backbone == (n in (2, 3))
        named, other = (backbone, adapters) if trains_backbone else (adapters, backbone)
        assert [p for p in actor.parameters() if p.requires_grad] == [p for p in actor.parameters()
                                                                     if any(p is q for q in named)]
        values = [p.detach().clone() for p in other]
        moments = [{k: v.clone() for k, v in optimizer.state[p].items()} for p in other]
        trained = [p.detach().clone() for p in named]
        step(optimizer)
        for p, value, moment in zip(other, values, moments, strict=True):
            assert p.grad is None and torch.equal(p, value)
            assert optimizer.state[p].keys() == moment.keys()
            assert all(torch.equal(optimizer.state[p][k], v) for k, v in moment.items())
        assert all(not torch.equal(p, value) for p, value in zip(named, trained, strict=True) if p.grad.any())
        assert any(p.grad.any() for p in named)
    steps = {id(p): int(optimizer.state[p]["step"]) for p in actor.parameters()}
    assert all(steps[id(p)] == 1 + 2 for p in backbone) and all(steps[id(p)] == 4 for p in adapters)


def test_paper_phase2_keeps_its_own_optimiser():
    actor = make_actor()
    phase1 = torch.optim.Adam(actor.parameters(), lr=1e-2)
    add_lora(actor, RANK)
    optimizer = phase2_actor_optimizer(actor, phase1, options())
    assert optimizer is not phase1 and len(optimizer.param_groups) == 1
    assert optimizer.param_groups[0]["params"] == lora_parameters(actor)


def test_a_checkpoint_with_other_options_is_refused_in_one_line():
    record = {"rank": 8, "alternate": 2, "bias": True, "critic": "frozen"}
    check_options(record, options(alternate=2, lora_bias=True, lora_critic="frozen"), "--resume run")
    for here, message in (
        (options(lora_bias=True, lora_critic="frozen"), "--alternate is 2 in the checkpoint, 0 here"),
        (options(alternate=2, lora_critic="frozen"), "--lora-bias is True in the checkpoint, False here"),
        (options(alternate=2, lora_bias=True, lora_critic="trained"), "--lora-critic is 'frozen' in the checkpoint"),
    ):
        with pytest.raises(ConfigError, match=message) as err:
            check_options(record, here, "--resume run")
        assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="--lora-critic is 'none' in the checkpoint, 'frozen' here"):
        check_options({"rank": 8}, options(lora_critic="frozen"), "--resume run")  # a checkpoint from before


# ---- The scripts: resume == straight, with every option -------------------------------------------------

mappo, a2po = load_script("mappo_lora"), load_script("a2po_lora")
ALL_OPTIONS = dict(alternate=1, lora_bias=True, lora_critic="trained")


@pytest.mark.parametrize(
    "script, env, extra",
    [
        (mappo, "3m", ALL_OPTIONS),
        (mappo, "walker3x2", dict(lora_bias=True, lora_critic="frozen")),  # full-rank std, mean head, critic output
        (a2po, "3m", dict(alternate=1, lora_bias=True, lora_critic="frozen")),
    ],
    ids=["mappo-3m-all", "mappo-walker-bias-critic", "a2po-3m-all"],
)
def test_resume_with_options_equals_straight_run(tmp_path, script, env, extra):
    """Switch at 400 (iteration 2); with --alternate 1, iterations 2, 4, 6 train the adapters and 3, 5, 7
    the backbone, so the halves meet with both sets' Adam state in the checkpoint."""
    common = dict(rank=4, switch_step=400, **extra)
    straight = script.main(quick_args(script, tmp_path, env, "straight", total_timesteps=1600, **common))
    first = script.main(quick_args(script, tmp_path, env, "halves", total_timesteps=800, **common))
    halfway, _, _ = load_checkpoint(first)
    resumed = script.main(replace(quick_args(script, tmp_path, env, "x", total_timesteps=1600), resume=str(first)))
    a, a_adapters, _ = load_checkpoint(straight)
    b, b_adapters, _ = load_checkpoint(resumed)
    assert a["global_step"] == b["global_step"] == 1600 and a["switch_iteration"] == b["switch_iteration"] == 2
    assert a["lora"]["bias"] and a["lora"]["critic"] == extra["lora_critic"]
    assert any(k.startswith("lora.layers.") for k in a["critic"])
    assert ("lora.layers.5.lora_delta" in a["critic"]) == (env == "walker3x2")  # --lora-full-rank narrow there
    assert {"obs_norm", "gru_norm"} <= set(a_adapters) and "bias_delta" in a_adapters["fc1"]
    for part in ("actor", "critic"):
        assert a[part].keys() == b[part].keys()
        for key, value in a[part].items():
            assert torch.equal(value, b[part][key]), (part, key)
    for layer, entry in a_adapters.items():
        assert entry.keys() == b_adapters[layer].keys()
        for key, value in entry.items():
            assert torch.equal(value, b_adapters[layer][key]) if key != "alpha" else value == b_adapters[layer][key]
    for name in ("actor_optimizer", "critic_optimizer"):
        assert len(a[name]["param_groups"]) == (2 if name == "critic_optimizer" or extra.get("alternate") else 1)
    rows = read_csv(straight)
    assert last(rows, "lora/switch_max_output_diff") < 1e-5
    resumed_rows = read_csv(resumed, "progress_resumed_at_800.csv")
    for key in ("losses/policy_loss", "losses/value_loss", "params/trainable"):
        assert last(rows, key) == last(resumed_rows, key), key
    backbone_moved = any(not torch.equal(v, a["actor"][k]) for k, v in halfway["actor"].items())
    if extra.get("alternate"):  # iterations 2, 4, 6 train the adapters, 3, 5, 7 the backbone
        assert [float(r["lora/trains_backbone"]) for r in rows[2:]] == [0, 1] * 3
        assert backbone_moved
    else:  # the backbone stays frozen; the actor trains its adapters and bias deltas only
        assert not backbone_moved
        adapter_sizes = sum(v.numel() for e in a_adapters.values() for k, v in e.items() if k != "alpha")
        assert last(rows, "params/actor_trainable") == adapter_sizes


def test_resume_asking_for_another_option_is_a_one_line_error(tmp_path):
    run_dir = mappo.main(quick_args(mappo, tmp_path, "3m", "plain", rank=4, switch_step=200, total_timesteps=400))
    with pytest.raises(ConfigError, match="the run was made with --lora-bias False, not True"):
        mappo.main(replace(quick_args(mappo, tmp_path, "3m", "x"), resume=str(run_dir), lora_bias=True))
    result = subprocess.run(
        [sys.executable, str(ROOT / "algos" / "mappo_lora.py"), "--resume", str(run_dir), "--lora-critic", "frozen"],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 1
    assert result.stderr.strip().count("\n") == 0
    assert result.stderr.startswith(f"error: --resume {run_dir}: the run was made with --lora-critic 'none', not "
                                    "'frozen'")


def test_options_need_a_phase_2(tmp_path):
    for flag in (dict(alternate=2), dict(lora_bias=True), dict(lora_critic="frozen")):
        with pytest.raises(ConfigError, match="they need --rank > 0"):
            mappo.main(quick_args(mappo, tmp_path, "3m", "no-rank", **flag))
    with pytest.raises(ConfigError, match="--alternate must be >= 0"):
        mappo.main(quick_args(mappo, tmp_path, "3m", "negative", rank=4, alternate=-1))
