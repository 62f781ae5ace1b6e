"""Metric names that one module writes and others read: the trainer logs them, the registry, the
table, the curves and the shipped-agent checks read them. A leaf, so the learner and the readers
share the name without the learner importing storage or reporting code."""

from __future__ import annotations

TRAIN_SR = "train/success_rate"  # the rolling train SR every trainer logs: curves, shipped agents and benchmarks read it by this name
