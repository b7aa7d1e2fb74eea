"""The ordinal (multi-hot) distance code of DistanceNet (Kreuzig et al., CVPR-W 2019, Sec. 3.3).

K = 155 sigmoid outputs code K+1 distance classes of d_step = d_max / K = 0.1 m up to d_max = 15.5 m: a distance's
class is c = round(distance / d_step) clipped to [0, K], and its code is c leading ones followed by zeros (ordinal
regression as in Niu et al., CVPR 2016 / Fu et al., DORN, CVPR 2018). Decoding thresholds each output at t; the
class is the number of leading ones, the distance c * d_step. The paper decodes by the leading ones; counting the
outputs above t and the expected value d_step * sum(p) are offered for comparison, and non_monotone_fraction reports
how often the network's outputs are not a valid code (a zero before a one).
"""

import torch
from torch import nn

K_DEFAULT = 155
D_MAX_DEFAULT = 15.5
DECODE_MODES = ("leading", "count", "expected")


def traveled_distance_class(distance, K=K_DEFAULT, d_max=D_MAX_DEFAULT) -> torch.Tensor:
    """c = round(distance / d_step) clipped to [0, K], rounding halves up (int64 tensor of distance's shape)."""
    distance = torch.as_tensor(distance, dtype=torch.float64)
    if not torch.isfinite(distance).all():
        raise ValueError("ordinal.encode: distances must be finite; got NaN or inf (a window lacking a pose?)")
    # float64 and a tiny slack so that e.g. 0.3 / 0.1 = 2.9999999999999996 lands in class 3 as intended.
    return torch.floor(distance / (d_max / K) + 0.5 + 1e-9).clamp(0, K).to(torch.int64)


def encode(distance, K=K_DEFAULT, d_max=D_MAX_DEFAULT) -> torch.Tensor:
    """Distances in metres (any shape) -> float32 targets (..., K): c leading ones, then zeros (paper Sec. 3.3)."""
    classes = traveled_distance_class(distance, K, d_max)
    device = distance.device if isinstance(distance, torch.Tensor) else None
    positions = torch.arange(K, device=device)
    return (positions < classes.to(device).unsqueeze(-1)).to(torch.float32)


def decode_leading_ones(bits: torch.Tensor) -> torch.Tensor:
    """Number of leading ones of each (..., K) 0/1 code: the class index of the paper's decoding."""
    return torch.cumprod(bits.to(torch.int64), dim=-1).sum(dim=-1)


def decode(probs: torch.Tensor, threshold=0.5, mode="leading", d_max=D_MAX_DEFAULT) -> torch.Tensor:
    """Sigmoid outputs (..., K) -> distances in metres (...).

    mode "leading": (number of leading outputs > threshold) * d_step (the paper's decoding);
    "count": (number of outputs > threshold) * d_step; "expected": d_step * sum(p) (no threshold).
    """
    if mode not in DECODE_MODES:
        raise ValueError(f"ordinal.decode: mode must be one of {list(DECODE_MODES)}, got {mode!r}")
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"ordinal.decode: threshold must be in [0, 1], got {threshold!r}")
    d_step = d_max / probs.shape[-1]
    if mode == "expected":
        return probs.sum(dim=-1).to(torch.float32) * d_step
    bits = probs > threshold
    classes = decode_leading_ones(bits) if mode == "leading" else bits.sum(dim=-1)
    return classes.to(torch.float32) * d_step


def non_monotone_fraction(probs: torch.Tensor, threshold=0.5) -> float:
    """Fraction of output vectors (rows of (..., K)) that are not a valid code: some output above the threshold
    follows one at or below it, i.e. leading-ones and count decoding disagree."""
    bits = probs > threshold
    if bits.numel() == 0:
        return 0.0
    broken = decode_leading_ones(bits) != bits.sum(dim=-1)
    return broken.float().mean().item()


class OrdinalHead(nn.Module):
    """The output layer: a linear map to K logits, one per ordinal threshold d > k * d_step (paper Sec. 3.3)."""

    def __init__(self, in_features, K=K_DEFAULT):
        super().__init__()
        self.linear = nn.Linear(in_features, K)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x)
