"""Defaults of the forecasting network, its loss and its training: one source, a comment per setting.

Every run saves the resolved :class:`ForecastConfig` as ``config.json`` next to its outputs and in
each checkpoint; ``ForecastConfig.from_dict`` reads it back. The paper's values are the defaults
(§IV, §V-B); the rows of its Table III ablation are :data:`ABLATIONS`, configs, not code changes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from dogmflow.datasets import settings
from dogmflow.datasets.grid import GridSpec, sample_grid_from
from dogmflow.datasets.shards import INPUT_CHANNELS, N_FUTURE, N_PAST

#: What ``network.prior`` may name: the reference forecast the heads refine (model/prior.py).
PRIORS = ("none", "persistence", "constant_velocity")


@dataclass(frozen=True)
class NetworkConfig:
    in_channels: int = len(INPUT_CHANNELS)  # X = [O_unk, O_stat, O_dyn, vx, vy, S] (paper eq. 2)
    n_past: int = N_PAST  # input frames t-1.0, t-0.5, t
    n_future: int = N_FUTURE  # T: futures t+0.5 .. t+2.5
    encoder_channels: tuple[int, ...] = (32, 64, 96, 128)  # E_phi per scale 1, 1/2, 1/4, 1/8; the
    #                          last is the temporal core's input (240 -> 30 x 30 cells of 2 m)
    lstm_layers: int = 4  # "a block of four ConvLSTM units" (§IV-B.1)
    hidden: int = 128  # "each containing 128 hidden channels"
    latent_dim: int = 32  # z: diagonal Gaussians in 32 dimensions (§IV-B.2)
    gru_layers: int = 3  # "three convolutional GRUs and residual convolutional units" per step
    head_channels: tuple[int, ...] = (64, 32, 16)  # decoder width at 1/4, 1/2, 1/1 after each
    #                          transposed convolution (30 -> 60 -> 120 -> 240)
    future_encoder_channels: tuple[int, ...] = (16, 32, 64, 64)  # Q's encoder of Y_1:T (veh + flow)
    # Which heads exist. A head that is off is not built, its loss is absent, and what depends on it
    # (W^veh needs D^veh and P^flow; W^dyn needs D^dyn and P^flow) is not produced.
    det_veh: bool = True  # D^veh at t
    det_dyn: bool = True  # D^dyn at t
    flow: bool = True  # P^flow per tau (the prediction head's 2 flow channels)
    ogm: bool = True  # Z^ogm: [O_unk, O_stat, O_dyn] per tau, with skips from E_phi
    velocity_unit_mps: float = 10.0  # inputs vx, vy are divided by this, so they sit near unit scale
    occupancy_prior: float = 0.01  # initial P^veh and D: the share of occupied cells in a scene
    #                                (unused with a prior below: the heads then start at it)
    prior: str = "none"  # none (the paper) | persistence | constant_velocity: the heads predict a
    #                      residual over that reference's forecast and start at it (model/prior.py;
    #                      a motion prior, not the CVAE's present distribution P(z | h_t))
    flow_scale_m: float = 2.0  # the flow channels' pre-activation unit, metres: a 0.5 s step of a
    #                          14 m/s car is 7 m, so outputs stay near unit scale

    def __post_init__(self) -> None:
        if self.prior not in PRIORS:  # named when the config is read, not after the data stages
            raise ValueError(f"network.prior must be one of {PRIORS}, got {self.prior!r}")


@dataclass(frozen=True)
class LossConfig:
    # The paper's lambdas (§V-B). lambda_flow is chosen by dataset when None: see resolve().
    det: float = 0.25  # lambda_det, applied to both D^veh and D^dyn (eq. 3)
    veh: float = 1.0  # lambda_veh (eq. 4)
    flow: float | None = None  # lambda_flow: 10 for nuScenes, 50 for Woven Planet (eq. 5)
    unk: float = 1.0  # lambda_unk (eq. 6)
    stat: float = 1.0  # lambda_stat
    dyn: float = 6.0  # lambda_dyn
    warp_veh: float = 0.1  # lambda_W^veh (eq. 7); 0 switches the warped loss off
    warp_dyn: float = 0.01  # lambda_W^dyn (eq. 8)
    kl: float = 0.005  # lambda_kl
    soft_iou: float = 0.0  # not in the paper (0 = eq. 9 as published): weight of 1 - soft-IoU of
    #                        P^veh, pooled over the batch per tau. BCE alone calibrates P^veh towards
    #                        the 2 % base rate, and the soft-IoU the paper reports rewards confident
    #                        mass where vehicles are: this term trains for the metric it is judged by
    static_threshold: float = 0.5  # the flow mask's "true O_stat > 0.5" (eq. 5)
    bce_eps: float = 1e-6  # clamp of the warped products W * P before their BCE (log 0)


FLOW_WEIGHT_BY_DATASET = {"nuscenes": 10.0, "lyft": 50.0}  # §V-B: WP's occlusions want a higher weight


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 3e-4  # Adam learning rate (§V-B)
    weight_decay: float = 3e-7  # Adam weight decay (§V-B)
    epochs: int = 20  # passes over the training split (§V-B)
    max_steps: int | None = None  # stop after this many optimizer steps (None: all epochs)
    max_minutes: float | None = None  # stop after this much wall time of training and validation,
    #                          counted across resumes (None: no limit): equal budgets for a fair race
    batch_size: int = 18  # per step, across all processes (§V-B: 18 on 8 V100s)
    workers: int = 2  # DataLoader worker processes per training process
    seed: int = 0  # seeds model init, data order and latent draws: same seed = same run on CPU
    grad_clip: float = 5.0  # global gradient-norm clip (0: off): ConvLSTMs can spike early
    bf16: bool = True  # bf16 autocast on CUDA (never on CPU, where it is slower and inexact)
    log_every: int = 10  # steps between TensorBoard scalars
    image_every: int = 200  # steps between TensorBoard image panels
    checkpoint_every: int = 200  # steps between checkpoints (and one at the end of each epoch)
    keep_checkpoints: int = 3  # newest checkpoints kept on disk
    val_every_epoch: bool = True  # validation loss and metrics after each epoch
    val_every_steps: int = 0  # also every this many steps (0: only after epochs): a long epoch
    #                           still gets a validation curve with points
    val_max_batches: int | None = None  # cap on validation batches (None: the whole split)
    train_split: str = "train"  # the store split trained on ("val" with val_split "val": the
    #                             overfit check of one split, scored on what it learnt)
    val_split: str = "val"  # the store split validated on after each epoch
    allow_gt_s: bool = False  # train on a store whose S is the ground-truth raster (gt / mixed),
    #                           which makes D^veh trivial: the ablation "S = GT" only


@dataclass(frozen=True)
class ForecastConfig:
    arch: str = "dogmflow"  # dogmflow | prednet | predrnn (the paper's baselines)
    dataset: str = "nuscenes"  # chooses lambda_flow; read from the store's attributes by `train`
    network: NetworkConfig = field(default_factory=NetworkConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    baseline: dict[str, Any] = field(default_factory=dict)  # the baseline's own settings
    grid: dict[str, Any] | None = None  # the sample grid {rows, cols, resolution}; `train` takes the
    #                          store's (None: datasets.grid.SAMPLE_GRID, the paper's 240 x 240 at 0.25 m)

    @property
    def sample_grid(self) -> GridSpec:
        """The grid the network is built for."""
        return sample_grid_from(self.grid)

    def resolve(self) -> ForecastConfig:
        """Fill what depends on the dataset (lambda_flow) so that the saved config is explicit."""
        if self.loss.flow is not None:
            return self
        if self.dataset not in FLOW_WEIGHT_BY_DATASET:
            raise ValueError(
                f"no default lambda_flow for dataset {self.dataset!r}; set loss.flow "
                f"(known: {sorted(FLOW_WEIGHT_BY_DATASET)})"
            )
        return replace(self, loss=replace(self.loss, flow=FLOW_WEIGHT_BY_DATASET[self.dataset]))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    #: Keys a run folder's config.json adds beside the config (where it trained); not settings.
    RUN_KEYS = ("store", "world_size", "rank_batches", "ran", "provenance")

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "the model config") -> ForecastConfig:
        """Rejects an unknown key in any section (:class:`datasets.settings.ConfigError`)."""
        sections = {"network": NetworkConfig, "loss": LossConfig, "train": TrainConfig}
        settings.check_keys(d, [f for f in settings.field_names(cls)] + list(cls.RUN_KEYS), where)
        baseline = d.get("baseline", {})
        if not isinstance(baseline, dict):
            raise settings.ConfigError(f"baseline in {where} must be an object, got {baseline!r}")
        return cls(
            arch=d.get("arch", "dogmflow"),
            dataset=d.get("dataset", "nuscenes"),
            baseline=dict(baseline),
            grid=d.get("grid"),
            **{
                name: settings.from_dict(kind, d.get(name, {}), f"section {name!r} of {where}")
                for name, kind in sections.items()
            },
        )

    def with_overrides(self, overrides: dict[str, Any]) -> ForecastConfig:
        """``{"train.lr": 1e-3, "network.ogm": False}`` -> a new config (the CLI's ``--set``)."""
        d = settings.set_nested(self.to_dict(), overrides, "the model config", open_sections=("baseline",))
        return ForecastConfig.from_dict(d)


#: The decoder configurations of the paper's Table III (rows top to bottom), as overrides.
#: "warped grids loss" on = its lambda at the paper's value; off = 0 (the grids are still produced
#: and evaluated whenever D and P^flow exist, as the table's row 5 reports W^veh recall).
ABLATIONS: dict[str, dict[str, Any]] = {
    "P": {
        "network.det_veh": False,
        "network.det_dyn": False,
        "network.ogm": False,
        "loss.warp_veh": 0.0,
        "loss.warp_dyn": 0.0,
    },
    "P-ogm": {
        "network.det_veh": False,
        "network.det_dyn": False,
        "network.flow": False,
        "loss.warp_veh": 0.0,
        "loss.warp_dyn": 0.0,
    },
    "P-flow-ogm": {
        "network.det_veh": False,
        "network.det_dyn": False,
        "loss.warp_veh": 0.0,
        "loss.warp_dyn": 0.0,
    },
    "Dveh-P-Wveh": {"network.det_dyn": False, "network.ogm": False, "loss.warp_dyn": 0.0},
    "D-P-ogm": {"loss.warp_veh": 0.0, "loss.warp_dyn": 0.0},
    "full": {},
}
