"""Benchmarks behind ``lobby-sim bench``: each module's ``main(argv)`` prints its tables.

``world`` and ``sensor`` time the world alone, ``env`` the Gymnasium env (PySocialForce beside
it), ``model`` TFVT's decision latency and training speed, ``rl`` PPO end to end (TFVT's,
and stock SB3's with and without the token extractor),
``cluster`` generation on Ray and the Minari export. Each table
carries an in-process baseline so runs on a shared, noisy machine compare by ratio.
"""

from __future__ import annotations

NAMES = ("world", "sensor", "env", "model", "rl")
"""The benchmarks in the order ``lobby-sim bench all`` runs them."""

OPTIONAL = ("cluster",)
"""Benchmarks that need an optional extra (``cluster``: ray and minari), run only by name."""
