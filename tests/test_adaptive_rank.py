"""`--lora-target-rank` (sb3_lorasa/adaptive_rank.py): AdaLoRA-style adapters P diag(s m) Q, pruned by importance.

The policy is unchanged at the switch, merged equals unmerged (float64), only P, s and Q train (each
agent's only from its own outputs) and a masked singular value never changes again, the
orthogonality penalty is zero exactly for orthonormal P and Q, the schedule reaches the budget at
its end and never exceeds the initial total, pruning removes the lowest scores of a hand-made
example, the counts are r (in + out + 1) per layer and agent, checkpoints round-trip, and a resumed
run equals a straight one bit for bit in both scripts.
"""

import copy
import math
import os
import signal
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from _scripts import last, load_script, quick_args, read_csv
from _tolerance import sum_tolerance

# the sizes and helpers of the other phase-2 options' tests
from test_beyond import HIDDEN, OBS, RANK, N, actor_inputs, make_actor, perturb  # noqa: E402
from torch import nn

from sb3_lorasa.adaptive_rank import (
    BETA1,
    BETA2,
    FINAL,
    WARMUP,
    kept_ranks,
    orthogonality_penalty,
    phase2_progress,
    prune_to_budget,
    rank_budget,
    svd_layers,
    update_importance,
)
from sb3_lorasa.beyond import check_options
from sb3_lorasa.checkpoints import load_actor, load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.lora import (
    AgentLinear,
    add_lora,
    agent_layers,
    count_parameters,
    load_lora_state_dict,
    lora_parameters,
    lora_state_dict,
    merge_lora,
)
from sb3_lorasa.networks import full_rank_layers

F64 = torch.float64
# As tests/test_beyond.py: an actor output over 4 steps adds about 4 (OBS + 4 x 16) terms of size below 10.
ACTOR_TOL = sum_tolerance(terms=4 * (OBS + 4 * HIDDEN), magnitude=10.0, dtype=F64)
PHASE2 = [("peft", "none"), ("authors", "narrow")]


def svd_actor(init: str = "authors", full: str = "narrow", discrete: bool = False, bias: bool = False):
    actor = make_actor(discrete)
    add_lora(actor, RANK, None, None, init, full_rank_layers(actor, RANK, full, None), bias=bias, svd=True)
    return actor


def wide(layer: AgentLinear) -> bool:
    return RANK < min(layer.in_features, layer.out_features)


# ---- The SVD form: unchanged at the switch, merged == unmerged ----------------------------------------


@pytest.mark.parametrize("init, full", PHASE2)
@pytest.mark.parametrize("discrete", [False, True])
def test_svd_form_leaves_the_policy_unchanged_and_merges(init, full, discrete):
    actor = make_actor(discrete).to(F64)
    obs, h0, starts = actor_inputs(F64)
    with torch.no_grad():
        before = actor(obs, h0, starts)
        add_lora(actor, RANK, None, None, init, full_rank_layers(actor, RANK, full, None), svd=True)
        after = actor(obs, h0, starts)
    for a, b in zip(after, before, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b, **ACTOR_TOL)
    layers = agent_layers(actor)
    assert set(svd_layers(actor)) == {name for name, layer in layers.items() if wide(layer)}
    assert {"fc1", "fc2", "gru.input_proj"} <= set(svd_layers(actor))
    for name, layer in layers.items():  # narrow layers keep what --lora-full-rank gives them
        if not wide(layer):
            assert layer.lora_s is None and (layer.lora_delta is not None) == (full == "narrow"), name
    perturb(lora_parameters(actor))
    with torch.no_grad():  # some singular values pruned, as prune_to_budget leaves them
        for layer in svd_layers(actor).values():
            layer.lora_mask[0, :3] = False
            layer.lora_s.masked_fill_(~layer.lora_mask, 0.0)
    unmerged_train = actor(obs, h0, starts)  # under autograd: the (T, B, N) layout
    merged = merge_lora(actor)
    assert not any(layer.adapted or layer.lora_mask is not None for layer in agent_layers(merged).values())
    assert not any(".lora_" in key for key in merged.state_dict())
    with torch.no_grad():
        unmerged, merged_out = actor(obs, h0, starts), merged(obs, h0, starts)
    for a, b, c in zip(merged_out, unmerged, unmerged_train, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b, **ACTOR_TOL)
            torch.testing.assert_close(a, c.detach(), **ACTOR_TOL)
    agents = torch.tensor([2, 0])  # A2PO's turn: a subset of columns gets exactly its columns' weights
    with torch.no_grad():
        part = actor(obs[:, :, agents], h0[:, agents], starts, agents)
    columns = (unmerged[0][:, :, agents], None if unmerged[1] is None else unmerged[1][:, :, agents],
               unmerged[2][:, agents])
    for a, b in zip(part, columns, strict=True):
        if a is not None:
            torch.testing.assert_close(a, b, **ACTOR_TOL)


