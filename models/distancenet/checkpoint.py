"""Pretrained FlowNet encoder weights for DistanceNet (the paper starts from a FlowNetC trained on optical flow and
keeps conv1..conv3_1 frozen, Kreuzig et al., CVPR-W 2019, Sec. 3.1).

Two public PyTorch formats, both a dict with 'state_dict' (possibly saved from nn.DataParallel: 'module.' prefix):
- NVIDIA flownet2-pytorch, `FlowNet2-C_checkpoint.pth.tar` (converted from the Caffe FlowNet2 release):
  keys `conv1.0.weight`, `conv1.0.bias`, ..., `conv_redir.0.*`, `conv3_1.0.*`; its decoder's
  `upsampled_flow*` transposed convs have a bias. Its FlowNet2C.forward takes RGB in 0..255, subtracts the
  per-channel mean of the image pair (over both frames and all pixels) and divides by rgb_max = 255; the converted
  Caffe weights already account for Caffe's BGR order (flownet2-pytorch issue #24).
- Clement Pinard's FlowNetPytorch, `flownetc_EPE1.766.pth.tar`: the same encoder keys plus 'arch' ('flownetc')
  and 'div_flow' in the dict; `upsampled_flow*` have no bias. Its training code feeds RGB images in [0, 1] minus
  the mean [0.45, 0.432, 0.411] per RGB channel (BGR-ordered values applied to RGB images; the repository later
  switched to [0.411, 0.432, 0.45], FlowNetPytorch issue #80). Its `*_bn` models put BatchNorm at index 1
  (`conv1.1.running_mean`, convs without bias): they load only into a model built with norm="batch".
Decoder keys (`deconv*`, `predict_flow*`, `upsampled_flow*`) are ignored. FlowNetS checkpoints of either repository
(conv1 on 6 channels, no conv_redir) load into the `flownets` preset the same way.
"""

import torch

DECODER_PREFIXES = ("deconv", "predict_flow", "upsampled_flow")

NORMALIZATION = {
    "flownet2-pytorch": {
        "range": "0..255", "channel_order": "RGB", "mean": "per-image-pair per-channel mean", "scale": 1 / 255,
        "description": "RGB in 0..255 minus the per-channel mean of the image pair, divided by 255 "
                       "(BGR order of the Caffe weights already converted)",
    },
    "FlowNetPytorch": {
        "range": "0..1", "channel_order": "RGB", "mean": [0.45, 0.432, 0.411], "scale": 1.0,
        "description": "RGB in [0, 1] minus [0.45, 0.432, 0.411] per R, G, B channel (BGR-ordered mean values "
                       "applied to RGB images when these weights were trained; later code uses [0.411, 0.432, 0.45])",
    },
}


def _read(path, trusted):
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:  # pickled numpy scalars etc. are refused by weights_only loading
        if not trusted:
            raise ValueError(f"load_flownet_checkpoint: {path} cannot be read as plain tensors ({error}); if you "
                             "trust the file, pass trusted=True to unpickle it fully") from error
        return torch.load(path, map_location="cpu", weights_only=False)


def _detect_format(checkpoint, state):
    if "arch" in checkpoint or "div_flow" in checkpoint:
        return "FlowNetPytorch"
    if any(key.startswith("upsampled_flow") and key.endswith(".bias") for key in state):
        return "flownet2-pytorch"
    if any(key.startswith("upsampled_flow") for key in state):
        return "FlowNetPytorch"
    return "unknown"


def load_flownet_checkpoint(model, path, trusted: bool = False) -> dict:
    """Copy a FlowNetC (or FlowNetS) checkpoint's encoder weights into `model.encoder` (a DistanceNet, or the
    encoder itself). Every encoder tensor of the model must be in the checkpoint with its shape, and every
    non-decoder tensor of the checkpoint must belong to the model, else ValueError with the lists.

    Returns info: format ("flownet2-pytorch", "FlowNetPytorch" or "unknown"), loaded (keys), ignored (decoder
    keys), input_normalization (what the checkpoint's network was trained on; see NORMALIZATION), arch, epoch,
    best_EPE where present.
    """
    encoder = getattr(model, "encoder", model)
    checkpoint = _read(path, trusted)
    if not isinstance(checkpoint, dict):
        raise ValueError(f"load_flownet_checkpoint: {path} holds a {type(checkpoint).__name__}, expected a dict "
                         "with 'state_dict' (flownet2-pytorch / FlowNetPytorch format)")
    state = checkpoint.get("state_dict", checkpoint)
    if not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"load_flownet_checkpoint: {path} has no 'state_dict' of tensors; keys: {sorted(checkpoint)}")
    state = {key[len("module."):] if key.startswith("module.") else key: value for key, value in state.items()}
    fmt = _detect_format(checkpoint, state)

    ignored = sorted(key for key in state if key.startswith(DECODER_PREFIXES))
    weights = {key: value for key, value in state.items() if not key.startswith(DECODER_PREFIXES)}
    expected = encoder.state_dict()
    has_bn = any(key.endswith("running_mean") for key in weights)
    model_bn = any(key.endswith("running_mean") for key in expected)
    if has_bn and not model_bn:
        raise ValueError(f"load_flownet_checkpoint: {path} is a batch-norm FlowNet (keys like "
                         f"{next(k for k in weights if k.endswith('running_mean'))}); build the model with "
                         "norm='batch' to load it, or use a checkpoint without batch norm")
    if model_bn and not has_bn:
        raise ValueError(f"load_flownet_checkpoint: the model has batch norm layers (norm='batch') but {path} has "
                         "none; build the model with norm='none' for this checkpoint")
    # Batch-norm checkpoints saved before PyTorch 0.4.1 have no step counter; it is unused with a fixed momentum.
    missing = sorted(key for key in set(expected) - set(weights) if not key.endswith("num_batches_tracked"))
    unexpected = sorted(set(weights) - set(expected))
    if missing or unexpected:
        raise ValueError(f"load_flownet_checkpoint: {path} ({fmt} format) does not match the "
                         f"{encoder.variant} encoder: missing keys {missing}, unexpected keys {unexpected}")
    wrong = [f"{key}: checkpoint {tuple(weights[key].shape)}, model {tuple(expected[key].shape)}"
             for key in expected if key in weights and weights[key].shape != expected[key].shape]
    if wrong:
        hint = ""
        if "conv1.0.weight" in weights and weights["conv1.0.weight"].shape[1] != expected["conv1.0.weight"].shape[1]:
            hint = " (conv1 on 6 channels is FlowNetS, on 3 FlowNetC: use the matching preset)"
        raise ValueError(f"load_flownet_checkpoint: {path} has tensors of other shapes than the {encoder.variant} "
                         f"encoder{hint}: " + "; ".join(wrong))
    with torch.no_grad():
        for key, target in expected.items():
            if key in weights:
                target.copy_(weights[key])
    info = {"format": fmt, "path": str(path), "loaded": sorted(set(expected) & set(weights)), "ignored": ignored,
            "input_normalization": NORMALIZATION.get(fmt, {"description": "unknown: not a recognised format"})}
    for key in ("arch", "epoch", "best_EPE", "div_flow"):
        if key in checkpoint:
            value = checkpoint[key]
            info[key] = value.item() if isinstance(value, torch.Tensor) and value.numel() == 1 else value
    return info
