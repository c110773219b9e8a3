"""stages: each stage of the pipeline as a plain function taking its config and its paths.

``frames`` (the DOGM filter -> the frames store), ``lss`` (train the camera network, write its S
into the frames store), ``shards`` (windows -> the sample store), ``train`` (the forecaster) and
``evaluate`` (the paper's tables and figures, and one sample's prediction). The scene stages run
their scenes through :func:`pipeline.executor.run_units` and return a
:class:`~pipeline.stages.report.StageReport`.
"""
