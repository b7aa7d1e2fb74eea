"""benchmarks/bench_correlation.py: the kernel variants named on its command line reach the extension's knobs, and
a CPU run writes its rows with the speedups over the baselines filled in."""

import csv
import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_correlation  # noqa: E402

CUDA_KNOBS = bench_correlation.CUDA_KNOBS


@pytest.mark.parametrize("backend,expected", [
    ("cuda", {}),
    ("cuda[nchw]", {"DISTANCENET_OPS_CUDA_LAYOUT": "nchw"}),
    ("cuda[fwd2x3+bwd64]", {"DISTANCENET_OPS_CUDA_FORWARD_TILE": "2x3", "DISTANCENET_OPS_CUDA_BACKWARD_CB": "64"}),
    ("cuda[fwd1x3]", {"DISTANCENET_OPS_CUDA_FORWARD_TILE": "1x3"}),
    ("cuda[bwd128+bwdg1]", {"DISTANCENET_OPS_CUDA_BACKWARD_CB": "128", "DISTANCENET_OPS_CUDA_BACKWARD_GROUPS": "1"}),
    ("cuda[bwd256]", {"DISTANCENET_OPS_CUDA_BACKWARD_CB": "256"}),
    ("cuda[bwdswap+bwd128]", {"DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS": "swapped",
                              "DISTANCENET_OPS_CUDA_BACKWARD_CB": "128"}),
    ("cuda[bwdband]", {"DISTANCENET_OPS_CUDA_BACKWARD_OPERANDS": "band"}),
    ("cuda[bwdtma]", {"DISTANCENET_OPS_CUDA_BACKWARD_COPY": "tma"}),
    ("cuda[bwdcpasync+bwdn2]", {"DISTANCENET_OPS_CUDA_BACKWARD_COPY": "cp.async",
                                "DISTANCENET_OPS_CUDA_BACKWARD_NTILES": "2"}),
    ("cuda[fwd2x2]", {"DISTANCENET_OPS_CUDA_FORWARD_TILE": "2x2"}),
    ("cuda[fwd2x3r168]", {"DISTANCENET_OPS_CUDA_FORWARD_TILE": "2x3r168"}),
    ("cuda[fwd1x3s3]", {"DISTANCENET_OPS_CUDA_FORWARD_TILE": "1x3s3"}),
    ("cuda[fwd2x3r168w]", {"DISTANCENET_OPS_CUDA_FORWARD_TILE": "2x3r168w"}),
    ("cuda[f32cvt]", {"DISTANCENET_OPS_CUDA_F32_SPLIT": "cvt"}),
    ("cuda[aten]", {"DISTANCENET_OPS_CUDA_TRANSPOSE": "aten"}),
    ("cuda[tiled]", {"DISTANCENET_OPS_CUDA_TRANSPOSE": "tiled"}),
    ("cuda[direct]", {"DISTANCENET_OPS_CUDA_PATCH": "direct"}),
    ("cuda[pool+nchw]", {"DISTANCENET_OPS_CUDA_PATCH": "pool", "DISTANCENET_OPS_CUDA_LAYOUT": "nchw"}),
    ("cuda[f32mask+fwd1x3r168]", {"DISTANCENET_OPS_CUDA_F32_SPLIT": "mask",
                                  "DISTANCENET_OPS_CUDA_FORWARD_TILE": "1x3r168"}),
])
def test_cuda_variants_set_exactly_their_knobs(monkeypatch, backend, expected):
    for name in CUDA_KNOBS:
        monkeypatch.setenv(name, "left over from the previous variant")
    bench_correlation.use_variant(backend)
    assert {name: os.environ[name] for name in CUDA_KNOBS if name in os.environ} == expected


def test_unknown_cuda_variant_is_refused():
    with pytest.raises(SystemExit, match="unknown cuda variant 'fwd3x3'"):
        bench_correlation.use_variant("cuda[fwd3x3]")


def test_floor_unit_follows_the_variant():
    import torch
    assert bench_correlation.gpu_unit("cuda", torch.float32, "forward") == "tensor"
    assert bench_correlation.gpu_unit("cuda[nchw+bwd64]", torch.float32, "forward") == "ffma"
    assert bench_correlation.gpu_unit("cuda[direct]", torch.float32, "forward") == "ffma"
    assert bench_correlation.gpu_unit("cuda[pool]", torch.float32, "forward") == "tensor"


def test_cpu_run_writes_rows_with_speedups(tmp_path, capsys):
    results = tmp_path / "correlation.csv"
    bench_correlation.main(["--device", "cpu", "--quick", "--batches", "1", "--backends", "cpu,torch",
                            "--csv", str(results)])
    with results.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert {row["backend"] for row in rows} == {"torch", "cpu"}
    assert all(row["speedup_vs_torch"] for row in rows)
    assert "MISMATCH" not in capsys.readouterr().out


