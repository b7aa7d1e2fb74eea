"""The config's mixed-precision modes ("none", "bf16", "fp16") as autocast dtypes and contexts: one mapping for
training, the feature cache and prediction."""

import contextlib

import torch

AMP_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def amp_dtype(amp: str):
    """The autocast dtype of amp mode `amp` (None: float32, no autocast)."""
    if amp not in AMP_DTYPES:
        raise ValueError(f"amp must be one of {sorted(AMP_DTYPES)}, got {amp!r}")
    return AMP_DTYPES[amp]


def autocast(device: torch.device, dtype):
    """torch.autocast on `device`'s type to `dtype`; no autocast for None."""
    return contextlib.nullcontext() if dtype is None else torch.autocast(device.type, dtype=dtype)