def test_delta_is_p_diag_s_q():
    actor = svd_actor()
    perturb(lora_parameters(actor))
    layer = actor.fc2
    with torch.no_grad():
        layer.lora_mask[1, 2] = False
        P, s, Q = layer.lora_B.double(), (layer.lora_s * layer.lora_mask).double(), layer.lora_A.double()
        expected = torch.stack([layer.scaling * P[i] @ torch.diag(s[i]) @ Q[i] for i in range(N)])
        torch.testing.assert_close(layer.delta_weight().double(), expected, **sum_tolerance(RANK, 1.0))


# ---- What trains: P, s and Q; a masked s never changes ---------------------------------------------------


def test_only_p_s_q_train_and_masked_values_never_change():
    actor = svd_actor("authors", "narrow", bias=False)
    svd = svd_layers(actor)
    names = {name for name, p in actor.named_parameters() if p.requires_grad}
    expected = {f"{n}.lora_{x}" for n in svd for x in ("A", "B", "s")}
    expected |= {f"{n}.lora_delta" for n, layer in agent_layers(actor).items() if not wide(layer)}
    assert names == expected
    before = copy.deepcopy(actor.state_dict())
    optimizer = torch.optim.Adam(lora_parameters(actor), lr=1e-2, eps=1e-5)

    def step(agents: torch.Tensor | None = None, penalty: bool = True) -> None:
        optimizer.zero_grad()
        out, log_std, _ = actor(*actor_inputs())
        if agents is not None:
            out, log_std = out[..., agents, :], log_std[..., agents, :]
        loss = out.pow(2).sum() + log_std.sum()
        (loss + orthogonality_penalty(actor, agents) if penalty else loss).backward()
        optimizer.step()
        update_importance(actor, agents)

    step(penalty=False)  # s = 0 at the switch: only s gets a gradient from the policy, P and Q none yet
    for layer in svd.values():
        assert layer.lora_s.grad.abs().min() > 0
        assert not layer.lora_B.grad.any() and not layer.lora_A.grad.any()
    step()
    prune_to_budget(actor, optimizer, target_rank=3, progress=1.0)  # 24 of 8 x 3 x 5 values kept
    assert sum(int(layer.lora_mask.sum()) for layer in svd.values()) == 3 * N * len(svd)
    masked = {n: ~layer.lora_mask.clone() for n, layer in svd.items()}
    for _ in range(3):
        step()
        for n, layer in svd.items():
            assert torch.all(layer.lora_s[masked[n]] == 0), n  # masked: zero, no gradient, never updated
            assert torch.all(layer.lora_s.grad[masked[n]] == 0), n
    step(torch.tensor([0]))  # agent 0's outputs and penalty only
    for name, p in actor.named_parameters():
        if p.requires_grad:
            assert torch.all(p.grad[1:] == 0), name  # agents 1 and 2 get nothing from agent 0's loss
        else:
            assert p.grad is None, name
    after = actor.state_dict()
    for key, value in before.items():
        if key.rsplit(".", 1)[-1] not in {"lora_A", "lora_B", "lora_s", "lora_delta", "lora_mask", "lora_importance",
                                          "lora_uncertainty"}:
            assert torch.equal(value, after[key]), key  # the backbone did not move


# ---- The orthogonality penalty -------------------------------------------------------------------------


