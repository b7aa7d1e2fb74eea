"""Loading FlowNet encoder weights from checkpoints in the layouts of NVIDIA flownet2-pytorch and Clement Pinard's
FlowNetPytorch, built here with random tensors at the tiny preset's widths."""

import warnings

import re

import pytest
import torch

from distancenet import build_model, load_flownet_checkpoint

warnings.filterwarnings("ignore", message="distancenet_ops: the 'cpu' backend", category=RuntimeWarning)


def _encoder_tensors(model, generator):
    return {key: torch.randn(value.shape, generator=generator) for key, value in model.encoder.state_dict().items()
            if value.is_floating_point()}


def _decoder_tensors(with_upsample_bias):
    decoder = {"deconv5.0.weight": torch.randn(8, 4, 4, 4), "predict_flow6.weight": torch.randn(2, 8, 3, 3),
               "upsampled_flow6_to_5.weight": torch.randn(2, 2, 4, 4)}
    if with_upsample_bias:  # flownet2-pytorch's transposed convs have a bias, FlowNetPytorch's do not
        decoder["upsampled_flow6_to_5.bias"] = torch.randn(2)
    return decoder


def _save(tmp_path, name, checkpoint):
    path = tmp_path / name
    torch.save(checkpoint, path)
    return path


@pytest.mark.parametrize("layout", ["flownet2-pytorch", "FlowNetPytorch", "dataparallel"])
def test_every_encoder_tensor_lands_in_its_layer(tmp_path, layout):
    model = build_model("tiny", norm="none")
    encoder = _encoder_tensors(model, torch.Generator().manual_seed(1))
    state = {**encoder, **_decoder_tensors(with_upsample_bias=layout != "FlowNetPytorch")}
    checkpoint = {"state_dict": state, "epoch": 7, "best_EPE": torch.tensor(1.766)}
    if layout == "FlowNetPytorch":
        checkpoint.update(arch="flownetc", div_flow=20)
    if layout == "dataparallel":
        checkpoint["state_dict"] = {"module." + key: value for key, value in state.items()}
    info = load_flownet_checkpoint(model, _save(tmp_path, "c.pth.tar", checkpoint))

    expected_format = "FlowNetPytorch" if layout == "FlowNetPytorch" else "flownet2-pytorch"
    assert info["format"] == expected_format
    assert info["loaded"] == sorted(encoder) and all(key.startswith(("deconv", "predict", "upsampled"))
                                                    for key in info["ignored"])
    assert info["epoch"] == 7 and info["best_EPE"] == pytest.approx(1.766)
    for key, tensor in encoder.items():
        layer, index, kind = key.split(".")
        assert torch.equal(getattr(getattr(model.encoder, layer)[int(index)], kind), tensor), key
    normalization = info["input_normalization"]
    if expected_format == "FlowNetPytorch":
        assert normalization["mean"] == [0.45, 0.432, 0.411] and normalization["range"] == "0..1"
    else:
        assert normalization["range"] == "0..255" and "per-channel mean" in normalization["description"]


def test_loaded_weights_are_used_and_stay_frozen(tmp_path):
    model = build_model("tiny", norm="none", frozen=["conv1", "conv2", "conv3", "conv_redir", "conv3_1"])
    encoder = _encoder_tensors(model, torch.Generator().manual_seed(2))
    load_flownet_checkpoint(model, _save(tmp_path, "c.pth", {"state_dict": encoder}))
    assert not model.encoder.conv1[0].weight.requires_grad
    assert torch.equal(model.encoder.conv3_1[0].weight, encoder["conv3_1.0.weight"])


def test_missing_and_unexpected_keys_are_listed(tmp_path):
    model = build_model("tiny", norm="none")
    encoder = _encoder_tensors(model, torch.Generator().manual_seed(3))
    del encoder["conv6_1.0.bias"]
    encoder["conv7.0.weight"] = torch.randn(2, 2, 3, 3)
    with pytest.raises(ValueError, match=r"missing keys \['conv6_1.0.bias'\], unexpected keys \['conv7.0.weight'\]"):
        load_flownet_checkpoint(model, _save(tmp_path, "c.pth", {"state_dict": encoder}))


def test_checkpoint_of_another_architecture_is_refused(tmp_path):
    flownetc = build_model("tiny", norm="none")
    flownets = build_model("tiny", norm="none", encoder="flownets")
    s_weights = _encoder_tensors(flownets, torch.Generator().manual_seed(4))
    path = _save(tmp_path, "s.pth", {"state_dict": s_weights})
    with pytest.raises(ValueError, match="missing keys \\['conv_redir.0.bias', 'conv_redir.0.weight'\\]"):
        load_flownet_checkpoint(flownetc, path)
    assert load_flownet_checkpoint(flownets, path)["loaded"] == sorted(s_weights)
    # same keys, other widths: the shapes are listed
    wider = 2 * flownetc.config["widths"]["conv6_1"]
    wide = _encoder_tensors(build_model("tiny", norm="none", widths={"conv6_1": wider}), torch.Generator())
    listed = (f"conv6_1.0.weight: checkpoint {tuple(wide['conv6_1.0.weight'].shape)}, "
              f"model {tuple(flownetc.encoder.conv6_1[0].weight.shape)}")
    with pytest.raises(ValueError, match=re.escape(listed)):
        load_flownet_checkpoint(flownetc, _save(tmp_path, "w.pth", {"state_dict": wide}))
    with pytest.raises(ValueError, match="FlowNetS"):
        stacked = dict(_encoder_tensors(flownetc, torch.Generator()), **{"conv1.0.weight": torch.randn(16, 6, 7, 7)})
        load_flownet_checkpoint(flownetc, _save(tmp_path, "x.pth", {"state_dict": stacked}))


def test_batch_norm_checkpoints_need_a_batch_norm_model(tmp_path):
    bn_model = build_model("tiny", norm="batch")
    bn_state = {key: value.clone() + 1 for key, value in bn_model.encoder.state_dict().items()}
    path = _save(tmp_path, "bn.pth", {"state_dict": bn_state, "arch": "flownetc_bn"})
    with pytest.raises(ValueError, match="batch-norm FlowNet .*norm='batch'"):
        load_flownet_checkpoint(build_model("tiny", norm="none"), path)
    info = load_flownet_checkpoint(bn_model, path)
    assert torch.equal(bn_model.encoder.conv2[1].running_var, bn_state["conv2.1.running_var"])
    assert info["arch"] == "flownetc_bn"
    # checkpoints from before PyTorch 0.4.1 lack the batch-norm step counters
    old = {key: value for key, value in bn_state.items() if not key.endswith("num_batches_tracked")}
    assert load_flownet_checkpoint(bn_model, _save(tmp_path, "old.pth", {"state_dict": old}))["loaded"] == sorted(old)


def test_not_a_checkpoint(tmp_path):
    model = build_model("tiny", norm="none")
    with pytest.raises(ValueError, match="expected a dict"):
        load_flownet_checkpoint(model, _save(tmp_path, "t.pth", torch.zeros(3)))
    with pytest.raises(FileNotFoundError):
        load_flownet_checkpoint(model, tmp_path / "absent.pth")
