"""dogm_filter: particle-based Bayesian DOGM on LiDAR sweeps (Numba), with a NumPy reference.

``DogmFilter(DogmConfig()).process(frame)`` gives a :class:`~dogm_filter.filter.Dogm` per sweep;
``dogm_filter.run.run_scene`` runs a whole scene and writes frames, pictures and a GIF.
Imports only :mod:`datasets` of dogmflow.
"""
