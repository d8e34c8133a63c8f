"""The continuous-action head: state-independent std = 0.5 sigmoid(p), its per-agent adapter, tanh squashing."""

import copy
import math

import numpy as np
import pytest
import torch
from _tolerance import sum_tolerance
from stable_baselines3.common.distributions import DiagGaussianDistribution, SquashedDiagGaussianDistribution

from sb3_lorasa.checkpoints import load_backbone
from sb3_lorasa.distributions import action_distribution
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.lora import (
    add_lora,
    count_parameters,
    load_lora_state_dict,
    lora_parameters,
    lora_state_dict,
    merge_lora,
)
from sb3_lorasa.networks import STD_LOGIT_INIT, STD_SCALE, RecurrentActor
from sb3_lorasa.vec_envs import EnvSpec, to_env_actions

N, D, A, H = 3, 5, 2, 8


def actor(sharing: str = "ps", squash: bool = True) -> RecurrentActor:
    torch.manual_seed(0)
    return RecurrentActor(D, N, A, discrete=False, hidden_size=H, sharing=sharing, squash=squash)


def inputs(T: int = 4, B: int = 2):
    torch.manual_seed(1)
    return torch.randn(T, B, N, D), torch.zeros(B, N, H), torch.zeros(T, B)


def test_std_is_state_independent_and_starts_at_0_37():
    policy = actor()
    obs, h0, starts = inputs()
    mean_a, log_std_a, _ = policy(obs, h0, starts)
    mean_b, log_std_b, _ = policy(obs * 3 + 1, h0, starts)
    assert not torch.allclose(mean_a, mean_b)
    assert log_std_a.shape == mean_a.shape
    torch.testing.assert_close(log_std_a, log_std_b, rtol=0, atol=0)  # exact: the same ops on the same parameter
    expected = STD_SCALE / (1 + math.exp(-STD_LOGIT_INIT))  # 0.5 sigmoid(1) = 0.366
    # A few float32 elementwise ops (sigmoid, scale, log, exp): a few rounding steps of 0.37.
    torch.testing.assert_close(log_std_a.exp(), torch.full_like(log_std_a, expected), **sum_tolerance(4, 0.5))


def test_std_stays_inside_0_and_0_5():
    policy = actor()
    with torch.no_grad():
        policy.head.std_logit.weight.copy_(torch.tensor([-50.0, 50.0]).reshape(1, A, 1))
    _, log_std, _ = policy(*inputs())
    std = log_std.exp()
    assert torch.all(std > 0) and torch.all(std <= STD_SCALE)
    assert torch.isfinite(log_std).all()


@pytest.mark.parametrize("sharing", ["ps", "nps", "mtl"])
def test_std_has_one_parameter_per_head_group(sharing):
    groups = {"ps": 1, "nps": N, "mtl": N}[sharing]
    assert actor(sharing).head.std_logit.weight.shape == (groups, A, 1)


def test_std_adapter_is_per_agent_counted_merged_and_saved():
    policy = actor()
    obs, h0, starts = inputs()
    before = count_parameters(policy)
    rank = 3
    add_lora(policy, rank)
    per_agent = sum(rank * (layer.in_features + layer.out_features) for layer in _adapted(policy))
    assert count_parameters(policy, trainable_only=True) == N * per_agent
    assert count_parameters(policy) == before + N * per_agent
    std_layer = policy.head.std_logit
    assert std_layer.lora_A.shape == (N, rank, 1) and std_layer.lora_B.shape == (N, A, rank)  # r (1 + A) per agent

    _, log_std0, _ = policy(obs, h0, starts)
    torch.testing.assert_close(log_std0, policy(obs, h0, starts)[1])
    with torch.no_grad():
        for p in lora_parameters(policy):
            p.normal_()
    mean, log_std, _ = policy(obs, h0, starts)
    per_agent_std = log_std[0, 0]  # (N, A): the std is the same at every step but differs by agent
    assert not torch.allclose(per_agent_std[0], per_agent_std[1])
    torch.testing.assert_close(log_std, per_agent_std.expand_as(log_std))

    # Merged == unmerged is algebra: checked in float64, where an output of the D -> H -> GRU -> A
    # network over 4 steps adds about 4 (D + 4 H) terms of size below 10.
    policy64 = copy.deepcopy(policy).to(torch.float64)
    inputs64 = [t.to(torch.float64) for t in (obs, h0, starts)]
    merged_mean, merged_log_std, _ = merge_lora(policy64)(*inputs64)
    mean64, log_std64, _ = policy64(*inputs64)
    tol = sum_tolerance(terms=4 * (D + 4 * H), magnitude=10.0, dtype=torch.float64)
    torch.testing.assert_close(merged_mean, mean64, **tol)
    torch.testing.assert_close(merged_log_std, log_std64, **tol)

    state = lora_state_dict(policy)
    assert {"head.mean", "head.std_logit"} <= set(state)
    fresh = actor()
    load_backbone(fresh, {k: v for k, v in policy.state_dict().items() if ".lora_" not in k}, "test")
    load_lora_state_dict(fresh, state)
    torch.testing.assert_close(fresh(obs, h0, starts)[1], log_std, rtol=0, atol=0)  # same weights, same kernels


