"""Model presets: every size of DistanceNet is a config key, so `build_model(**model.config)` rebuilds a model.

`paper` is the model of Kreuzig, Ochs, Mester, "DistanceNet: Estimating Traveled Distance from Monocular Images
using a Recurrent Convolutional Neural Network", CVPR-W 2019 (Sec. 3): FlowNetC encoder on 9 consecutive pairs of
10 frames at 768x256, 2x BiLSTM-800, 155 sigmoid ordinal outputs (0.1 m steps to 15.5 m), focal loss, pretrained
conv1..conv3_1 frozen. `reg`, `bce`, `lstm`, `flownets` are the paper's ablations (Sec. 4: DistanceNet-Reg,
-BCE, -LSTM, -FlowNetS). `tiny` keeps the structure with narrow layers and small images for CPU demos and tests.
"""

import copy

# FlowNetC's encoder widths (Dosovitskiy et al., "FlowNet", ICCV 2015, Fig. 2 / Caffe prototxt).
FLOWNET_WIDTHS = {
    "conv1": 64, "conv2": 128, "conv3": 256, "conv_redir": 32, "conv3_1": 256,
    "conv4": 512, "conv4_1": 512, "conv5": 512, "conv5_1": 512, "conv6": 1024, "conv6_1": 1024,
}

_PAPER = {
    "preset": "paper",
    "encoder": "flownetc",          # "flownetc" (correlation of two streams) or "flownets" (stacked 6 channels)
    "input_size": [256, 768],       # (H, W) after resizing (paper Sec. 3.1)
    "num_frames": 10,               # 10 frames -> 9 pairs, one per LSTM step (paper Sec. 3)
    "input_mean": [0.411, 0.432, 0.45],  # RGB mean subtracted from [0, 1] images (paper Sec. 3.1)
    "widths": dict(FLOWNET_WIDTHS),
    "trunk_strides": [2, 2, 2],     # strides of conv1, conv2, conv3 (FlowNet: 2, 2, 2 -> correlation at 1/8)
    "corr_normalize": False,        # correlate unit-length features (cosine) instead of FlowNet's raw products
    "norm": "none",                 # "none" (FlowNet), "batch" or "group" after every conv
    "corr_max_displacement": 20,    # FlowNetC: k=1, d=20, s1=1, s2=2, padding d -> 441 channels
    "corr_stride2": 2,
    "corr_backend": "auto",         # distancenet_ops backend for the correlation
    "channels_last": False,         # run the encoder in NHWC (helps cuDNN/tensor cores on GPUs)
    "pool": "flatten",              # LSTM input: "flatten" the 1024x4x12 map (paper) or "avg" (global average)
    "lstm_hidden": 800,
    "lstm_layers": 2,
    "bidirectional": True,
    "dropout": 0.3,                 # between and after the LSTM layers (paper Sec. 3.2)
    "readout": "last",              # many-to-one: the output at the last step ("last") or both directions'
                                    # final states ("final_states": the backward LSTM's state after all steps)
    "num_outputs": 155,             # K sigmoid outputs of the ordinal code (paper Sec. 3.3)
    "d_max": 15.5,                  # metres; d_step = d_max / K = 0.1 m
    "loss": "focal",                # "focal", "bce" (ordinal) or "mse" (regression of one output)
    "focal_gamma": 2.0,
    "decode": "leading",            # default ordinal decoding (ordinal.decode): "leading" ones (paper Sec. 3.3),
                                    # "count" or "expected" (d_step * sum of the sigmoids)
    "frozen": ["conv1", "conv2", "conv3", "conv_redir", "conv3_1"],  # pretrained FlowNetC layers kept fixed
}


def _variant(**changes):
    config = copy.deepcopy(_PAPER)
    config.update(changes)
    return config


PRESETS = {
    "paper": _variant(),
    "reg": _variant(preset="reg", loss="mse", num_outputs=1),
    "bce": _variant(preset="bce", loss="bce"),
    "lstm": _variant(preset="lstm", bidirectional=False),
    # FlowNetS has no conv_redir; conv3_1 follows conv3 directly. Freezing its analogue of FlowNetC's prefix.
    "flownets": _variant(preset="flownets", encoder="flownets",
                         widths={k: v for k, v in FLOWNET_WIDTHS.items() if k != "conv_redir"},
                         frozen=["conv1", "conv2", "conv3", "conv3_1"]),
    # Same structure, small enough to train on a CPU; tuned for the demo by the synth teammate (configs/demo.json
    # also sets input_size [48, 128] to match the synthetic images). BatchNorm: GroupNorm over the 2x4 / 1x2 maps of
    # conv5/conv6 normalises away the per-window magnitude that carries the distance (with it nothing was learnt).
    # Correlation d=4 at stride 1 on the stride-8 conv3 maps covers the ground flow at 14 m/s (<= 2.3 feature pixels
    # at the bottom rows). A 2-channel conv_redir and narrow widths leave little room to memorise the training
    # sequences' appearance (the wider default fitted them and lost to a constant on held-out sequences).
    # final_states: both LSTM directions have seen all 9 pairs. The demo (configs/demo.json) runs it at 128x48 with
    # trunk_strides [2, 2, 1]: at stride 8 the ground flow of a frame (<= ~10 px at the bottom rows, 1.4 m at 14 m/s)
    # is about a pixel of the correlated maps; at stride 4 it is 1-3 pixels, within d=4.
    "tiny": _variant(
        preset="tiny", input_size=[64, 192],
        widths={"conv1": 16, "conv2": 32, "conv3": 32, "conv_redir": 2, "conv3_1": 32, "conv4": 32,
                "conv4_1": 32, "conv5": 32, "conv5_1": 32, "conv6": 32, "conv6_1": 32},
        norm="batch", corr_max_displacement=4, corr_stride2=1, pool="avg", lstm_hidden=32, dropout=0.3,
        readout="final_states", frozen=[]),
}

