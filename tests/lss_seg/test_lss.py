"""lss_seg: frustum geometry round trips (with augmentation), fast splat == naive splat, a tiny
fused model overfits one batch, and block-averaging onto the BEV grid."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from dogmflow.datasets import geometry
from dogmflow.datasets.grid import GridSpec
from dogmflow.lss_seg.config import LssConfig
from dogmflow.lss_seg.data import block_average
from dogmflow.lss_seg.geometry.frustum import (
    ImageAug,
    aug_affine,
    frustum_lattice,
    frustum_to_ego,
    sample_aug,
    warp_image,
)
from dogmflow.lss_seg.model import LiftSplatShoot
from dogmflow.lss_seg.splat import bev_flat_index, splat, splat_reference

K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
# nuScenes-like CAM_FRONT_LEFT: optical axis 55 deg left of forward, 1.5 m up, a little pitch.
EGO_FROM_CAM = geometry.transform_from_quaternion(
    geometry.quaternion_from_rotation(
        np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        @ cv2.Rodrigues(np.array([0.02, 0.0, 0.0]))[0]
    ),
    [1.5, 0.5, 1.5],
) @ geometry.transform_from_yaw(0.0, [0, 0, 0])
EGO_FROM_CAM = geometry.transform_from_yaw(np.deg2rad(55.0), [0.0, 0.0, 0.0]) @ EGO_FROM_CAM

AUGS = [
    ImageAug(resize=0.22, crop_xy=(0.0, 22.0)),
    ImageAug(resize=0.2, crop_xy=(3.0, 40.0), flip=True),
    ImageAug(resize=0.215, crop_xy=(7.0, 30.0), flip=False, rotate_deg=5.0),
    ImageAug(resize=0.197, crop_xy=(1.0, 15.0), flip=True, rotate_deg=-4.0),
]


def _geometry_inputs(augs: list[ImageAug], cfg: LssConfig) -> tuple[torch.Tensor, ...]:
    rots, trans = zip(*[aug_affine(a, (cfg.image_h, cfg.image_w)) for a in augs])
    n = len(augs)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float64)[None]  # noqa: E731
    return t([K] * n), t([EGO_FROM_CAM] * n), t(rots), t(trans)


def test_frustum_points_project_back_onto_their_pixels_under_augmentation() -> None:
    cfg = LssConfig()
    lattice = frustum_lattice(cfg)
    intr, e_from_c, rot, trans = _geometry_inputs(AUGS, cfg)
    points = frustum_to_ego(lattice, intr, e_from_c, rot, trans)[0].numpy()  # N, D, h, w, 3
    assert points.shape == (len(AUGS), cfg.n_depth) + cfg.feature_hw + (3,)
    cam_from_ego = geometry.invert(EGO_FROM_CAM)
    for n in range(len(AUGS)):
        p_cam = geometry.transform_points(cam_from_ego, points[n].reshape(-1, 3).T)
        uv = (K @ p_cam)[:2] / p_cam[2]
        post_rot, post_trans = aug_affine(AUGS[n], (cfg.image_h, cfg.image_w))
        uv_aug = post_rot @ uv + post_trans[:, None]
        want = lattice.reshape(-1, 3).numpy().T
        np.testing.assert_allclose(uv_aug, want[:2], atol=1e-6)
        np.testing.assert_allclose(p_cam[2], want[2], atol=1e-6)  # depth along the optical axis
    # A flip mirrors the lattice: the leftmost feature column looks where the rightmost one did.
    np.testing.assert_allclose(points[1, :, :, 0], _unflipped(cfg)[:, :, -1], atol=1e-6)


def _unflipped(cfg: LssConfig) -> np.ndarray:
    intr, e_from_c, rot, trans = _geometry_inputs([ImageAug(resize=0.2, crop_xy=(3.0, 40.0))], cfg)
    return frustum_to_ego(frustum_lattice(cfg), intr, e_from_c, rot, trans)[0, 0].numpy()


@pytest.mark.parametrize("aug", AUGS)
def test_augmented_image_agrees_with_the_affine(aug: ImageAug) -> None:
    """A bright dot of the original image appears where ``post_rot @ p + post_trans`` says,
    also when the image was cached at a quarter of its size first."""
    h, w = 128, 352
    img = np.zeros((900, 1600, 3), np.uint8)
    u0, v0 = 820, 500
    cv2.circle(img, (u0, v0), 12, (255, 255, 255), -1)
    rot, trans = aug_affine(aug, (h, w))
    want = rot @ np.array([u0, v0], float) + trans
    for scale in (1.0, 0.25):
        src = img if scale == 1.0 else cv2.resize(img, (400, 225), interpolation=cv2.INTER_AREA)
        out = warp_image(src, rot, trans, (h, w), source_scale=scale)[..., 0].astype(float)
        vv, uu = np.nonzero(out > 0)
        wts = out[vv, uu]
        got = np.array([np.sum(uu * wts), np.sum(vv * wts)]) / wts.sum()
        np.testing.assert_allclose(got, want, atol=0.35)


def test_sample_aug_stays_inside_the_image_and_test_time_is_fixed() -> None:
    cfg = LssConfig()
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = sample_aug(cfg, (900, 1600), rng)
        assert cfg.aug_resize[0] <= a.resize <= cfg.aug_resize[1]
        # A narrower resize than the input is padded (black) on the right, never cropped off-image.
        assert 0 <= a.crop_xy[0] <= max(0.0, 1600 * a.resize - cfg.image_w) + 1e-9
        assert 0 <= a.crop_xy[1] <= 900 * a.resize - cfg.image_h + 1e-9
    assert sample_aug(cfg, (900, 1600), None) == sample_aug(cfg, (900, 1600), None)


def test_splat_known_answer_and_fast_equals_naive() -> None:
    grid = GridSpec(4, 6, 0.5)
    feats = torch.tensor([1.0, 2.0, 4.0, 8.0]).view(1, 1, 1, 1, 4, 1)
    # (0.25, 0.25) is cell (1, 2); (0.3, 0.4) too; (-0.9, -1.4) is (3, 5); one point beyond the grid.
    pts = torch.tensor([[0.25, 0.25, 0.0], [0.3, 0.4, 0.0], [-0.9, -1.4, 1.0], [1.1, 0.0, 0.0]]).view(
        1, 1, 1, 1, 4, 3
    )
    out = splat(feats, pts, grid, (-2.0, 2.0))
    want = torch.zeros(1, 1, 4, 6)
    want[0, 0, 1, 2], want[0, 0, 3, 5] = 3.0, 4.0
    torch.testing.assert_close(out, want)
    assert splat(feats, pts, grid, (0.5, 2.0)).sum() == 4.0  # z filter: only the point at z = 1

    gen = torch.Generator().manual_seed(0)
    grid = GridSpec(10, 8, 1.0)
    shape = (2, 3, 4, 2, 5)
    pts = torch.stack(
        [
            torch.rand(shape, generator=gen) * 14 - 7,
            torch.rand(shape, generator=gen) * 12 - 6,
            torch.rand(shape, generator=gen) * 4 - 2,
        ],
        dim=-1,
    )  # some beyond the grid / z range
    feats = torch.randn(shape + (3,), generator=gen, requires_grad=True)
    fast = splat(feats, pts, grid, (-1.5, 1.5))
    torch.testing.assert_close(fast, splat_reference(feats, pts, grid, (-1.5, 1.5)), atol=1e-5, rtol=1e-5)
    assert 0 < fast.abs().sum() < feats.abs().sum()  # some points were dropped, some kept
    fast.sum().backward()  # the gradient reaches exactly the kept points
    kept = (pts[..., 2] >= -1.5) & (pts[..., 2] < 1.5) & (pts[..., 0].abs() < 5) & (pts[..., 1].abs() < 4)
    torch.testing.assert_close(feats.grad, kept[..., None].float().expand_as(feats))


def tiny_config(**kw) -> LssConfig:
    base = dict(
        encoder="tiny",
        image_h=32,
        image_w=64,
        depth_min_m=2.0,
        depth_max_m=18.0,
        depth_step_m=4.0,
        context_channels=8,
        bev_rows=24,
        bev_cols=24,
        bev_resolution_m=1.0,
        bev_channels=8,
    )
    return LssConfig(**{**base, **kw})


def tiny_batch(cfg: LssConfig, b: int = 2, n: int = 2, seed: int = 0) -> tuple:
    gen = torch.Generator().manual_seed(seed)
    rot = torch.eye(2).expand(b, n, 2, 2) * 0.04
    trans = torch.zeros(b, n, 2)
    e_from_c = torch.tensor(
        np.stack(
            [
                geometry.transform_from_yaw(np.pi * i, [0, 0, 1.5])
                @ np.linalg.inv(
                    geometry.invert(EGO_FROM_CAM) @ geometry.transform_from_yaw(np.deg2rad(55.0), [0, 0, 0])
                )
                for i in range(n)
            ]
        ),
        dtype=torch.float32,
    )
    images = torch.rand(b, n, 3, cfg.image_h, cfg.image_w, generator=gen)
    dogm = torch.rand(b, 3, cfg.bev_rows, cfg.bev_cols, generator=gen)
    target = (torch.rand(b, 1, cfg.bev_rows, cfg.bev_cols, generator=gen) < 0.15).float()
    return (
        images,
        torch.tensor(K, dtype=torch.float32).expand(b, n, 3, 3),
        e_from_c.expand(b, n, 4, 4),
        rot,
        trans,
        dogm,
    ), target


@pytest.mark.slow
def test_tiny_fused_model_overfits_one_batch() -> None:
    torch.manual_seed(0)
    cfg = tiny_config()
    model = LiftSplatShoot(cfg)
    args, target = tiny_batch(cfg)
    # The frustum must reach the grid, or the camera half of the network is never exercised.
    points = frustum_to_ego(model.lattice, *args[1:5])
    assert (bev_flat_index(points, cfg.bev_grid, (cfg.z_min_m, cfg.z_max_m)) >= 0).float().mean() > 0.3
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    loss_fn = torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(cfg.pos_weight))
    losses = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny tensors: more threads only contend on a shared machine
    try:
        for _ in range(150):
            opt.zero_grad()
            loss = loss_fn(model(*args), target)
            loss.backward()
            opt.step()
            losses.append(loss.item())
    finally:
        torch.set_num_threads(threads)
    assert losses[-1] <= 0.1 * losses[0], f"loss {losses[0]:.3f} -> {losses[-1]:.3f}"


def test_cameras_only_model_takes_no_dogm_and_fused_refuses_without() -> None:
    args, _ = tiny_batch(tiny_config())
    fused = LiftSplatShoot(tiny_config())
    with pytest.raises(ValueError, match="dogm"):
        fused(*args[:5], None)
    cams = LiftSplatShoot(tiny_config(use_dogm=False))
    assert cams(*args[:5], None).shape == (2, 1, 24, 24)
    assert cams.bev.stem[0][0].in_channels == fused.bev.stem[0][0].in_channels - 3
    with pytest.raises(ValueError, match="images must be"):
        cams(args[0][:, :, :, :16], *args[1:5], None)


def test_block_average_known_answer_and_unknown_fill() -> None:
    src = GridSpec(4, 4, 0.1)
    g = np.arange(16, dtype=np.float32).reshape(1, 4, 4)
    np.testing.assert_allclose(
        block_average(g, src, GridSpec(2, 2, 0.2), (0.0,))[0], [[2.5, 4.5], [10.5, 12.5]]
    )
    big = block_average(g, src, GridSpec(4, 4, 0.2), (-1.0,))[0]  # 0.8 m target around a 0.4 m source
    np.testing.assert_allclose(big[1:3, 1:3], [[2.5, 4.5], [10.5, 12.5]])
    assert (big[0] == -1).all() and (big[:, 3] == -1).all()
    with pytest.raises(ValueError, match="whole multiple"):
        block_average(g, src, GridSpec(2, 2, 0.25), (0.0,))
