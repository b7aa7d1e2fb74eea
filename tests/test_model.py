"""DistanceNet model: presets, shapes, shared trunk vs naive, frozen prefix, bad inputs, the paper preset's size."""

import warnings

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

import distancenet
from distancenet import build_model, count_flops
from distancenet.presets import PRESETS

warnings.filterwarnings("ignore", message="distancenet_ops: the 'cpu' backend", category=RuntimeWarning)

PAPER_FROZEN = ["conv1", "conv2", "conv3", "conv_redir", "conv3_1"]


def _frames(model, batch=2, generator_seed=0):
    generator = torch.Generator().manual_seed(generator_seed)
    return torch.randn(batch, model.num_frames, 3, *model.input_size, generator=generator)


@pytest.fixture(scope="module")
def paper_meta():
    with torch.device("meta"):
        return build_model("paper")


def test_presets_are_listed_and_unknown_ones_rejected():
    assert set(PRESETS) == {"paper", "reg", "bce", "lstm", "flownets", "tiny"}
    assert distancenet.PRESETS is PRESETS
    with pytest.raises(ValueError, match="presets are .*paper.*tiny"):
        build_model("huge")
    with pytest.raises(ValueError, match="unknown config keys \\['lstm_size'\\]"):
        build_model("tiny", lstm_size=3)
    with pytest.raises(ValueError, match="frozen names unknown layers \\['conv9'\\]"):
        build_model("tiny", frozen=["conv9"])
    with pytest.raises(ValueError, match="pool must be one of"):
        build_model("tiny", pool="max")


def test_tiny_forward_shapes_and_rebuild():
    model = build_model("tiny")
    logits = model(_frames(model))
    assert logits.shape == (2, 155)
    assert model.preset == "tiny" and model.num_frames == 10 and len(model.input_mean) == 3
    rebuilt = build_model(**model.config)
    assert rebuilt.config == model.config
    assert {k: v.shape for k, v in rebuilt.state_dict().items()} == {k: v.shape for k, v in model.state_dict().items()}
    rebuilt.load_state_dict(model.state_dict())


def test_overrides_merge_widths():
    model = build_model("tiny", widths={"conv6_1": 40}, lstm_hidden=8)
    assert model.encoder.output_shape[0] == 40 and model.config["widths"]["conv1"] == PRESETS["tiny"]["widths"]["conv1"]
    assert model.rnn.lstm.input_size == 40 and model.rnn.lstm.hidden_size == 8


@pytest.mark.parametrize("overrides", [
    dict(), dict(encoder="flownets"), dict(bidirectional=False), dict(readout="final_states"),
    dict(pool="flatten", norm="batch"), dict(norm="none", frozen=PAPER_FROZEN),
])
def test_shared_trunk_equals_naive_per_pair_computation(overrides):
    model = build_model("tiny", **overrides).eval()
    frames = _frames(model)
    with torch.no_grad():
        torch.testing.assert_close(model(frames), model(frames, naive=True), rtol=1e-5, atol=1e-6)


def test_shared_trunk_runs_the_trunk_once_per_frame():
    model = build_model("tiny").eval()
    seen = []
    model.encoder.conv1.register_forward_hook(lambda module, args, out: seen.append(args[0].shape[0]))
    with torch.no_grad():
        model(_frames(model, batch=3))
        model(_frames(model, batch=3), naive=True)
    assert seen == [3 * 10, 3 * 9, 3 * 9]


def test_reg_and_variants_outputs():
    reg = build_model("tiny", loss="mse", num_outputs=1)
    out = reg(_frames(reg))
    assert out.shape == (2, 1)
    assert reg.decode(out).shape == (2,)
    assert reg.loss(out, torch.tensor([1.0, 2.0])).ndim == 0
    for loss in ("focal", "bce"):
        model = build_model("tiny", loss=loss)
        logits = model(_frames(model))
        assert model.loss(logits, torch.tensor([0.5, 12.0])).item() > 0
        decoded = model.decode(logits, threshold=0.4, mode="count")
        assert decoded.shape == (2,) and (decoded >= 0).all() and (decoded <= 15.5).all()
    with pytest.raises(ValueError, match="num_outputs=1"):
        build_model("tiny", loss="mse")


def test_bad_inputs_name_what_was_expected():
    model = build_model("tiny")
    frames = _frames(model)
    with pytest.raises(ValueError, match="expected 10 frames"):
        model(frames[:, :9])
    with pytest.raises(ValueError, match="H x W = 64 x 192"):
        model(torch.randn(1, 10, 3, 64, 190))
    with pytest.raises(ValueError, match="3 \\(RGB\\) channels"):
        model(torch.randn(1, 10, 1, 64, 192))
    with pytest.raises(ValueError, match="5-D"):
        model(frames[0])
    with pytest.raises(TypeError, match="normalize"):
        model(torch.zeros(1, 10, 3, 64, 192, dtype=torch.uint8))


