"""benchmarks/bench_train.py's code paths (every configuration, the breakdown, the Adam variants, the CSV) run on
the CPU at the tiny preset, so the GPU run of the paper preset does not find its bugs on the device."""

import csv
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_train  # noqa: E402


def test_bench_train_cpu_smoke(tmp_path, capsys):
    path = tmp_path / "train.csv"
    bench_train.main(["--device", "cpu", "--preset", "tiny", "--micro-batch", "2", "--repeats", "1", "--quick",
                      "--freeze-prefix", "--csv", str(path)])
    out = capsys.readouterr().out
    assert "baseline" in out and "breakdown of one micro-step" in out and "fused" in out
    rows = list(csv.DictReader(path.open()))
    timed = {row["config"]: row for row in rows if row["windows_per_s"]}
    assert {"baseline", "ours cpu fp32", "ours cpu bf16", "ours cpu bf16 NHWC, cached prefix"} <= set(timed)
    assert float(timed["ours cpu bf16 NHWC, cached prefix"]["build_pairs_per_s"]) > 0
    assert "cached prefix: " in out and "built once in" in out
    for row in timed.values():
        assert float(row["windows_per_s"]) > 0 and math.isnan(float(row["peak_gib"]))
        assert row["device"].startswith("CPU") and row["micro_batch"] == "2"
    parts = {row["part"] for row in rows if row["config"].startswith("breakdown")}
    assert {"correlation (9 pairs, no grad)", "adam fused", "rest"} <= parts
