"""Environment registry: a name -> PettingZoo ParallelEnv factory.

    make_env("walker3x2")                  # a paper scenario (MaMuJoCo)
    make_env("3s5z")                       # a SMAC-like combat map
    make_env("mamujoco:Hopper-3x1")        # any gymnasium-robotics MaMuJoCo scenario
    make_env("my_pkg.my_module:my_env")    # any user ParallelEnv factory
    register("my_env", factory)            # then make_env("my_env")

Factories import their module lazily, so `import envs` stays cheap (no MuJoCo, no numba).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from pettingzoo.utils.env import ParallelEnv

from envs._checks import EnvOutputError
from envs.array_env import ArrayEnv, without_state

MAMUJOCO_SCENARIOS = ("halfcheetah2x3", "ant4x2", "walker3x2", "humanoid9|8", "humanoid9x8")
COMBAT_MAPS = ("3m", "8m", "2s3z", "3s5z", "1c3s5z", "3s5z_vs_3s6z", "MMM", "MMM2")

_REGISTRY: dict[str, Callable[..., ParallelEnv]] = {}


def register(name: str, factory: Callable[..., ParallelEnv]) -> None:
    """Make `make_env(name, **kwargs)` call `factory(**kwargs)`."""
    if not callable(factory):
        raise ValueError(f"register({name!r}, ...): factory must be callable, got {type(factory).__name__}")
    _REGISTRY[name] = factory


def list_envs() -> list[str]:
    """Registered names (plus the `mamujoco:<Scenario>-<conf>` and `module:factory` forms)."""
    return sorted(_REGISTRY)


def _mamujoco(name: str) -> Callable[..., ParallelEnv]:
    def factory(**kwargs: Any) -> ParallelEnv:
        from envs.mamujoco import mamujoco_env

        return mamujoco_env(name, **kwargs)

    return factory


def _combat(map_name: str) -> Callable[..., ParallelEnv]:
    def factory(**kwargs: Any) -> ParallelEnv:
        from envs.combat import combat_env

        return combat_env(map_name, **kwargs)

    return factory


for _name in MAMUJOCO_SCENARIOS:
    register(_name, _mamujoco(_name))
for _name in COMBAT_MAPS:
    register(_name, _combat(_name))


def is_mamujoco(name: str) -> bool:
    return name in MAMUJOCO_SCENARIOS or name.startswith("mamujoco:")


def make_env(name: str, **kwargs: Any) -> ParallelEnv:
    """Build the PettingZoo ParallelEnv called `name` (see the module docstring for the forms)."""
    if name in _REGISTRY:
        return _REGISTRY[name](**kwargs)
    if name.startswith("mamujoco:"):
        return _mamujoco(name)(**kwargs)
    if ":" in name:
        module_name, _, attr = name.partition(":")
        try:
            factory = getattr(importlib.import_module(module_name), attr)
        except (ImportError, AttributeError) as err:
            raise ValueError(f"cannot import env factory {name!r}: {err}") from None
        return factory(**kwargs)
    raise ValueError(
        f"unknown env {name!r}; known: {', '.join(list_envs())}, "
        "or 'mamujoco:<Scenario>-<conf>', or 'package.module:factory'"
    )


__all__ = [
    "ArrayEnv", "EnvOutputError", "without_state", "make_env", "register", "list_envs", "is_mamujoco",
    "MAMUJOCO_SCENARIOS", "COMBAT_MAPS",
]
