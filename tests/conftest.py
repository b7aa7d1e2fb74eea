import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED_KITTI = ROOT.parent / "shared" / "kitti"
_config = None  # the session's pytest config, for the report hook below (pytest hands that hook no config)


def pytest_configure(config):
    torch.manual_seed(0)
    global _config
    _config = config


def pytest_runtest_logreport(report):
    """With DISTANCENET_TESTS_EARLY_FAILURES=1 a failure's traceback is printed when it happens, not in the summary
    at the end: a device call cut short by its time limit still tells why its tests failed."""
    if not (report.failed and os.environ.get("DISTANCENET_TESTS_EARLY_FAILURES") == "1"):
        return
    reporter = _config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line(f"\n---- failed at once: {report.nodeid} ({report.when})")
        reporter.write_line(report.longreprtext)


@pytest.fixture
def kitti_shared():
    """The real KITTI pose files beside the checkout; the test skips where the folder is absent."""
    if not (SHARED_KITTI / "poses").is_dir():
        pytest.skip("../shared/kitti is not present")
    return SHARED_KITTI
