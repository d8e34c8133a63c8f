"""Episode pictures: combat frames (view, shots, heals, caption) and MaMuJoCo GIFs via --capture-gif."""

import copy
import os
import pickle
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
from _scripts import ROOT, load_script, quick_args

import envs
from envs import _combat_kernels as K
from envs.combat import _TEAM_COLOURS, CAPTION_HEIGHT, combat_env, fit_view, focus_fire_policy, heuristic_policy

mappo = load_script("mappo_lora")


def episode(map_name: str, seed: int, policy=focus_fire_policy):
    """Frames and per-step (units before, units after) of one scripted episode."""
    env = combat_env(map_name, render_mode="rgb_array")
    obs, infos = env.reset(seed=seed)
    act, frames, steps = policy(env), [env.render()], []
    while env.agents:
        before = env._units.copy()
        obs, _, _, _, infos = env.step(act(obs, infos))
        steps.append((before, env._units.copy()))
        frames.append(env.render())
    return env, frames, steps


def test_frames_keep_one_size_and_a_steady_view():
    env, frames, _ = episode("3s5z", seed=1)
    assert len({f.shape for f in frames}) == 1
    view = env._view
    assert fit_view(env._units, view) == pytest.approx(view)  # a view that holds the units stays put
    start = combat_env("3s5z")
    start.reset(seed=1)
    x0, y0, w, h = fit_view(start._units)
    xy = start._units[:, [K.X, K.Y]]
    assert (xy >= [x0, y0]).all() and (xy <= [x0 + w, y0 + h]).all()
    assert w < 0.75 * 32  # zoomed in on the armies, not the whole arena
    grown = fit_view(start._units, (x0 + 1, y0, w - 1, h))
    assert grown[2] >= w - 1 and grown[3] / grown[2] == pytest.approx(h / (w - 1))  # grown, same aspect


def test_shots_and_heals_are_recorded_when_they_happen():
    dt = 8 / 22.4 / 8
    heals = 0
    for map_name in ("3s5z", "MMM"):
        _, _, steps = episode(map_name, seed=0)
        for before, after in steps[:-1]:  # the last step may end within fewer ticks
            for u in range(len(after)):
                t = int(after[u, K.SHOT_AT])
                if before[u, K.ALIVE] == 0:
                    assert t == -1
                elif after[u, K.HEALER] > 0:
                    if t >= 0:
                        heals += 1
                        assert after[t, K.TEAM] == after[u, K.TEAM] and after[t, K.HEALER] == 0 and t != u
                elif after[u, K.ALIVE] > 0:  # it fired iff its weapon cooldown was restarted in this step
                    fired = after[u, K.COOLDOWN_LEFT] > max(before[u, K.COOLDOWN_LEFT] - 8 * dt, 0.0) + 1e-9
                    assert (t >= 0) == fired
                    if fired:
                        assert after[t, K.TEAM] != after[u, K.TEAM]
    assert heals > 0


def test_frame_shows_letters_bars_lines_and_caption():
    env, frames, _ = episode("MMM", seed=0, policy=heuristic_policy)
    frame = frames[len(frames) // 2]
    units = env._units
    view = env._view
    scale = frame.shape[1] / view[2]
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    assert {_TEAM_COLOURS[0], _TEAM_COLOURS[1], (40, 180, 40)} <= colours  # teams and hp bars
    assert (255, 200, 0) in colours  # shot impacts
    caption = frame[:CAPTION_HEIGHT]
    assert (caption.max(-1) > 200).sum() > 200  # caption text
    assert (frames[-1][:CAPTION_HEIGHT, -80:].max(-1) > 180).any()  # the outcome, at the right of the last frame
    # A unit's letter is white on its team colour, at its centre.
    u = int(np.flatnonzero(units[:, K.ALIVE] > 0)[0])
    cx = int((units[u, K.X] - view[0]) * scale)
    cy = int(CAPTION_HEIGHT + (view[1] + view[3] - units[u, K.Y]) * scale)
    patch = frames[-1][cy - 6 : cy + 7, cx - 6 : cx + 7].reshape(-1, 3)
    assert (patch.min(-1) > 230).any()


def test_old_pickles_get_the_new_column():
    env = combat_env("3m")
    env.reset(seed=0)
    state = copy.copy(env.__dict__)
    state["_units"] = env._units[:, : K.SHOT_AT]
    state["_stats"] = env._stats[:, : K.SHOT_AT]
    del state["_result"], state["_view"]
    old = object.__new__(type(env))
    old.__setstate__(state)
    assert old._units.shape[1] == K.N_COLUMNS and old._stats.shape[1] == K.N_COLUMNS
    clone = pickle.loads(pickle.dumps(old))
    clone.step({agent: 1 for agent in clone.agents})


def short_cheetah(**kwargs):
    """halfcheetah2x3 with 12-step episodes (a quick GIF), made as the scripts make MaMuJoCo envs."""
    return envs.make_env("halfcheetah2x3", agent_id=False, max_episode_steps=12, **kwargs)


def _osmesa_problem() -> str | None:
    probe = "from mujoco.osmesa import GLContext; c = GLContext(16, 16); c.make_current(); c.free()"
    done = subprocess.run(
        [sys.executable, "-c", probe], env={**os.environ, "MUJOCO_GL": "osmesa"}, capture_output=True, text=True
    )
    lines = (done.stderr or done.stdout).strip().splitlines()
    return None if done.returncode == 0 else (lines[-1] if lines else f"exit code {done.returncode}")


def test_mamujoco_gif_through_capture_gif(tmp_path):
    problem = _osmesa_problem()
    if problem:
        pytest.skip(f"no offscreen GL: MUJOCO_GL=osmesa fails ({problem}); install Debian's libosmesa6")
    run_dir = mappo.main(quick_args(mappo, tmp_path, "test_pictures:short_cheetah", "cheetah", total_timesteps=200))
    path = os.pathsep.join([str(ROOT / "tests"), str(ROOT), os.environ.get("PYTHONPATH", "")])
    done = subprocess.run(
        [
            sys.executable,
            str(ROOT / "algos" / "mappo_lora.py"),
            "--eval-only",
            "--checkpoint",
            str(run_dir),
            "--capture-gif",
        ],
        env={**os.environ, "MUJOCO_GL": "osmesa", "PYTHONPATH": path},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    frames = imageio.mimread(run_dir / "eval_200.gif")
    assert len(frames) == 12
    assert frames[0].shape[:2] == (480, 480) and np.asarray(frames[0]).std() > 10
