"""The ordinal distance code (paper Sec. 3.3): encoding, the three decodings, monotonicity reporting."""

import pytest
import torch

from distancenet import ordinal


def test_encode_is_leading_ones_of_the_rounded_class():
    distances = torch.tensor([0.0, 0.04, 0.06, 0.3, 1.0, 7.77, 15.5, 20.0, -1.0], dtype=torch.float64)
    codes = ordinal.encode(distances)
    assert codes.shape == (9, 155) and codes.dtype == torch.float32
    for distance, code in zip(distances.tolist(), codes):
        expected_class = min(max(round(distance / 0.1), 0), 155)
        assert code[:expected_class].eq(1).all() and code[expected_class:].eq(0).all(), distance


def test_encode_rounds_halves_up_and_counts_exact_steps():
    # 0.3 / 0.1 is 2.999... in floating point: it must still be class 3; 0.15 is a half step: class 2.
    assert ordinal.traveled_distance_class(torch.tensor([0.3, 0.15, 0.149])).tolist() == [3, 2, 1]


def test_encode_rejects_nan():
    with pytest.raises(ValueError, match="finite"):
        ordinal.encode(torch.tensor([1.0, float("nan")]))


def test_decode_round_trips_every_class():
    classes = torch.arange(156)
    distances = classes * 0.1
    codes = ordinal.encode(distances)
    for mode in ("leading", "count", "expected"):
        torch.testing.assert_close(ordinal.decode(codes, mode=mode), distances.float(), atol=1e-5, rtol=0)


def test_decode_modes_differ_on_a_broken_code():
    probs = torch.full((1, 155), 0.1)
    probs[0, :5] = 0.9
    probs[0, 7] = 0.8   # a one after a zero: not a valid code
    step = 15.5 / 155
    assert ordinal.decode(probs, mode="leading").item() == pytest.approx(5 * step)
    assert ordinal.decode(probs, mode="count").item() == pytest.approx(6 * step)
    assert ordinal.decode(probs, mode="expected").item() == pytest.approx(probs.sum().item() * step, rel=1e-5)
    # a threshold above 0.8 drops the stray one
    assert ordinal.decode(probs, threshold=0.85, mode="count").item() == pytest.approx(5 * step)


def test_decode_rejects_unknown_mode_and_threshold():
    with pytest.raises(ValueError, match="mode"):
        ordinal.decode(torch.rand(2, 155), mode="median")
    with pytest.raises(ValueError, match="threshold"):
        ordinal.decode(torch.rand(2, 155), threshold=1.5)


def test_non_monotone_fraction():
    valid = ordinal.encode(torch.tensor([0.5, 3.0, 9.0]))
    assert ordinal.non_monotone_fraction(valid) == 0.0
    broken = valid.clone()
    broken[1, 100] = 1.0
    assert ordinal.non_monotone_fraction(broken) == pytest.approx(1 / 3)
