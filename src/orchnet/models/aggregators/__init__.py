"""Aggregators: local features z (B, C, M) -> global descriptor (B, K). Each module registers itself on import."""

from orchnet.models.aggregators.gem import GeM
from orchnet.models.aggregators.mac import MAC
from orchnet.models.aggregators.netvlad import NetVLAD
from orchnet.models.aggregators.orchnet import ORCHNetHead
from orchnet.models.aggregators.spoc import SPoC

__all__ = ["MAC", "SPoC", "GeM", "NetVLAD", "ORCHNetHead"]