def test_rows_name_the_commit_given(monkeypatch):
    """The device machine's copy keeps a stale .git: DISTANCENET_GIT_SHA names the commit instead."""
    monkeypatch.setenv("DISTANCENET_GIT_SHA", "0123abc")
    assert bench_correlation.git_sha() == "0123abc"
    monkeypatch.delenv("DISTANCENET_GIT_SHA")
    assert bench_correlation.git_sha() != "0123abc"


def test_triton_variants_set_layout_and_float32_mode(monkeypatch):
    triton_correlation = pytest.importorskip("distancenet_ops.triton.correlation")
    monkeypatch.setattr(triton_correlation, "LAYOUT", "left over")
    monkeypatch.setattr(triton_correlation, "F32_MODE", "left over")
    bench_correlation.use_variant("triton[given+presplit]")
    assert (triton_correlation.LAYOUT, triton_correlation.F32_MODE) == ("given", "presplit")
    bench_correlation.use_variant("triton")
    assert (triton_correlation.LAYOUT, triton_correlation.F32_MODE) == ("nhwc-all", "tf32x3")
    bench_correlation.use_variant("triton[aten]")
    assert triton_correlation.TRANSPOSE == "aten"
    bench_correlation.use_variant("triton")
    assert triton_correlation.TRANSPOSE == "tiled"
    monkeypatch.setattr(triton_correlation, "EAGER", triton_correlation.EAGER)
    bench_correlation.use_variant("triton[op]")
    assert triton_correlation.EAGER == "op"
    bench_correlation.use_variant("triton")
    assert triton_correlation.EAGER == "direct"
    with pytest.raises(SystemExit, match="unknown triton variant 'nchw'"):
        bench_correlation.use_variant("triton[nchw]")


def test_a_new_triton_variant_tunes_again(monkeypatch):
    """The tuners' key holds no layout: a variant must not run the block shapes picked under the one before it,
    while the same variant at the next shape keeps its picks (the tuners key on C, D and the geometry only)."""
    triton_correlation = pytest.importorskip("distancenet_ops.triton.correlation")
    tuner = triton_correlation._correlation_forward_flat_kernel
    monkeypatch.setattr(tuner, "cache", {})
    bench_correlation.use_variant("triton")
    tuner.cache[("picked",)] = "a config"
    bench_correlation.use_variant("triton")
    assert tuner.cache == {("picked",): "a config"}
    bench_correlation.use_variant("triton[nhwc]")
    assert tuner.cache == {}
    tuner.cache[("picked",)] = "a config"
    bench_correlation.use_variant("cuda")
    bench_correlation.use_variant("triton[nhwc]")
    assert tuner.cache == {("picked",): "a config"}
    bench_correlation.use_variant("triton")


def test_batches_take_sizes_and_whole_shapes_in_order():
    args = bench_correlation.parse_args(["--batches", "36,8x256x48x64,9"])
    assert bench_correlation.shapes_for(args) == [(36, 256, 32, 96), (8, 256, 48, 64), (9, 256, 32, 96)]
    for bad in ("36,", "2x3", "0", "8x256x48"):
        with pytest.raises(SystemExit, match="--batches must be"):
            bench_correlation.shapes_for(bench_correlation.parse_args(["--batches", bad]))


def test_rows_are_written_per_backend(tmp_path, monkeypatch):
    """A run cut short by its time limit keeps the rows of the backends it finished."""
    results = tmp_path / "correlation.csv"
    finished = []

    def stop_at_second_backend(backend):
        finished.append(backend)
        if len(finished) == 2:
            raise KeyboardInterrupt  # what the device script's timeout amounts to, as far as the rows go

    monkeypatch.setattr(bench_correlation, "use_variant", stop_at_second_backend)
    with pytest.raises(KeyboardInterrupt):
        bench_correlation.main(["--device", "cpu", "--quick", "--batches", "1", "--backends", "cpu,torch",
                                "--csv", str(results)])
    with results.open(newline="") as handle:
        assert {row["backend"] for row in csv.DictReader(handle)} == {"torch"}


def test_passes_limit_what_is_timed(tmp_path, monkeypatch):
    """--passes forward times and checks the forward alone: no backward runs, not even in the check."""
    results = tmp_path / "correlation.csv"
    backward_calls = []
    monkeypatch.setattr(bench_correlation.torch.autograd, "grad",
                        lambda *args, **kwargs: backward_calls.append(args) or pytest.fail("a backward ran"))
    bench_correlation.main(["--device", "cpu", "--quick", "--batches", "1", "--backends", "cpu,torch",
                            "--passes", "forward", "--csv", str(results)])
    with results.open(newline="") as handle:
        assert {(row["backend"], row["pass"]) for row in csv.DictReader(handle)} == {("torch", "forward"),
                                                                                     ("cpu", "forward")}
    assert not backward_calls


