"""The composite loss: the paper's eqs. 3-9 (§IV-E), and an optional soft-IoU term (off by
default). Computed in float32, outside autocast.

Every term is a mean over the h x w cells (and the T steps) of one sample, averaged over the
batch: the ``1 / (hwT)`` of the equations. The flow term keeps that normaliser although it is
masked (eq. 5 divides by hwT, not by the number of masked cells). Terms are returned unweighted
under their own names, the weighted sum under ``total``; a head that is off has no term.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import LossConfig, NetworkConfig


def bce_logits(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean binary cross-entropy H(sigmoid(logits), target) over every element."""
    return F.binary_cross_entropy_with_logits(logits.float(), target.float())


def bce_probs(prob: torch.Tensor, target: torch.Tensor, eps: float) -> torch.Tensor:
    """Mean BCE of probabilities (the warped products W * P are not logits), clamped from log 0."""
    p = prob.float().clamp(eps, 1 - eps)
    t = target.float()
    return -(t * torch.log(p) + (1 - t) * torch.log(1 - p)).mean()


def masked_flow_l1(
    flow: torch.Tensor, true_flow: torch.Tensor, true_stat: torch.Tensor, threshold: float
) -> torch.Tensor:
    """Eq. 5: ``1/(hwT) sum |P^flow - P~^flow|_1 * I(P~^flow != 0 or O~^stat > 0.5)``.

    :param flow, true_flow: <B, T, 2, H, W> metres; :param true_stat: <B, T, H, W>.
    """
    mask = (true_flow.abs().sum(dim=2) > 0) | (true_stat > threshold)
    l1 = (flow.float() - true_flow.float()).abs().sum(dim=2)  # the L1 norm of the 2-vector
    return (l1 * mask).mean()


def soft_iou_loss(prob: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - soft-IoU``, the ratio :mod:`model.metrics` scores: per tau, ``sum p g / sum (p + g -
    p g)`` over the batch and the cells, then the mean over tau.

    :param prob, target: <B, T, H, W> in [0, 1]. A tau whose union is empty counts as IoU 1 here
        (the metric leaves it out; a sigmoid's output is never 0, so it does not arise).
    """
    p, g = prob.float(), target.float()
    inter = (p * g).sum(dim=(0, 2, 3))
    union = (p + g - p * g).sum(dim=(0, 2, 3))
    iou = torch.where(union > 0, inter / union.clamp_min(1e-6), torch.ones_like(union))
    return 1 - iou.mean()


def kl_diagonal(
    mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor
) -> torch.Tensor:
    """KL(Q || P) of diagonal Gaussians, summed over the latent dimensions, mean over the batch."""
    mu_q, logvar_q, mu_p, logvar_p = (t.float() for t in (mu_q, logvar_q, mu_p, logvar_p))
    kl = 0.5 * (logvar_p - logvar_q + (torch.exp(logvar_q) + (mu_q - mu_p) ** 2) / torch.exp(logvar_p) - 1)
    return kl.sum(dim=1).mean()


def forecast_losses(out: dict, batch: dict, lam: LossConfig, net: NetworkConfig) -> dict[str, torch.Tensor]:
    """All terms of eq. 9 that this configuration has, and their weighted sum.

    :return: {"det_veh", "det_dyn", "veh", "soft_iou", "flow", "ogm_unk", "ogm_stat", "ogm_dyn", "warp_veh",
        "warp_dyn", "kl"} (those that exist) and "total", each a scalar float32 tensor.
    """
    if lam.flow is None:
        raise ValueError("loss.flow (lambda_flow) is unresolved: call ForecastConfig.resolve() first")
    terms: dict[str, torch.Tensor] = {}
    weights: dict[str, float] = {}
    fut_ogm = batch["fut_ogm"]  # [O_unk, O_stat, O_dyn]
    if "det_logits" in out:
        for k, name, on in ((0, "det_veh", net.det_veh), (1, "det_dyn", net.det_dyn)):
            if on:  # eq. 3, applied to both detection grids with lambda_det
                terms[name] = bce_logits(out["det_logits"][:, k], batch["det"][:, k])
                weights[name] = lam.det
    terms["veh"] = bce_logits(out["veh_logits"], batch["fut_veh"])  # eq. 4
    weights["veh"] = lam.veh
    if lam.soft_iou > 0:
        terms["soft_iou"] = soft_iou_loss(out["veh"], batch["fut_veh"])
        weights["soft_iou"] = lam.soft_iou
    if "flow" in out:  # eq. 5
        terms["flow"] = masked_flow_l1(out["flow"], batch["fut_flow"], fut_ogm[:, :, 1], lam.static_threshold)
        weights["flow"] = lam.flow
    if "ogm" in out:  # eq. 6, one term per channel
        for k, name, w in ((0, "ogm_unk", lam.unk), (1, "ogm_stat", lam.stat), (2, "ogm_dyn", lam.dyn)):
            terms[name] = F.mse_loss(out["ogm"][:, :, k].float(), fut_ogm[:, :, k].float())
            weights[name] = w
    if "w_veh" in out and lam.warp_veh > 0:  # eq. 7: H(W^veh . P^veh, P~^veh)
        terms["warp_veh"] = bce_probs(out["w_veh"] * out["veh"], batch["fut_veh"], lam.bce_eps)
        weights["warp_veh"] = lam.warp_veh
    if "w_dyn" in out and "ogm" in out and lam.warp_dyn > 0:  # eq. 8: H(W^dyn . O^dyn, O~^dyn)
        terms["warp_dyn"] = bce_probs(out["w_dyn"] * out["ogm"][:, :, 2], fut_ogm[:, :, 2], lam.bce_eps)
        weights["warp_dyn"] = lam.warp_dyn
    if "mu_q" in out:  # training only: the posterior exists
        terms["kl"] = kl_diagonal(out["mu_q"], out["logvar_q"], out["mu_p"], out["logvar_p"])
        weights["kl"] = lam.kl
    terms["total"] = sum(weights[k] * terms[k] for k in weights)
    return terms