def penalty(actor: nn.Module, agents: torch.Tensor | None = None) -> float:
    with torch.no_grad():
        return float(orthogonality_penalty(actor, agents))


def test_orthogonality_penalty_is_zero_for_orthonormal_p_and_q_and_positive_otherwise():
    actor = svd_actor().to(F64)
    # nn.init.orthogonal_ in float32: each entry of P^T P - I is a sum of up to 3 x HIDDEN float32 roundings
    entry = sum_tolerance(3 * HIDDEN, 1.0)["atol"]
    assert 0 <= penalty(actor) < 2 * RANK**2 * entry**2
    with torch.no_grad():
        for layer in svd_layers(actor).values():  # exactly orthonormal: columns / rows of the identity
            layer.lora_B.copy_(torch.eye(layer.out_features, RANK, dtype=F64).expand_as(layer.lora_B))
            layer.lora_A.copy_(torch.eye(RANK, layer.in_features, dtype=F64).expand_as(layer.lora_A))
    assert penalty(actor) == 0.0
    with torch.no_grad():
        actor.fc2.lora_B[1, 0, 0] = 2.0  # agent 1: P's column 0 is 2 e_0: (4 - 1)^2 = 9
        actor.fc2.lora_A[1, 0, 1] = 1.0  # Q's row 0 is e_0 + e_1: (2 - 1)^2, and 1^2 twice off the diagonal: 3
    n_terms = N * len(svd_layers(actor))
    assert penalty(actor) == pytest.approx(12.0 / n_terms, rel=1e-12)
    assert penalty(actor, torch.tensor([1])) == pytest.approx(12.0 / len(svd_layers(actor)))
    assert penalty(actor, torch.tensor([0, 2])) == 0.0
    assert penalty(make_actor()) == 0.0  # no SVD-form layers


# ---- The schedule and the pruning -------------------------------------------------------------------------


@pytest.mark.parametrize("initial, final", [(84, 42), (96, 48), (448, 8), (10, 10), (7, 0)])
def test_schedule_reaches_the_budget_at_its_end_and_never_exceeds_the_initial_total(initial, final):
    progress = np.linspace(0, 1, 2001)
    budgets = [rank_budget(p, initial, final) for p in progress]
    assert all(isinstance(b, int) for b in budgets)
    assert all(final <= b <= initial for b in budgets)
    assert all(a >= b for a, b in zip(budgets, budgets[1:], strict=False))  # non-increasing
    assert all(b == initial for p, b in zip(progress, budgets, strict=True) if p <= WARMUP)
    assert all(b == final for p, b in zip(progress, budgets, strict=True) if p >= 1 - FINAL)
    assert rank_budget(1 - FINAL, initial, final) == final
    assert rank_budget(1.0, initial, final) == final


def test_schedule_is_cubic_in_between():
    middle = WARMUP + 0.5 * (1 - FINAL - WARMUP)  # half way: (1 - 1/2)^3 of the gap is left
    assert rank_budget(middle, 84, 42) == 42 + math.floor(42 / 8)
    assert phase2_progress(3, 2, 2000, 200) == 1 / 8  # 10 iterations, phase 2 from iteration 2
    assert phase2_progress(10, 2, 2000, 200) == 1.0
    assert phase2_progress(5, 0, 950, 200) == 1.0  # ceil(950 / 200) = 5 iterations


def two_layers(rank: int = 3) -> nn.Module:
    torch.manual_seed(4)
    module = nn.ModuleDict({"a": AgentLinear(6, 5, 2), "b": AgentLinear(4, 7, 2)})
    for layer in module.values():
        layer.add_lora(rank, svd=True)
    return module


