"""u2rle pipelines: Ray Tune sweeps, ablations, MLflow tracking and reports.

The library (``u2rle``) knows nothing of these; a trial (:mod:`pipelines.trial`) is a
plain function of a config, wrapped for Ray Tune in :mod:`pipelines.sweep`.
"""
