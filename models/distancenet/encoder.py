"""The FlowNet encoders DistanceNet uses as its CNN (Kreuzig et al., CVPR-W 2019, Sec. 3.1).

FlowNetC (Dosovitskiy et al., ICCV 2015, Sec. 3 / Fig. 2): conv1 7x7/2, conv2 5x5/2, conv3 5x5/2 run on each frame
with shared weights; conv_redir 1x1 on the first frame; the correlation (k=1, d=20, s1=1, s2=2, padding 20) of the
two conv3 maps followed by LeakyReLU(0.1); [conv_redir, correlation] -> conv3_1 3x3, conv4 3x3/2, conv4_1,
conv5 3x3/2, conv5_1, conv6 3x3/2, conv6_1, each conv followed by LeakyReLU(0.1). FlowNetS stacks the two frames
into 6 channels and has no correlation and no conv_redir.

Two things the paper does not spell out and we add:
- Shared trunk: conv1..conv3 see one frame at a time, so in a window of T frames each frame's trunk features are
  computed once and used by both pairs it belongs to (T images instead of 2(T-1)). `naive=True` recomputes them
  per pair, the plain transcription, for tests and as a benchmark baseline.
- Frozen prefix: the leading layers whose parameters are all frozen run under torch.no_grad(), so they keep no
  activations for backward. Gradients therefore never flow to the input frames through a frozen prefix.

Layers are nn.Sequential(conv, [norm], LeakyReLU) named as in NVIDIA's flownet2-pytorch and Clement Pinard's
FlowNetPytorch, so their checkpoints' `conv1.0.weight`, ... keys map directly (see checkpoint.py).
"""

import contextlib
import math

import torch
from torch import nn

import distancenet_ops

# (name, kernel size, stride); the order is the order of computation.
FLOWNETC_LAYERS = (("conv1", 7, 2), ("conv2", 5, 2), ("conv3", 5, 2), ("conv_redir", 1, 1), ("conv3_1", 3, 1),
                   ("conv4", 3, 2), ("conv4_1", 3, 1), ("conv5", 3, 2), ("conv5_1", 3, 1), ("conv6", 3, 2),
                   ("conv6_1", 3, 1))
FLOWNETS_LAYERS = tuple(layer for layer in FLOWNETC_LAYERS if layer[0] != "conv_redir")
TRUNK = ("conv1", "conv2", "conv3")  # per-frame layers of FlowNetC
LEAKY_SLOPE = 0.1  # FlowNet's LeakyReLU slope


def layer_names(variant: str):
    return tuple(name for name, _, _ in (FLOWNETC_LAYERS if variant == "flownetc" else FLOWNETS_LAYERS))


def layer_specs(trunk_strides=(2, 2, 2)) -> dict:
    """{name: (kernel, stride)} of the FlowNetC layers with conv1..conv3's strides replaced by `trunk_strides`.
    FlowNet's (2, 2, 2) puts the correlation at 1/8 of the image; on small images a stride of 1 somewhere in the
    trunk keeps the ground flow between frames at more than a pixel of the correlated maps."""
    specs = {name: (kernel, stride) for name, kernel, stride in FLOWNETC_LAYERS}
    for name, stride in zip(TRUNK, trunk_strides):
        specs[name] = (specs[name][0], int(stride))
    return specs