def test_update_importance_is_smoothed_sensitivity_and_uncertainty():
    module = two_layers()
    layer = module["a"]
    s = torch.tensor([[1.0, -2.0, 0.5], [0.0, 3.0, -1.0]])
    grads = [torch.tensor([[0.5, 0.25, -2.0], [1.0, -1.0, 1.0]]), torch.tensor([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])]
    with torch.no_grad():
        layer.lora_s.copy_(s)
    importance, uncertainty = torch.zeros(2, 3), torch.zeros(2, 3)
    for grad in grads:
        layer.lora_s.grad = grad.clone()
        update_importance(module)
        sensitivity = (s * grad).abs()
        importance = BETA1 * importance + (1 - BETA1) * sensitivity
        uncertainty = BETA2 * uncertainty + (1 - BETA2) * (sensitivity - importance).abs()
        torch.testing.assert_close(layer.lora_importance, importance, rtol=0, atol=0)
        torch.testing.assert_close(layer.lora_uncertainty, uncertainty, rtol=0, atol=0)
    assert not module["b"].lora_importance.any()  # no gradient: its importance waits
    layer.lora_s.grad = torch.ones(2, 3)
    update_importance(module, torch.tensor([1]))  # A2PO's turn of agent 1: agent 0's state stays
    torch.testing.assert_close(layer.lora_importance[0], importance[0], rtol=0, atol=0)
    assert not torch.equal(layer.lora_importance[1], importance[1])


def test_pruning_removes_the_lowest_importance_values():
    module = two_layers()
    scores = {  # importance x uncertainty, set by hand: 12 values over 2 layers x 2 agents
        "a": torch.tensor([[9.0, 1.0, 5.0], [0.5, 7.0, 3.0]]),
        "b": torch.tensor([[2.0, 8.0, 0.25], [6.0, 4.0, 10.0]]),
    }
    optimizer = torch.optim.Adam(lora_parameters(module), lr=1e-2)
    with torch.no_grad():
        for name, layer in module.items():
            layer.lora_importance.copy_(scores[name])
            layer.lora_uncertainty.fill_(1.0)
            layer.lora_s.fill_(0.3)
    loss = sum(layer.delta_weight().pow(2).sum() for layer in module.values())
    loss.backward()
    optimizer.step()  # Adam moments to be cleared for the masked values
    # budget 2 x 4 = 8 at the end (progress 1): the 4 lowest scores go (0.25, 0.5, 1, 2)
    assert prune_to_budget(module, optimizer, target_rank=2, progress=1.0) == 8
    assert module["a"].lora_mask.tolist() == [[True, False, True], [False, True, True]]
    assert module["b"].lora_mask.tolist() == [[False, True, False], [True, True, True]]
    for layer in module.values():
        assert torch.all(layer.lora_s[~layer.lora_mask] == 0) and torch.all(layer.lora_s[layer.lora_mask] != 0)
        state = optimizer.state[layer.lora_s]
        for key in ("exp_avg", "exp_avg_sq"):
            assert torch.all(state[key][~layer.lora_mask] == 0), key
        assert torch.all(state["exp_avg_sq"][layer.lora_mask] > 0)
    assert {n: v["kept"].tolist() for n, v in kept_ranks(module).items()} == {"a": [2, 2], "b": [1, 3]}
    with torch.no_grad():  # pruning is permanent: a masked value's new importance does not bring it back
        module["a"].lora_importance[0, 1] = 100.0
    assert prune_to_budget(module, optimizer, target_rank=1, progress=1.0) == 4  # next lowest: 3, 4, 5, 6
    assert module["a"].lora_mask.tolist() == [[True, False, False], [False, True, False]]
    assert module["b"].lora_mask.tolist() == [[False, True, False], [False, False, True]]
    assert prune_to_budget(module, optimizer, target_rank=1, progress=0.0) == 12  # the budget rises: nothing back
    assert sum(int(layer.lora_mask.sum()) for layer in module.values()) == 4


# ---- Counts, checkpoints --------------------------------------------------------------------------------


@pytest.mark.parametrize("full", ["none", "narrow"])
def test_counts_are_r_in_out_plus_one_per_layer_and_agent(full):
    actor = svd_actor("peft", full)
    layers = agent_layers(actor)
    svd = sum(RANK * (layer.in_features + layer.out_features + 1) for layer in layers.values() if wide(layer))
    narrow = sum(layer.out_features * layer.in_features if full == "narrow"
                 else RANK * (layer.in_features + layer.out_features) for layer in layers.values() if not wide(layer))
    assert count_parameters(actor, trainable_only=True) == N * (svd + narrow)
    kept = kept_ranks(actor)
    assert list(kept) == list(svd_layers(actor))
    assert all(v["rank"] == RANK and v["kept"].tolist() == [RANK] * N for v in kept.values())


