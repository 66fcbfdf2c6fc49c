"""Forward and inverse MLP surrogates trained on FEM data (issue 5).

>>> from parmslab.models import ForwardMLP, InverseMLP, load_model
>>> ForwardMLP.paper().hidden
(73, 300, 580, 880, 1200)

``python -m parmslab.models train --help`` trains and ships the models
(see ``data/models/README.md``).
"""

from __future__ import annotations

from .metrics import mse, r2_score, rmse
from .mlp import (FIELDS, FORMAT_VERSION, PAPER_FORWARD_HIDDEN, PAPER_INVERSE_HIDDEN, ForwardMLP,
                  InverseMLP, StandardisedMLP, SurrogateMLP, EnsembleModule, SymmetrisedModule, SYMMETRIES,
                  load_model, merge_models)
from .training import TrainConfig, TrainingHistory

__all__ = [
    "ForwardMLP", "InverseMLP", "SurrogateMLP", "StandardisedMLP", "EnsembleModule", "load_model", "r2_score", "mse", "rmse",
    "TrainConfig", "TrainingHistory", "FORMAT_VERSION", "FIELDS", "PAPER_FORWARD_HIDDEN",
    "PAPER_INVERSE_HIDDEN", "merge_models",
]
