"""Forecasting networks, losses, training, the paper's metrics and the baselines.

The contract every architecture (``dogmflow``, ``prednet``, ``predrnn``) keeps, so that one
training loop, one evaluator and one set of metrics serve them all:

**Batch** (a collated :class:`datasets.shards.ShardDataset` item; float32 unless said)::

    inputs   [B, 3, 6, H, W]   X = [O_unk, O_stat, O_dyn, vx, vy, S] at t-1, t-0.5, t
    det      [B, 2, H, W]      {0,1} vehicle, dynamic agent (any class) at t
    fut_veh  [B, T, H, W]      {0,1} vehicles at t+0.5 .. t+2.5 (T = 5)
    fut_flow [B, T, 2, H, W]   backward flow (x, y) in metres, 0 off vehicles
    fut_ogm  [B, T, 3, H, W]   annotation-corrected [O_unk, O_stat, O_dyn]
    fut_ped  [B, T, 2, H, W]   {0,1} pedestrian, dynamic pedestrian
    fut_cyc  [B, T, 2, H, W]   {0,1} cyclist, dynamic cyclist
    meta     [B, 3] int64;  scene: list[str]

**Forecaster** (``torch.nn.Module``)::

    out = model(batch, step=None)     # training may read the futures (posterior Q, scheduled sampling)
    terms = model.loss(out, batch)    # dict of scalar tensors, one per term, and "total"

**Output** ``out`` (probabilities in [0, 1] unless the name says ``logits``; an architecture
returns the subset it predicts)::

    veh   [B, T, H, W]      P^veh            ogm   [B, T, 3, H, W]   [O_unk, O_stat, O_dyn]
    flow  [B, T, 2, H, W]   P^flow, metres   det   [B, 2, H, W]      D^veh, D^dyn at t
    w_veh [B, T, H, W]      W^veh            w_dyn [B, T, H, W]      W^dyn
"""