ENCODERS = ("flownetc", "flownets")
NORMS = ("none", "batch", "group")
POOLS = ("flatten", "avg")
DECODES = ("leading", "count", "expected")  # ordinal.DECODE_MODES
LOSSES = ("focal", "bce", "mse")
READOUTS = ("last", "final_states")


def resolve_config(preset="paper", **overrides) -> dict:
    """The preset's config with `overrides` applied (dict-valued keys such as `widths` are merged), validated."""
    if preset not in PRESETS:
        raise ValueError(f"build_model: unknown preset {preset!r}; the presets are {sorted(PRESETS)}")
    config = copy.deepcopy(PRESETS[preset])
    unknown = sorted(set(overrides) - set(config))
    if unknown:
        raise ValueError(f"build_model: unknown config keys {unknown}; the keys are {sorted(config)}")
    for key, value in overrides.items():
        if isinstance(config[key], dict) and isinstance(value, dict):
            config[key] = {**config[key], **value}
        else:
            config[key] = copy.deepcopy(value)
    if config["encoder"] == "flownets":
        config["widths"].pop("conv_redir", None)
    _validate(config)
    return config


def _choice(config, key, choices):
    if config[key] not in choices:
        raise ValueError(f"build_model: {key} must be one of {list(choices)}, got {config[key]!r}")


def _positive_int(config, key):
    value = config[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"build_model: {key} must be a positive int, got {value!r}")


def _validate(config):
    from .encoder import layer_names  # the layer list depends on the encoder variant

    for key, choices in (("encoder", ENCODERS), ("norm", NORMS), ("pool", POOLS), ("loss", LOSSES),
                         ("readout", READOUTS), ("decode", DECODES)):
        _choice(config, key, choices)
    for key in ("num_frames", "lstm_hidden", "lstm_layers", "num_outputs", "corr_stride2"):
        _positive_int(config, key)
    if config["num_frames"] < 2:
        raise ValueError(f"build_model: num_frames must be at least 2 (one pair), got {config['num_frames']}")
    size = config["input_size"]
    if len(size) != 2 or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in size):
        raise ValueError(f"build_model: input_size must be two positive ints (H, W), got {size!r}")
    config["input_size"] = [int(s) for s in size]
    if len(config["input_mean"]) != 3:
        raise ValueError(f"build_model: input_mean must be 3 floats (R, G, B), got {config['input_mean']!r}")
    config["input_mean"] = [float(m) for m in config["input_mean"]]
    strides = config["trunk_strides"]
    if (not isinstance(strides, (list, tuple)) or len(strides) != 3
            or any(isinstance(s, bool) or not isinstance(s, int) or s not in (1, 2) for s in strides)):
        raise ValueError(f"build_model: trunk_strides must be 3 strides (conv1, conv2, conv3), each 1 or 2, "
                         f"got {strides!r}")
    config["trunk_strides"] = [int(s) for s in strides]
    if not isinstance(config["corr_normalize"], bool):
        raise ValueError(f"build_model: corr_normalize must be true or false, got {config['corr_normalize']!r}")
    layers = layer_names(config["encoder"])
    if sorted(config["widths"]) != sorted(layers):
        raise ValueError(f"build_model: widths must give the channels of exactly the layers {list(layers)}, "
                         f"got {sorted(config['widths'])}")
    for name, width in config["widths"].items():
        if isinstance(width, bool) or not isinstance(width, int) or width < 1:
            raise ValueError(f"build_model: widths[{name!r}] must be a positive int, got {width!r}")
    bad = [name for name in config["frozen"] if name not in layers]
    if bad:
        raise ValueError(f"build_model: frozen names unknown layers {bad}; the {config['encoder']} layers are "
                         f"{list(layers)}")
    if not isinstance(config["corr_max_displacement"], int) or config["corr_max_displacement"] < 0:
        raise ValueError("build_model: corr_max_displacement must be a non-negative int, "
                         f"got {config['corr_max_displacement']!r}")
    if not 0.0 <= config["dropout"] < 1.0:
        raise ValueError(f"build_model: dropout must be in [0, 1), got {config['dropout']!r}")
    if not config["d_max"] > 0:
        raise ValueError(f"build_model: d_max must be positive (metres), got {config['d_max']!r}")
    if (config["loss"] == "mse") != (config["num_outputs"] == 1):
        raise ValueError("build_model: loss 'mse' regresses one output (num_outputs=1) and the ordinal losses "
                         f"need K > 1 outputs; got loss={config['loss']!r}, num_outputs={config['num_outputs']}")
