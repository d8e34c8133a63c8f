"""sb3_lorasa/analysis.py: norms against closed forms, the paper's sparsity definition, distances."""

import math

import numpy as np
import pytest
import torch
from torch import nn

from sb3_lorasa.analysis import (
    action_distances,
    collect_actions,
    delta_spectra,
    energy_rank,
    layer_norms,
    load_actor,
    pairwise_wasserstein,
    sparsity_comparison,
    sparsity_curve,
    weight_values,
)
from sb3_lorasa.checkpoints import save_checkpoint
from sb3_lorasa.lora import AgentLinear, add_lora, lora_state_dict
from sb3_lorasa.networks import ACTOR_LAYERS, RecurrentActor
from sb3_lorasa.vec_envs import EnvSpec, make_array_env


class Holder(nn.Module):
    def __init__(self, layer: AgentLinear) -> None:
        super().__init__()
        self.layer = layer


def hand_built(n_groups: int = 1, group_of_agent=None) -> AgentLinear:
    """in 3, out 2, 2 agents, rank 1, alpha 2 (scaling 2), with round-number norms."""
    layer = AgentLinear(3, 2, n_agents=2, n_groups=n_groups, group_of_agent=group_of_agent)
    layer.add_lora(1, alpha=2.0)
    with torch.no_grad():
        layer.weight[0] = torch.tensor([[1.0, 2.0, 0.0], [0.0, 0.0, 2.0]])  # ||W|| = 3
        if n_groups == 2:
            layer.weight[1] = torch.tensor([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0]])  # ||W|| = 4
        layer.lora_A[0] = torch.tensor([[1.0, 0.0, 0.0]])
        layer.lora_B[0] = torch.tensor([[1.0], [0.0]])  # dW_0 = 2 [[1,0,0],[0,0,0]], norm 2
        layer.lora_A[1] = torch.tensor([[0.0, 3.0, 4.0]])
        layer.lora_B[1] = torch.tensor([[0.0], [1.0]])  # dW_1 = 2 [[0,0,0],[0,3,4]], norm 10
    return layer


def test_layer_norms_closed_form_shared_weight():
    norms = layer_norms(Holder(hand_built()))
    assert list(norms) == ["layer"]
    n = norms["layer"]
    # merged: W + dW_0 = [[3,2,0],[0,0,2]] (sqrt 17), W + dW_1 = [[1,2,0],[0,6,10]] (sqrt 141)
    assert n["shared"] == pytest.approx(3.0)
    assert n["delta"] == pytest.approx((2.0 + 10.0) / 2)
    assert n["merged"] == pytest.approx((math.sqrt(17) + math.sqrt(141)) / 2)
    assert n["rank"] == 1


def test_layer_norms_closed_form_grouped_weight():
    # agent 0 uses group 1, agent 1 uses group 0
    n = layer_norms(Holder(hand_built(n_groups=2, group_of_agent=[1, 0])))["layer"]
    assert n["shared"] == pytest.approx((4.0 + 3.0) / 2)
    assert n["delta"] == pytest.approx(6.0)
    # W[1] + dW_0 = [[2,0,0],[0,4,0]] (sqrt 20), W[0] + dW_1 = [[1,2,0],[0,6,10]] (sqrt 141)
    assert n["merged"] == pytest.approx((math.sqrt(20) + math.sqrt(141)) / 2)


