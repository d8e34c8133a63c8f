"""SePS and SePS+LoRA through both training scripts: smoke runs, clusters in checkpoints, refusals."""

from dataclasses import replace

import pytest
from _scripts import load_script, quick_args

from sb3_lorasa.checkpoints import load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.lora import AgentLinear
from sb3_lorasa.vec_envs import EnvSpec, make_array_env

SCRIPTS = ["mappo_lora", "a2po_lora"]


def seps_args(script, tmp_path, name, **overrides):
    return quick_args(script, tmp_path, overrides.pop("env", "2s3z"), name, **{"sharing": "seps", **overrides})


@pytest.mark.parametrize("name", SCRIPTS)
def test_seps_and_seps_lora_runs_keep_their_clusters(tmp_path, name):
    script = load_script(name)
    run_dir = script.main(
        seps_args(script, tmp_path, "seps-lora", rank=4, switch_step=400, total_timesteps=600, seps_k=2)
    )
    backbone, adapters, _ = load_checkpoint(run_dir)
    clusters = backbone["arch"]["clusters"]
    assert sorted(set(clusters)) == [0, 1] and len(clusters) == 5
    assert backbone["phase"] == 2 and set(adapters) == set(script.ACTOR_LAYERS)
    assert backbone["actor"]["fc1.weight"].shape[0] == 2  # one network per cluster
    assert backbone["actor"]["fc1.group_of_agent"].tolist() == clusters

    resumed = script.main(replace(seps_args(script, tmp_path, "ignored", total_timesteps=1000), resume=str(run_dir)))
    after, _, _ = load_checkpoint(resumed)
    assert after["global_step"] == 1000 and after["arch"]["clusters"] == clusters

    spec = EnvSpec.of(make_array_env("2s3z"))
    actor = script.make_actor(spec, script.Args(env="2s3z", sharing="seps"), "cpu", clusters)
    assert all(layer.n_groups == 2 for layer in actor.modules() if isinstance(layer, AgentLinear))


@pytest.mark.parametrize("name", SCRIPTS)
def test_seps_is_refused_on_two_agent_envs(tmp_path, name):
    script = load_script(name)
    with pytest.raises(ConfigError, match="SePS needs at least 3 agents"):
        script.main(seps_args(script, tmp_path, "hc", env="halfcheetah2x3"))
