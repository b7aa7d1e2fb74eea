"""DistanceNet (Kreuzig, Ochs, Mester, CVPR-W 2019): the traveled distance between the first and the last of 10
monocular frames, from a FlowNetC encoder on the 9 consecutive pairs, a 2-layer BiLSTM and K = 155 ordinal sigmoid
outputs (Sec. 3). `build_model(preset, **overrides)` builds any preset of presets.py.
"""

import torch
from torch import nn

from . import losses, ordinal
from .encoder import TRUNK, FlowNetEncoder, conv_output_size
from .presets import resolve_config
from .recurrent import TraveledDistanceRNN, pool_features


class DistanceNet(nn.Module):
    """forward(frames (N, T, 3, H, W) float, normalised) -> (N, K) logits of the ordinal code, or (N, 1) metres
    for the regression variant (loss "mse")."""

    def __init__(self, config: dict):
        super().__init__()
        self.config = config
        self.preset = config["preset"]
        self.input_size = tuple(config["input_size"])
        self.num_frames = config["num_frames"]
        self.input_mean = tuple(config["input_mean"])
        self.register_buffer("_mean", torch.tensor(self.input_mean).view(3, 1, 1), persistent=False)
        self.encoder = FlowNetEncoder(
            config["encoder"], config["widths"], self.input_size, config["norm"], config["corr_max_displacement"],
            config["corr_stride2"], config["corr_backend"], config["channels_last"],
            trunk_strides=config["trunk_strides"], corr_normalize=config["corr_normalize"])
        channels, height, width = self.encoder.output_shape
        in_features = channels * height * width if config["pool"] == "flatten" else channels
        self.rnn = TraveledDistanceRNN(in_features, config["lstm_hidden"], config["lstm_layers"],
                                       config["bidirectional"], config["dropout"], config["readout"])
        if config["loss"] == "mse":
            self.head = nn.Linear(self.rnn.out_features, 1)
        else:
            self.head = ordinal.OrdinalHead(self.rnn.out_features, config["num_outputs"])
        for name in config["frozen"]:
            getattr(self.encoder, name).requires_grad_(False)

    # -- inputs ----------------------------------------------------------------------------------------------------
    def normalize(self, frames_uint8: torch.Tensor) -> torch.Tensor:
        """uint8 frames (..., 3, H, W) on any device -> float32 on the model's device: RGB / 255 - mean (paper
        Sec. 3.1). Moving the uint8 tensor first keeps the host-to-device copy 4x smaller."""
        if frames_uint8.dtype != torch.uint8:
            raise TypeError(f"DistanceNet.normalize: frames must be uint8 (0..255), got {frames_uint8.dtype}")
        if frames_uint8.dim() < 3 or frames_uint8.shape[-3] != 3:
            raise ValueError("DistanceNet.normalize: frames must be (..., 3, H, W) RGB, got shape "
                             f"{tuple(frames_uint8.shape)}")
        frames = frames_uint8.to(self._mean.device, non_blocking=True).to(torch.float32)
        return frames / 255.0 - self._mean

    def batch_inputs(self, batch: dict) -> dict:
        """forward()'s keyword arguments for a loader batch, on the model's device: its cached prefix features
        (FeatureLoader), or its uint8 frames normalised (the frame loaders)."""
        if "features" in batch:
            return {"prefix_features": batch["features"].to(self._mean.device, non_blocking=True)}
        return {"frames": self.normalize(batch["frames"])}

    def _check_frames(self, frames):
        expected = f"(N, {self.num_frames}, 3, {self.input_size[0]}, {self.input_size[1]})"
        if not isinstance(frames, torch.Tensor) or not frames.is_floating_point():
            what = frames.dtype if isinstance(frames, torch.Tensor) else type(frames).__name__
            raise TypeError(f"DistanceNet: frames must be a float tensor {expected} (normalize() converts uint8), "
                            f"got {what}")
        if frames.dim() != 5:
            raise ValueError(f"DistanceNet: frames must be 5-D {expected}, got shape {tuple(frames.shape)}")
        if frames.shape[1] != self.num_frames:
            raise ValueError(f"DistanceNet ({self.preset}): expected {self.num_frames} frames per window "
                             f"{expected}, got {frames.shape[1]} (shape {tuple(frames.shape)})")
        if frames.shape[2] != 3:
            raise ValueError(f"DistanceNet: frames must have 3 (RGB) channels {expected}, got {frames.shape[2]}")
        if tuple(frames.shape[3:]) != self.input_size:
            raise ValueError(f"DistanceNet ({self.preset}): expected images of H x W = {self.input_size[0]} x "
                             f"{self.input_size[1]} {expected}, got {frames.shape[3]} x {frames.shape[4]}; resize "
                             "them or build the model with input_size=[H, W]")

    # -- model -----------------------------------------------------------------------------------------------------
    def forward(self, frames=None, naive: bool = False, prefix_features=None) -> torch.Tensor:
        """naive=True computes conv1..conv3 separately for both images of every pair (the plain transcription);
        the default computes them once per frame. Both give the same result.

        prefix_features instead of frames: the frozen prefix's output for the N(T-1) pairs (N(T-1), C, h, w), pair
        t of window n at n(T-1) + t, as FrozenFeatureCache.gather returns it; the rest of the model runs on it."""
        if (frames is None) == (prefix_features is None):
            raise ValueError("DistanceNet: pass either frames or prefix_features")
        if prefix_features is not None:
            last = self.encoder.cacheable_layer()
            pairs = self.num_frames - 1
            if last is None:
                raise ValueError(f"DistanceNet ({self.preset}): prefix_features need a frozen prefix through conv3_1; "
                                 f"frozen: {self.config['frozen']}")
            if prefix_features.dim() != 4 or prefix_features.shape[0] % pairs:
                raise ValueError(f"DistanceNet: prefix_features must be (N*{pairs}, C, h, w), the output of {last} "
                                 f"for every pair, got shape {tuple(prefix_features.shape)}")
            features = self.encoder.layers_after(prefix_features, last, prefix_features.shape[0] // pairs)
        else:
            self._check_frames(frames)
            features = self.encoder(frames, naive=naive)            # (N, T-1, C, h, w)
        summary = self.rnn(pool_features(features, self.config["pool"]))
        return self.head(summary)

    def decode(self, logits: torch.Tensor, threshold: float = 0.5, mode=None) -> torch.Tensor:
        """Logits -> distances in metres (N,): ordinal decoding of sigmoid(logits) (see ordinal.decode; mode None:
        the config's `decode`), or the regressed value for the "mse" variant."""
        mode = self.config["decode"] if mode is None else mode
        if self.config["loss"] == "mse":
            return logits[..., 0]
        return ordinal.decode(torch.sigmoid(logits), threshold, mode, self.config["d_max"])

    def loss(self, logits: torch.Tensor, distances: torch.Tensor, weights=None) -> torch.Tensor:
        """The preset's loss of logits against distances in metres (targets are encoded here); weights: optional
        per-sample class-balance weights (losses.class_balance_weights)."""
        kind = self.config["loss"]
        if kind == "mse":
            return losses.mse_loss(logits, distances, weights)
        targets = ordinal.encode(distances.detach(), self.config["num_outputs"], self.config["d_max"])
        targets = targets.to(logits.device)
        if kind == "bce":
            return losses.bce_loss(logits, targets, weights)
        return losses.focal_loss(logits, targets, self.config["focal_gamma"], weights)

    def frozen_parameter_names(self):
        """Names of the parameters that are not trained (requires_grad False)."""
        return [name for name, p in self.named_parameters() if not p.requires_grad]


def build_model(preset: str = "paper", **overrides) -> DistanceNet:
    """A DistanceNet of the named preset (presets.PRESETS) with config overrides; `build_model(**model.config)`
    rebuilds the same architecture. Unknown presets or keys raise ValueError listing the valid ones."""
    return DistanceNet(resolve_config(preset, **overrides))


# -- cost ------------------------------------------------------------------------------------------------------------
def _lstm_macs(in_features, hidden, layers, directions, steps):
    macs = 0
    for layer in range(layers):
        inputs = in_features if layer == 0 else hidden * directions
        macs += directions * steps * 4 * hidden * (inputs + hidden)  # four gates: W_ih x + W_hh h
    return macs


def count_flops(model: DistanceNet, naive: bool = False) -> dict:
    """Parameters and FLOPs (2 per multiply-add) of one window (batch 1), counted from the architecture.

    forward: convs (trunk on T frames, or 2(T-1) images if naive), correlation (D*D*C products per output pixel),
    LSTM gates and the output layer; elementwise ops are left out. backward: a conv's weight gradient
    (as many FLOPs as its forward) if it is trainable, plus its input gradient (again as many) if a layer before
    it is trainable; the correlation's backward (2x its forward) only if conv1..conv3 are trainable; LSTM and
    output layer 2x their forward. So the frozen prefix costs nothing in backward.
    """
    config, encoder = model.config, model.encoder
    frames, pairs = model.num_frames, model.num_frames - 1
    height, width = model.input_size
    specs = encoder.specs
    trunk_images = 2 * pairs if naive else frames
    order = encoder.layer_order

    def trainable(name):
        return any(p.requires_grad for p in getattr(encoder, name).parameters())

    forward, backward, rows, sizes = 0, 0, [], {}
    for index, name in enumerate(order):
        conv = getattr(encoder, name)[0]
        # conv_redir and conv3_1 both read conv3's resolution (conv3_1 through the concatenation).
        source = "conv3" if name in ("conv_redir", "conv3_1") else (order[index - 1] if index else None)
        h_in, w_in = sizes[source] if source else (height, width)
        kernel, stride = specs[name]
        sizes[name] = h_out, w_out = conv_output_size(h_in, kernel, stride), conv_output_size(w_in, kernel, stride)
        images = trunk_images if (name in TRUNK and encoder.variant == "flownetc") else pairs
        flops = 2 * images * h_out * w_out * conv.out_channels * conv.in_channels * kernel * kernel
        upstream_trainable = any(trainable(earlier) for earlier in order[:index])
        back = (flops if trainable(name) else 0) + (flops if upstream_trainable else 0)
        rows.append((name, flops, back))
        forward += flops
        backward += back
    if encoder.variant == "flownetc":
        h3, w3 = sizes["conv3"]
        params = encoder.correlation.params
        out_h, out_w = params.output_size(h3, w3)
        corr = 2 * pairs * params.side ** 2 * getattr(encoder, "conv3")[0].out_channels * out_h * out_w
        corr_back = 2 * corr if any(trainable(name) for name in TRUNK) else 0
        rows.append(("correlation", corr, corr_back))
        forward += corr
        backward += corr_back
    directions = 2 if config["bidirectional"] else 1
    lstm = 2 * _lstm_macs(model.rnn.lstm.input_size, config["lstm_hidden"], config["lstm_layers"], directions,
                          pairs)
    head = 2 * model.rnn.out_features * config["num_outputs"]
    rows += [("lstm", lstm, 2 * lstm), ("head", head, 2 * head)]
    forward += lstm + head
    backward += 2 * lstm + 2 * head
    parameters = sum(p.numel() for p in model.parameters())
    trainable_count = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return {"parameters": parameters, "trainable_parameters": trainable_count, "forward_flops": forward,
            "backward_flops": backward, "layers": rows}
