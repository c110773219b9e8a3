"""lss_seg: Lift-Splat-Shoot camera->BEV vehicle segmentation fused with DOGM states (paper §IV-A.2).

- :mod:`.config`: :class:`~lss_seg.config.LssConfig`, every setting with its default;
- :mod:`.geometry.frustum`: image augmentation as an explicit 2-D affine, frustum -> ego points;
- :mod:`.splat`: sum-pooling of lifted features into BEV cells (and the naive reference);
- :mod:`.model`: EfficientNet-B0 trunk, lift, splat, BEV encoder fused with [unk, stat, dyn];
- :mod:`.data`: one keyframe's network inputs from camera records and the keyframe's grids file;
- :mod:`.train`, :mod:`.infer`: training with checkpoints / resume, S for a keyframe.

Imports only ``datasets`` of dogmflow (docs/design.md); the stage lives in
``pipeline.stages.lss``, its commands in ``pipeline.cli.lss``.
"""
