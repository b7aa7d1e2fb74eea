"""Model config keys of presets.py that the paper does not vary: trunk_strides and decode."""

import json
from pathlib import Path

import pytest
import torch

import distancenet
from distancenet import ordinal
from distancenet.model import count_flops
from distancenet.presets import resolve_config

DEMO_CONFIG = Path(__file__).resolve().parents[1] / "models" / "distancenet" / "configs" / "demo.json"
SMALL = {"input_size": [64, 64], "widths": {name: 8 for name in distancenet.PRESETS["tiny"]["widths"]},
         "lstm_hidden": 8}


def test_the_paper_presets_keep_flownets_strides_and_decoding():
    for name in ("paper", "reg", "bce", "lstm", "flownets"):
        config = resolve_config(name)
        assert config["trunk_strides"] == [2, 2, 2], name
        assert config["decode"] == "leading", name


@pytest.mark.parametrize("strides", [[2, 2], [2, 2, 3], [2, 2, 0], "221", [2, 2, True], [2.0, 2, 2]])
def test_bad_trunk_strides_name_the_key(strides):
    with pytest.raises(ValueError, match="trunk_strides"):
        resolve_config("tiny", trunk_strides=strides)


def test_bad_decode_names_the_key():
    with pytest.raises(ValueError, match="decode"):
        resolve_config("tiny", decode="mean")


def test_a_stride_1_conv3_doubles_the_correlated_maps():
    default = distancenet.build_model("tiny", **SMALL)
    finer = distancenet.build_model("tiny", **SMALL, trunk_strides=[2, 2, 1])
    # 64 -> conv1 32 -> conv2 16 -> conv3 8 (FlowNet) or 16; conv4..conv6 halve each: 1 or 2 at the end.
    assert default.encoder.output_shape == (8, 1, 1)
    assert finer.encoder.output_shape == (8, 2, 2)
    frames = torch.randn(2, 10, 3, 64, 64)
    assert finer(frames).shape == (2, 155)
    with torch.no_grad():
        trunk = finer.encoder.conv3(finer.encoder.conv2(finer.encoder.conv1(frames[:, 0])))
    assert trunk.shape[-2:] == (16, 16)
    # count_flops follows the strides the encoder was built with: conv3 on 4x the pixels.
    conv3 = {name: flops for name, flops, _ in count_flops(finer)["layers"]}["conv3"]
    assert conv3 == 4 * {name: flops for name, flops, _ in count_flops(default)["layers"]}["conv3"]


def test_decode_follows_the_config_unless_a_mode_is_given():
    torch.manual_seed(0)
    model = distancenet.build_model("tiny", **SMALL, decode="expected")
    logits = torch.randn(5, 155)
    probs = torch.sigmoid(logits)
    torch.testing.assert_close(model.decode(logits), ordinal.decode(probs, mode="expected"))
    torch.testing.assert_close(model.decode(logits, mode="leading"), ordinal.decode(probs, mode="leading"))
    assert not torch.equal(model.decode(logits), model.decode(logits, mode="leading"))


def test_the_demo_model_is_the_tiny_structure():
    demo = json.loads(DEMO_CONFIG.read_text())
    config = resolve_config(demo["train"].get("train_preset", "tiny"), **demo["train"].get("model", {}))
    tiny = resolve_config("tiny")
    for key in ("encoder", "pool", "bidirectional", "lstm_layers", "num_outputs", "loss"):
        assert config[key] == tiny[key], key
