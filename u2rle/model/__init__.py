"""U2RLE network: ResNet encoder, height compression (CPHC, HCM or CPHCAttn), Bi-LSTM, heads.

``build_model(stage=..., backbone=..., compression=...)`` or ``build_model(ModelConfig(...))``;
see ``network.py`` for the tensor contract.
"""

from u2rle.model.backbone import ResNet, load_backbone_weights
from u2rle.model.compression import CPHC, HCM, CPHCAttn
from u2rle.model.network import PARTS, ModelConfig, U2RLENet, build_model, count_parameters, saved_model_config

__all__ = [
    "CPHC",
    "CPHCAttn",
    "HCM",
    "PARTS",
    "ModelConfig",
    "ResNet",
    "U2RLENet",
    "build_model",
    "count_parameters",
    "load_backbone_weights",
    "saved_model_config",
]
