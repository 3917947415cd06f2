"""Networks: preprocessing, backbones (PointNet, ResNet50), aggregators (MAC, SPoC, GeM, NetVLAD, ORCHNet)."""

from orchnet.models import aggregators, backbones  # noqa: F401  (explicit imports fill the registries)
from orchnet.models.model import PlaceRecognitionNet, build_model, build_model_from_config, make_config
from orchnet.models.registry import AGGREGATORS, BACKBONES, register_aggregator, register_backbone

__all__ = [
    "PlaceRecognitionNet",
    "build_model",
    "build_model_from_config",
    "make_config",
    "BACKBONES",
    "AGGREGATORS",
    "register_backbone",
    "register_aggregator",
]
