"""U2RLE network: ResNet or EfficientNet-Lite encoder, height compression (CPHC, HCM or CPHCAttn), Bi-LSTM, heads.

``build_model(stage=..., backbone=..., compression=...)`` or ``build_model(ModelConfig(...))``;
see ``network.py`` for the tensor contract.
"""

from u2rle.model.backbone import ResNet, load_backbone_weights
from u2rle.model.compression import CPHC, HCM, CPHCAttn
from u2rle.model.efficientnet import EfficientNetLite, load_lite_weights, pretrained_weights_path
from u2rle.model.network import (
    BACKBONES,
    PARTS,
    ModelConfig,
    U2RLENet,
    build_model,
    count_parameters,
    encoder_init,
    load_pretrained_encoder,
    saved_model_config,
)

__all__ = [
    "BACKBONES",
    "CPHC",
    "CPHCAttn",
    "EfficientNetLite",
    "HCM",
    "PARTS",
    "ModelConfig",
    "ResNet",
    "U2RLENet",
    "build_model",
    "count_parameters",
    "encoder_init",
    "load_backbone_weights",
    "load_lite_weights",
    "load_pretrained_encoder",
    "pretrained_weights_path",
    "saved_model_config",
]
