"""`--preset paper` (sb3_lorasa/presets.py): its table against the paper's own tables, the Args it
gives, the rule that given flags win, and phase 2's own flags in a run."""

import re
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from _scripts import ROOT, load_script, read_csv

from sb3_lorasa import presets
from sb3_lorasa.checkpoints import load_checkpoint
from sb3_lorasa.errors import ConfigError
from sb3_lorasa.networks import ACTOR_LAYERS, RecurrentActor

mappo = load_script("mappo_lora")
a2po = load_script("a2po_lora")

# The excerpt of the paper's LaTeX source: the budget sentence and the appendix "Hyperparameters" tables.
PAPER_TEX = ROOT / "tests" / "data" / "paper_hyperparameters.tex"
SCENARIOS = {"Halfcheetah 2x3": "halfcheetah2x3", "Walker 3x2": "walker3x2", "Ant 4x2": "ant4x2",
             "Humanoid $9|8$": "humanoid9|8", "3s5z": "3s5z", "1c3s5z": "1c3s5z",
             r"3s5z\_vs\_3s6z": "3s5z_vs_3s6z", "MMM2": "MMM2"}
RULES = re.compile(r"\\(toprule|midrule|bottomrule|hline)|\\cmidrule\{[^}]*\}")


def cell(text: str):
    """A table cell as a number where it is one, None for N/A, else the text."""
    if text == "N/A":
        return None
    try:
        return float(text)
    except ValueError:
        return text


def paper_tables() -> dict[str, list[list]]:
    """label -> the rows of its tabular, each a list of its non-empty cells (spacer columns dropped)."""
    tables = {}
    for block in re.findall(r"\\begin\{table\}(.*?)\\end\{table\}", PAPER_TEX.read_text(), re.S):
        label = re.search(r"\\label\{(.*?)\}", block)[1]
        body = re.search(r"\\begin\{tabular\}\{[^}]*\}(.*?)\\end\{tabular\}", block, re.S)[1]
        rows = [[cell(c.strip()) for c in RULES.sub("", line).split("&") if c.strip()] for line in body.split(r"\\")]
        tables[label] = [r for r in rows if r and "multicolumn" not in str(r[0]) + str(r[-1])]
    return tables


def by_scenario(rows: list[list]) -> dict[str, list]:
    return {SCENARIOS[r[0]]: r[1:] for r in rows if r[0] in SCENARIOS}