def conv_output_size(size: int, kernel: int, stride: int) -> int:
    """Output size of a conv with FlowNet's padding (k-1)/2."""
    return (size + 2 * ((kernel - 1) // 2) - kernel) // stride + 1


def _norm_layer(norm: str, channels: int):
    if norm == "batch":
        return nn.BatchNorm2d(channels)
    # Groups of up to 8: the largest power of two that divides the width, so any width works.
    return nn.GroupNorm(math.gcd(channels, 8), channels)


def conv_block(in_channels, out_channels, kernel, stride, norm="none"):
    """nn.Sequential(Conv2d, [norm], LeakyReLU(0.1)); with a norm the conv has no bias (as FlowNet's bn models)."""
    layers = [nn.Conv2d(in_channels, out_channels, kernel, stride, padding=(kernel - 1) // 2, bias=norm == "none")]
    if norm != "none":
        layers.append(_norm_layer(norm, out_channels))
    layers.append(nn.LeakyReLU(LEAKY_SLOPE, inplace=True))
    return nn.Sequential(*layers)


class FlowNetEncoder(nn.Module):
    """FlowNetC or FlowNetS encoder applied to the T-1 consecutive pairs of a window of T frames.

    forward(frames (N, T, 3, H, W)) -> (N, T-1, C6, H/64, W/64) (sizes rounded up at each stride-2 conv).
    """

    def __init__(self, variant="flownetc", widths=None, input_size=(256, 768), norm="none",
                 corr_max_displacement=20, corr_stride2=2, corr_backend="auto", channels_last=False,
                 trunk_strides=(2, 2, 2), corr_normalize=False):
        super().__init__()
        self.corr_normalize = corr_normalize
        self.variant = variant
        self.channels_last = channels_last
        self.layer_order = layer_names(variant)
        specs = layer_specs(trunk_strides)
        self.specs = specs
        in_channels = {"conv1": 3 if variant == "flownetc" else 6}
        previous = "conv1"
        for name in self.layer_order[1:]:
            in_channels[name] = widths[previous]
            previous = name
        if variant == "flownetc":
            self.correlation = distancenet_ops.Correlation(
                kernel_size=1, max_displacement=corr_max_displacement, stride1=1, stride2=corr_stride2,
                padding=corr_max_displacement, backend=corr_backend)
            in_channels["conv_redir"] = widths["conv3"]
            # conv3_1 sees [conv_redir, correlation]: 32 + 441 = 473 channels in FlowNetC.
            in_channels["conv3_1"] = widths["conv_redir"] + self.correlation.out_channels
        for name in self.layer_order:
            kernel, stride = specs[name]
            self.add_module(name, conv_block(in_channels[name], widths[name], kernel, stride, norm))
        self._init_weights()
        self.input_size = tuple(input_size)
        self.output_shape = self.layer_output_shape(self.layer_order[-1])

    def layer_output_shape(self, name: str):
        """(channels, height, width) of layer `name`'s output at the encoder's input size (conv_redir runs beside
        the correlation, at conv3's resolution)."""
        height, width = self.input_size
        for layer in self.layer_order[:self.layer_order.index(name) + 1]:
            if layer != "conv_redir":
                kernel, stride = self.specs[layer]
                height, width = conv_output_size(height, kernel, stride), conv_output_size(width, kernel, stride)
        return getattr(self, name)[0].out_channels, height, width

    def _init_weights(self):
        # FlowNet's PyTorch ports initialise convs with Kaiming-normal for a LeakyReLU of slope 0.1, zero bias.
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, a=LEAKY_SLOPE)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)

    # -- the frozen prefix ---------------------------------------------------------------------------------------
    def frozen_prefix(self) -> int:
        """How many leading layers (in order of computation) have all their parameters frozen, checked now."""
        count = 0
        for name in self.layer_order:
            if any(p.requires_grad for p in getattr(self, name).parameters()):
                break
            count += 1
        return count

    def _grad_context(self, prefix: int, after: str):
        """no_grad for a step whose inputs come only from layers up to and including `after`, if all are frozen."""
        return torch.no_grad() if self.layer_order.index(after) < prefix else contextlib.nullcontext()

    def train(self, mode: bool = True):
        # Normalisation layers inside frozen layers keep their running statistics: they are pretrained too.
        super().train(mode)
        for name in self.layer_order:
            layer = getattr(self, name)
            if not any(p.requires_grad for p in layer.parameters()):
                for module in layer.modules():
                    if isinstance(module, nn.modules.batchnorm._BatchNorm):
                        module.eval()
        return self

    # -- forward ---------------------------------------------------------------------------------------------------
    def _run(self, names, x, prefix):
        for name in names:
            with self._grad_context(prefix, name):
                x = getattr(self, name)(x)
        return x

    def cacheable_layer(self):
        """The last layer of the frozen prefix if its output is a function of one pair of frames, so that it can be
        computed once per pair and reused (FrozenFeatureCache); None when nothing pairwise is frozen (FlowNetC:
        conv1..conv3_1 frozen at least, as in the paper; FlowNetS: any frozen prefix)."""
        prefix = self.frozen_prefix()
        first_pairwise = self.layer_order.index("conv3_1") if self.variant == "flownetc" else 0
        return self.layer_order[prefix - 1] if prefix > first_pairwise else None

    def forward(self, frames: torch.Tensor, naive: bool = False) -> torch.Tensor:
        batch, steps = frames.shape[:2]
        return self.pair_features(frames, naive).unflatten(0, (batch, steps - 1))

    def pair_features(self, frames: torch.Tensor, naive: bool = False, last=None) -> torch.Tensor:
        """frames (N, T, 3, H, W) -> the output of layer `last` (default: the last layer) for the N(T-1) pairs,
        (N(T-1), C, h, w); pair t of window n at n(T-1) + t. FlowNetC's `last` is conv3_1 or a later layer."""
        last = self.layer_order[-1] if last is None else last
        batch, steps = frames.shape[:2]
        prefix = self.frozen_prefix()
        memory_format = torch.channels_last if self.channels_last else torch.contiguous_format
        if self.variant == "flownets":
            # FlowNetS: the pair stacked into 6 channels; nothing can be shared between pairs.
            stacked = torch.cat([frames[:, :-1], frames[:, 1:]], dim=2).flatten(0, 1)
            return self._run(self._layers_through(self.layer_order[0], last),
                             stacked.contiguous(memory_format=memory_format), prefix)
        if self.layer_order.index(last) < self.layer_order.index("conv3_1"):
            raise ValueError(f"FlowNetEncoder.pair_features: FlowNetC's pairs start at conv3_1, got last={last!r}")

        if naive:
            # Plain transcription: the trunk runs on both images of every pair (2(T-1) images per window).
            first = self._run(TRUNK, frames[:, :-1].flatten(0, 1).contiguous(memory_format=memory_format), prefix)
            second = self._run(TRUNK, frames[:, 1:].flatten(0, 1).contiguous(memory_format=memory_format), prefix)
        else:
            # Shared trunk: each of the T frames once, then pair t = (frame t, frame t+1).
            trunk = self._run(TRUNK, frames.flatten(0, 1).contiguous(memory_format=memory_format), prefix)
            if self.channels_last:
                # Gather the pairs' images in NHWC, which the conv_redir and the correlation kernels read as is; the
                # NCHW reshape would copy into contiguous NCHW and the kernels copy that back to NHWC.
                trunk = trunk.permute(0, 2, 3, 1).unflatten(0, (batch, steps))
                first = trunk[:, :-1].flatten(0, 1).permute(0, 3, 1, 2)
                second = trunk[:, 1:].flatten(0, 1).permute(0, 3, 1, 2)
            else:
                trunk = trunk.unflatten(0, (batch, steps))
                first, second = trunk[:, :-1].flatten(0, 1), trunk[:, 1:].flatten(0, 1)

        with self._grad_context(prefix, "conv_redir"):
            redirected = self.conv_redir(first)
        with self._grad_context(prefix, "conv3"):
            # Every correlation backend takes any strides (the CUDA kernels read NHWC, the others NCHW).
            if self.corr_normalize:
                # Cosine correlation: unit-length feature vectors, so the cost volume says how well pixels match,
                # not how much texture contrast they have (a cue to the scene rather than to the motion).
                channels = first.shape[1]
                first = nn.functional.normalize(first, dim=1) * channels ** 0.5
                second = nn.functional.normalize(second, dim=1) * channels ** 0.5
            cost_volume = self.correlation(first, second)
        if not (cost_volume.requires_grad or redirected.requires_grad):
            # Frozen (the paper): the LeakyReLU, the layout change and the concatenation as one pass over the cost
            # volume, written into conv3_1's input, instead of three.
            x = torch.empty((cost_volume.shape[0], redirected.shape[1] + cost_volume.shape[1],
                             *cost_volume.shape[2:]), dtype=cost_volume.dtype, device=cost_volume.device,
                            memory_format=memory_format)
            x[:, :redirected.shape[1]] = redirected
            torch.ops.aten.leaky_relu.out(cost_volume, LEAKY_SLOPE, out=x[:, redirected.shape[1]:])
        else:
            with self._grad_context(prefix, "conv3"):
                cost_volume = nn.functional.leaky_relu(cost_volume, LEAKY_SLOPE)
                cost_volume = cost_volume.contiguous(memory_format=memory_format)
            with self._grad_context(prefix, "conv_redir"):
                x = torch.cat([redirected, cost_volume], dim=1)
        return self._run(self._layers_through("conv3_1", last), x, prefix)

    def layers_after(self, features: torch.Tensor, last: str, batch: int) -> torch.Tensor:
        """Continue from pair_features(..., last=last) (N(T-1), C, h, w) through the remaining layers ->
        (N, T-1, C6, h6, w6), as forward() would."""
        memory_format = torch.channels_last if self.channels_last else torch.contiguous_format
        names = self.layer_order[self.layer_order.index(last) + 1:]
        out = self._run(names, features.contiguous(memory_format=memory_format), self.frozen_prefix())
        return out.unflatten(0, (batch, out.shape[0] // batch))

    def _layers_through(self, first: str, last: str):
        return self.layer_order[self.layer_order.index(first):self.layer_order.index(last) + 1]
