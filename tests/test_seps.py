"""SePS: transitions of the initial policy, agent embeddings, k-means clusters, per-cluster networks."""

import numpy as np
import pytest
import torch

from sb3_lorasa.networks import ACTOR_LAYERS, RecurrentActor
from sb3_lorasa.seps import agent_embeddings, cluster_agents, collect_transitions, seps_clusters
from sb3_lorasa.vec_envs import EnvSpec, make_array_env, make_vec_env


@pytest.fixture(scope="module")
def transitions_2s3z():
    spec = EnvSpec.of(make_array_env("2s3z"))
    vec_env = make_vec_env("2s3z", 4, seed=0)
    transitions = collect_transitions(vec_env, spec, steps=200, seed=0)
    vec_env.close()
    return spec, transitions


def test_transitions_shapes_and_legal_actions(transitions_2s3z):
    spec, tr = transitions_2s3z
    assert tr["obs"].shape == tr["next_obs"].shape == (200, 4, spec.n_agents, spec.obs_dim)
    assert tr["actions"].shape == tr["rewards"].shape == tr["alive"].shape == (200, 4, spec.n_agents)
    chosen = np.take_along_axis(tr["action_masks"], tr["actions"][..., None], axis=-1)
    assert (chosen == 1).all()
    assert 0 < tr["alive"].mean() < 1  # some agents die under the random policy


def test_2s3z_separates_stalkers_from_zealots(transitions_2s3z):
    spec, tr = transitions_2s3z
    unit_types = make_array_env("2s3z").env.unit_types
    clusters = cluster_agents(agent_embeddings(tr, spec.n_agents, seed=0), seed=0)
    by_type = {t: {c for c, u in zip(clusters, unit_types, strict=True) if u == t} for t in set(unit_types)}
    assert all(len(groups) == 1 for groups in by_type.values()), (clusters, unit_types)
    assert by_type["stalker"] != by_type["zealot"]


def test_embeddings_deterministic_and_leave_global_rng(transitions_2s3z):
    spec, tr = transitions_2s3z
    torch.manual_seed(123)
    expected_draw = torch.rand(1)
    torch.manual_seed(123)
    first = agent_embeddings(tr, spec.n_agents, epochs=5, seed=3)
    assert torch.rand(1) == expected_draw
    np.testing.assert_array_equal(first, agent_embeddings(tr, spec.n_agents, epochs=5, seed=3))
    assert not np.array_equal(first, agent_embeddings(tr, spec.n_agents, epochs=5, seed=4))


def test_seps_clusters_same_seed_same_clusters():
    first = seps_clusters("3m", n_envs=2, steps=50, seed=1)
    assert first == seps_clusters("3m", n_envs=2, steps=50, seed=1)
    assert len(first) == 3 and first[0] == 0


def test_two_agents_refused():
    with pytest.raises(ValueError, match="SePS needs at least 3 agents to cluster; halfcheetah2x3 has 2"):
        seps_clusters("halfcheetah2x3")


def test_silhouette_picks_two_well_separated_groups():
    rng = np.random.default_rng(0)
    embeddings = np.concatenate([rng.normal(5.0, 0.1, (3, 4)), rng.normal(-5.0, 0.1, (4, 4))])
    assert cluster_agents(embeddings[[3, 0, 4, 1, 5, 2, 6]]) == [0, 1, 0, 1, 0, 1, 0]


def test_explicit_k_respected_and_checked():
    rng = np.random.default_rng(1)
    embeddings = rng.normal(size=(6, 3))
    for k in (1, 3, 6):
        clusters = cluster_agents(embeddings, k=k)
        assert sorted(set(clusters)) == list(range(k)) and clusters[0] == 0
    with pytest.raises(ValueError, match="k must be between 1"):
        cluster_agents(embeddings, k=7)


def test_identical_embeddings_share_one_group():
    assert cluster_agents(np.ones((4, 2))) == [0, 0, 0, 0]


def test_actor_has_one_group_per_cluster():
    clusters = [0, 0, 1, 1, 2]
    actor = RecurrentActor(obs_dim=7, n_agents=5, action_dim=3, discrete=True, sharing="seps", clusters=clusters)
    for name in ACTOR_LAYERS:
        assert actor.get_submodule(name).n_groups == 3, name
