"""Frustum geometry: which ego-frame point every (depth bin, feature pixel) of a camera stands for.

Pixel coordinates are continuous with pixel *centres* at integers (u = column, v = row), the
convention of the intrinsics K (u = fx x/z + cx) and of ``cv2.warpAffine``. Image augmentation
(resize, crop, flip, rotation) is one 2-D affine of those coordinates, kept explicitly as
``post_rot <2, 2>`` and ``post_trans <2>``:  ``p_aug = post_rot @ p_orig + post_trans``. The
network sees the augmented image; the frustum undoes the affine before un-projecting, so the
geometry follows every augmentation exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..config import LssConfig


@dataclass(frozen=True)
class ImageAug:
    """One image's augmentation, applied in this order to the original image.

    :param resize: scale factor (both axes).
    :param crop_xy: (x0, y0) top-left corner of the crop in the resized image, pixels.
    :param flip: mirror left-right after the crop.
    :param rotate_deg: counter-clockwise rotation (as seen on screen) about the crop's centre.
    """

    resize: float
    crop_xy: tuple[float, float]
    flip: bool = False
    rotate_deg: float = 0.0


def sample_aug(cfg: LssConfig, orig_hw: tuple[int, int], rng: np.random.Generator | None) -> ImageAug:
    """A random augmentation (``rng`` given: training) or the fixed test-time one (``rng`` None).

    :param orig_hw: (H0, W0) of the original image, pixels.
    """
    h0, w0 = orig_hw
    if rng is None:
        s, top_frac, flip, rot = cfg.test_resize, cfg.test_crop_h_frac, False, 0.0
    else:
        s = float(rng.uniform(*cfg.aug_resize))
        top_frac = float(rng.uniform(*cfg.aug_crop_h_frac))
        flip = bool(cfg.aug_flip and rng.random() < 0.5)
        rot = float(rng.uniform(-cfg.aug_rotate_deg, cfg.aug_rotate_deg))
    new_w, new_h = w0 * s, h0 * s
    y0 = min(top_frac * new_h, max(0.0, new_h - cfg.image_h))  # cut sky, keep the road at the bottom
    slack_x = max(0.0, new_w - cfg.image_w)
    x0 = slack_x / 2 if rng is None else float(rng.uniform(0.0, slack_x))
    return ImageAug(resize=s, crop_xy=(float(np.floor(x0)), float(np.floor(y0))), flip=flip, rotate_deg=rot)


def aug_affine(aug: ImageAug, out_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The augmentation as ``p_aug = post_rot @ p_orig + post_trans``.

    :param out_hw: (H, W) of the network input, pixels.
    :return: (post_rot <np.float64: 2, 2>, post_trans <np.float64: 2>).
    """
    h, w = out_hw
    s = aug.resize
    # Resize with centres at integers: the original pixel u covers [u-0.5, u+0.5] -> s*(u+0.5)-0.5.
    m = np.array([[s, 0.0, 0.5 * (s - 1.0)], [0.0, s, 0.5 * (s - 1.0)], [0.0, 0.0, 1.0]])
    m = np.array([[1.0, 0.0, -aug.crop_xy[0]], [0.0, 1.0, -aug.crop_xy[1]], [0.0, 0.0, 1.0]]) @ m
    if aug.flip:
        m = np.array([[-1.0, 0.0, w - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ m
    if aug.rotate_deg:
        # cv2's angle convention: positive = counter-clockwise on screen (v points down).
        rot = np.vstack(
            [cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), aug.rotate_deg, 1.0), [0.0, 0.0, 1.0]]
        )
        m = rot @ m
    return m[:2, :2].copy(), m[:2, 2].copy()


def warp_image(
    image: np.ndarray,
    post_rot: np.ndarray,
    post_trans: np.ndarray,
    out_hw: tuple[int, int],
    source_scale: float = 1.0,
) -> np.ndarray:
    """The network input: ``image`` moved by the augmentation affine (bilinear, black outside).

    :param image: <np.uint8: H', W', 3> the original image, or a copy pre-scaled by ``source_scale``.
    :param source_scale: the scale of ``image`` w.r.t. the original (the affine is the original's).
    :return: <np.uint8: H, W, 3>.
    """
    m = np.vstack([np.hstack([post_rot, post_trans[:, None]]), [0.0, 0.0, 1.0]])
    if source_scale != 1.0:  # original pixel = (cached pixel + 0.5) / scale - 0.5
        inv = 1.0 / source_scale
        m = m @ np.array([[inv, 0.0, 0.5 * (inv - 1.0)], [0.0, inv, 0.5 * (inv - 1.0)], [0.0, 0.0, 1.0]])
    return cv2.warpAffine(
        image, m[:2], (out_hw[1], out_hw[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )


def frustum_lattice(cfg: LssConfig) -> torch.Tensor:
    """(u, v, depth) of every lifted point, in augmented-image pixels and metres.

    Feature cell (i, j) of stride ``downsample`` is centred on pixel ((j+0.5)*ds-0.5, (i+0.5)*ds-0.5).

    :return: <torch.float32: D, h, w, 3>.
    """
    h, w = cfg.feature_hw
    ds = cfg.downsample
    d = torch.tensor(cfg.depth_bins(), dtype=torch.float32)
    v = (torch.arange(h, dtype=torch.float32) + 0.5) * ds - 0.5
    u = (torch.arange(w, dtype=torch.float32) + 0.5) * ds - 0.5
    dd, vv, uu = torch.meshgrid(d, v, u, indexing="ij")
    return torch.stack([uu, vv, dd], dim=-1)


def _check(name: str, t: torch.Tensor, tail: tuple[int, ...], bn: tuple[int, int] | None) -> tuple[int, int]:
    if (
        t.dim() != 2 + len(tail)
        or tuple(t.shape[2:]) != tail
        or (bn is not None and tuple(t.shape[:2]) != bn)
    ):
        want = ("B, N" if bn is None else f"{bn[0]}, {bn[1]}") + ", " + ", ".join(map(str, tail))
        raise ValueError(f"{name} must be <{want}>, got {tuple(t.shape)}")
    return int(t.shape[0]), int(t.shape[1])


def frustum_to_ego(
    lattice: torch.Tensor,
    intrinsics: torch.Tensor,
    ego_from_camera: torch.Tensor,
    post_rot: torch.Tensor,
    post_trans: torch.Tensor,
) -> torch.Tensor:
    """Ego-frame points of the lattice for every camera: undo the augmentation, un-project, mount.

    :param lattice: <torch.float: D, h, w, 3> from :func:`frustum_lattice`.
    :param intrinsics: <torch.float: B, N, 3, 3> K of the *original* image.
    :param ego_from_camera: <torch.float: B, N, 4, 4> camera frame (x right, y down, z forward) to
        the keyframe's ego frame (compose the camera's own ego pose in first: see the data module).
    :param post_rot: <torch.float: B, N, 2, 2>; ``post_trans`` <torch.float: B, N, 2>.
    :return: <torch.float64: B, N, D, h, w, 3> ego (x, y, z), metres (float64: poses are exact).
    """
    bn = _check("intrinsics", intrinsics, (3, 3), None)
    _check("ego_from_camera", ego_from_camera, (4, 4), bn)
    _check("post_rot", post_rot, (2, 2), bn)
    _check("post_trans", post_trans, (2,), bn)
    if lattice.dim() != 4 or lattice.shape[-1] != 3:
        raise ValueError(f"lattice must be <D, h, w, 3>, got {tuple(lattice.shape)}")
    f64 = torch.float64
    uv = lattice[..., :2].to(f64)[None, None] - post_trans.to(f64)[:, :, None, None, None]  # B,N,D,h,w,2
    uv = torch.einsum("bnij,bndhwj->bndhwi", torch.linalg.inv(post_rot.to(f64)), uv)
    depth = lattice[..., 2:].to(f64)[None, None].expand(*uv.shape[:-1], 1)
    pix = torch.cat([uv * depth, depth], dim=-1)  # (u z, v z, z): K @ p_cam
    cam_from_pix = torch.linalg.inv(intrinsics.to(f64))
    p_cam = torch.einsum("bnij,bndhwj->bndhwi", cam_from_pix, pix)
    rot, trans = ego_from_camera.to(f64)[..., :3, :3], ego_from_camera.to(f64)[..., :3, 3]
    return torch.einsum("bnij,bndhwj->bndhwi", rot, p_cam) + trans[:, :, None, None, None]
