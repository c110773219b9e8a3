"""A scene as a Rerun recording (``dogmflow view``): points, boxes, cameras, grids and forecasts.

:mod:`.layout` owns the entity paths and timelines, :mod:`.log` logs one kind of data each, and
:mod:`.record` gathers a scene from the dataroot and the stages' outputs and writes the ``.rrd``.
"""
