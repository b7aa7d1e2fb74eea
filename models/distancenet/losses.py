"""DistanceNet's losses (Kreuzig et al., CVPR-W 2019, Sec. 3.3 and 4): focal loss over the K ordinal outputs
(Lin et al., "Focal Loss for Dense Object Detection", ICCV 2017, Eq. 5, gamma = 2), binary cross-entropy
(DistanceNet-BCE) and mean squared error on one output (DistanceNet-Reg). Each is the mean over the batch and the
K outputs; optional per-sample weights (the class-balance weights alpha_c) multiply each sample's loss.
"""

import torch
import torch.nn.functional as F

ALPHA_RANGE = (0.25, 0.75)  # the paper maps inverse class frequencies linearly into this range


def _weighted_mean(per_sample: torch.Tensor, weights) -> torch.Tensor:
    if weights is None:
        return per_sample.mean()
    weights = torch.as_tensor(weights, dtype=per_sample.dtype, device=per_sample.device)
    if weights.shape != per_sample.shape:
        raise ValueError(f"losses: weights must have one entry per sample, shape {tuple(per_sample.shape)}, "
                         f"got {tuple(weights.shape)}")
    return (weights * per_sample).mean()


def _check_pair(name, logits, targets):
    if logits.shape != targets.shape:
        raise ValueError(f"{name}: logits and targets must have the same shape (N, K), "
                         f"got {tuple(logits.shape)} and {tuple(targets.shape)}")


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, gamma: float = 2.0, weights=None) -> torch.Tensor:
    """FL(p, t) = -t (1-p)^gamma log p - (1-t) p^gamma log(1-p), p = sigmoid(logits) (Lin et al., Eq. 5 without
    its alpha; DistanceNet's alpha is the per-sample class-balance weight). Computed from the logits with
    logsigmoid, so saturated outputs (|logit| ~ 100) give finite losses and gradients."""
    _check_pair("focal_loss", logits, targets)
    targets = targets.to(logits.dtype)
    log_p = F.logsigmoid(logits)
    log_not_p = F.logsigmoid(-logits)  # log(1 - p)
    loss = -(targets * torch.exp(gamma * log_not_p) * log_p + (1 - targets) * torch.exp(gamma * log_p) * log_not_p)
    return _weighted_mean(loss.mean(dim=-1), weights)


def bce_loss(logits: torch.Tensor, targets: torch.Tensor, weights=None) -> torch.Tensor:
    """Binary cross-entropy of the K sigmoid outputs (DistanceNet-BCE): focal loss with gamma = 0."""
    _check_pair("bce_loss", logits, targets)
    loss = F.binary_cross_entropy_with_logits(logits, targets.to(logits.dtype), reduction="none")
    return _weighted_mean(loss.mean(dim=-1), weights)


def mse_loss(pred: torch.Tensor, distances: torch.Tensor, weights=None) -> torch.Tensor:
    """Squared error of the regressed distance in metres (DistanceNet-Reg); pred (N,) or (N, 1)."""
    if pred.dim() == 2 and pred.shape[1] == 1:
        pred = pred[:, 0]
    distances = torch.as_tensor(distances, dtype=pred.dtype, device=pred.device)
    if pred.shape != distances.shape:
        raise ValueError(f"mse_loss: pred must be (N,) or (N, 1) for N distances, got {tuple(pred.shape)} and "
                         f"{tuple(distances.shape)} distances")
    return _weighted_mean((pred - distances) ** 2, weights)


def class_balance_weights(distances, reference=None) -> torch.Tensor:
    """Per-sample weights alpha_c (paper Sec. 3.3): the inverse frequency of each sample's class, the distance
    rounded to full metres, mapped linearly into [0.25, 0.75] (the most frequent class gets 0.25, the rarest 0.75).

    Frequencies are counted over `reference` (e.g. all training windows' distances) when given, else over
    `distances` itself; a class absent from `reference` counts as the rarest. With a single class all weights are
    0.5 (the middle of the range: nothing to balance). Returns float32 weights of `distances`' shape.
    """
    distances = torch.as_tensor(distances, dtype=torch.float64)
    if not torch.isfinite(distances).all():
        raise ValueError("class_balance_weights: distances must be finite; got NaN or inf")
    reference = distances if reference is None else torch.as_tensor(reference, dtype=torch.float64)
    reference = reference[torch.isfinite(reference)]
    if reference.numel() == 0:
        raise ValueError("class_balance_weights: no finite reference distances to count class frequencies from")
    classes = torch.floor(distances + 0.5).to(torch.int64)
    ref_classes = torch.floor(reference + 0.5).to(torch.int64)
    offset = int(min(ref_classes.min(), classes.min() if classes.numel() else 0))
    counts = torch.bincount(ref_classes - offset).to(torch.float64)
    inverse = 1.0 / counts[counts > 0]
    low, high = ALPHA_RANGE
    if inverse.max() == inverse.min():
        return torch.full(distances.shape, (low + high) / 2, dtype=torch.float32)
    index = (classes - offset).clamp(min=0)
    count = torch.where(index < counts.numel(), counts[index.clamp(max=counts.numel() - 1)],
                        torch.zeros((), dtype=torch.float64))
    sample_inverse = torch.where(count > 0, 1.0 / count.clamp(min=1), inverse.max())
    alpha = low + (high - low) * (sample_inverse - inverse.min()) / (inverse.max() - inverse.min())
    return alpha.to(torch.float32)
