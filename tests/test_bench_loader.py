"""benchmarks/bench_loader.py on a small synthetic cache: one CSV row per worker count, appended atomically under
the current header, rows of an older header kept."""

import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_loader  # noqa: E402


def test_bench_loader_appends_rows_under_the_current_header(tmp_path, monkeypatch, capsys):
    results = tmp_path / "loader.csv"
    old_fields = [f for f in bench_loader.FIELDS if f != "to_device"]
    results.write_text(",".join(old_fields) + "\n" + ",".join("7" for _ in old_fields) + "\n")
    monkeypatch.setattr(bench_loader, "RESULTS", results)
    bench_loader.main(["--size", "96x32", "--frames", "30", "--workers", "0", "1", "--batch-size", "4",
                       "--batches", "3", "--warmup", "1", "--on-device", "cpu"])
    out = capsys.readouterr().out
    assert "per core" in out and "windows gathered there" in out
    with results.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == bench_loader.FIELDS
    assert rows[0]["workers"] == "7" and rows[0]["to_device"] == ""
    assert [row["workers"] for row in rows[1:]] == ["0", "1"]
    for row in rows[1:]:
        assert int(row["windows"]) == 12 and float(row["windows_per_s"]) > 0 and row["width"] == "96"
    assert not list(tmp_path.glob(".loader.csv.tmp-*"))
