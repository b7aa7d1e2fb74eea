"""benchmarks/ncu_source_summary.py: sums an ncu source page's stall samples by opcode (predicate guards skipped,
thousands separators read) and ranks the instructions."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import ncu_source_summary  # noqa: E402

PAGE = '''==PROF== Connected to process
"Address","Source","Warp Stall Sampling (All Samples)","Warp Stall Sampling (Not-issued Samples)"
"0x10","HMMA.16816.F32 R0, R4, R8, R0","1,200","900"
"0x20","@P0 STG.E.U16 [R2], R5","300","200"
"0x30","HMMA.16816.F32 R12, R4, R8, R12","100","90"
"0x40","LDSM.16.M88.4 R4, [R10]","500","400"
'''


def test_sums_by_opcode_and_ranks_instructions(tmp_path, capsys):
    page = tmp_path / "source.csv"
    page.write_text(PAGE)
    ncu_source_summary.main([str(page), "--top", "2"])
    out = capsys.readouterr().out
    assert "4 instructions, 2100 stall samples" in out
    totals = {line.split()[0]: line.split()[1:] for line in out.split("top")[0].splitlines()[1:]}
    assert totals["HMMA"] == ["1300", "61.9", "%"] and totals["STG"] == ["300", "14.3", "%"]
    ranked = out.split("top 2 instructions:")[1].strip().splitlines()
    assert [line.split()[0] for line in ranked] == ["1200", "500"]
