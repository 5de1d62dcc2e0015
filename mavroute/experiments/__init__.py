"""Reproductions of the paper's figures, and the robustness study behind its attack model.

Each experiment is a module (see :mod:`mavroute.experiments.common` for the contract) and runs as
``mavroute experiment NAME``. Modules are imported on demand, so listing them stays cheap.
"""

from __future__ import annotations

import importlib
from types import ModuleType

EXPERIMENTS: dict[str, str] = {
    "reward-episodes": "reward_episodes",
    "steps-episodes": "steps_episodes",
    "delay-nodes": "delay_nodes",
    "hops": "hops",
    "robustness": "robustness",
    "field": "field",
}
"""``mavroute experiment`` name -> module of this package."""


def load(name: str) -> ModuleType:
    """The module of experiment ``name``. Raises KeyError naming the choices for another name."""
    if name not in EXPERIMENTS:
        raise KeyError(f"unknown experiment {name!r}; choose from {', '.join(EXPERIMENTS)}")
    return importlib.import_module(f"{__name__}.{EXPERIMENTS[name]}")
