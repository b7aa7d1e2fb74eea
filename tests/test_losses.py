"""Losses (paper Sec. 3.3): focal loss against its formula, BCE, MSE, and the class-balance weights alpha_c."""

import pytest
import torch

from distancenet import losses, ordinal


def _focal_formula(logits, targets, gamma):
    p = torch.sigmoid(logits.double())
    t = targets.double()
    return (-t * (1 - p) ** gamma * torch.log(p) - (1 - t) * p ** gamma * torch.log(1 - p)).mean()


@pytest.mark.parametrize("gamma", [0.0, 2.0, 3.5])
def test_focal_loss_matches_the_formula(gamma):
    logits = torch.randn(6, 155) * 3
    targets = ordinal.encode(torch.rand(6) * 15.5)
    got = losses.focal_loss(logits, targets, gamma=gamma)
    torch.testing.assert_close(got.double(), _focal_formula(logits, targets, gamma), rtol=1e-5, atol=1e-7)


def test_focal_with_gamma_zero_is_bce():
    logits = torch.randn(4, 155)
    targets = ordinal.encode(torch.rand(4) * 15.5)
    torch.testing.assert_close(losses.focal_loss(logits, targets, gamma=0.0), losses.bce_loss(logits, targets))


def test_focal_loss_is_finite_for_saturated_logits():
    logits = torch.tensor([[100.0, -100.0, 100.0, -100.0]], requires_grad=True)
    targets = torch.tensor([[1.0, 0.0, 0.0, 1.0]])  # two right, two confidently wrong
    loss = losses.focal_loss(logits, targets)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    assert loss.item() == pytest.approx(2 * 100.0 / 4, rel=1e-4)  # the wrong ones cost ~|logit| each
    assert logits.grad[0, 0].abs() < 1e-30  # a right, saturated output gets no gradient


def test_weights_multiply_each_sample():
    logits = torch.randn(3, 155)
    targets = ordinal.encode(torch.tensor([1.0, 5.0, 9.0]))
    per_sample = torch.stack([losses.focal_loss(logits[i:i + 1], targets[i:i + 1]) for i in range(3)])
    weights = torch.tensor([0.25, 0.5, 0.75])
    torch.testing.assert_close(losses.focal_loss(logits, targets, weights=weights), (weights * per_sample).mean())
    with pytest.raises(ValueError, match="one entry per sample"):
        losses.bce_loss(logits, targets, weights=torch.ones(2))


def test_mse_loss_accepts_n_by_1():
    pred = torch.tensor([[1.0], [2.0]])
    assert losses.mse_loss(pred, torch.tensor([2.0, 4.0])).item() == pytest.approx((1 + 4) / 2)
    with pytest.raises(ValueError, match="pred"):
        losses.mse_loss(torch.ones(3, 2), torch.ones(3))


def test_class_balance_weights_map_inverse_frequency_into_the_range():
    # classes (full metres): 1 x4, 2 x2, 5 x1
    distances = torch.tensor([0.6, 1.0, 1.2, 1.4, 2.2, 1.6, 4.9])
    weights = losses.class_balance_weights(distances)
    inverse = {1: 1 / 4, 2: 1 / 2, 5: 1 / 1}
    low, high = min(inverse.values()), max(inverse.values())
    for d, w in zip(distances.tolist(), weights.tolist()):
        c = int(d + 0.5)
        assert w == pytest.approx(0.25 + 0.5 * (inverse[c] - low) / (high - low), rel=1e-6)
    assert weights.min().item() == pytest.approx(0.25) and weights.max().item() == pytest.approx(0.75)


def test_class_balance_weights_against_a_reference_set():
    reference = torch.tensor([1.0, 1.0, 1.0, 3.0])
    weights = losses.class_balance_weights(torch.tensor([1.1, 3.0, 8.0]), reference=reference)
    assert weights.tolist() == pytest.approx([0.25, 0.75, 0.75])  # 8 m is unseen: treated as the rarest
    assert losses.class_balance_weights(torch.tensor([2.0, 2.1])).tolist() == [0.5, 0.5]
    with pytest.raises(ValueError, match="finite"):
        losses.class_balance_weights(torch.tensor([float("nan")]))
