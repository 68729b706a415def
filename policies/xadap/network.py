"""The xadap networks (pure torch; no rsl-rl needed at deployment).

Architecture (after the deployed original of Zhang et al., T-RO 2025, sized for a 2-core CPU budget; the sizes
are `XAdapPolicy`'s arguments, `TrainConfig`'s fields and the checkpoint's "architecture"; defaults: 128 × 128
hidden layers, 16 channels):
  state encoder  15 normalised observations → hidden widths (`state_hidden`) → 8, tanh;
  latent z (8)   phase 1: privileged encoder 29 → 64 → 8, tanh (the true vehicle and disturbances);
                 phase 2 / deployed: `AdaptationEncoder` of the last `history` observations (RMA's
                 state-history encoder as in the original: per step Linear 15→C + tanh, Conv1d C channels
                 (kernel 8 stride 4, 5/1, 5/1, LeakyReLU), flatten, Linear → 8, tanh), C channels over 50 steps
                 (0.5 s) instead of the original's 32 over 100 (1 s);
  head           [state code (8), z (8)] → hidden widths (`head_hidden`) → 4 (collective, roll, pitch, yaw),
                 tanh hidden layers, linear output mixed into per-rotor actions and clipped to [−1, 1]
                 (`mix_actions`; the original: 256 → 256 → 4 rotor actions → tanh; the fixed mixer decouples
                 the exploration noise of the four axes).
The observation normaliser is (x − μ)/(σ + 0.01) with μ, σ from PPO's running statistics (rsl-rl's
`EmpiricalNormalization`), frozen after training; the history entries are normalised the same way.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from policies.xadap.interface import MIX, NUM_ACTIONS, OBS_DIM, PRIV_DIM, apply_mix

LATENT_DIM = 8
NORM_EPS = 1e-2


class TanhMLP(nn.Sequential):
    """`nn.Sequential` of `nn.Linear` and `nn.Tanh` layers (the same parameters and state-dict keys) whose tanh
    is computed as tanh(x) = 2 sigmoid(2x) − 1 (the same function, within 2e-7 of torch.tanh in float32; 2.5×
    cheaper on an AVX2 CPU, where torch's tanh costs ≈ 5 ns a value), in place on the linear layer's fresh
    output when no gradient is asked for (deployment) and out of place otherwise: the same values either way."""

    def __init__(self, *layers: nn.Module) -> None:
        super().__init__(*layers)
        if isinstance(layers[0], nn.Tanh) or not all(isinstance(m, (nn.Linear, nn.Tanh)) for m in layers):
            raise ValueError("TanhMLP takes Linear and Tanh layers, a Linear first")
        self.tanh_at: list[bool] = [isinstance(m, nn.Tanh) for m in layers]

    def forward(self, x: Tensor) -> Tensor:
        for i, m in enumerate(self):
            if not self.tanh_at[i]:
                x = m(x)
            elif x.requires_grad:
                x = torch.sigmoid(x * 2.0) * 2.0 - 1.0
            else:  # x is the previous Linear's output, used nowhere else
                x = x.mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0)
        return x


def mlp(sizes: list[int], out_tanh: bool = False) -> nn.Sequential:
    """Linear layers with tanh between them (and after the last one if `out_tanh`)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or out_tanh:
            layers.append(nn.Tanh())
    return TanhMLP(*layers)


def state_encoder(hidden: tuple[int, ...] = (128, 128)) -> nn.Sequential:
    return mlp([OBS_DIM, *hidden, LATENT_DIM], out_tanh=True)


def priv_encoder(hidden: tuple[int, ...] = (64,)) -> nn.Sequential:
    return mlp([PRIV_DIM, *hidden, LATENT_DIM], out_tanh=True)


class Normalizer(nn.Module):
    """Fixed (x − mean)/(std + 0.01) over the last dimension."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.eps = NORM_EPS

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / (self.std + self.eps)


class AdaptationEncoder(nn.Module):
    """History [B, H, 15] (normalised, oldest first) → latent [B, 8]."""

    def __init__(self, history: int = 50, channels: int = 16) -> None:
        super().__init__()
        length = ((history - 8) // 4 + 1) - 8
        if history < 8 or length < 1:
            raise ValueError(f"history must be ≥ 40 steps for the conv stack, got {history}")
        self.history = history
        self.embed = TanhMLP(nn.Linear(OBS_DIM, channels), nn.Tanh())
        self.conv = nn.Sequential(
            nn.Conv1d(channels, channels, 8, stride=4), nn.LeakyReLU(),
            nn.Conv1d(channels, channels, 5, stride=1), nn.LeakyReLU(),
            nn.Conv1d(channels, channels, 5, stride=1), nn.LeakyReLU(),
        )
        self.out = TanhMLP(nn.Linear(channels * length, LATENT_DIM), nn.Tanh())

    def forward(self, hist: Tensor) -> Tensor:
        return self.from_embedded(self.embed(hist).transpose(1, 2))

    def from_embedded(self, e: Tensor) -> Tensor:
        """Latent [B, 8] from the per-step embeddings e [B, C, H] (oldest first): `forward` without the
        per-step linear + tanh, which acts on each step alone, so a controller can embed each observation
        once when it enters the history instead of re-embedding the whole history at every refresh."""
        return self.out(self.conv(e).flatten(1))


class XAdapPolicy(nn.Module):
    """The deployed policy: (observation [B,15], history [B,H,15]) → action [B,4] in [−1, 1], deterministic."""

    def __init__(self, history: int = 50, head_hidden: tuple[int, ...] = (128, 128),
                 state_hidden: tuple[int, ...] = (128, 128), channels: int = 16) -> None:
        super().__init__()
        self.history, self.channels = history, channels
        self.normalizer = Normalizer(OBS_DIM)
        self.state_encoder = state_encoder(state_hidden)
        self.adaptation = AdaptationEncoder(history, channels)
        self.head = mlp([2 * LATENT_DIM, *head_hidden, NUM_ACTIONS])
        self.register_buffer("mix", torch.tensor(MIX), persistent=False)

    def latent(self, hist: Tensor) -> Tensor:
        return self.adaptation(self.normalizer(hist))

    def embed(self, obs: Tensor) -> Tensor:
        """The adaptation encoder's per-step embedding [..., C] of raw observations [..., 15]."""
        return self.adaptation.embed(self.normalizer(obs))

    def output(self, obs: Tensor, z: Tensor) -> Tensor:
        """The head's output u [B,4] = (collective, roll, pitch, yaw) for latent z (what `QuadTask.step` takes)."""
        return self.output_normalized(self.normalizer(obs), z)

    def output_normalized(self, x: Tensor, z: Tensor) -> Tensor:
        """`output` of already normalised observations x [B,15] (a step that also embeds them normalises once)."""
        return self.head(torch.cat((self.state_encoder(x), z), -1))

    def forward(self, obs: Tensor, hist: Tensor) -> Tensor:
        """Per-rotor actions a [B,4] in [−1, 1] (`mix_actions` of the head's output)."""
        return apply_mix(self.output(obs, self.latent(hist)), self.mix)


__all__ = ["LATENT_DIM", "AdaptationEncoder", "Normalizer", "TanhMLP", "XAdapPolicy", "mlp",
           "priv_encoder", "state_encoder"]
