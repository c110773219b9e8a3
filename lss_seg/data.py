"""Training / inference inputs of one keyframe: six augmented camera images with their geometry,
the DOGM states and the ground-truth vehicle grid, all on the LSS BEV grid.

The LSS stage (``pipeline.stages.lss``) lists the keyframes as :class:`KeyframeRecord` s: camera
records from the dataset adapter and the path of the keyframe's grids file in the frames store,
read through :mod:`datasets.frames_store` (``kf_<k>.npz``: ``P <float16: 4, H, W>`` = [free, stat,
dyn, unk] and ``vehicle <uint8: H, W>`` on the DOGM grid, ego frame of the keyframe).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from dogmflow.datasets import geometry
from dogmflow.datasets.errors import DatasetError
from dogmflow.datasets.frames_store import read_keyframe
from dogmflow.datasets.grid import GridSpec
from dogmflow.datasets.records import Camera

from .config import LssConfig
from .geometry.frustum import aug_affine, sample_aug, warp_image

DOGM_FILL = (0.0, 0.0, 0.0, 1.0)  # [free, stat, dyn, unk] beyond the DOGM grid: unknown (docs/design.md)


@dataclass(frozen=True)
class KeyframeRecord:
    """One keyframe as the LSS stage needs it.

    :param global_from_ego: <np.float64: 4, 4> the keyframe's (LiDAR) ego pose: the BEV frame.
    :param grids_path: the keyframe's grids file ('' at inference without DOGM / truth).
    """

    scene: str
    index: int
    token: str
    global_from_ego: np.ndarray
    cameras: dict[str, Camera]
    grids_path: str = ""
    dogm_grid: GridSpec | None = None
    extra: dict = field(default_factory=dict)


def keyframe_ego_from_camera(camera: Camera, global_from_ego_kf: np.ndarray) -> np.ndarray:
    """<np.float64: 4, 4> camera frame -> the keyframe's ego frame, through the camera's own ego
    pose (it fired tens of ms from the LiDAR: decimetres at speed)."""
    return geometry.invert(global_from_ego_kf) @ camera.global_from_ego @ camera.ego_from_camera


def block_average(
    grids: np.ndarray, source: GridSpec, target: GridSpec, fill: tuple[float, ...]
) -> np.ndarray:
    """Area-average <C, H, W> grids of one ego frame onto a coarser, concentric grid of the same frame.

    Exact when the target cell is a whole number of source cells and the grids' corners line up
    on the source lattice (DOGM 0.1 m -> BEV 0.5 m); the target beyond the source takes ``fill``.

    :return: <np.float32: C, H', W'>.
    """
    f = target.resolution / source.resolution
    k = int(round(f))
    if abs(f - k) > 1e-6 or k < 1:
        raise ValueError(
            f"target resolution {target.resolution} m must be a whole multiple of {source.resolution} m"
        )
    x0, y0 = target.metres_from_cell(-0.5, -0.5)  # the target's top-left corner
    r0, c0 = source.cell_from_metres(x0, y0)
    r0, c0 = float(r0) + 0.5, float(c0) + 0.5  # corner, in source cells
    if abs(r0 - round(r0)) > 1e-6 or abs(c0 - round(c0)) > 1e-6:
        raise ValueError(f"grids {source} and {target} do not line up on the source lattice")
    r0, c0 = int(round(r0)), int(round(c0))
    rows, cols = target.rows * k, target.cols * k
    out = np.empty((grids.shape[0], rows, cols), np.float32)
    out[:] = np.asarray(fill, np.float32)[:, None, None]
    sr0, sc0 = max(r0, 0), max(c0, 0)
    sr1, sc1 = min(r0 + rows, source.rows), min(c0 + cols, source.cols)
    if sr1 > sr0 and sc1 > sc0:
        out[:, sr0 - r0 : sr1 - r0, sc0 - c0 : sc1 - c0] = grids[:, sr0:sr1, sc0:sc1]
    return out.reshape(grids.shape[0], target.rows, k, target.cols, k).mean(axis=(2, 4))


def load_bev_grids(record: KeyframeRecord, cfg: LssConfig) -> tuple[np.ndarray, np.ndarray]:
    """DOGM states and the vehicle truth of a keyframe, on the BEV grid.

    :return: (dogm <np.float32: 3, H, W> [unk, stat, dyn], vehicle <np.float32: H, W> in {0, 1}:
        a cell is a vehicle when at least half of it is).
    """
    if record.dogm_grid is None or not record.grids_path:
        raise ValueError(f"keyframe {record.index} of {record.scene} has no grids file")
    grids = read_keyframe(record.grids_path, names=("P", "vehicle"), scene=record.scene)
    P, vehicle = grids["P"].astype(np.float32), grids["vehicle"].astype(np.float32)
    if P.shape != (4,) + record.dogm_grid.shape or vehicle.shape != record.dogm_grid.shape:
        raise DatasetError(
            f"scene {record.scene}: {record.grids_path} has P {P.shape}, vehicle {vehicle.shape}; "
            f"the DOGM grid is {record.dogm_grid.shape}"
        )
    grid = cfg.bev_grid
    dogm = block_average(P, record.dogm_grid, grid, DOGM_FILL)[[3, 1, 2]]
    veh = block_average(vehicle[None], record.dogm_grid, grid, (0.0,))[0]
    return dogm, (veh >= 0.5).astype(np.float32)


class ImageCache:
    """Decoded camera images kept at ``scale`` of their size (decoding 1600 x 900 JPEGs dominates
    otherwise); keyed by path."""

    def __init__(self, scale: float) -> None:
        self.scale = scale
        self._images: dict[str, np.ndarray] = {}

    def get(self, camera: Camera) -> np.ndarray:
        """<np.uint8: h, w, 3> RGB at ``scale``."""
        img = self._images.get(camera.image_path)
        if img is None:
            full = camera.load_image()
            if full.shape[:2] != (camera.height, camera.width):
                raise DatasetError(
                    f"scene {camera.scene}: {camera.image_path} is {full.shape[1]}x{full.shape[0]}, "
                    f"the calibration says {camera.width}x{camera.height}"
                )
            size = (int(round(camera.width * self.scale)), int(round(camera.height * self.scale)))
            img = cv2.resize(full, size, interpolation=cv2.INTER_AREA) if self.scale != 1.0 else full
            self._images[camera.image_path] = img
        return img


def camera_inputs(
    record: KeyframeRecord, cfg: LssConfig, cache: ImageCache, rng: np.random.Generator | None
) -> dict[str, np.ndarray]:
    """The network's camera inputs of one keyframe (``rng``: random augmentation; None: test-time).

    :return: images <np.float32: N, 3, H, W> in [0, 1], intrinsics <np.float32: N, 3, 3>,
        ego_from_camera <np.float32: N, 4, 4> (to the keyframe's ego frame), post_rot
        <np.float32: N, 2, 2>, post_trans <np.float32: N, 2>.
    """
    missing = [c for c in cfg.cameras if c not in record.cameras]
    if missing:
        raise DatasetError(
            f"scene {record.scene}, keyframe {record.index} ({record.token}): no camera {missing}"
        )
    out: dict[str, list] = {
        k: [] for k in ("images", "intrinsics", "ego_from_camera", "post_rot", "post_trans")
    }
    out_hw = (cfg.image_h, cfg.image_w)
    for name in cfg.cameras:
        cam = record.cameras[name]
        aug = sample_aug(cfg, (cam.height, cam.width), rng)
        rot, trans = aug_affine(aug, out_hw)
        img = warp_image(cache.get(cam), rot, trans, out_hw, source_scale=cache.scale)
        out["images"].append(img.transpose(2, 0, 1).astype(np.float32) / 255.0)
        out["intrinsics"].append(cam.intrinsics)
        out["ego_from_camera"].append(keyframe_ego_from_camera(cam, record.global_from_ego))
        out["post_rot"].append(rot)
        out["post_trans"].append(trans)
    return {k: np.stack(v).astype(np.float32) for k, v in out.items()}


class KeyframeDataset(torch.utils.data.Dataset):
    """Keyframes -> dicts of tensors (camera inputs, ``dogm``, ``vehicle``, ``index``).

    BEV grids are read once and kept (3 x 200 x 200 float32 each); images through an :class:`ImageCache`.
    """

    def __init__(
        self,
        records: list[KeyframeRecord],
        cfg: LssConfig,
        train: bool,
        seed: int = 0,
        with_truth: bool = True,
    ) -> None:
        self.records, self.cfg, self.train, self.with_truth = records, cfg, train, with_truth
        self.cache = ImageCache(cfg.cache_scale)
        self._bev: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rec = self.records[i]
        item = {
            k: torch.from_numpy(v)
            for k, v in camera_inputs(rec, self.cfg, self.cache, self.rng if self.train else None).items()
        }
        if self.with_truth or self.cfg.use_dogm:
            if i not in self._bev:
                self._bev[i] = load_bev_grids(rec, self.cfg)
            dogm, veh = self._bev[i]
            item["dogm"], item["vehicle"] = torch.from_numpy(dogm), torch.from_numpy(veh)
        item["index"] = torch.tensor(i)
        return item


def to_model_args(batch: dict[str, torch.Tensor], device: torch.device | str = "cpu") -> tuple:
    """The positional arguments of :meth:`LiftSplatShoot.forward` from a collated batch."""
    names = ("images", "intrinsics", "ego_from_camera", "post_rot", "post_trans")
    args = tuple(batch[n].to(device) for n in names)
    return args + (batch["dogm"].to(device) if "dogm" in batch else None,)
