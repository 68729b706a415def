"""Classical controllers (geometric, adaptive, L1, INDI, MPC) (registered as entry points of `diffquad.controllers`
in `pyproject.toml`; the registry is `diffquad.control.registry`)."""

from classical.geo import GeoController, GeoGains, OuterLoop
from classical.geo_adaptive import GeoAdaptiveController, GeoAdaptiveGains
from classical.l1geo import L1Augmentation, L1Config, L1GeoController, L1GeoGains
from diffquad.control.gains import Gains

__all__ = [
    "Gains",
    "GeoAdaptiveController",
    "GeoAdaptiveGains",
    "GeoController",
    "GeoGains",
    "L1Augmentation",
    "L1Config",
    "L1GeoController",
    "L1GeoGains",
    "OuterLoop",
]
