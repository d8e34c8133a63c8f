"""A small PettingZoo ParallelEnv that misbehaves on purpose at a given step, as a user's env might.

Two agents, `Discrete(3)` actions, 4-dim observations, a global state and action masks; episodes of
100 steps. `FaultyEnv(fault, at)` is well behaved until step `at` of an episode, then does `fault`.
The training scripts reach it as `--env faulty_envs:<fault>` with `tests/` on PYTHONPATH.
"""

from __future__ import annotations

import os
import signal

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

AT = 30


class FaultyEnv(ParallelEnv):
    metadata = {"name": "faulty", "render_modes": []}

    def __init__(self, fault: str = "none", at: int = AT) -> None:
        self.fault, self.at = fault, at
        self.possible_agents = ["a", "b"]
        self.agents: list[str] = []
        self.rng = np.random.default_rng(0)
        self.t = 0

    def observation_space(self, agent: str) -> spaces.Space:
        return spaces.Box(-1.0, 1.0, (4,), np.float32)

    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(3)

    @property
    def state_space(self) -> spaces.Space:
        return spaces.Box(-1.0, 1.0, (8,), np.float32)

    def state(self) -> np.ndarray:
        state = self._state.copy()
        if self.faulting("nan_state"):
            state[3] = np.nan
        if self.faulting("state_shape"):
            return state[:5]
        return state

    def faulting(self, fault: str) -> bool:
        return self.fault == fault and self.t == self.at

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        # "joins": b is missing at reset and observes at step `at`
        self.agents, self.t = (["a"] if self.fault == "joins" else list(self.possible_agents)), 0
        return self._observe()

    def _observe(self):
        self._state = self.rng.uniform(-1, 1, 8).astype(np.float32)
        obs = {agent: self._state[4 * i : 4 * i + 4].copy() for i, agent in enumerate(self.agents)}
        infos = {agent: {"action_mask": np.ones(3, np.int8)} for agent in self.agents}
        if self.faulting("nan_obs"):
            obs["b"][2] = np.nan
        if self.faulting("obs_shape"):
            obs["a"] = np.zeros(7, np.float32)
        if self.faulting("obs_dtype"):
            obs["a"] = np.array(["x"] * 4)
        if self.faulting("mask_shape"):
            infos["a"]["action_mask"] = np.ones(5, np.int8)
        if self.faulting("mask_empty"):
            infos["b"]["action_mask"] = np.zeros(3, np.int8)
        return obs, infos

    def step(self, actions: dict):
        self.t += 1
        if self.faulting("raise"):
            raise RuntimeError("simulator crashed")
        if self.faulting("sigkill"):  # as the out-of-memory killer would
            os.kill(os.getpid(), signal.SIGKILL)
        obs, infos = self._observe()
        rewards = {agent: float(actions[agent] == 1) for agent in self.agents}
        done = self.t >= 100
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: done for agent in self.agents}
        if self.faulting("nan_reward"):
            rewards["a"] = float("nan")
        if self.faulting("no_flags"):
            del truncations["b"]
        if self.faulting("joins") or self.faulting("stranger"):  # b, or an agent nobody declared
            joiner = "b" if self.fault == "joins" else "stranger"
            obs[joiner], rewards[joiner], infos[joiner] = obs["a"].copy(), 0.0, {}
            terminations[joiner] = truncations[joiner] = False
        if self.faulting("vanish"):
            del obs["b"], rewards["b"], terminations["b"], truncations["b"], infos["b"]
            self.agents = ["a"]
        if done:
            self.agents = []
        return obs, rewards, terminations, truncations, infos


FAULTS = ("nan_obs", "obs_shape", "obs_dtype", "nan_state", "state_shape", "nan_reward", "no_flags", "vanish",
          "joins", "stranger", "mask_shape", "mask_empty", "raise", "sigkill")


def _factory(fault: str):
    def make(**kwargs) -> FaultyEnv:
        return FaultyEnv(fault, **kwargs)

    return make


globals().update({fault: _factory(fault) for fault in (*FAULTS, "none")})
