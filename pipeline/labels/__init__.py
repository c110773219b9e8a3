"""labels: boxes and grids -> a sample's network input and targets, in ego(t)'s frame.

``ground_truth`` rasterises boxes (agent grids, backward flow, the corrected DOGM); ``allocentric``
brings a grid from its own ego frame into ego(t)'s crop; ``network_input`` assembles X per past
frame (the shards stage and the online loop both call it); ``windows`` plans a scene's windows of
keyframes and builds its samples from them.
"""