def test_std_adapter_gets_gradients_only_from_its_agent():
    policy = actor()
    add_lora(policy, 2)
    _, log_std, _ = policy(*inputs())
    log_std[..., 1, :].sum().backward()  # agent 1 only
    grad_B = policy.head.std_logit.lora_B.grad
    grad_A = policy.head.std_logit.lora_A.grad
    assert grad_B is not None and policy.head.std_logit.weight.grad is None  # backbone frozen
    # B starts at 0, so the first gradient reaches B (through A) and only agent 1's row of it.
    assert grad_B[1].abs().sum() > 0
    assert grad_B[0].abs().sum() == 0 and grad_B[2].abs().sum() == 0
    assert grad_A.abs().sum() == 0


def _adapted(module):
    return [m for m in module.modules() if getattr(m, "lora_A", None) is not None]


def test_squashed_ratio_equals_gaussian_ratio_on_stored_pre_tanh_actions():
    """With the pre-tanh sample u stored, the squashed log-prob is log N(u) - sum log(1 - tanh(u)^2):
    the Jacobian term does not depend on the policy, so PPO's ratio is the Gaussian one."""
    torch.manual_seed(0)
    u = torch.randn(64, A) * 2
    old_mean, new_mean = torch.randn(64, A), torch.randn(64, A)
    old_log_std, new_log_std = torch.full((64, A), -1.0), torch.full((64, A), -0.7)

    def squashed(mean, log_std):
        dist = SquashedDiagGaussianDistribution(A).proba_distribution(mean, log_std)
        return dist.log_prob(torch.tanh(u), gaussian_actions=u)  # SB3's reference squashed log-prob

    def ours(mean, log_std):
        return action_distribution(mean, log_std, None).log_prob(u)

    # Compared as log-ratios (an absolute error in log r is the relative error of r): two log-probs of
    # about 3 terms per dim, each below 40 in size (|u| up to 8 puts log(1 - tanh(u)^2 + 1e-6) near -14
    # and (u - m)^2 / 2 s^2 up to about 35 at s = e^-1).
    squashed_log_ratio = squashed(new_mean, new_log_std) - squashed(old_mean, old_log_std)
    our_log_ratio = ours(new_mean, new_log_std) - ours(old_mean, old_log_std)
    torch.testing.assert_close(our_log_ratio, squashed_log_ratio, **sum_tolerance(terms=2 * 3 * A, magnitude=40.0))


def test_stored_pre_tanh_actions_keep_log_probs_finite_at_the_bounds():
    """Recovering u = atanh(a) from a saturated action breaks (|u| ~ 9 gives a = 1.0 in float32);
    the stored u keeps an exact, finite log-prob."""
    mean, log_std = torch.zeros(1, A), torch.full((1, A), math.log(0.3))
    u = torch.tensor([[9.5, -12.0]])
    assert torch.isinf(torch.atanh(torch.tanh(u))).all()
    ours = action_distribution(mean, log_std, None).log_prob(u)
    reference = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
    # About 3 terms per dim of size up to (12 / 0.3)^2 / 2 = 800.
    torch.testing.assert_close(ours, reference, **sum_tolerance(terms=3 * A, magnitude=800.0))
    assert torch.isfinite(ours).all()


def test_env_actions_squash_to_the_bounds_or_clip():
    spec = EnvSpec(1, D, 1, False, 2, np.array([-0.4, -1.0], np.float32), np.array([0.4, 1.0], np.float32))
    u = torch.tensor([[[0.0, 0.0], [20.0, -20.0], [0.5, 3.0]]])
    squashed = to_env_actions(u, spec, squash=True)
    # float32 tanh and scaling against float64 references: a few float32 rounding steps of values below 1.
    tol = sum_tolerance(terms=4, magnitude=1.0)
    np.testing.assert_allclose(squashed[0, 0], [0.0, 0.0], **tol)
    np.testing.assert_allclose(squashed[0, 1], [0.4, -1.0], **tol)
    np.testing.assert_allclose(squashed[0, 2], [0.4 * np.tanh(0.5), np.tanh(3.0)], **tol)
    clipped = to_env_actions(u, spec, squash=False)
    np.testing.assert_allclose(clipped[0, 2], [0.4, 1.0], **tol)  # the float32 bounds themselves
    np.testing.assert_allclose(clipped[0, 1], [0.4, -1.0], **tol)


def test_deterministic_action_is_the_mean():
    mean, log_std = torch.randn(4, A), torch.full((4, A), -1.0)
    dist = action_distribution(mean, log_std, None)
    assert isinstance(dist, DiagGaussianDistribution)
    torch.testing.assert_close(dist.get_actions(deterministic=True), mean)


def test_load_backbone_refuses_another_head_layout():
    old_layout = {k.replace("head.mean.", "head."): v for k, v in actor().state_dict().items()}
    old_layout.pop("head.std_logit.weight")
    old_layout.pop("head.std_logit.group_of_agent")
    with pytest.raises(ConfigError, match="do not fit this architecture"):
        load_backbone(actor(), old_layout, "--checkpoint x")
    wrong_shape = actor().state_dict()
    wrong_shape["head.mean.weight"] = torch.zeros(1, A + 1, H)
    with pytest.raises(ConfigError, match="do not fit this architecture"):
        load_backbone(actor(), wrong_shape, "--checkpoint x")
