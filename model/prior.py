"""A reference forecast that the network's heads refine (``network.prior``; the paper has none).

A *motion prior* in the forecasting sense: a forecast made before learning anything. It is not
the CVAE's present distribution P(z | h_t) (``DogmFlowNet.present``).

With ``prior = "constant_velocity"`` (or ``"persistence"``) every head predicts a *residual* over
what that reference forecasts from the same inputs (``model.references``), and the heads' last
convolutions start at zero, so that an untrained network *is* the reference and training can only
move it where the loss says the reference is wrong:

* P^veh logits = ``gain * logit(prior veh) + head``;
* P^flow = ``prior flow + head`` (metres, the backward-flow convention);
* Z^ogm logits = ``log [free, stat, dyn, unk] of the prior + head`` (softmax: probabilities again,
  renormalised where the reference's channels sum over 1: constant velocity can land dynamic mass
  on a cell that keeps its static mass);
* D^veh, D^dyn logits = ``gain * logit(S_t or O^dyn_t) + head`` (the present: the detection at t).

Why: on CPU budgets the paper's network spends its first thousands of steps at the constant
prior of P^veh, below thresholded persistence and constant velocity
(docs/results/forecast-vs-baselines/), while constant velocity already encodes most of the
motion. The reference is computed without gradient and outside autocast (float32, as the scored
reference rows): it is an input, not a learnt part.
"""

from __future__ import annotations

import torch

from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.shards import INPUT_CHANNELS

from .references import FORECASTS, present_frame

#: The clamp of a prior probability before its logit or log: ``logit(1e-3) = -6.9``, confident
#: enough for an empty cell, and a finite gradient for the head that corrects it.
PRIOR_EPS = 1e-3

_S = INPUT_CHANNELS.index("S")
_DYN = INPUT_CHANNELS.index("O_dyn")


@torch.no_grad()
def prior_forecast(batch: dict, name: str, n_future: int, grid: GridSpec) -> dict[str, torch.Tensor]:
    """The reference's forecast in the heads' terms.

    :param batch: the contract's batch (``inputs <B, 3, 6, H, W>``, velocities in m/s).
    :param name: a key of :data:`model.references.FORECASTS` (``config.PRIORS`` less ``none``).
    :param n_future: T, the steps forecast; :param grid: the sample grid (cells to metres).
    :return: ``veh_logits <B, T, H, W>``, ``flow <B, T, 2, H, W>`` (m), ``ogm_logprobs
        <B, T, 4, H, W>`` in the DOGM head's order [free, stat, dyn, unk], ``det_logits
        <B, 2, H, W>`` ([S_t, O^dyn_t] as logits).
    """
    if name not in FORECASTS:
        raise ValueError(f"no reference forecast is called {name!r} ({', '.join(FORECASTS)})")
    with torch.autocast(batch["inputs"].device.type, enabled=False):
        ref = FORECASTS[name](batch, n_future, grid)
    unk, stat, dyn = ref["ogm"].float().unbind(2)
    free = (1 - unk - stat - dyn).clamp_min(0)
    four = torch.stack([free, stat, dyn, unk], dim=2)
    present = present_frame(batch)
    det = torch.stack([present[:, _S], present[:, _DYN]], dim=1).clamp(0, 1)
    return {
        "veh_logits": torch.logit(ref["veh"].float(), eps=PRIOR_EPS),
        "flow": ref["flow"].float(),
        "ogm_logprobs": torch.log(four.clamp_min(PRIOR_EPS)),
        "det_logits": torch.logit(det, eps=PRIOR_EPS),
    }
