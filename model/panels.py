"""Prediction-vs-truth pictures laid out like the paper's Fig. 5, and their GIF.

Columns: predictions P^veh | P^flow | W^veh | O (DOGM RGB) | W^dyn, then truth veh | flow | O.
Rows: the three input frames (S, DOGM RGB, velocity), the present t (D^veh, D^dyn and the
input DOGM at t), then tau = 1..T. Flow and velocity are drawn in the optical-flow colour code
(hue = direction, brightness = length, saturating at ``flow_max_m``); the ego drives up the picture.
"""

from __future__ import annotations

import cv2
import numpy as np

from dogmflow.datasets.pictures import ogm_rgb, write_gif

PRED_COLUMNS = ("P^veh", "P^flow", "W^veh", "O pred", "W^dyn")
TRUE_COLUMNS = ("veh true", "flow true", "O true")
LABEL_H = 22


def gray(p: np.ndarray) -> np.ndarray:
    """<np.uint8: H, W, 3> of a probability grid <H, W>."""
    g = np.clip(p * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=-1)


def vector_rgb(vec: np.ndarray, max_len: float) -> np.ndarray:
    """<np.uint8: H, W, 3> colour code of a (x, y) vector field <2, H, W> (metres or m/s).

    Hue is the direction in the picture (x up, y left), brightness the length up to ``max_len``.
    """
    x, y = vec[0].astype(np.float32), vec[1].astype(np.float32)
    angle = (np.degrees(np.arctan2(y, x)) % 360.0) / 2.0  # OpenCV hue is 0..180
    value = np.clip(np.hypot(x, y) / max_len, 0, 1) * 255.0
    hsv = np.stack([angle, np.full_like(angle, 255.0), value], axis=-1).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    bar = np.zeros((LABEL_H, tile.shape[1], 3), np.uint8)
    cv2.putText(bar, text, (4, LABEL_H - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([bar, tile])


def _row(tiles: list[np.ndarray | None], labels: list[str], shape: tuple[int, int]) -> np.ndarray:
    blank = np.full(shape + (3,), 40, np.uint8)
    cells = [_label(blank if t is None else t, lab) for t, lab in zip(tiles, labels)]
    sep = np.full((cells[0].shape[0], 2, 3), 255, np.uint8)
    out = []
    for k, c in enumerate(cells):
        out += [c, sep] if k < len(cells) - 1 else [c]
    return np.hstack(out)


def prediction_rows(sample: dict, pred: dict, flow_max_m: float = 5.0) -> list[np.ndarray]:
    """One RGB row per time: inputs (3 rows), present, then tau = 1..T.

    :param sample: one sample's numpy arrays (the shard schema, float32).
    :param pred: one sample's predictions (the contract's keys, numpy, no batch axis).
    """
    H, W = sample["inputs"].shape[-2:]
    ncol = len(PRED_COLUMNS) + len(TRUE_COLUMNS)
    rows = []
    for k, when in enumerate(("t-1.0 s", "t-0.5 s", "t")):
        x = sample["inputs"][k]
        tiles = [gray(x[5]), vector_rgb(x[3:5] * 0.5, flow_max_m), None, ogm_rgb(x[:3])] + [None] * (ncol - 4)
        rows.append(_row(tiles, [f"{when} S", "V (0.5 s)", "", "O input"] + [""] * (ncol - 4), (H, W)))
    det = pred.get("det")
    tiles = [
        gray(det[0]) if det is not None else None,
        None,
        None,
        ogm_rgb(sample["inputs"][-1, :3]),
        gray(det[1]) if det is not None else None,
        gray(sample["det"][0]),
        None,
        None,
    ]
    rows.append(_row(tiles, ["t D^veh", "", "", "O at t", "D^dyn", "veh true", "", ""], (H, W)))
    T = sample["fut_veh"].shape[0]
    for tau in range(T):

        def get(key, tau=tau):
            return pred[key][tau] if key in pred else None

        tiles = [
            gray(get("veh")) if "veh" in pred else None,
            vector_rgb(get("flow"), flow_max_m) if "flow" in pred else None,
            gray(get("w_veh")) if "w_veh" in pred else None,
            ogm_rgb(get("ogm")) if "ogm" in pred else None,
            gray(get("w_dyn")) if "w_dyn" in pred else None,
            gray(sample["fut_veh"][tau]),
            vector_rgb(sample["fut_flow"][tau], flow_max_m),
            ogm_rgb(sample["fut_ogm"][tau]),
        ]
        when = f"t+{0.5 * (tau + 1):.1f} s"
        rows.append(
            _row(
                tiles,
                [f"{when} {c}" if i == 0 else c for i, c in enumerate(PRED_COLUMNS + TRUE_COLUMNS)],
                (H, W),
            )
        )
    return rows


def write_panel(
    path_png: str, sample: dict, pred: dict, title: str = "", gif: str | None = None
) -> np.ndarray:
    """Write the Fig. 5-like panel (PNG) and, if ``gif``, an animation over the rows from t on."""
    rows = prediction_rows(sample, pred)
    sep = np.full((2, rows[0].shape[1], 3), 255, np.uint8)
    parts = []
    for r in rows:
        parts += [r, sep]
    panel = np.vstack(parts[:-1])
    if title:
        bar = np.zeros((28, panel.shape[1], 3), np.uint8)
        cv2.putText(bar, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        panel = np.vstack([bar, panel])
    cv2.imwrite(path_png, cv2.cvtColor(panel, cv2.COLOR_RGB2BGR))
    if gif:
        write_gif(gif, rows[2:], fps=2.0, max_side=1400)
    return panel
