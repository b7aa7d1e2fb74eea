"""benchmarks/compare_builds.py: a build compared with itself is identical, and a changed value is reported."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import compare_builds  # noqa: E402

SMALL = "pad_gt_d,s2_3"


def test_a_build_matches_itself_and_a_changed_value_is_reported(tmp_path, capsys):
    saved = tmp_path / "old.pt"
    args = ["--backend", "cpu", "--device", "cpu", "--cases", SMALL]
    assert compare_builds.main(args + ["--save", str(saved)]) == 0
    assert compare_builds.main(args + ["--against", str(saved)]) == 0
    assert "36 of 36 tensors identical bit for bit" in capsys.readouterr().out

    results = torch.load(saved)
    out, grad1, grad2 = results["s2_3/bfloat16/channels_last"]
    grad1 = grad1.clone()
    grad1.view(-1)[7] += 1
    results["s2_3/bfloat16/channels_last"] = (out, grad1, grad2)
    torch.save(results, saved)
    assert compare_builds.main(args + ["--against", str(saved)]) == 1
    printed = capsys.readouterr().out
    assert "DIFFERS s2_3/bfloat16/channels_last grad1" in printed and "35 of 36" in printed


def test_unknown_cases_are_refused(capsys):
    with pytest.raises(SystemExit):
        compare_builds.main(["--save", "unused.pt", "--cases", "flownetc,bogus"])
    assert "--cases: unknown bogus" in capsys.readouterr().err
