"""Gains of `mpc` and `l1mpc`: the MPC's diagonal cost weights (`MPCGains`) and, for `l1mpc`, the `L1Config`
parameters of `classical.l1geo` (`L1MPCGains`).

Given to a controller they replace the weights of its `MPCConfig` (`MPCGains.apply_to`); like every `Gains` they
load from JSON. Weights are shared by all envs (the solver takes one weight vector per solve; per-env weights
are refused). Units: w_pos 1/m², w_vel s²/m², w_att on vec(q_ref⁻¹ ⊗ q) (dimensionless), w_rate s²/rad²,
w_thrust 1/N² on u − u_ref; terminal weights Q_N = terminal_scale · Q.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from torch import Tensor

from classical.l1geo import L1Config
from classical.mpc.config import MPCConfig
from diffquad.control.gains import Gains, gain

__all__ = ["L1MPCGains", "MPCGains"]

_DEFAULT_CFG = MPCConfig()


@dataclass(eq=False)
class MPCGains(Gains):
    """MPC cost weights (diagonal, ≥ 0; defaults = `MPCConfig`'s): w_pos (3,) 1/m², w_vel (3,) s²/m², w_att
    (3,) on vec(q_ref⁻¹ ⊗ q) (roll, pitch, yaw), w_rate (3,) s²/rad², w_thrust (4,) 1/N² on u − u_ref,
    terminal_scale () Q_N = terminal_scale · Q."""

    w_pos: Tensor = gain(*_DEFAULT_CFG.w_pos)
    w_vel: Tensor = gain(*_DEFAULT_CFG.w_vel)
    w_att: Tensor = gain(*_DEFAULT_CFG.w_att)
    w_rate: Tensor = gain(*_DEFAULT_CFG.w_rate)
    w_thrust: Tensor = gain(*_DEFAULT_CFG.w_thrust)
    terminal_scale: Tensor = gain(_DEFAULT_CFG.terminal_scale)

    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {
        "w_pos": (3,), "w_vel": (3,), "w_att": (3,), "w_rate": (3,), "w_thrust": (4,), "terminal_scale": (),
    }
    DOC: ClassVar[dict[str, str]] = {
        "w_pos": "position error weight, 1/m^2, world axes",
        "w_vel": "velocity error weight, s^2/m^2, world axes",
        "w_att": "attitude error weight on vec(q_ref^-1 q) (roll, pitch, yaw)",
        "w_rate": "body-rate error weight, s^2/rad^2",
        "w_thrust": "rotor-thrust deviation weight (u - u_ref), 1/N^2",
        "terminal_scale": "terminal weights Q_N = terminal_scale * Q",
    }

    def apply_to(self, config: MPCConfig) -> MPCConfig:
        """A copy of `config` with these weights (per-env weights are refused: one weight vector per solve)."""
        vals: dict[str, Any] = {}
        for name in MPCGains.SHAPES:
            v = getattr(self, name).detach().cpu().double()
            if v.dim() > len(self.SHAPES[name]):
                if v.shape[0] != 1:
                    raise ValueError(f"{type(self).__name__}.{name}: per-env MPC weights are not supported "
                                     f"(shape {tuple(v.shape)}); give one value for all envs")
                v = v[0]
            vals[name] = float(v) if name == "terminal_scale" else tuple(float(x) for x in v.reshape(-1))
        return dataclasses.replace(config, **vals)


_L1_FIELDS = {f.name: f for f in fields(L1Config)}


@dataclass(eq=False)
class L1MPCGains(MPCGains):
    """`MPCGains` plus the `L1Config` parameters (same names, units and defaults as `classical.l1geo`)."""

    as_v: Tensor = dataclasses.field(default_factory=_L1_FIELDS["as_v"].default_factory)
    as_w: Tensor = dataclasses.field(default_factory=_L1_FIELDS["as_w"].default_factory)
    w_thrust_lp: Tensor = dataclasses.field(default_factory=_L1_FIELDS["w_thrust"].default_factory)
    w_moment1: Tensor = dataclasses.field(default_factory=_L1_FIELDS["w_moment1"].default_factory)
    w_moment2: Tensor = dataclasses.field(default_factory=_L1_FIELDS["w_moment2"].default_factory)

    # L1Config's `w_thrust` (low-pass bandwidth) is called `w_thrust_lp` here: `w_thrust` is the MPC weight.
    _L1_RENAME: ClassVar[dict[str, str]] = {"w_thrust_lp": "w_thrust"}
    SHAPES: ClassVar[dict[str, tuple[int, ...]]] = {
        **MPCGains.SHAPES, "as_v": (3,), "as_w": (3,), "w_thrust_lp": (), "w_moment1": (3,), "w_moment2": (3,),
    }
    POSITIVE: ClassVar[frozenset[str]] = frozenset(("as_v", "as_w", "w_thrust_lp", "w_moment1", "w_moment2"))
    DOC: ClassVar[dict[str, str]] = {
        **MPCGains.DOC,
        **{k: v for k, v in L1Config.DOC.items() if k != "w_thrust"},
        "w_thrust_lp": L1Config.DOC["w_thrust"],
    }

    def l1_config(self) -> L1Config:
        vals = {self._L1_RENAME.get(n, n): getattr(self, n) for n in ("as_v", "as_w", "w_thrust_lp", "w_moment1",
                                                                       "w_moment2")}
        return L1Config(**vals)
