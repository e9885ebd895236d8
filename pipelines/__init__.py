"""Orchestration on top of the u2rle library: searches, sweeps and tracking (Optuna, Ray, MLflow)."""