def test_normalize():
    model = build_model("tiny")
    frames = torch.randint(0, 256, (1, 10, 3, 64, 192), dtype=torch.uint8)
    normalized = model.normalize(frames)
    mean = torch.tensor(model.input_mean).view(3, 1, 1)
    torch.testing.assert_close(normalized, frames.float() / 255 - mean)
    assert normalized.dtype == torch.float32
    with pytest.raises(TypeError, match="uint8"):
        model.normalize(frames.float())


def test_frozen_parameters_get_no_gradient_and_do_not_change_under_adam_with_weight_decay():
    model = build_model("tiny", norm="none", frozen=PAPER_FROZEN)
    frozen = set(model.frozen_parameter_names())
    assert frozen == {f"encoder.{layer}.0.{p}" for layer in PAPER_FROZEN for p in ("weight", "bias")}
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    # The usual mistake: every parameter handed to the optimizer. Weight decay must still not touch frozen ones.
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2, weight_decay=0.1)
    model.loss(model(_frames(model)), torch.tensor([2.0, 7.0])).backward()
    for name, p in model.named_parameters():
        assert (p.grad is None) == (name in frozen), name
    optimizer.step()
    for name, p in model.named_parameters():
        assert torch.equal(p, before[name]) == (name in frozen), name


def test_frozen_prefix_builds_no_autograd_graph():
    model = build_model("tiny", norm="none", frozen=PAPER_FROZEN)
    outputs = {}
    for name in ("conv1", "conv3_1", "conv4"):
        getattr(model.encoder, name).register_forward_hook(
            lambda module, args, out, name=name: outputs.__setitem__(name, out.requires_grad))
    frames = _frames(model).requires_grad_(True)  # would drag a graph through the prefix without no_grad
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.shape) or t, lambda t: t):
        model(frames)
    assert outputs == {"conv1": False, "conv3_1": False, "conv4": True}
    conv1_out = (20, model.config["widths"]["conv1"], 32, 96)
    assert conv1_out not in saved and frames.shape not in saved


def test_nothing_frozen_gradients_reach_conv1():
    model = build_model("tiny", frozen=[])
    model.loss(model(_frames(model)), torch.tensor([2.0, 7.0])).backward()
    assert model.encoder.conv1[0].weight.grad.abs().sum() > 0
    assert model.frozen_parameter_names() == []


def test_frozen_batch_norm_keeps_its_statistics():
    model = build_model("tiny", norm="batch", frozen=["conv1"]).train()
    conv1_stats = model.encoder.conv1[1].running_mean.clone()
    conv2_stats = model.encoder.conv2[1].running_mean.clone()
    model(_frames(model))
    assert torch.equal(model.encoder.conv1[1].running_mean, conv1_stats)
    assert not torch.equal(model.encoder.conv2[1].running_mean, conv2_stats)


def test_channels_last_gives_the_same_result():
    model = build_model("tiny").eval()
    nhwc = build_model(**{**model.config, "channels_last": True}).eval()
    nhwc.load_state_dict(model.state_dict())
    frames = _frames(model)
    with torch.no_grad():
        torch.testing.assert_close(nhwc(frames), model(frames), rtol=1e-4, atol=1e-5)


def test_lstm_runs_in_float32_under_cpu_autocast():
    """CPU autocast would hand the LSTM to oneDNN in bfloat16, which torch 2.13 lacks on some x86 CPUs: under it,
    the recurrent part gives exactly its float32 result, from float32 or bfloat16 features, with gradients."""
    from distancenet.recurrent import TraveledDistanceRNN
    rnn = TraveledDistanceRNN(24, hidden=16, dropout=0.0).eval()
    features = torch.randn(3, 9, 24, generator=torch.Generator().manual_seed(0))
    expected = rnn(features)
    for dtype in (torch.float32, torch.bfloat16):
        leaf = features.to(dtype, copy=True).requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            summary = rnn(leaf)
        assert summary.dtype == torch.float32
        torch.testing.assert_close(summary, rnn(leaf.detach().float()), rtol=0, atol=0)
        summary.sum().backward()
        assert leaf.grad is not None and leaf.grad.dtype == dtype
    torch.testing.assert_close(rnn(features), expected, rtol=0, atol=0)


