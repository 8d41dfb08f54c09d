"""Policies for lobby-sim: the TFVT-HRI decision model, behaviour cloning and offline metrics.

Importing this package is cheap: it does not import torch. The submodules are loaded on first use
(``policies.tfvt``, ``policies.inference``, ``policies.losses``, ``policies.metrics``,
``policies.bc``), and the names below resolve lazily, so ``from policies import TFVT`` works too.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> submodule that defines it; resolved lazily so `import policies` stays light (the env
# workers and the metrics scripts import this package without needing torch).
_LAZY = {
    "TFVT": "tfvt",
    "TFVTConfig": "tfvt",
    "TFVTOutput": "tfvt",
    "PRESETS": "tfvt",
    "load_checkpoint": "tfvt",
    "box_sin_embedding": "tfvt",
    "decide": "inference",
    "trigger_scores": "inference",
    "MODES": "inference",
    "tfvt_loss": "losses",
    "BCConfig": "bc",
    "train_bc": "bc",
    "collate": "bc",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
