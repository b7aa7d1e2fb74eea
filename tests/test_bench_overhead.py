"""benchmarks/bench_overhead.py on the CPU: a row per backend and pass, profiles where asked, clear errors."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_overhead  # noqa: E402


def test_bench_overhead_reports_each_pass_and_profiles_where_asked(capsys):
    bench_overhead.main(["--device", "cpu", "--backends", "cpu", "--calls", "2", "--rounds", "1", "--profile", "cpu",
                         "--trace", "cpu"])
    out = capsys.readouterr().out
    rows = [line.rsplit(None, 2) for line in out.splitlines() if line.startswith("cpu ")]
    assert [row[0].split(None, 1)[1].strip() for row in rows] == list(bench_overhead.PASSES)
    assert bench_overhead.PASSES == ("forward", "forward, graph recorded", "backward by autograd", "forward+backward",
                                     "backward op", "backward op, worker thread")
    assert all(float(row[1]) > 0 and float(row[2]) > 0 for row in rows)
    assert out.count("Ordered by: internal time") == 6 and "correlation" in out
    assert "distancenet_ops::correlation_backward" in out and "Self CPU" in out  # the torch.profiler table


@pytest.mark.parametrize("argv, message", [
    (["--device", "cpu", "--shape", "1x16x8"], "--shape must be four positive integers"),
    (["--device", "cpu", "--calls", "0"], "--calls and --rounds must be positive"),
])
def test_bench_overhead_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit):
        bench_overhead.main(argv)
    assert message in capsys.readouterr().err


def test_bench_overhead_names_an_unavailable_backend():
    with pytest.raises(SystemExit, match="--backends: not available on cpu: cuda"):
        bench_overhead.main(["--device", "cpu", "--backends", "cuda"])


def test_triton_variants_pick_the_eager_mode(monkeypatch):
    triton_correlation = pytest.importorskip("distancenet_ops.triton.correlation")
    monkeypatch.setattr(triton_correlation, "EAGER", triton_correlation.EAGER)
    assert bench_overhead.split_variant("triton[cached]") == ("triton", "cached")
    assert bench_overhead.split_variant("cuda") == ("cuda", None)
    bench_overhead.use_variant("triton[op]")
    assert triton_correlation.EAGER == "op"
    bench_overhead.use_variant("triton")
    assert triton_correlation.EAGER == bench_overhead.DEFAULT_TRITON_EAGER == "direct"
    with pytest.raises(SystemExit, match=r"triton\[fast\]: the triton eager mode must be one of"):
        bench_overhead.use_variant("triton[fast]")