def test_svd_adapters_round_trip_and_mismatches_are_one_line_errors():
    actor = svd_actor("authors", "narrow", bias=True)
    perturb(lora_parameters(actor))
    with torch.no_grad():
        for layer in svd_layers(actor).values():
            layer.lora_importance.uniform_()
            layer.lora_uncertainty.uniform_()
            layer.lora_mask[2, 1:4] = False
    state = lora_state_dict(actor)
    assert set(state["fc1"]) == {"lora_A", "lora_B", "lora_s", "mask", "importance", "uncertainty", "alpha",
                                 "bias_delta"}
    assert "lora_s" not in state["head.mean"]
    fresh = load_lora_state_dict(make_actor(), state)
    with torch.no_grad():
        for a, b in zip(fresh(*actor_inputs()), actor(*actor_inputs()), strict=True):
            assert torch.equal(a, b)
    for name, layer in svd_layers(actor).items():
        other = agent_layers(fresh)[name]
        for key in ("lora_s", "lora_mask", "lora_importance", "lora_uncertainty", "lora_A", "lora_B"):
            assert torch.equal(getattr(layer, key), getattr(other, key)), (name, key)
    assert count_parameters(fresh, trainable_only=True) == count_parameters(actor, trainable_only=True)

    plain = make_actor()
    add_lora(plain, RANK, None, None, "authors", full_rank_layers(plain, RANK, "narrow", None), bias=True)
    messages = []
    for module, file in ((plain, state), (svd_actor("authors", "narrow", bias=True), lora_state_dict(plain))):
        with pytest.raises(ValueError) as err:
            load_lora_state_dict(module, file)
        messages.append(str(err.value))
    assert "layer 'fc1': the file has an adapter in SVD form (--lora-target-rank), the module a rank-r product" \
        in messages[0]
    assert "layer 'fc1': the module has an adapter in SVD form (--lora-target-rank), the file a rank-r product" \
        in messages[1]
    assert all("\n" not in m for m in messages)
    record = {"rank": 8, "target_rank": 4}
    check_options(record, phase2_options(lora_target_rank=4), "--resume run")
    with pytest.raises(ConfigError, match="--lora-target-rank is 4 in the checkpoint, 0 here"):
        check_options(record, phase2_options(), "--resume run")
    with pytest.raises(ConfigError, match="--lora-target-rank is 0 in the checkpoint, 2 here"):
        check_options({"rank": 8}, phase2_options(lora_target_rank=2), "--resume run")  # a checkpoint from before


def phase2_options(**overrides) -> SimpleNamespace:
    """The phase-2 options `check_options` reads, all off but `overrides`."""
    return SimpleNamespace(**{"alternate": 0, "lora_bias": False, "lora_critic": "none", "lora_target_rank": 0,
                              **overrides})


# ---- The scripts: resume == straight, the kept ranks in the logs and the checkpoint -------------------------

mappo, a2po = load_script("mappo_lora"), load_script("a2po_lora")


def interrupt_after(script, monkeypatch, iterations: int) -> None:
    """Send this process a SIGINT (Ctrl-C) after the run's `iterations`-th iteration: the script saves at
    the end of it and stops."""
    calls = []
    show_progress = script.show_progress

    def show(*args) -> None:
        show_progress(*args)
        calls.append(1)
        if len(calls) == iterations:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(script, "show_progress", show)


