"""The gains base class lives in `diffquad.control.gains` (a controller package outside this repository needs
nothing of `classical`); re-exported here for old imports. Each controller's own gains class sits beside it
(`classical.geo.GeoGains`, ...)."""

from diffquad.control.gains import Gains, as_gains, gain

__all__ = ["Gains", "as_gains", "gain"]
