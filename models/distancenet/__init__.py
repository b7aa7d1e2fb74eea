"""DistanceNet (Kreuzig, Ochs, Mester, CVPR-W 2019): traveled distance from 10 monocular frames with a FlowNetC
encoder, a BiLSTM and an ordinal output. `build_model(preset)` builds a model; see presets.PRESETS."""

from .checkpoint import load_flownet_checkpoint
from .model import DistanceNet, build_model, count_flops
from .presets import PRESETS

__all__ = ["build_model", "DistanceNet", "count_flops", "load_flownet_checkpoint", "PRESETS"]
