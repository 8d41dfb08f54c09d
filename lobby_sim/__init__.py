"""lobby-sim: a 2D pymunk lobby with pedestrians, a synthetic camera and a scripted expert.

This package is the world (numpy + pymunk only). Gymnasium lives in ``envs``, torch in ``policies``.
"""

from __future__ import annotations

from lobby_sim.config import (
    INTENTIONS,
    SCENARIOS,
    ConfigError,
    ScenarioConfig,
    load_scenario,
    save_scenario,
)

__version__ = "0.1.0"

__all__ = [
    "INTENTIONS",
    "SCENARIOS",
    "ConfigError",
    "ScenarioConfig",
    "load_scenario",
    "save_scenario",
    "__version__",
]

from lobby_sim.snapshot import WorldSnapshot  # noqa: E402
from lobby_sim.world import World  # noqa: E402

__all__ += ["World", "WorldSnapshot"]
