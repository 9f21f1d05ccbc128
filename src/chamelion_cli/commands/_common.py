"""Help panel names shared by the command modules (no heavy imports here)."""

from __future__ import annotations

PANEL_INSPECT = "Inspect"
PANEL_SIMULATE = "Simulate"
PANEL_MAP = "Build the prior map"
PANEL_TRAIN = "Train a model"
PANEL_DETECT = "Detect changes"
PANEL_SCORE = "Evaluate"
