"""benchmarks/bench_ddp.py on the CPU with gloo: 2 ranks see the same global batches as 1 process, so their
losses step by step agree within float tolerance, and the CSV gets one row per run."""

import csv
import os
import socket
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_ddp  # noqa: E402

ARGS = ["--preset", "tiny", "--input-size", "48x128", "--norm", "group", "--effective-batch", "8", "--micro-batch",
        "2", "--steps", "2", "--amp", "none", "--backend", "torch", "--pool", "6", "--device", "cpu"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank, world_size, port, argv):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), LOCAL_RANK=str(rank),
                      WORLD_SIZE=str(world_size))
    torch.set_num_threads(1)
    bench_ddp.main(argv)


@pytest.fixture
def no_torchrun_env(monkeypatch):
    for name in ("RANK", "LOCAL_RANK", "WORLD_SIZE"):
        monkeypatch.delenv(name, raising=False)


def test_two_gloo_ranks_match_one_process(tmp_path, no_torchrun_env):
    path = tmp_path / "ddp.csv"
    single = bench_ddp.main(ARGS + ["--csv", str(path)])
    assert single["world_size"] == 1 and len(single["losses"]) == 3
    context = mp.spawn(_rank, args=(2, _free_port(), ARGS + ["--csv", str(path)]), nprocs=2, join=False)
    deadline = time.monotonic() + 300  # a hung collective fails the test instead of stalling the suite
    while not context.join(timeout=5):
        if time.monotonic() > deadline:
            for process in context.processes:
                process.kill()
            pytest.fail("the 2 gloo ranks did not finish within 300 s")
    rows = list(csv.DictReader(path.open()))
    assert [row["world_size"] for row in rows] == ["1", "2"]
    two = [float(v) for v in rows[1]["losses"].strip("[]").split(",")]
    assert two == pytest.approx(single["losses"], rel=1e-4)
    assert float(rows[1]["windows_per_s"]) > 0


def test_rejects_a_batch_the_ranks_cannot_share(no_torchrun_env):
    with pytest.raises(SystemExit, match="does not divide"):
        bench_ddp.main(ARGS[:-2] + ["--micro-batch", "3", "--csv", ""])
