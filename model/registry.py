"""One constructor for every architecture that ``dogmflow train --arch`` knows."""

from __future__ import annotations

from dataclasses import fields

import torch

from .config import ForecastConfig

ARCHS = ("dogmflow", "prednet", "predrnn")


def build_model(cfg: ForecastConfig) -> torch.nn.Module:
    """The forecaster of ``cfg.arch`` (the contract in :mod:`model`), freshly initialised."""
    if cfg.arch == "dogmflow":
        from .network import DogmFlowNet

        return DogmFlowNet(cfg)
    if cfg.arch == "prednet":
        from .baselines.prednet import PredNetConfig, build_prednet

        return build_prednet(_baseline_config(PredNetConfig, cfg.baseline))
    if cfg.arch == "predrnn":
        from .baselines.predrnn import PredRNNConfig, build_predrnn

        return build_predrnn(_baseline_config(PredRNNConfig, cfg.baseline))
    raise ValueError(f"unknown architecture {cfg.arch!r}; known: {', '.join(ARCHS)}")


def _baseline_config(kind, settings: dict):
    """The baseline's own config dataclass from ``cfg.baseline`` (lists from JSON become tuples)."""
    known = {f.name for f in fields(kind)}
    unknown = set(settings) - known
    if unknown:
        raise ValueError(f"unknown {kind.__name__} settings {sorted(unknown)}; known: {sorted(known)}")
    return kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()})


def count_parameters(model: torch.nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level module, and ``total``."""
    rows = {
        name: sum(p.numel() for p in child.parameters() if p.requires_grad)
        for name, child in model.named_children()
    }
    rows = {k: v for k, v in rows.items() if v}
    rows["total"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return rows
