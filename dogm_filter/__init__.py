"""dogm_filter: particle-based Bayesian DOGM on LiDAR sweeps (Numba), with a NumPy reference.

``DogmFilter(DogmConfig()).process(frame)`` gives a :class:`~dogm_filter.filter.Dogm` per sweep;
``dogm_filter.filter_scene.run_scene`` runs a whole scene and writes frames, pictures and a GIF.
Imports only :mod:`datasets` of dogmflow.
"""

import os

# Numba's parallel kernels run on OpenMP (libgomp), whose idle threads spin for a while after
# every parallel loop by default. Between the kernels, OpenCV's and NumPy's own work (the
# states step's morphology and connected components) would then share the cores with spinning
# threads. Passive threads sleep at once, and waking them costs microseconds, a few per parallel
# loop. Only if the user set no policy, and only where OpenMP is not yet running in this process
# (it reads the variable once, when it starts).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