@pytest.mark.parametrize("bad", ["", "forwards", "forward,", "backward"])
def test_passes_refuse_what_cannot_be_timed(bad):
    with pytest.raises(SystemExit):
        bench_correlation.parse_args(["--device", "cpu", "--passes", bad])


def test_graph_timing_needs_cuda():
    with pytest.raises(SystemExit):
        bench_correlation.parse_args(["--device", "cpu", "--graph"])


@pytest.mark.skipif(not bench_correlation.torch.cuda.is_available(), reason="CUDA graphs need a GPU")
def test_graph_rows_beside_the_eager_ones(tmp_path, capsys):
    """--graph adds a PASS@graph row for every eager one, with the same work and its own baseline: the CUDA graph
    of the torch backend gives the speedups of the others' graph rows."""
    results = tmp_path / "correlation.csv"
    bench_correlation.main(["--device", "cuda", "--batches", "2x16x8x12", "--dtypes", "float32", "--repeats", "5",
                            "--backends", "torch,cuda", "--graph", "--csv", str(results)])
    with results.open(newline="") as handle:
        rows = {(row["backend"], row["pass"]): row for row in csv.DictReader(handle)}
    for backend in ("torch", "cuda"):
        for pass_name in bench_correlation.PASSES:
            eager, graphed = rows[(backend, pass_name)], rows[(backend, f"{pass_name}@graph")]
            assert float(graphed["median_ms"]) > 0 and graphed["floor_ms"] == eager["floor_ms"]
            assert graphed["speedup_vs_torch"]
    assert "no CUDA graph" not in capsys.readouterr().out


@pytest.mark.skipif(not bench_correlation.torch.cuda.is_available(), reason="CUDA graphs need a GPU")
def test_a_failed_graph_capture_leaves_the_callers_stream_current():
    """A pass that cannot be captured raises, and the caller's stream is current again: torch.cuda.graph leaves its
    own stream current when the capture fails, and the peer, timed next on the legacy default stream, would then
    read inputs that stream never waited for."""
    torch = bench_correlation.torch
    pairs = [tuple(torch.randn(1, 2, 4, 4, device="cuda", requires_grad=True) for _ in range(2))]

    def forward(a, b):
        if torch.cuda.is_current_stream_capturing():
            torch.cuda.synchronize()  # not allowed while capturing
        return a * b

    caller = torch.cuda.current_stream()
    with pytest.raises(Exception):
        bench_correlation.time_pass_graph(forward, "forward", pairs, repeats=2)
    assert torch.cuda.current_stream() == caller


def _row(**values):
    return {name: values.get(name, "") for name in bench_correlation.COLUMNS}


def test_a_file_begun_by_an_older_bench_is_rewritten_under_todays_columns(tmp_path):
    # the header before speedup_vs_peer existed, one row of that form, then one appended by a newer bench under
    # the stale header (one field more): the case of benchmarks/results/correlation_cpu.csv
    old_columns = [c for c in bench_correlation.COLUMNS if c != "speedup_vs_peer"]
    path = tmp_path / "rows.csv"
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(old_columns)
        writer.writerow(["correlation", "torch", "forward"] + [""] * 6 + ["1.00", "old cpu"] + [""] * 4)
        writer.writerow(["correlation", "cpu", "forward"] + [""] * 6 + ["9.96", "", "newer cpu"] + [""] * 4)
    bench_correlation.append_csv(path, [_row(op="correlation", backend="cpu", device="today")])
    with open(path, newline="") as f:
        assert next(csv.reader(f)) == bench_correlation.COLUMNS
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["backend"], r["speedup_vs_torch"], r["speedup_vs_peer"], r["device"]) for r in rows] == [
        ("torch", "1.00", "", "old cpu"), ("cpu", "9.96", "", "newer cpu"), ("cpu", "", "", "today")]
    # a file already in today's form is appended to as it is
    before = path.read_text()
    bench_correlation.append_csv(path, [_row(backend="torch")])
    assert path.read_text().startswith(before) and len(path.read_text().splitlines()) == 5


@pytest.mark.parametrize("content,message", [
    ("op,backend,mystery\ncorrelation,cpu,1\n", "mystery"),
    ("op,backend\ncorrelation,cpu,1\n", "line 2: 3 fields"),
])
def test_a_file_that_is_not_this_benchs_is_refused_and_left_alone(tmp_path, content, message):
    path = tmp_path / "rows.csv"
    path.write_text(content)
    with pytest.raises(ValueError, match=message):
        bench_correlation.append_csv(path, [_row(backend="cpu")])
    assert path.read_text() == content and [p.name for p in tmp_path.iterdir()] == ["rows.csv"]


