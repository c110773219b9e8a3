"""The paper's video-prediction baselines on DOGM frames (§V-B): PredNet (4 ch) and PredRNN-V2 (4 and 6 ch).

Both keep the forecaster contract of :mod:`model` (``out = model(batch, step)``,
``terms = model.loss(out, batch)``) and return ``veh``, ``ogm`` (and, with 6 channels, ``flow``),
plus ``frames`` (every next-frame prediction, for the loss) and, for PredRNN, ``decouple``.
"""

from .prednet import PredNet, PredNetConfig, build_prednet
from .predrnn import PredRNN, PredRNNConfig, build_predrnn, sampling_probabilities

__all__ = [
    "PredNet",
    "PredNetConfig",
    "build_prednet",
    "PredRNN",
    "PredRNNConfig",
    "build_predrnn",
    "sampling_probabilities",
    "n_parameters",
]


def n_parameters(model) -> int:
    """Trainable parameters of a module."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
