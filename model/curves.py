"""Training curves of one or more runs, from their TensorBoard scalars, drawn into one PNG.

``train`` logs ``loss/*`` every ``log_every`` steps, ``val_loss/*`` and ``val/<metric>/mean``,
``.../pooled`` (the paper's metrics on the val split, :mod:`model.metrics`) after each epoch, and
``time/minutes`` (training wall time, counted across resumes) with both. The curves are drawn
against those minutes, so that runs that raced for the same wall-time budget
(``train.max_minutes``) share one x axis; their steps differ.

``dogmflow curves --run Ours=runs/x/runs/dogmflow --run PredNet=... --out curves.png`` also writes
``curves.json`` beside the picture: the commit, and each run's folder, store and last step.
"""

from __future__ import annotations

import json
import os

import numpy as np

from dogmflow.datasets.provenance import provenance

#: (panel title, tag, y label): what a learning run is judged by. A panel no run has is left out.
PANELS = (
    # the two losses are not one quantity: training decodes z from the posterior (it sees the
    # future) and adds the KL; validation decodes the prior's mean and has no KL
    ("training loss (posterior z, with KL; smoothed)", "loss/total", "loss"),
    ("validation loss (prior z, without KL)", "val_loss/total", "loss"),
    ("validation vehicle soft-IoU (mean over tau)", "val/veh/soft_iou/mean", "soft-IoU"),
    ("validation flow EPE", "val/flow/epe/mean", "m"),
)


def read_scalars(run_dir: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every scalar of the run's ``tb/`` event files: ``{tag: (steps <int64: n>, values <float64: n>)}``,
    sorted by step; a step logged twice (a resumed run) keeps its last value."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tb = os.path.join(run_dir, "tb")
    if not os.path.isdir(tb):
        raise FileNotFoundError(f"{run_dir} has no TensorBoard folder tb/")
    acc = EventAccumulator(tb, size_guidance={"scalars": 0})  # 0: keep every event
    acc.Reload()
    out = {}
    for tag in acc.Tags()["scalars"]:
        by_step = {e.step: e.value for e in acc.Scalars(tag)}
        steps = np.array(sorted(by_step), dtype=np.int64)
        out[tag] = (steps, np.array([by_step[s] for s in steps], dtype=np.float64))
    return out


def minutes_at(scalars: dict, steps: np.ndarray) -> np.ndarray | None:
    """The training minutes at ``steps`` (interpolated in ``time/minutes``); None if not logged."""
    if "time/minutes" not in scalars:
        return None
    t_steps, t_min = scalars["time/minutes"]
    return np.interp(steps, t_steps, t_min)


def smooth(values: np.ndarray, weight: float = 0.9) -> np.ndarray:
    """TensorBoard's exponential moving average, debiased so that the first points are not pulled to 0."""
    out, last, norm = np.empty_like(values), 0.0, 0.0
    for i, v in enumerate(values):
        last, norm = weight * last + (1 - weight) * v, weight * norm + (1 - weight)
        out[i] = last / norm
    return out


def plot_curves(runs: dict[str, str], path: str, title: str = "") -> str:
    """One panel per :data:`PANELS` entry, a line per run (``{label: run_dir}``); returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    data = {label: read_scalars(run_dir) for label, run_dir in runs.items()}
    panels = [p for p in PANELS if any(p[1] in d for d in data.values())]
    if not panels:
        raise ValueError(f"none of {[p[1] for p in PANELS]} was logged by {list(runs.values())}")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.8), squeeze=False)
    by_minutes = all("time/minutes" in d for d in data.values())
    for ax, (name, tag, unit) in zip(axes[0], panels):
        for label, scalars in data.items():
            if tag not in scalars:
                continue
            steps, values = scalars[tag]
            x = minutes_at(scalars, steps) if by_minutes else steps
            y = smooth(values) if tag.startswith("loss/") else values
            ax.plot(x, y, marker="" if tag.startswith("loss/") else "o", ms=3, label=label)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("training wall time (min)" if by_minutes else "optimizer step")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    with open(os.path.splitext(path)[0] + ".json", "w") as f:  # where the picture came from
        json.dump(provenance(runs={label: _run_record(d) for label, d in runs.items()}), f, indent=1)
    return path


def _run_record(run_dir: str) -> dict:
    """A run's folder, the store it trained on and its last logged step."""
    record = {"run": os.path.abspath(run_dir)}
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            record["store"] = json.load(f).get("store")
    except (OSError, ValueError):
        record["store"] = None
    steps = read_scalars(run_dir).get("loss/total")
    record["last_step"] = int(steps[0][-1]) if steps is not None and len(steps[0]) else None
    return record