def test_autotune_report_names_the_last_tunings_pick_and_a_different_last_call(monkeypatch, capsys):
    """configs_timings is the last tuning's (one tuning key), best_config the last call's pick, which may be another
    key's: the report keeps the fastest of the timings and names the other pick beside it."""
    triton = pytest.importorskip("triton")
    from distancenet_ops.triton import correlation as triton_correlation
    kernel = triton_correlation._correlation_grad1_kernel
    fast, slow = kernel.configs[0], triton.Config({"BLOCK_X": 1, "BLOCK_N": 1, "BLOCK_P": 1, "BLOCK_C": 1})
    monkeypatch.setattr(kernel, "configs_timings", {slow: [2.0, 1.9, 2.1], fast: [1.0, 0.9, 1.1]}, raising=False)
    monkeypatch.setattr(kernel, "best_config", slow, raising=False)
    bench_correlation.report_autotune()
    line = next(line for line in capsys.readouterr().out.splitlines() if "_correlation_grad1_kernel" in line)
    assert f"last tuning of 2 kept {fast} (the last call ran {slow})" in line
    monkeypatch.setattr(kernel, "best_config", fast, raising=False)
    bench_correlation.report_autotune()
    line = next(line for line in capsys.readouterr().out.splitlines() if "_correlation_grad1_kernel" in line)
    assert f"kept {fast}; best: {fast} 1.000 ms; {slow} 2.000 ms" in line


def test_geometry_presets_and_custom_parameters_parse():
    assert bench_correlation.parse_geometry("flownetc") == bench_correlation.FLOWNETC
    assert bench_correlation.parse_geometry("pwcnet")["max_displacement"] == 4
    params = bench_correlation.parse_geometry("kernel_size=3,max_displacement=4,stride1=2,stride2=1,padding=5")
    assert params == dict(kernel_size=3, max_displacement=4, stride1=2, stride2=1, padding=5)
    assert bench_correlation.geometry_label(params) == "k3d4s2s1p5"
    # spelt out, a preset is still named as the preset
    spelt = bench_correlation.parse_geometry("kernel_size=1,max_displacement=4,stride1=1,stride2=1,padding=4")
    assert bench_correlation.geometry_label(spelt) == "pwcnet"


@pytest.mark.parametrize("text,message", [
    ("flownet", "expected flownetc or pwcnet"),
    ("kernel_size=1,max_displacement=4", "expected flownetc or pwcnet"),
    ("kernel_size=1,max_displacement=4,stride1=1,stride2=1,padding=x", "expected flownetc or pwcnet"),
    ("kernel_size=2,max_displacement=4,stride1=1,stride2=1,padding=4", "kernel_size must be odd"),
    ("kernel_size=1,max_displacement=4,stride1=0,stride2=1,padding=4", "stride1 must be positive"),
])
def test_bad_geometry_is_refused_naming_what_is_wrong(capsys, text, message):
    with pytest.raises(SystemExit):
        bench_correlation.parse_args(["--geometry", text])
    assert message in capsys.readouterr().err


def test_work_counts_the_geometry():
    import torch
    shape = (2, 8, 10, 12)
    flops, _ = bench_correlation.work(shape, torch.float32, "forward", bench_correlation.PWCNET)
    assert flops == 2 * 2 * 8 * 9 * 9 * 10 * 12  # D = 9, same-size output
    patch = dict(kernel_size=3, max_displacement=2, stride1=2, stride2=1, padding=3)
    flops, _ = bench_correlation.work(shape, torch.float32, "backward", patch)
    # Ho = ceil((10 + 6 - 2 * 3) / 2) = 5, Wo = ceil((12 + 6 - 6) / 2) = 6; a 3x3 patch per product, twice backward
    assert flops == 2 * 2 * 2 * 8 * 5 * 5 * 5 * 6 * 9
    assert not bench_correlation.peer_computes(patch)
    assert bench_correlation.peer_computes(bench_correlation.PWCNET)


def test_cpu_run_of_another_geometry_names_it_in_the_shape(tmp_path, capsys):
    results = tmp_path / "correlation.csv"
    bench_correlation.main(["--device", "cpu", "--quick", "--batches", "1x16x12x16", "--backends", "cpu,torch",
                            "--geometry", "pwcnet", "--csv", str(results)])
    with results.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert {row["shape"] for row in rows} == {"1x16x12x16@pwcnet"}
    assert all(row["speedup_vs_torch"] for row in rows)
    assert "MISMATCH" not in capsys.readouterr().out