@pytest.mark.parametrize(
    "script, extra",
    [(mappo, {}), (a2po, dict(alternate=1, lora_bias=True, lora_critic="frozen"))],
    ids=["mappo-3m", "a2po-3m-alternate-bias-critic"],
)
def test_resume_with_adaptive_rank_equals_straight_run(tmp_path, monkeypatch, script, extra):
    """Switch at 400 (iteration 2) of 1600 (8 iterations): phase 2 has 6, pruning starts after the first
    (progress 1/6 > WARMUP) and the budget, 2 x (7 layers x 3 agents) = 42 of 84, holds from the 5th on
    (progress 5/6 >= 1 - FINAL) at the latest. The schedule follows the run's --total-timesteps, so the
    first half is a 1600-step run stopped by Ctrl-C (SIGINT) at 800, mid-schedule, and then resumed."""
    common = dict(rank=4, switch_step=400, lora_target_rank=2, total_timesteps=1600, **extra)
    straight = script.main(quick_args(script, tmp_path, "3m", "straight", **common))
    interrupt_after(script, monkeypatch, iterations=4)
    first = script.main(quick_args(script, tmp_path, "3m", "halves", **common))
    assert load_checkpoint(first)[0]["global_step"] == 800
    monkeypatch.undo()
    resumed = script.main(replace(quick_args(script, tmp_path, "3m", "x", total_timesteps=1600), resume=str(first)))
    a, a_adapters, _ = load_checkpoint(straight)
    b, b_adapters, _ = load_checkpoint(resumed)
    assert a["global_step"] == b["global_step"] == 1600 and a["lora"]["target_rank"] == 2
    for part in ("actor", "critic"):
        assert a[part].keys() == b[part].keys()
        for key, value in a[part].items():
            assert torch.equal(value, b[part][key]), (part, key)
    for layer, entry in a_adapters.items():
        assert entry.keys() == b_adapters[layer].keys()
        for key, value in entry.items():
            assert torch.equal(value, b_adapters[layer][key]) if key != "alpha" else value == b_adapters[layer][key]
    assert {"lora_s", "mask", "importance", "uncertainty"} <= set(a_adapters["fc2"])
    assert a["actor_optimizer"]["state"].keys() == b["actor_optimizer"]["state"].keys()
    for i, state in a["actor_optimizer"]["state"].items():
        for key, value in state.items():
            assert torch.equal(value, b["actor_optimizer"]["state"][i][key]), (i, key)

    rows = read_csv(straight)
    assert last(rows, "lora/switch_max_output_diff") < 1e-5
    budgets = [int(r["lora/rank_budget"]) for r in rows if r.get("lora/rank_budget", "")]
    assert len(budgets) == 6 and budgets[0] < 84 and budgets == sorted(budgets, reverse=True)
    assert budgets[-2:] == [42, 42]
    actor, _ = load_actor(straight)
    kept = kept_ranks(actor)
    assert len(kept) == 7 and sum(int(v["kept"].sum()) for v in kept.values()) == 42  # the head too (9 actions)
    for name, v in kept.items():  # the logs show the mean over agents of the same ranks
        assert last(rows, f"lora/kept_rank/{name}") == pytest.approx(v["kept"].mean())
    resumed_rows = read_csv(resumed, "progress_resumed_at_800.csv")
    for key in ("losses/policy_loss", "losses/value_loss", "lora/rank_budget", "lora/orth_penalty"):
        assert last(rows, key) == last(resumed_rows, key), key


def test_adaptive_rank_flags_are_checked_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match="they need --rank > 0"):
        mappo.main(quick_args(mappo, tmp_path, "3m", "no-rank", lora_target_rank=2))
    with pytest.raises(ConfigError, match=r"--lora-target-rank must lie in \[0, --rank \(4\)\], got 5"):
        a2po.main(quick_args(a2po, tmp_path, "3m", "above", rank=4, lora_target_rank=5))
    with pytest.raises(ConfigError, match="--lora-orth-coef must be >= 0"):
        mappo.main(quick_args(mappo, tmp_path, "3m", "negative", rank=4, lora_target_rank=2, lora_orth_coef=-1.0))
    with pytest.raises(ConfigError, match=r"needs --rank \(16\) < --hidden-size \(16\)"):
        mappo.main(quick_args(mappo, tmp_path, "3m", "narrow", rank=16, hidden_size=16, lora_target_rank=2))
    run_dir = mappo.main(quick_args(mappo, tmp_path, "3m", "plain", rank=4, switch_step=200, total_timesteps=400))
    with pytest.raises(ConfigError, match="the run was made with --lora-target-rank 0, not 2"):
        mappo.main(replace(quick_args(mappo, tmp_path, "3m", "x"), resume=str(run_dir), lora_target_rank=2))
