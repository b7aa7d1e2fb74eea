"""`python -m distancenet_ops.info`: every backend's status with a reason, and the DISTANCENET_OPS_* settings."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from distancenet_ops import info


def run_info(*args, **env):
    result = subprocess.run([sys.executable, "-m", "distancenet_ops.info", *args], capture_output=True, text=True,
                            env={**{k: v for k, v in os.environ.items() if not k.startswith("DISTANCENET_OPS_")},
                                 **env})
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_lists_every_backend_with_a_reason_when_unavailable():
    collected = info.collect()
    assert {"torch", "cpu", "cuda", "triton"} <= set(collected["backends"])
    for status in collected["backends"].values():
        assert status["available"] or status["reason"]


def test_reports_the_settings_that_choose_kernels():
    assert "defaults (no DISTANCENET_OPS_* variable set)" in run_info()
    assert "DISTANCENET_OPS_CUDA_LAYOUT=nchw" in run_info(DISTANCENET_OPS_CUDA_LAYOUT="nchw")
    settings = json.loads(run_info("--json", DISTANCENET_OPS_TRITON_AUTOTUNE="0"))["settings"]
    assert settings["DISTANCENET_OPS_TRITON_AUTOTUNE"] == "0" and settings["DISTANCENET_OPS_CUDA_LAYOUT"] is None


def test_every_run_time_knob_the_sources_read_is_reported():
    # build-time names (setup.py's switches, compile definitions) are not run-time settings
    build_time = {"DISTANCENET_OPS_FORCE_CUDA", "DISTANCENET_OPS_SKIP_CUDA", "DISTANCENET_OPS_NO_EXTENSION",
                  "DISTANCENET_OPS_WITH_CUDA", "DISTANCENET_OPS_CUDA_ARCHS"}
    root = Path(__file__).resolve().parents[1]
    sources = [*root.glob("csrc/**/*.c*"), *root.glob("distancenet_ops/**/*.py")]
    named = {name for path in sources for name in re.findall(r"DISTANCENET_OPS_[A-Z0-9_]+", path.read_text())}
    assert named - build_time == set(info.KNOBS)
