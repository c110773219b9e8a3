"""The paper's figures from an evaluation (``dogmflow evaluate`` without ``--no-figures``).

Written into ``OUT/figures/``:

* ``fig5_panel.png`` + ``fig5_panel.gif``: the Fig. 5 layout (:mod:`model.panels`) for the split's
  sample with the most dynamic-vehicle cells over the horizon, predicted by Ours (else the first
  network);
* ``fig6_unknown.png``: Fig. 6, the unknown state O^unk: input at t, predicted and true at
  tau = 1..T, for the sample whose true O^unk changes most between t and t + 2.5 s;
* ``fig7_dynamic_recall.png``: Fig. 7, per-tau recall of dynamic pedestrians (and cyclists) in
  O^dyn of every network against W^dyn of Ours; the W^dyn curve starts at t = 0 from D^dyn (W^dyn_0
  is D^dyn, scored on the store's per-class dynamic masks at t, ``det_dyn_class``), as in the paper;
* ``vehicle_recall.png``: per-tau recall and recall-dynamic of P^veh, W^veh P^veh and W^veh (the
  paper's claim "recall of W^veh above P^veh", Table II), with the baselines' P^veh.

Line plots read ``metrics.json`` (the report of :func:`model.evaluate.evaluate`); the two grid
figures run the network on one sample.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from .metrics import dynamic_vehicle_mask
from .tables import NETWORK, REFERENCE, is_forecaster, is_twin

#: line styles of the references, by their report key
REFERENCE_STYLES = {
    "persistence": {"color": "0.5", "linestyle": ":"},
    "persistence_thresholded": {"color": "0.3", "linestyle": ":"},
    "constant_velocity": {"color": "tab:brown", "linestyle": "-."},
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def pick_samples(store: str, split: str) -> dict[str, int]:
    """Split-wide indices: ``dynamic``, the most dynamic-vehicle cells summed over tau (Fig. 5);
    ``unknown``, the largest mean |O^unk(t + T) - O^unk(t)| of the ground truth (Fig. 6)."""
    from dogmflow.datasets.shards import ShardDataset

    data = ShardDataset(store, split)
    if len(data) == 0:
        raise ValueError(f"split {split!r} of {store} has no samples")
    dyn, unk = [], []
    for k in range(len(data)):
        item = data[k]
        keys = [k for k in ("fut_veh", "fut_veh_dyn", "fut_flow") if k in item]
        dyn.append(int(dynamic_vehicle_mask({key: item[key][None] for key in keys}).sum()))
        unk.append(float((item["fut_ogm"][-1, 0] - item["inputs"][-1, 0]).abs().mean()))
    return {
        "dynamic": int(np.argmax(dyn)),
        "unknown": int(np.argmax(unk)),
        "dynamic_cells": int(max(dyn)),
        "unknown_change": float(max(unk)),
    }


def _one(store: str, split: str, index: int) -> tuple[dict, dict]:
    """(numpy sample without batch axis, batch of one) of a split-wide index."""
    from dogmflow.datasets.shards import ShardDataset

    item = ShardDataset(store, split)[index]
    batch = {k: (v[None] if torch.is_tensor(v) else [v]) for k, v in item.items()}
    return {k: v.numpy() for k, v in item.items() if torch.is_tensor(v)}, batch


@torch.no_grad()
def fig5_panel(checkpoint: str, store: str, split: str, index: int, out_dir: str, label: str) -> list[str]:
    """The Fig. 5 panel (PNG) and its GIF for one sample; returns the two paths."""
    from .panels import write_panel
    from .predict import OUTPUT_KEYS, load_forecaster

    sample, batch = _one(store, split, index)
    out = load_forecaster(checkpoint)(batch)
    pred = {k: out[k][0].float().numpy() for k in OUTPUT_KEYS if k in out}
    png, gif = os.path.join(out_dir, "fig5_panel.png"), os.path.join(out_dir, "fig5_panel.gif")
    write_panel(
        png,
        sample,
        pred,
        title=f"Fig. 5: {label} on {split}/{batch['scene'][0]} sample {int(sample['meta'][2])} (mean of P)",
        gif=gif,
    )
    return [png, gif]


@torch.no_grad()
def fig6_unknown(checkpoint: str, store: str, split: str, index: int, path: str, label: str) -> str:
    """Fig. 6: O^unk <H, W> at t, then predicted (top) and true (bottom) at tau = 1..T."""
    from .predict import load_forecaster

    sample, batch = _one(store, split, index)
    out = load_forecaster(checkpoint)(batch)
    if "ogm" not in out:
        raise ValueError(f"{label} predicts no DOGM (no ogm output): no Fig. 6")
    pred, true, now = out["ogm"][0, :, 0].float().numpy(), sample["fut_ogm"][:, 0], sample["inputs"][-1, 0]
    T = pred.shape[0]
    plt = _pyplot()
    fig, axes = plt.subplots(2, T + 1, figsize=(1.9 * (T + 1), 4.4), constrained_layout=True)
    for r, (name, grids) in enumerate((("predicted", pred), ("true", true))):
        axes[r, 0].imshow(now, cmap="gray", vmin=0, vmax=1)
        axes[r, 0].set_title("input t", fontsize=9)
        axes[r, 0].set_ylabel(name, fontsize=10)
        for tau in range(T):
            im = axes[r, tau + 1].imshow(grids[tau], cmap="gray", vmin=0, vmax=1)
            axes[r, tau + 1].set_title(f"t+{0.5 * (tau + 1):.1f} s", fontsize=9)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes, shrink=0.8, label="O^unk")
    fig.suptitle(
        f"Fig. 6: unknown state O^unk, {label}, {split}/{batch['scene'][0]} sample {int(sample['meta'][2])}",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _tex(label: str) -> str:
    """'Ours W^veh·P^veh' -> matplotlib mathtext for the grid names."""
    for grid in ("W^veh·P^veh", "P^veh", "W^veh", "W^dyn", "O^dyn"):
        if grid in label:
            return label.replace(
                grid,
                "$" + grid.replace("·", r"\cdot ").replace("^veh", "^{veh}").replace("^dyn", "^{dyn}") + "$",
            )
    return label


def _curve(
    ax, tau_s: list[float], entry: dict | None, label: str, at_t0: dict | None = None, **style
) -> bool:
    """Plot one metric's per-tau values (gaps where undefined); False when nothing is defined.

    :param at_t0: a one-value metric at t = 0 (e.g. D^dyn's recall, W^dyn_0), drawn as the first point.
    """
    if entry is None or all(v is None for v in entry["per_tau"]):
        return False
    x, y = list(tau_s), [np.nan if v is None else v for v in entry["per_tau"]]
    if at_t0 is not None:
        x, y = [0.0] + x, [np.nan if at_t0["per_tau"][0] is None else at_t0["per_tau"][0]] + y
    ax.plot(x, y, label=_tex(label), **{"marker": "o", **style})
    return True


def _style(net: dict, label: str) -> dict:
    if net["kind"] == REFERENCE:
        return REFERENCE_STYLES.get(net.get("key"), {"color": "0.5", "linestyle": ":"})
    return {} if net.get("arch") == "dogmflow" else {"linestyle": "--"}


def fig7_dynamic_recall(report: dict, path: str) -> str:
    """Fig. 7: recall of dynamic pedestrians (left) and cyclists (right) per tau (seconds)."""
    plt = _pyplot()
    tau = report["tau_s"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, agent, name in zip(axes, ("ped", "cyc"), ("pedestrians", "cyclists")):
        drawn = False
        for label, net in report["networks"].items():
            if is_twin(net):  # its O^dyn and W^dyn are its network's
                continue
            m = net["result"]["metrics"]
            drawn |= _curve(
                ax, tau, m.get(f"{agent}_dyn/recall_o_dyn"), f"{label} O^dyn", **_style(net, label)
            )
            t0 = m.get(f"{agent}_dyn/recall_d_dyn_t0")  # W^dyn_0 = D^dyn
            drawn |= _curve(
                ax,
                tau,
                m.get(f"{agent}_dyn/recall_w_dyn"),
                f"{label} W^dyn" + (" (t = 0: D^dyn)" if t0 else ""),
                at_t0=t0,
                linewidth=2.5,
                marker="s",
            )
        if not drawn:
            ax.text(
                0.5,
                0.5,
                f"no dynamic {name}\nin this split's ground truth",
                ha="center",
                va="center",
                transform=ax.transAxes,
            )
        else:
            ax.legend(fontsize=8)
        support = [  # the horizon's cells (recall_d_dyn_t0 counts those at t = 0)
            n["result"]["metrics"][key]["support"]
            for n in report["networks"].values()
            for key in (f"{agent}_dyn/recall_o_dyn", f"{agent}_dyn/recall_w_dyn")
            if key in n["result"]["metrics"]
        ][:1]
        cells = (
            f" ({int(min(support[0]))}-{int(max(support[0]))} true cells per τ)"
            if support and max(support[0]) > 0
            else ""
        )
        ax.set(
            title=f"dynamic {name}{cells}",
            xlabel="prediction horizon τ (s)",
            ylabel="recall",
            ylim=(-0.02, 1.02),
            xticks=[0.0] + list(tau),
        )
        ax.grid(alpha=0.3)
    fig.suptitle(
        f"Fig. 7: agent-agnostic recall, {report['split']} ({report['n_samples']} samples)", fontsize=11
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def vehicle_recall_curve(report: dict, path: str) -> str:
    """Per-tau binary recall and recall-dynamic of P^veh, W^veh P^veh, W^veh and the baselines."""
    plt = _pyplot()
    tau = report["tau_s"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for ax, which, title in zip(axes, ("recall", "recall_dyn"), ("all vehicles", "dynamic vehicles")):
        for label, net in report["networks"].items():
            if not is_forecaster(net):
                continue
            m = net["result"]["metrics"]
            style = _style(net, label)
            if net.get("arch") == "dogmflow" and not is_twin(net):
                for key, grid, width in (
                    ("veh", "P^veh", 1.5),
                    ("w_veh_p_veh", "W^veh·P^veh", 1.5),
                    ("w_veh", "W^veh", 2.5),
                ):
                    _curve(ax, tau, m.get(f"{key}/{which}"), f"{label} {grid}", linewidth=width)
            else:
                _curve(ax, tau, m.get(f"veh/{which}"), label if is_twin(net) else f"{label} P^veh", **style)
        ax.set(
            title=f"{title}: recall (p > 0.5)",
            xlabel="prediction horizon τ (s)",
            ylabel="recall",
            ylim=(-0.02, 1.02),
            xticks=tau,
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"Vehicle recall per τ, {report['split']} ({report['n_samples']} samples)", fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_figures(report: dict, out_dir: str) -> list[str]:
    """All figures of an evaluation report into ``out_dir`` (created); returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    written = [
        fig7_dynamic_recall(report, os.path.join(out_dir, "fig7_dynamic_recall.png")),
        vehicle_recall_curve(report, os.path.join(out_dir, "vehicle_recall.png")),
    ]
    nets = [(label, n) for label, n in report["networks"].items() if n["kind"] == NETWORK]
    if not nets:
        return written
    ours = [x for x in nets if x[1]["arch"] == "dogmflow"]
    label, net = (ours or nets)[0]
    picks = pick_samples(report["store"], report["split"])
    written += fig5_panel(
        net["checkpoint"], report["store"], report["split"], picks["dynamic"], out_dir, label
    )
    with_ogm = [x for x in (ours or []) + nets if x[1]["config"]["network"].get("ogm", True)]
    if with_ogm:
        label, net = with_ogm[0]
        written.append(
            fig6_unknown(
                net["checkpoint"],
                report["store"],
                report["split"],
                picks["unknown"],
                os.path.join(out_dir, "fig6_unknown.png"),
                label,
            )
        )
    return written
