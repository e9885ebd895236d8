"""u2rle: uncertainty-guided two-stage room layout estimation from 360-degree panoramas.

The library (geometry, data, model, losses, merge, metrics, training, inference) imports
no Ray, Optuna or MLflow; orchestration lives in ``pipelines/``.
"""

__version__ = "0.1.0"