def test_energy_rank_closed_form():
    spectra = np.array([[3.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [2.0, 2.0, 1.0]])
    # 9 of 10 is exactly 90%; equal values need all three; a zero delta has rank 0; 8 of 9 < 90%
    assert energy_rank(spectra).tolist() == [1, 3, 0, 3]
    assert energy_rank(spectra, energy=0.85).tolist() == [1, 3, 0, 2]
    with pytest.raises(ValueError, match="energy"):
        energy_rank(spectra, energy=0.0)


def test_delta_spectra_of_known_deltas():
    low = hand_built()  # dW_0 = 2 [[1,0,0],[0,0,0]] (singular values 2, 0), dW_1 = 2 [[0,0,0],[0,3,4]] (10, 0)
    full = AgentLinear(2, 2, n_agents=2, bias=False)
    full.add_lora(8, full_rank=True)
    with torch.no_grad():
        full.lora_delta[0] = torch.tensor([[3.0, 0.0], [0.0, 1.0]])  # singular values 3, 1: 90% at rank 1
        full.lora_delta[1] = torch.tensor([[1.0, 0.0], [0.0, -1.0]])  # 1, 1: rank 2
    holder = nn.Module()
    holder.low, holder.full, holder.plain = low, full, AgentLinear(2, 2, n_agents=2)
    spectra = delta_spectra(holder)
    assert list(spectra) == ["low", "full"]  # layers without adapters are left out
    np.testing.assert_allclose(spectra["low"]["singular_values"], [[2.0, 0.0], [10.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(spectra["full"]["singular_values"], [[3.0, 1.0], [1.0, 1.0]], rtol=1e-12)
    assert spectra["low"]["energy_rank"].tolist() == [1, 1] and spectra["low"]["rank"] == 1
    assert spectra["full"]["energy_rank"].tolist() == [1, 2] and spectra["full"]["rank"] == 0


def small_actor(discrete: bool = True, sharing: str = "ps") -> RecurrentActor:
    torch.manual_seed(0)
    return RecurrentActor(obs_dim=5, n_agents=3, action_dim=4, discrete=discrete, hidden_size=8, sharing=sharing)


@pytest.mark.parametrize("sharing", ["ps", "nps"])
def test_delta_norms_zero_right_after_add_lora(sharing):
    actor = small_actor(sharing=sharing)
    before = layer_norms(actor)
    assert list(before) == list(ACTOR_LAYERS)
    add_lora(actor, rank=2)
    after = layer_norms(actor)
    for name in ACTOR_LAYERS:
        assert after[name]["delta"] == 0.0
        assert after[name]["merged"] == pytest.approx(after[name]["shared"])
        assert after[name]["shared"] == pytest.approx(before[name]["shared"])
        assert after[name]["rank"] == 2 and before[name]["rank"] == 0
    expected_fc1 = float(torch.linalg.matrix_norm(actor.fc1.weight.detach(), "fro").mean())
    assert after["fc1"]["shared"] == pytest.approx(expected_fc1)


def test_sparsity_curve_exact_percentages():
    values = np.array([-4.0, 0.0, 1.0, 2.0, 3.0])  # |values| = 0, 1, 2, 3, 4
    thresholds, percent = sparsity_curve(values, n_thresholds=5)
    np.testing.assert_array_equal(thresholds, [0.0, 1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(percent, [100.0, 80.0, 60.0, 40.0, 20.0])

    thresholds, percent = sparsity_curve(values)  # the paper's 100 thresholds, min and max included
    assert thresholds.shape == percent.shape == (100,)
    assert thresholds[0] == 0.0 and thresholds[-1] == 4.0
    assert percent[0] == 100.0 and percent[-1] == pytest.approx(20.0)
    reference = [(np.abs(values) >= t).mean() * 100 for t in thresholds]  # the caption's formula
    np.testing.assert_allclose(percent, reference)
    assert np.all(np.diff(percent) <= 0)


def test_sparsity_curve_ties_tensor_input_and_given_thresholds():
    values = torch.tensor([[0.5, -5.0], [5.0, -0.5]])  # two entries equal the max
    thresholds, percent = sparsity_curve(values, n_thresholds=3)
    np.testing.assert_allclose(thresholds, [0.5, 2.75, 5.0])
    np.testing.assert_allclose(percent, [100.0, 50.0, 50.0])
    _, percent = sparsity_curve(values, thresholds=np.array([0.0, 1.0, 6.0]))
    np.testing.assert_allclose(percent, [100.0, 50.0, 0.0])
    with pytest.raises(ValueError):
        sparsity_curve(np.zeros(0))


def test_sparsity_comparison_shared_vs_delta():
    actor = small_actor()
    curves = sparsity_comparison(actor)
    assert set(curves) == {"shared"}  # no adapters yet
    add_lora(actor, rank=2)
    shared, delta = weight_values(actor)
    n_weights = sum(actor.get_submodule(name).weight.numel() for name in ACTOR_LAYERS)  # all 7 are adapted
    assert shared.size == n_weights  # PS: one shared copy
    assert delta.size == 3 * n_weights  # one delta per agent
    curves = sparsity_comparison(actor)
    thresholds, percent = curves["delta"]  # B = 0: all deltas are 0, so every threshold is 0
    assert np.all(thresholds == 0.0) and np.all(percent == 100.0)
    with torch.no_grad():
        actor.fc1.lora_B.fill_(1.0)
    shared_only_fc1, delta_fc1 = weight_values(actor, ["fc1"])
    assert shared_only_fc1.size == actor.fc1.weight.numel() and np.any(delta_fc1 != 0)


def test_pairwise_wasserstein_known_values():
    same = np.array([0, 1, 1, 2])
    dist = pairwise_wasserstein([same, same.copy(), same + 1, np.zeros(0)])
    assert dist.shape == (4, 4)
    assert dist[0, 1] == 0.0  # identical agents
    assert dist[0, 2] == pytest.approx(1.0) and dist[1, 2] == pytest.approx(1.0)  # shifted by one action
    assert np.all(np.isnan(dist[3])) and np.all(np.isnan(dist[:, 3]))  # an agent without samples
    finite = dist[:3, :3]
    np.testing.assert_array_equal(finite, finite.T)
    np.testing.assert_array_equal(np.diag(finite), 0.0)

    rng = np.random.default_rng(0)
    base = rng.normal(size=(200, 2))
    shifted = base + np.array([1.0, 3.0])  # per-dimension distances 1 and 3
    dist = pairwise_wasserstein([base, shifted])
    assert dist[0, 1] == pytest.approx(2.0) and dist[1, 0] == dist[0, 1]
    with pytest.raises(ValueError):
        pairwise_wasserstein([base, np.zeros((5, 3))])


def test_action_distances_on_combat_env():
    torch.manual_seed(0)
    spec = EnvSpec.of(make_array_env("3m"))
    actor = RecurrentActor(spec.obs_dim, spec.n_agents, spec.action_dim, discrete=True, hidden_size=8)
    state = torch.get_rng_state()
    samples = collect_actions(actor, "3m", episodes=2, seed=3, max_steps=30)
    assert torch.equal(state, torch.get_rng_state())  # sampling does not touch the global RNG
    assert len(samples) == 3 and all(s.ndim == 1 and 0 < s.size <= 30 for s in samples)
    assert all(np.all(s >= 1) for s in samples)  # live agents never no-op (0): dead steps are dropped
    dist = action_distances(actor, "3m", episodes=2, seed=3, max_steps=30)
    assert dist.shape == (3, 3)
    np.testing.assert_array_equal(dist, dist.T)
    np.testing.assert_array_equal(np.diag(dist), 0.0)
    np.testing.assert_array_equal(dist, pairwise_wasserstein(samples))  # same seed, same actions
    greedy = collect_actions(actor, "3m", episodes=1, seed=3, deterministic=True, max_steps=10)
    assert all(s.size == 10 for s in greedy)


def test_load_actor_round_trip(tmp_path):
    actor = small_actor(sharing="nps")
    add_lora(actor, rank=2)
    with torch.no_grad():
        for p in (actor.fc2.lora_B, actor.head.lora_B):
            p.normal_()
    backbone = {
        "algo": "mappo",
        "arch": {"env": "x", "n_agents": 3, "obs_dim": 5, "state_dim": 1, "discrete": True, "action_dim": 4}
        | {"hidden_size": 8, "sharing": "nps", "clusters": None},
        "actor": {k: v for k, v in actor.state_dict().items() if ".lora_" not in k},
        "global_step": 7,
    }
    save_checkpoint(tmp_path, 7, backbone, lora_state_dict(actor), None)
    loaded, saved = load_actor(tmp_path)
    assert saved["global_step"] == 7
    for name, values in layer_norms(actor).items():
        assert layer_norms(loaded)[name] == pytest.approx(values)
    obs = torch.randn(4, 2, 3, 5)
    starts = torch.zeros(4, 2)
    expected, _, _ = actor(obs, actor.initial_state(2), starts)
    got, _, _ = loaded(obs, loaded.initial_state(2), starts)
    torch.testing.assert_close(got, expected)


def test_policy_analysis_prints_the_spectra_and_draws_them(tmp_path, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    import importlib.util

    from _scripts import ROOT, load_script, quick_args

    mappo = load_script("mappo_lora")
    run = mappo.main(quick_args(mappo, tmp_path, "3m", "lora", total_timesteps=400, rank=4, switch_step=200))
    spec = importlib.util.spec_from_file_location("policy_analysis", ROOT / "benchmarks" / "policy_analysis.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    figure = tmp_path / "spectra.png"
    monkeypatch.setattr("sys.argv", ["policy_analysis.py", "--checkpoint", str(run), "--episodes", "1",
                                     "--max-steps", "5", "--spectra-figure", str(figure)])
    capsys.readouterr()
    script.main()
    table = capsys.readouterr().out.split("## Spectra of the deltas")[1].split("##")[0]
    rows = [line for line in table.splitlines() if line.startswith("| fc1 ") or line.startswith("| head ")]
    assert len(rows) == 2 and all(" | 4 | " in row for row in rows)  # r = 4 on every adapted layer
    assert figure.stat().st_size > 1000