def test_the_excerpt_has_every_table_of_the_preset():
    assert set(paper_tables()) == set(presets.TABLES)
    assert re.search(r"train for up to (\d+) million steps", PAPER_TEX.read_text())[1] == str(presets.BUDGET // 10**6)


def test_global_table_equals_the_papers():
    rows = paper_tables()["tab:global_hyperparams"]
    assert {name: value for name, value in rows} == presets.TABLES["tab:global_hyperparams"]


@pytest.mark.parametrize("label", ["tab:mujoco_common_hyperparams", "tab:smac_common_hyperparams"])
def test_family_tables_equal_the_papers(label):
    header, *rows = paper_tables()[label]  # scenarios across, parameters down
    columns = {name: values for name, *values in rows}
    order = ("episode length", "eval episode", "rollout threads", "gae lambda")
    paper = {SCENARIOS[s]: tuple(columns[name][i] for name in order) for i, s in enumerate(header)}
    assert paper == presets.TABLES[label]


@pytest.mark.parametrize("label", ["tab:algo_common_hyperparams", "tab:a2po_hyperparams_ps",
                                   "tab:a2po_hyperparams_pslora_sepslora", "tab:mappo_hyperparams_pslora_sepslora"])
def test_method_tables_equal_the_papers(label):
    header, *_ = paper_tables()[label]
    assert header == ["Scenario", "clip", "epoch", "actor lr", "critic lr", "entropy coefficient"]
    paper = {env: tuple(values) for env, values in by_scenario(paper_tables()[label]).items()}
    assert paper == presets.TABLES[label]


@pytest.mark.parametrize("label", ["tab:a2po_lora_hyperparams", "tab:mappo_lora_hyperparams"])
def test_rank_and_checkpoint_tables_equal_the_papers(label):
    paper = {env: (tuple(v[:2]), None if v[2] is None else tuple(v[2:]))
             for env, v in by_scenario(paper_tables()[label]).items()}
    assert paper == presets.TABLES[label]


def test_what_the_code_fixes_equals_the_global_table():
    """Gain and Adam eps have no flag: the head's init and every optimiser in the scripts."""
    table = presets.TABLES["tab:global_hyperparams"]
    for discrete in (True, False):
        net = RecurrentActor(12, 3, 4, discrete, 64, "ps")
        head = net.head if discrete else net.head.mean
        weight = head.weight.data[0]  # orthogonal with gain g: singular values all g
        torch.testing.assert_close(torch.linalg.svdvals(weight), torch.full((4,), table["gain"]))
    for script in ("mappo_lora", "a2po_lora"):
        source = (ROOT / "algos" / f"{script}.py").read_text()
        adams = re.findall(r"torch\.optim\.Adam\(.*?\)\n", source)
        assert table["optim eps"] == 1e-5 and adams and all("eps=1e-5" in a for a in adams)
    assert (table["chunk length"], table["hidden layer dim"]) == (mappo.Args.chunk_len, mappo.Args.hidden_size)
    # 2 MLP layers after the input layer fc1 (fc2, fc3), then the GRU, 1 layer after it (fc6), the head
    assert ACTOR_LAYERS == ("fc1", "fc2", "fc3", "gru.input_proj", "gru.hidden_proj", "fc6", "head")


def resolved(script, argv: list[str]):
    """The script's Args from a command line, with its per-env defaults filled as `main` fills them."""
    args = presets.preset_cli(script.Args, script.ALGO, script.DEFAULT_ENV, argv)
    return script.resolve_args(args, discrete=args.env not in presets.MAMUJOCO)


PAPER_RUN = dict(preset="paper", total_timesteps=12_000_000, gamma=0.99, num_minibatches=1, chunk_len=10,
                 hidden_size=64, max_grad_norm=10.0, huber_delta=10.0, value_clip="clip-coef", layer_norm="every-layer",
                 critic="recurrent")
WALKER = dict(PAPER_RUN, env="walker3x2", num_envs=16, num_steps=250, gae_lambda=0.93, eval_episodes=10,
              eval_interval=200_000, clip_coef=0.2, update_epochs=5, learning_rate=3e-4, ent_coef=0.0, ratio="per-dim")
MMM2 = dict(PAPER_RUN, env="MMM2", num_envs=10, num_steps=320, gae_lambda=0.95, eval_episodes=32,
            eval_interval=160_000, clip_coef=0.2, update_epochs=5, learning_rate=5e-4, ent_coef=0.01, ratio="joint")
LORA = dict(lora_init="authors", lora_full_rank="narrow")


@pytest.mark.parametrize("flags,expected", [
    (["--env", "walker3x2", "--rank", "0"], dict(WALKER, rank=0)),
    (["--env", "walker3x2"], dict(WALKER, **LORA, rank=8, switch_step=2_000_000, lora_clip_coef=0.2,
                                  lora_update_epochs=5, lora_learning_rate=3e-4, lora_critic_learning_rate=3e-4,
                                  lora_ent_coef=0.0)),
    (["--env", "MMM2", "--rank", "0"], dict(MMM2, rank=0)),
    (["--env", "MMM2"], dict(MMM2, **LORA, rank=8, switch_step=7_000_000, lora_clip_coef=0.05, lora_update_epochs=5,
                             lora_learning_rate=3e-4, lora_critic_learning_rate=3e-4, lora_ent_coef=0.001)),
])
def test_mappo_preset_gives_the_papers_args(flags, expected):
    args = resolved(mappo, ["--preset", "paper", *flags])
    assert {k: getattr(args, k) for k in expected} == expected


def test_a2po_ps_pretrains_with_its_own_table_and_fine_tunes_with_the_lora_table():
    args = resolved(a2po, ["--preset", "paper", "--env", "walker3x2"])
    assert (args.update_epochs, args.lora_update_epochs, args.loop_order) == (3, 5, "agent")
    args = resolved(a2po, ["--preset", "paper", "--env", "3s5z_vs_3s6z", "--sharing", "nps"])
    assert (args.clip_coef, args.rank, args.loop_order) == (0.2, 0, "ppo")  # NPS: the common table, no adapters


def test_given_flags_win_on_the_command_line():
    args = resolved(mappo, ["--preset", "paper", "--env", "walker3x2", "--num-envs", "8", "--rank", "0",
                            "--clip-coef", "0.1", "--lora-clip-coef=0.3"])
    assert (args.num_envs, args.rank, args.clip_coef, args.lora_clip_coef) == (8, 0, 0.1, 0.3)
    assert args.num_steps == 250 and args.preset_values["num_steps"] == 250
    assert not {"num_envs", "rank", "clip_coef", "lora_clip_coef"} & set(args.preset_values)
    described = presets.describe(args, "mappo")
    assert "num_envs=8 (preset 16)" in described and "tab:mujoco_common_hyperparams: num_steps=250" in described


def test_given_fields_win_in_python_and_the_preset_applies_once():
    args = presets.apply_preset(mappo.Args(preset="paper", env="MMM2", num_envs=4, rank=16), "mappo")
    assert (args.num_envs, args.rank, args.num_steps, args.switch_step) == (4, 16, 320, 7_000_000)
    assert presets.apply_preset(replace(args, num_steps=100), "mappo").num_steps == 100  # applied already


@pytest.mark.parametrize("env", ["3m", "pettingzoo.sisl.multiwalker_v9:parallel_env"])
def test_an_env_outside_the_papers_tables_is_one_line(env, capsys):
    with pytest.raises(ConfigError, match=r"^--preset paper: the paper's tables have no row for --env .*; they cover"):
        presets.apply_preset(mappo.Args(preset="paper", env=env), "mappo")
    with pytest.raises(SystemExit, match=r"^error: --preset paper: .*\n?$") as stop:
        presets.preset_cli(mappo.Args, "mappo", "walker3x2", ["--preset", "paper", "--env", env])
    assert "\n" not in str(stop.value)


def tiny(tmp_path: Path, name: str, *flags: str) -> list[str]:
    return ["--preset", "paper", *flags, "--no-progress-bar", "--runs-dir", str(tmp_path), "--run-name", name,
            "--eval-episodes", "1", "--save-interval", "1"]


def test_mappo_smoke_run_uses_phase_2s_flags_after_the_switch(tmp_path, capsys):
    """MMM2 at the preset (2 envs x 320 steps, switched after the first iteration): phase 2 logs its own
    clip (0.05) and entropy coefficient (0.001), and the critic trains at phase 2's rate."""
    argv = tiny(tmp_path, "mmm2", "--env", "MMM2", "--num-envs", "2", "--total-timesteps", "1280",
                "--switch-step", "640")
    run_dir = mappo.main(presets.preset_cli(mappo.Args, "mappo", "walker3x2", argv))
    rows = read_csv(run_dir)
    assert [(float(r["charts/clip_coef"]), float(r["charts/ent_coef"])) for r in rows] == [(0.2, 0.01), (0.05, 0.001)]
    backbone, _, _ = load_checkpoint(run_dir)
    assert backbone["critic_optimizer"]["param_groups"][0]["lr"] == 3e-4  # PS trained it at 5e-4
    assert backbone["args"]["preset"] == "paper" and backbone["args"]["preset_values"]["num_steps"] == 320
    assert "--preset paper (mappo, MMM2, --sharing ps):" in capsys.readouterr().out


def test_a2po_smoke_run_and_resume_keeps_the_given_flags(tmp_path):
    """A2PO on 3s5z_vs_3s6z: phase 1 clips at A2PO PS's 0.1, phase 2 at the PS+LoRA table's 0.2. A flag
    given at its usual default (--num-envs 8 against the preset's 10) survives --resume."""
    argv = tiny(tmp_path, "a2po", "--env", "3s5z_vs_3s6z", "--num-envs", "8", "--num-steps", "20",
                "--total-timesteps", "320", "--switch-step", "160")
    run_dir = a2po.main(presets.preset_cli(a2po.Args, "a2po", "walker3x2", argv))
    resumed = presets.preset_cli(a2po.Args, "a2po", "walker3x2", ["--resume", str(run_dir), "--total-timesteps",
                                                                   "480", "--no-progress-bar"])
    a2po.main(resumed)
    backbone, _, _ = load_checkpoint(run_dir)
    assert (backbone["global_step"], backbone["args"]["num_envs"], backbone["args"]["num_steps"]) == (480, 8, 20)
    rows = read_csv(run_dir) + read_csv(run_dir, "progress_resumed_at_320.csv")
    assert [float(r["charts/clip_coef"]) for r in rows] == [0.1, 0.2, 0.2]
