"""One constructor for every architecture that ``dogmflow train --arch`` knows."""

from __future__ import annotations

import torch

from dogmflow.datasets import settings

from .config import ForecastConfig

ARCHS = ("dogmflow", "prednet", "predrnn")


def build_model(cfg: ForecastConfig) -> torch.nn.Module:
    """The forecaster of ``cfg.arch`` (the contract in :mod:`model`), freshly initialised."""
    if cfg.arch == "dogmflow":
        from .network import DogmFlowNet

        return DogmFlowNet(cfg, cfg.sample_grid)
    if cfg.arch == "prednet":
        from .baselines.prednet import PredNetConfig, build_prednet

        return build_prednet(_baseline_config(PredNetConfig, cfg.baseline))
    if cfg.arch == "predrnn":
        from .baselines.predrnn import PredRNNConfig, build_predrnn

        return build_predrnn(_baseline_config(PredRNNConfig, cfg.baseline))
    raise ValueError(f"unknown architecture {cfg.arch!r}; known: {', '.join(ARCHS)}")


def _baseline_config(kind, values: dict):
    """The baseline's own config dataclass from ``cfg.baseline`` (lists from JSON become tuples)."""
    return settings.from_dict(kind, values, f"the {kind.__name__} settings (baseline.*)")


def count_parameters(model: torch.nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level module, and ``total``."""
    rows = {
        name: sum(p.numel() for p in child.parameters() if p.requires_grad)
        for name, child in model.named_children()
    }
    rows = {k: v for k, v in rows.items() if v}
    rows["total"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return rows
