"""``dogmflow ablate``: train and evaluate the decoder configurations of the paper's Table III.

Each row of :data:`model.config.ABLATIONS` is ``base_cfg`` with that row's overrides (same seed and
training settings), trained into ``OUT/<row>/`` and evaluated into ``OUT/<row>/eval/``
(:func:`model.evaluate.evaluate`, no references). Output::

    OUT/table_3.md  OUT/table_3.csv   the Table III layout
    OUT/ablation.json                 per row: config, checkpoint, the horizon figures shown

Resumable: a row whose ``eval/metrics.json`` names a checkpoint that still exists is neither
retrained nor re-evaluated; an interrupted row resumes training from its latest checkpoint. A row
folder trained with other settings is an error (mixing them would make the table a lie).
"""

from __future__ import annotations

import dataclasses
import json
import os

from dogmflow.datasets.grid import sample_grid_from
from dogmflow.datasets.shards import store_grid

from .config import ABLATIONS, ForecastConfig
from .evaluate import check_s_source
from .tables import Table, grid_label, metric, s_source_label

CHECK = "✓"
#: Table III's metric columns: (header, metric name, scale).
COLUMNS = [
    ("EPE (m) ↓", "flow/epe", 1.0),
    ("EPE (cells) ↓", "flow/epe_cells", 1.0),
    ("MSE O^unk ×1e-2 ↓", "ogm/mse_unk", 100.0),
    ("MSE O^dyn ×1e-2 ↓", "ogm/mse_dyn", 100.0),
    ("MSE O^stat ×1e-2 ↓", "ogm/mse_stat", 100.0),
    ("Veh IoU ↑", "veh/iou", 1.0),
    ("Veh Recall ↑", "veh/recall", 1.0),
    ("Veh R-dyn ↑", "veh/recall_dyn", 1.0),
    ("Warped R-dyn Veh (W^veh) ↑", "w_veh/recall_dyn", 1.0),
    ("Warped R-dyn Ped (W^dyn) ↑", "ped_dyn/recall_w_dyn", 1.0),
    ("Warped R-dyn Cyc (W^dyn) ↑", "cyc_dyn/recall_w_dyn", 1.0),
]
DECODER = ["D^veh", "D^dyn", "P^veh", "P^flow", "Z^ogm", "W^veh loss", "W^dyn loss"]


def decoder_marks(cfg: ForecastConfig) -> list[str]:
    """Table III's checkmarks: which heads exist and which warped-grid losses are on."""
    n, loss = cfg.network, cfg.loss
    on = [
        n.det_veh,
        n.det_dyn,
        True,
        n.flow,
        n.ogm,
        n.det_veh and n.flow and loss.warp_veh > 0,
        n.det_dyn and n.flow and loss.warp_dyn > 0,
    ]
    return [CHECK if x else "" for x in on]


def _comparable(d: dict) -> dict:
    """A config dict as saved (JSON lists, not tuples), without what train() adds."""
    return json.loads(
        json.dumps({k: v for k, v in d.items() if k not in ForecastConfig.RUN_KEYS and k != "dataset"})
    )


