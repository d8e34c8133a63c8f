"""The docs' env frames: one frame of MMM played by SMAC's scripted team, and one of halfcheetah2x3.

    python benchmarks/frames.py                          # both, into docs/img/
    MUJOCO_GL=egl python benchmarks/frames.py --env mamujoco

The combat frame renders with Pillow; the MaMuJoCo frame needs an offscreen GL (`MUJOCO_GL=egl`, or
`MUJOCO_GL=osmesa` with Debian's libosmesa6), and is skipped with the reason where none works.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from envs.combat import heuristic_policy  # noqa: E402

OUT = ROOT / "docs" / "img"


def combat_frame(path: Path, step: int = 15, seed: int = 0) -> Path:
    """MMM at `step` of an episode of SMAC's heuristic team against the built-in enemy."""
    env = envs.make_env("MMM", render_mode="rgb_array")
    policy = heuristic_policy(env)
    obs, infos = env.reset(seed=seed)
    for _ in range(step):
        if not env.agents:
            break
        obs, _, _, _, infos = env.step(policy(obs, infos))
    imageio.imwrite(path, env.render())
    return path


def mamujoco_frame(path: Path, steps: int = 30, seed: int = 0) -> Path:
    """halfcheetah2x3 after `steps` steps of random actions."""
    env = envs.make_env("halfcheetah2x3", render_mode="rgb_array")
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        env.step({agent: rng.uniform(-1, 1, env.action_space(agent).shape).astype(np.float32)
                  for agent in env.agents})
    imageio.imwrite(path, env.render())
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", choices=["combat", "mamujoco", "both"], default="both")
    opts = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    if opts.env in ("combat", "both"):
        print(f"wrote {combat_frame(OUT / 'combat_frame.png')}")
    if opts.env in ("mamujoco", "both"):
        try:
            print(f"wrote {mamujoco_frame(OUT / 'mamujoco_frame.png')}")
        except Exception as err:  # no offscreen GL: MuJoCo's renderer raises from deep inside
            print(f"skipped the MaMuJoCo frame ({type(err).__name__}: {err}); set MUJOCO_GL=egl or osmesa")


if __name__ == "__main__":
    main()