@pytest.mark.parametrize("channels_last", [False, True])
def test_frozen_prefix_gives_the_result_of_the_trainable_one(channels_last):
    """A frozen conv1..conv3_1 takes the one-pass LeakyReLU + concatenation into conv3_1's input; the same weights
    trainable take the autograd path: both give the same logits."""
    trainable = build_model("tiny", frozen=[], channels_last=channels_last, norm="group").eval()
    frozen = build_model(**{**trainable.config, "frozen": PAPER_FROZEN}).eval()
    frozen.load_state_dict(trainable.state_dict())
    frames = _frames(trainable)
    expected = trainable(frames)
    assert expected.requires_grad
    torch.testing.assert_close(frozen(frames), expected, rtol=1e-5, atol=1e-6)


def test_paper_preset_architecture(paper_meta):
    model = paper_meta
    assert model.input_size == (256, 768) and model.num_frames == 10
    assert model.encoder.output_shape == (1024, 4, 12)
    assert model.encoder.conv3_1[0].in_channels == 32 + 441
    assert model.encoder.correlation.out_channels == 441
    lstm = model.rnn.lstm
    assert (lstm.input_size, lstm.hidden_size, lstm.num_layers, lstm.bidirectional) == (49152, 800, 2, True)
    first_layer = sum(p.numel() for n, p in lstm.named_parameters() if n.endswith(("_l0", "_l0_reverse")))
    assert 310e6 < first_layer < 325e6
    assert model.head.linear.out_features == 155
    frozen_layers = {name.split(".")[1] for name in model.frozen_parameter_names()}
    assert frozen_layers == set(PAPER_FROZEN)
    assert model.config["loss"] == "focal" and model.config["focal_gamma"] == 2.0


def test_count_flops_matches_torch_flop_counter_for_convs_and_head():
    model = build_model("tiny").eval()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(_frames(model, batch=1))
    counts = counter.get_flop_counts()
    ours = {name: flops for name, flops, _ in count_flops(model)["layers"]}
    for layer in model.encoder.layer_order:
        assert ours[layer] == counts[f"DistanceNet.encoder.{layer}"][torch.ops.aten.convolution], layer
    assert ours["head"] == sum(counts["DistanceNet.head"].values())
    # LSTM: two FLOPs per weight (biases are elementwise) per step and direction.
    weights = sum(p.numel() for n, p in model.rnn.lstm.named_parameters() if n.startswith("weight"))
    assert ours["lstm"] == 2 * weights * (model.num_frames - 1)


def test_count_flops_of_the_paper_preset(paper_meta):
    cost = count_flops(paper_meta)
    naive = count_flops(paper_meta, naive=True)
    assert cost["parameters"] == sum(p.numel() for p in paper_meta.parameters())
    assert 340e6 < cost["parameters"] < 380e6
    trunk = {name: flops for name, flops, _ in cost["layers"] if name in ("conv1", "conv2", "conv3")}
    naive_trunk = {name: flops for name, flops, _ in naive["layers"] if name in ("conv1", "conv2", "conv3")}
    assert all(naive_trunk[name] * 10 == trunk[name] * 18 for name in trunk)
    backward = {name: back for name, _, back in cost["layers"]}
    assert all(backward[name] == 0 for name in PAPER_FROZEN + ["correlation"])
    assert backward["conv4"] > 0


def _cost_volume(model, frames, feature_scale=None):
    """The cost volume conv3_1 receives (after conv_redir's channels), with conv3's output optionally scaled."""
    encoder, captured = model.encoder, []
    redirect = encoder.conv_redir[0].out_channels
    hooks = [encoder.conv3_1.register_forward_pre_hook(lambda m, args: captured.append(args[0][:, redirect:]))]
    if feature_scale is not None:
        hooks.append(encoder.conv3.register_forward_hook(lambda m, args, out: out * feature_scale(out)))
    try:
        with torch.no_grad():
            model(frames)
    finally:
        for hook in hooks:
            hook.remove()
    return captured[0]


@pytest.mark.parametrize("normalize", [True, False])
def test_corr_normalize_makes_the_cost_volume_blind_to_feature_contrast(normalize):
    torch.manual_seed(0)
    model = build_model("tiny", norm="none", corr_normalize=normalize).eval()
    frames = torch.randn(1, model.num_frames, 3, *model.input_size)
    generator = torch.Generator().manual_seed(1)

    def contrast(out):  # a positive factor per pixel: more or less texture contrast, same pattern
        return torch.rand(out.shape[0], 1, *out.shape[2:], generator=generator) * 3 + 0.5
    plain, scaled = _cost_volume(model, frames), _cost_volume(model, frames, contrast)
    assert torch.allclose(plain, scaled, atol=1e-5) == normalize


def test_corr_normalize_must_be_a_bool():
    with pytest.raises(ValueError, match="corr_normalize must be true or false"):
        build_model("tiny", corr_normalize="yes")
