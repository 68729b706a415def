"""The phase-1 actor as an rsl-rl model (imports rsl_rl: training only).

`XAdapActor` subclasses rsl-rl's `MLPModel`: its input groups are "policy" (12) and "priv" (29), normalised
together by the runner's `EmpiricalNormalization`; `get_latent` returns [state code (8), privileged latent
(8)] and the MLPModel's own MLP is the head. `to_policy` copies the parts into a deployable `XAdapPolicy`.
"""

from __future__ import annotations

import torch
from rsl_rl.models import MLPModel
from tensordict import TensorDict

from policies.xadap.interface import OBS_DIM
from policies.xadap.network import LATENT_DIM, XAdapPolicy, priv_encoder, state_encoder


class XAdapActor(MLPModel):
    """rsl-rl actor: head(state_encoder(obs), priv_encoder(priv)). Extra kwargs: state_hidden, priv_hidden."""

    def __init__(self, obs: TensorDict, obs_groups: dict, obs_set: str, output_dim: int,
                 hidden_dims=(128, 128), activation: str = "tanh", obs_normalization: bool = True,
                 distribution_cfg: dict | None = None, state_hidden=(128, 128), priv_hidden=(64,)) -> None:
        if activation != "tanh":
            raise ValueError(f"XAdapActor uses tanh hidden layers (the deployed head does), got {activation!r}")
        super().__init__(obs, obs_groups, obs_set, output_dim, hidden_dims, activation, obs_normalization,
                         distribution_cfg)
        if list(self.obs_groups) != ["policy", "priv"]:
            raise ValueError(f"XAdapActor needs the observation groups ['policy', 'priv'], got {self.obs_groups}")
        self.state_encoder = state_encoder(tuple(state_hidden))
        self.priv_encoder = priv_encoder(tuple(priv_hidden))
        self.hidden_dims, self.state_hidden = tuple(hidden_dims), tuple(state_hidden)

    def _get_latent_dim(self) -> int:
        return 2 * LATENT_DIM

    def normalized(self, obs: TensorDict) -> torch.Tensor:
        return self.obs_normalizer(torch.cat([obs[g] for g in self.obs_groups], dim=-1))

    def priv_latent(self, obs: TensorDict) -> torch.Tensor:
        """The phase-1 latent z [B,8] (the adaptation module's regression target)."""
        return self.priv_encoder(self.normalized(obs)[:, OBS_DIM:])

    def get_latent(self, obs: TensorDict, masks=None, hidden_state=None) -> torch.Tensor:
        x = self.normalized(obs)
        return torch.cat((self.state_encoder(x[:, :OBS_DIM]), self.priv_encoder(x[:, OBS_DIM:])), -1)

    def to_policy(self, history: int, channels: int = 16) -> XAdapPolicy:
        """A deployable policy with this actor's normaliser (observation part), state encoder and head (its
        adaptation encoder, of `channels` channels over `history` steps, is fresh: phase 2 trains it)."""
        head_hidden = tuple(m.out_features for m in self.mlp if isinstance(m, torch.nn.Linear))[:-1]
        pol = XAdapPolicy(history=history, head_hidden=head_hidden, state_hidden=self.state_hidden, channels=channels)
        norm = self.obs_normalizer
        if isinstance(norm, torch.nn.Identity):
            raise ValueError("XAdapActor needs obs_normalization=True to export a policy")
        pol.normalizer.mean.copy_(norm._mean[0, :OBS_DIM])
        pol.normalizer.std.copy_(norm._std[0, :OBS_DIM])
        pol.state_encoder.load_state_dict(self.state_encoder.state_dict())
        linears = [m for m in self.mlp if isinstance(m, torch.nn.Linear)]
        head_linears = [m for m in pol.head if isinstance(m, torch.nn.Linear)]
        for src, dst in zip(linears, head_linears, strict=True):
            dst.load_state_dict(src.state_dict())
        return pol


__all__ = ["XAdapActor"]
