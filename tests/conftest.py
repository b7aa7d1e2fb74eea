import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SHARED_KITTI = ROOT.parent / "shared" / "kitti"


def pytest_configure(config):
    torch.manual_seed(0)


@pytest.fixture
def kitti_shared():
    """The real KITTI pose files beside the checkout; the test skips where the folder is absent."""
    if not (SHARED_KITTI / "poses").is_dir():
        pytest.skip("../shared/kitti is not present")
    return SHARED_KITTI
