"""PettingZoo's own parallel envs (SISL, butterfly) and mpe2's, as a user reaches them: `--env
module:parallel_env`. Each trains with PS+LoRA, resumes from its checkpoint and plays one episode
through `load_policy(...).predict`, or stops at once with a one-line error that says why and what to
do. The envs come with the `pettingzoo-envs` extra; the default run keeps budgets tiny (a few hundred
steps), the slow one trains each env for a few thousand."""

import re
import warnings
from dataclasses import replace

import numpy as np
import pytest
from _scripts import ROOT, last, load_script, quick_args, read_csv

from sb3_lorasa.checkpoints import ENVS_FILE, find_checkpoint, load_checkpoint
from sb3_lorasa.cli import run_cli
from sb3_lorasa.policy import load_policy

sisl = pytest.importorskip("pettingzoo.sisl.all_modules", reason="pip install -e '.[pettingzoo-envs]'")
butterfly = pytest.importorskip("pettingzoo.butterfly.all_modules", reason="pip install -e '.[pettingzoo-envs]'")
mpe2 = pytest.importorskip("mpe2.all_modules", reason="pip install -e '.[pettingzoo-envs]'")

mappo = load_script("mappo_lora")

pytestmark = [
    # Competing teams and agents with local reward terms: the warning is tested in tests/test_array_env.py.
    pytest.mark.filterwarnings("ignore:env .* gives its agents different rewards"),
    # PettingZoo 1.28 on `from pettingzoo.sisl import pursuit_v6`, the form `--env module:factory` uses
    pytest.mark.filterwarnings("ignore:The old environment creation API has been deprecated:DeprecationWarning"),
]

MPE2 = [f"mpe2.{name}" for name in (
    "collect_treasure_v1", "simple_v3", "simple_adversary_v3", "simple_crypto_v3", "simple_formation_v2",
    "simple_line_v2", "simple_push_v3", "simple_reference_v3", "simple_speaker_listener_v4", "simple_spread_v4",
    "simple_tag_v4", "simple_world_comm_v3",
)]
TRAINS = ["pettingzoo.sisl.multiwalker_v10", "pettingzoo.sisl.pursuit_v6",
          "pettingzoo.butterfly.knights_archers_zombies_v11", *MPE2]
REFUSED = {  # env -> what its one-line error says
    "pettingzoo.butterfly.cooperative_pong_v6": r"agent 'paddle_0' observes images of shape \(280, 480, 3\)",
    "pettingzoo.butterfly.pistonball_v6": r"agent 'piston_0' observes images of shape \(457, 120, 3\)",
}
# The default run's stand-ins, with shorter episodes (a greedy pursuit episode is 500 steps of 10 ms)
SHORT = {"pettingzoo.sisl.pursuit_v6": "test_pettingzoo_envs:pursuit_50_steps"}
PIXEL_FIX = r"supersuit.color_reduction_v0.*resize_v1.*flatten_v0.*envs.without_state.*docs/envs/custom.md"


def test_every_parallel_env_of_the_three_families_is_covered():
    modules = {**sisl.sisl_environments, **butterfly.butterfly_environments, **mpe2.mpe_environments}
    assert sorted(m.__name__ for m in modules.values()) == sorted([*TRAINS, *REFUSED])


def pursuit_50_steps(**kwargs):
    from pettingzoo.sisl import pursuit_v6

    return pursuit_v6.parallel_env(max_cycles=50, **kwargs)


def train_resume_and_play(tmp_path, env: str, steps: int, **flags) -> None:
    """PS for the first half of `steps`, PS+LoRA (rank 8) after; resumed for one more iteration;
    then one greedy episode of the resumed policy."""
    args = quick_args(mappo, tmp_path, env, "run", num_envs=2, total_timesteps=steps, switch_step=steps // 2,
                      rank=8, **flags)
    run_dir = mappo.main(args)
    backbone, adapters, _ = load_checkpoint(run_dir)
    assert backbone["phase"] == 2 and backbone["global_step"] == steps and adapters
    assert np.isfinite(last(read_csv(run_dir), "losses/policy_loss"))
    # These envs pickle as their constructor arguments: the resumed run starts new episodes.
    assert not (find_checkpoint(run_dir) / ENVS_FILE).exists()

    more = steps + args.num_envs * args.num_steps
    assert mappo.main(replace(args, total_timesteps=more, resume=str(run_dir))) == run_dir
    assert load_checkpoint(run_dir)[0]["global_step"] == more
    assert np.isfinite(last(read_csv(run_dir, f"progress_resumed_at_{steps}.csv"), "losses/policy_loss"))

    policy = load_policy(run_dir)
    env = policy.make_env()
    obs, _ = env.reset(seed=0)
    state, start, length = None, True, 0
    while True:
        actions, state = policy.predict(obs, state, episode_start=start)
        assert env.action_space.contains(actions.astype(env.action_space.dtype))
        obs, _, terminated, truncated, _ = env.step(actions)
        start, length = False, length + 1
        if terminated or truncated:
            break
    env.close()
    assert length > 0


@pytest.mark.parametrize("env", TRAINS)
def test_trains_resumes_and_predicts(tmp_path, env):
    train_resume_and_play(tmp_path, SHORT.get(env, f"{env}:parallel_env"), 300, num_steps=50)


@pytest.mark.slow
@pytest.mark.parametrize("env", TRAINS)
def test_trains_a_few_thousand_steps(tmp_path, env):
    train_resume_and_play(tmp_path, f"{env}:parallel_env", 3000, num_steps=100)


@pytest.mark.parametrize("env", REFUSED)
def test_pixel_envs_stop_in_one_line_naming_the_wrappers(tmp_path, env):
    args = quick_args(mappo, tmp_path, f"{env}:parallel_env", "run")
    with pytest.raises(SystemExit) as stop:
        run_cli(mappo.main, args)
    message = str(stop.value.code)
    assert "\n" not in message and message.startswith(f"error: env '{env}:parallel_env': "), message
    assert re.search(REFUSED[env], message) and re.search(PIXEL_FIX, message), message
    assert not (tmp_path / "run").exists()  # stopped before the run folder


def custom_page_example(name: str) -> str:
    """The python block of docs/envs/custom.md whose first line is `# <name>`."""
    text = (ROOT / "docs" / "envs" / "custom.md").read_text()
    blocks = re.findall(r"^```python\n(.*?)^```", text, re.S | re.M)
    return next(block for block in blocks if block.startswith(f"# {name}"))


def test_the_custom_pages_pixel_example_trains(tmp_path, monkeypatch):
    """docs/envs/custom.md's cooperative pong, made small and flat with SuperSuit, as it is printed there."""
    (tmp_path / "pong_small.py").write_text(custom_page_example("pong_small.py"))
    monkeypatch.syspath_prepend(str(tmp_path))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SuperSuit's and pygame's own
        train_resume_and_play(tmp_path, "pong_small:parallel_env", 200, num_steps=50)
