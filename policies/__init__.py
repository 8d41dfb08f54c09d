"""Policies for lobby-sim: the TFVT-HRI decision model, its training, evaluation and experiments.

Sub-packages, each importing only from those listed before it (a test enforces the order):

* ``policies.common``       metrics and statistics (numpy only);
* ``policies.model``        TFVT, its token packing and masks, the loss, inference (plain torch);
* ``policies.train``        behaviour cloning, runs, validation thresholds, DAgger, PPO (SB3),
                            a token features extractor for stock SB3 policies;
* ``policies.video``        the clip-level video baseline: its model and trainer;
* ``policies.eval``         offline Table I scoring, the online (user-study) evaluation;
* ``policies.experiments``  Table I, the demo, rerun recordings;
* ``policies.cli``          the ``lobby-sim`` console script and its benchmarks.

Importing this package is cheap: it does not import torch. The names below resolve lazily, so
``from policies import TFVT`` works too.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> submodule that defines it; resolved lazily so `import policies` stays light (the env
# workers and the metrics scripts import this package without needing torch).
_LAZY = {
    "TFVT": "model.tfvt",
    "TFVTConfig": "model.tfvt",
    "TFVTOutput": "model.tfvt",
    "PRESETS": "model.tfvt",
    "load_checkpoint": "model.tfvt",
    "box_sin_embedding": "model.tfvt",
    "decide": "model.inference",
    "MODES": "model.inference",
    "tfvt_loss": "model.losses",
    "BCConfig": "train.bc",
    "train_bc": "train.bc",
    "collate": "train.bc",
    "train_run": "train.runs",
    "load_pretrained": "train.pretrained",
    "TokenFeaturesExtractor": "train.sb3_extractor",
    "evaluate_run": "eval.offline",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module = importlib.import_module(f"{__name__}.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