def _row_done(run_dir: str) -> dict | None:
    """The row's evaluation report, when it names a checkpoint that exists; else None."""
    path = os.path.join(run_dir, "eval", "metrics.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        report = json.load(f)
    if all(os.path.isdir(c) for c in report["checkpoints"]):
        return report
    return None


def table_3(rows: dict[str, dict], s_source: dict | None = None, grid: dict | None = None) -> Table:
    """Table III from ``{row: {"config": ForecastConfig dict, "result": accumulator result}}``.

    :param s_source: the store's (:func:`model.evaluate.store_s_source`), named in the title.
    :param grid: the store's sample grid (None: the paper's), named in the title; its cell edge
        is the unit of the EPE (cells) column.
    """
    cell_m = sample_grid_from(grid).resolution
    t = Table(
        "Table III: ablation of the decoder configuration (mean over the horizon); "
        + s_source_label(s_source)
        + "; "
        + grid_label(grid),
        ["Row"] + DECODER + [c[0] for c in COLUMNS],
    )
    undefined = []
    for name, row in rows.items():
        cfg = ForecastConfig.from_dict(_comparable(row["config"]))
        cells = []
        for _, key, scale in COLUMNS:
            v = metric(row["result"], key, scale)
            if v is None and key in row["result"]["metrics"]:
                undefined.append(key)
            cells.append(v)
        t.rows.append((name, decoder_marks(cfg) + cells))
    text = "–: the configuration has no such output"
    if undefined:
        text += f"; or no ground-truth cells of that kind in the split: {', '.join(sorted(set(undefined)))}"
    t.notes += [
        text + ".",
        (
            "Vehicles: binary (p > 0.5) P^veh; warped: binary recall of dynamic vehicles in W^veh, "
            "of dynamic pedestrians and cyclists in W^dyn."
        ),
        f"EPE in metres and in cells of {cell_m:g} m.",
    ]
    return t


def ablate(
    store: str,
    out_dir: str,
    base_cfg: ForecastConfig,
    rows: list[str] | None = None,
    split: str = "val",
    batch_size: int = 2,
    max_batches: int | None = None,
    progress: bool = True,
    allow_gt_s: bool = False,
) -> dict:
    """Train and evaluate each Table III row; write and return the table.

    A store whose S is ground truth (``gt`` / ``mixed``) is refused before any training unless
    ``allow_gt_s`` (:func:`model.evaluate.check_s_source`).

    :param rows: keys of :data:`ABLATIONS` (default all six, in the paper's order).
    :param batch_size, max_batches: of the evaluation (training uses ``base_cfg.train``).
    :return: ``{"rows": {row: {config, checkpoint, result, trained}}, "table": Table, "files": {...}}``.
    """
    from .evaluate import evaluate
    from .train import dataset_of_store, train

    rows = list(ABLATIONS) if rows is None else list(rows)
    unknown = [r for r in rows if r not in ABLATIONS]
    if unknown:
        raise ValueError(f"unknown ablation rows {unknown}; known: {', '.join(ABLATIONS)}")
    if base_cfg.arch != "dogmflow":
        raise ValueError(f"Table III ablates the dogmflow network, not {base_cfg.arch!r}")
    s_source = check_s_source(store, allow_gt_s)
    if base_cfg.loss.flow is None:  # resolved as train() does, so that the saved config compares equal
        base_cfg = base_cfg.with_overrides({"dataset": dataset_of_store(store)}).resolve()
    # the store's grid, as train() records it: a row trained on another grid is not reused
    base_cfg = dataclasses.replace(base_cfg, grid=store_grid(store).to_dict())
    base_cfg = base_cfg.with_overrides({"train.allow_gt_s": allow_gt_s})  # train() checks it too
    os.makedirs(out_dir, exist_ok=True)
    done: dict[str, dict] = {}
    for name in rows:
        cfg = base_cfg.with_overrides(ABLATIONS[name])
        run_dir = os.path.join(out_dir, name)
        saved = os.path.join(run_dir, "config.json")
        if os.path.isfile(saved):
            with open(saved) as f:
                before = _comparable(json.load(f))
            if before != _comparable(cfg.resolve().to_dict()):
                raise ValueError(f"{run_dir} was trained with other settings; use another --out or delete it")
        report = _row_done(run_dir)
        trained = report is None
        if trained:
            train(cfg, store, run_dir, resume=True, progress=progress)
            report = evaluate(
                [run_dir],
                store,
                os.path.join(run_dir, "eval"),
                split=split,
                batch_size=batch_size,
                max_batches=max_batches,
                persistence=False,
                progress=progress,
                allow_gt_s=allow_gt_s,
            )
        net = next(iter(report["networks"].values()))
        done[name] = {
            "config": net["config"],
            "checkpoint": net["checkpoint"],
            "result": net["result"],
            "trained": trained,
        }
    table = table_3(done, s_source, store_grid(store).to_dict())
    files = {
        "table": os.path.join(out_dir, "table_3.md"),
        "csv": os.path.join(out_dir, "table_3.csv"),
        "json": os.path.join(out_dir, "ablation.json"),
    }
    with open(files["table"], "w") as f:
        f.write(table.markdown())
    table.write_csv(files["csv"])
    with open(files["json"], "w") as f:
        json.dump(
            {
                "store": os.path.abspath(store),
                "split": split,
                "s_source": s_source,
                "rows": {
                    k: {
                        "config": v["config"],
                        "checkpoint": v["checkpoint"],
                        "figures": {key: metric(v["result"], key) for _, key, _ in COLUMNS},
                    }
                    for k, v in done.items()
                },
            },
            f,
            indent=1,
        )
    return {"rows": done, "table": table, "files": files}
