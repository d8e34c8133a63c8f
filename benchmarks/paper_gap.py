"""Where our PS under `--preset paper` stands against the authors' code and HARL, one difference at a
time (issue 37): MAPPO PS on walker3x2, one run per call, logged like any run of algos/mappo_lora.py.

    python benchmarks/paper_gap.py --variant paper --seed 1 --total-timesteps 3000000
    python benchmarks/paper_gap.py --variant authors-obs --seed 1 --total-timesteps 3000000
    python benchmarks/paper_gap.py --variant authors-ln --seed 1 --total-timesteps 3000000
    python benchmarks/paper_gap.py --variant authors-critic --seed 1 --total-timesteps 3000000
    python benchmarks/paper_gap.py --variant harl --seed 1 --total-timesteps 2000000

Variants:
  paper        `--preset paper` with `--layer-norm input-gru --critic mlp`: the preset as first measured,
               LayerNorms on the input and after the GRU only, our MLP critic.
  authors-obs  `paper` with the authors' observations: each agent sees its own joints and its
               neighbours' positions, not the root's height, angle and velocities. gymnasium-robotics
               adds the root to every agent's observation; the authors' `mujoco_multi.py` adds no global
               categories unless its config names some. Built as `global_categories=()`.
  authors-ln   `paper` with the authors' LayerNorms: also one after every hidden layer's ReLU
               (`--layer-norm every-layer`; their lora_v3 mlp.py and rnn.py). The preset sets it since
               this comparison (3 seeds, docs/reproducing.md).
  authors-critic  `authors-ln` with the authors' critic (`--critic recurrent`): the actor's layers and GRU
               on [state, agent id], trained on the same chunks, instead of our MLP critic. This
               variant is `--preset paper` as it is now.
  harl         HARL's tuned Walker 2x3 MAPPO config where our flags can express it: 20 x 200 steps per
               update, lr 1e-3 for actor and critic, clip 0.05 (value clip too), 5 epochs, 2 minibatches,
               GAE lambda 0.95, no entropy bonus, hidden 128. Not expressible: its MLP actor (ours is
               recurrent) and its linear lr decay. It shows whether our PS learns as HARL's does from
               HARL's own settings.

Any other argument goes to algos/mappo_lora.py (after the variant's flags, so it wins), e.g.
`--runs-dir`, `--eval-interval`. The run's name says the variant.
"""

from __future__ import annotations

import argparse
import functools
import runpy
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import envs  # noqa: E402
from envs.mamujoco import MaMuJoCoEnv  # noqa: E402

HARL_FLAGS = ["--num-envs", "20", "--num-steps", "200", "--learning-rate", "1e-3", "--clip-coef", "0.05",
              "--value-clip", "clip-coef", "--update-epochs", "5", "--num-minibatches", "2", "--gae-lambda", "0.95",
              "--ent-coef", "0", "--hidden-size", "128", "--rank", "0", "--eval-interval", "200000",
              "--eval-episodes", "10"]
PAPER = ["--preset", "paper", "--rank", "0", "--layer-norm", "input-gru", "--critic", "mlp"]
AUTHORS_LN = [*PAPER, "--layer-norm", "every-layer"]
VARIANTS = {"paper": PAPER, "authors-obs": PAPER, "authors-ln": AUTHORS_LN,
            "authors-critic": [*AUTHORS_LN, "--critic", "recurrent"], "harl": HARL_FLAGS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", choices=list(VARIANTS), required=True)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--total-timesteps", type=int, default=3_000_000)
    opts, rest = parser.parse_known_args()
    if opts.variant == "authors-obs":  # the scripts build walker3x2 through this registry
        envs.register("walker3x2", functools.partial(MaMuJoCoEnv, "walker3x2", global_categories=()))
    sys.argv = ["mappo_lora.py", "--env", "walker3x2", *VARIANTS[opts.variant], "--seed", str(opts.seed),
                "--total-timesteps", str(opts.total_timesteps),
                "--run-name", f"gap-{opts.variant}-walker3x2-s{opts.seed}", *rest]
    runpy.run_path(str(ROOT / "algos" / "mappo_lora.py"), run_name="__main__")


if __name__ == "__main__":
    main()
