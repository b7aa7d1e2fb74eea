"""benchmarks/bench_triton_f32_dot.py computes what it times: every variant's kernel, run by Triton's interpreter
on small tiles, gives the float64 product to its tolerance (split4's joined high and low parts in the right k'
slots; a wrong interleave doubles or drops terms)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("triton")
BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_triton_f32_dot.py"


def test_every_variant_gives_the_product_in_the_interpreter():
    result = subprocess.run([sys.executable, str(BENCH), "--check"], capture_output=True, text=True, timeout=300,
                            env=dict(os.environ, TRITON_INTERPRET="1"))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "split4" in result.stdout and "tf32x3" in result.stdout
