"""The multi-head forecasting network (paper §IV, Fig. 1).

    X_{t-2:t} --E_phi--> F_i --4 ConvLSTM--> h_t --P(z|h_t), Q(z|h_t, Y)--> z
    h_t, z --sGRU x T--> h^_1..T --heads--> D^veh, D^dyn (on h^_1); P^veh, P^flow, O (per tau)
    D, P^flow --recursive warp--> W^veh, W^dyn

Shapes (batch B, T = 5, the 240 x 240 sample grid, core at 1/8 = 30 x 30): see ``forward``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dogmflow.datasets.grid import SAMPLE_GRID, GridSpec

from .config import ForecastConfig, NetworkConfig
from .layers import ConvBlock, ConvGRUCell, ConvLSTMCell, ResUnit, UpDecoder
from .prior import prior_forecast
from .warp import FlowWarp

VELOCITY_CHANNELS = slice(3, 5)  # vx, vy in X = [O_unk, O_stat, O_dyn, vx, vy, S]


class Encoder(nn.Module):
    """E_phi: one frame -> features at 1, 1/2, 1/4, 1/8 (the last feeds the ConvLSTMs)."""

    def __init__(self, cin: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.stages = nn.ModuleList()
        for k, width in enumerate(widths):
            self.stages.append(
                nn.Sequential(ConvBlock(cin, width, stride=1 if k == 0 else 2), ResUnit(width))
            )
            cin = width

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class GaussianHead(nn.Module):
    """A diagonal Gaussian over z from a feature map: conv, spatial mean, 1x1 -> (mu, log sigma^2)."""

    def __init__(self, cin: int, hidden: int, latent: int) -> None:
        super().__init__()
        self.body = nn.Sequential(ConvBlock(cin, hidden), ResUnit(hidden))
        self.out = nn.Conv2d(hidden, 2 * latent, 1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        stats = self.out(self.body(x).mean(dim=(2, 3), keepdim=True)).flatten(1)
        mu, logvar = stats.chunk(2, dim=1)
        return mu, logvar.clamp(-10.0, 5.0)  # keeps exp() finite early in training


class SpatialGRU(nn.Module):
    """One future step: 3 ConvGRUs, each followed by a residual unit, conditioned on z."""

    def __init__(self, hidden: int, latent: int, layers: int) -> None:
        super().__init__()
        self.cells = nn.ModuleList(
            ConvGRUCell(hidden + (latent if k == 0 else 0), hidden) for k in range(layers)
        )
        self.res = nn.ModuleList(ResUnit(hidden) for _ in range(layers))

    def forward(
        self, x: torch.Tensor, z_map: torch.Tensor, states: list[torch.Tensor]
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        x = torch.cat([x, z_map], dim=1)
        new_states = []
        for cell, res, h in zip(self.cells, self.res, states):
            h = cell(x, h)
            new_states.append(h)
            x = res(h)
        return x, new_states


class DogmFlowNet(nn.Module):
    """The paper's network. ``forward(batch)`` follows the contract in :mod:`model`."""

    arch = "dogmflow"

    def __init__(self, cfg: ForecastConfig, grid: GridSpec = SAMPLE_GRID) -> None:
        super().__init__()
        self.cfg = cfg.resolve()
        n: NetworkConfig = self.cfg.network
        self.n = n
        enc, hid = n.encoder_channels, n.hidden
        if grid.rows % 2 ** (len(enc) - 1) or grid.cols % 2 ** (len(enc) - 1):
            raise ValueError(
                f"grid {grid.shape} is not divisible by the encoder's {2 ** (len(enc) - 1)}x downsampling"
            )
        self.encoder = Encoder(n.in_channels, enc)
        self.lstms = nn.ModuleList(
            ConvLSTMCell(enc[-1] if k == 0 else hid, hid) for k in range(n.lstm_layers)
        )
        self.present = GaussianHead(hid, hid, n.latent_dim)
        fut_in = n.n_future * 3  # Y_1:T = future vehicle grids and backward flows
        self.future_encoder = Encoder(fut_in, n.future_encoder_channels)
        self.future = GaussianHead(hid + n.future_encoder_channels[-1], hid, n.latent_dim)
        self.sgru = SpatialGRU(hid, n.latent_dim, n.gru_layers)
        widths = n.head_channels
        self.det_head = UpDecoder(hid, widths, 2) if (n.det_veh or n.det_dyn) else None
        # The prediction head's 3 channels come from two decoder branches, P^veh and P^flow: with one
        # shared decoder the masked L1 flow term (lambda_flow = 10) drowns the vehicle BCE in the
        # shared weights and P^veh stays at its prior (measured on the overfit test).
        self.veh_head = UpDecoder(hid, widths, 1)
        self.flow_head = UpDecoder(hid, widths, 2) if n.flow else None
        # DOGM head: 4 logits -> softmax [free, stat, dyn, unk], so the three outputs are
        # probabilities whose sum never exceeds 1 (docs/design.md's channel invariant).
        self.ogm_head = UpDecoder(hid, widths, 4, skips=tuple(reversed(enc[:-1]))) if n.ogm else None
        self.warp = FlowWarp(grid)
        if n.prior != "none":
            self._start_at_prior()
        else:
            # Occupancy is rare (vehicles cover ~1 % of cells): start the logits at that prior, not
            # at 0.5, so the first steps do not spend themselves unlearning a grid of half-vehicles.
            occupancy_logit = math.log(n.occupancy_prior / (1 - n.occupancy_prior))
            with torch.no_grad():
                self.veh_head.out.bias.fill_(occupancy_logit)
                if self.det_head is not None:
                    self.det_head.out.bias.fill_(occupancy_logit)

    def _start_at_prior(self) -> None:
        """Residual heads (:mod:`model.prior`): every head's last conv at 0, so that the untrained
        network outputs the reference; a learnt gain on the reference's logits of P^veh, D^veh and
        D^dyn lets training sharpen or soften them (a soft LSS grid is over-confident)."""
        with torch.no_grad():
            for head in (self.veh_head, self.flow_head, self.det_head, self.ogm_head):
                if head is not None:
                    head.out.weight.zero_()
                    head.out.bias.zero_()
        self.prior_gain = nn.Parameter(torch.ones(3))  # P^veh, D^veh, D^dyn

    # -- pieces --------------------------------------------------------------------------------
    def _scaled_inputs(self, inputs: torch.Tensor) -> torch.Tensor:
        x = inputs.clone()
        x[:, :, VELOCITY_CHANNELS] /= self.n.velocity_unit_mps
        return x

    def encode_past(self, inputs: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """:param inputs: <B, 3, 6, H, W> -> h_t <B, hidden, H/8, W/8>, skips of frame t (fine to coarse)."""
        B, N = inputs.shape[:2]
        feats = self.encoder(self._scaled_inputs(inputs).flatten(0, 1))
        sequence = feats[-1]  # <B N, C, h, w>: layer k's input at every time step
        # Layer by layer, not step by step: layer k at step i needs only layer k - 1 at step i and
        # itself at i - 1, so this is the same recurrence, and each layer's input convolution runs
        # once over all N steps (one batched call) instead of N times.
        for cell in self.lstms:
            x_gates = cell.input_gates(sequence).unflatten(0, (B, N))
            state, hidden = None, []
            for i in range(N):
                state = cell.step(x_gates[:, i], state)
                hidden.append(state[0])
            sequence = torch.stack(hidden, dim=1).flatten(0, 1)
        skips = [f.unflatten(0, (B, N))[:, -1] for f in feats[:-1]]
        return sequence.unflatten(0, (B, N))[:, -1], skips

    def future_distribution(self, h: torch.Tensor, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        y = torch.cat([batch["fut_veh"], batch["fut_flow"].flatten(1, 2) / self.n.flow_scale_m], dim=1)
        return self.future(torch.cat([h, self.future_encoder(y)[-1]], dim=1))

    def rollout(self, h: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """h_t, z <B, latent> -> h^_1..T <B, T, hidden, h, w>."""
        z_map = z[:, :, None, None].expand(-1, -1, *h.shape[-2:])
        states, x, out = [h] * len(self.sgru.cells), h, []
        for _ in range(self.n.n_future):
            x, states = self.sgru(x, z_map, states)
            out.append(x)
        return torch.stack(out, dim=1)

    def prior(self, batch: dict) -> dict[str, torch.Tensor] | None:
        """The reference the heads refine, None for the paper's network: :func:`model.prior.
        prior_forecast`'s ``veh_logits <B, T, H, W>``, ``flow <B, T, 2, H, W>``, ``ogm_logprobs
        <B, T, 4, H, W>`` and ``det_logits <B, 2, H, W>``."""
        if self.n.prior == "none":
            return None
        return prior_forecast(batch, self.n.prior, self.n.n_future, self.warp.grid)

    def decode(
        self, future: torch.Tensor, skips: list[torch.Tensor], prior: dict[str, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        """h^_1..T -> the heads' outputs and the warped grids (the contract's keys, plus logits).

        :param prior: :meth:`prior`'s reference (None exactly when ``network.prior`` is none): the
            heads' outputs are added to its flow and log-probabilities, and to its gain-scaled logits.
        """
        if (prior is None) != (self.n.prior == "none"):  # the residual heads alone mean nothing
            raise ValueError(f"network.prior is {self.n.prior!r}: pass decode the batch's model.prior(batch)")
        B, T = future.shape[:2]
        flat = future.flatten(0, 1)
        out: dict[str, torch.Tensor] = {}
        out["veh_logits"] = self.veh_head(flat).unflatten(0, (B, T))[:, :, 0]
        if prior is not None:
            out["veh_logits"] = out["veh_logits"] + self.prior_gain[0] * prior["veh_logits"]
        out["veh"] = torch.sigmoid(out["veh_logits"])
        if self.flow_head is not None:
            out["flow"] = self.flow_head(flat).unflatten(0, (B, T)) * self.n.flow_scale_m
            if prior is not None:
                out["flow"] = out["flow"] + prior["flow"]
        if self.det_head is not None:
            out["det_logits"] = self.det_head(future[:, 0])
            if prior is not None:
                out["det_logits"] = out["det_logits"] + self.prior_gain[1:, None, None] * prior["det_logits"]
            out["det"] = torch.sigmoid(out["det_logits"])
        if self.ogm_head is not None:
            terms = self.ogm_head.skip_terms(list(reversed(skips)))  # coarse to fine, once per sample
            logits = self.ogm_head(flat, terms, repeat=T).float().unflatten(0, (B, T))
            if prior is not None:
                logits = logits + prior["ogm_logprobs"]
            probs = torch.softmax(logits, dim=2)
            out["ogm"] = probs[:, :, [3, 1, 2]]  # [free, stat, dyn, unk] -> [O_unk, O_stat, O_dyn]
        if self.n.flow:
            flow = out["flow"].float()
            if self.n.det_veh:
                out["w_veh"] = self.warp.rollout(out["det"][:, 0].float(), flow)
            if self.n.det_dyn:
                out["w_dyn"] = self.warp.rollout(out["det"][:, 1].float(), flow)
        return out

    # -- the contract --------------------------------------------------------------------------
    def forward(self, batch: dict, step: int | None = None, sample: bool = False) -> dict[str, torch.Tensor]:
        """:param batch: the contract's batch; training reads ``fut_veh`` and ``fut_flow`` for Q.
        :param sample: in evaluation, draw z from P instead of taking its mean (``--samples K``).
        """
        inputs = batch["inputs"]
        if inputs.ndim != 5 or inputs.shape[1:3] != (self.n.n_past, self.n.in_channels):
            raise ValueError(
                f"inputs must be [B, {self.n.n_past}, {self.n.in_channels}, H, W], got {tuple(inputs.shape)}"
            )
        h, skips = self.encode_past(inputs)
        mu_p, logvar_p = self.present(h)
        out: dict[str, torch.Tensor] = {"mu_p": mu_p, "logvar_p": logvar_p}
        if self.training:  # z ~ Q(z | h_t, Y_1:T), regularised by KL(Q || P)
            mu_q, logvar_q = self.future_distribution(h, batch)
            out.update(mu_q=mu_q, logvar_q=logvar_q)
            z = mu_q + torch.randn_like(mu_q) * torch.exp(0.5 * logvar_q)
        elif sample:
            z = mu_p + torch.randn_like(mu_p) * torch.exp(0.5 * logvar_p)
        else:  # the paper's evaluation: the mean of the present distribution
            z = mu_p
        out.update(self.decode(self.rollout(h, z), skips, self.prior(batch)))
        return out

    def draw_futures(self, batch: dict, k: int) -> list[dict[str, torch.Tensor]]:
        """K futures with z ~ P(z | h_t) (evaluation's ``--samples K``): the past is encoded once,
        only the rollout and the heads run per draw."""
        h, skips = self.encode_past(batch["inputs"])
        mu_p, logvar_p = self.present(h)
        prior, draws = self.prior(batch), []
        for _ in range(k):
            z = mu_p + torch.randn_like(mu_p) * torch.exp(0.5 * logvar_p)
            draws.append(self.decode(self.rollout(h, z), skips, prior))
        return draws

    def loss(self, out: dict, batch: dict) -> dict[str, torch.Tensor]:
        from .losses import forecast_losses

        return forecast_losses(out, batch, self.cfg.loss, self.n)
