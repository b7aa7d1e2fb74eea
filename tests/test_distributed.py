"""DDP on the CPU with gloo: 2 ranks hold identical weights, equal (within float tolerance) to one process with
the same effective batch: 2 ranks x micro 4 x 1 accumulation against 1 rank x micro 4 x 2 accumulations."""

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from distancenet.train import train

from test_train import TINY_MODEL, assert_same_weights, make_tiny_cache, tiny_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank, world_size, port, config, run_dir, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), LOCAL_RANK=str(rank),
                      WORLD_SIZE=str(world_size))
    torch.set_num_threads(1)  # 2 ranks on 2 cores
    try:
        summary = train(config, run_dir)
        torch.save({k: v.detach().clone() for k, v in summary["model"].state_dict().items()},
                   os.path.join(out_dir, f"rank{rank}.pt"))
    finally:
        torch.distributed.destroy_process_group()


def _config(cache):
    # Dropout off: its masks come from each process's own RNG, which differ between 1 and 2 processes.
    # Flips stay on: they are a function of (seed, epoch, window), the same in both.
    # GroupNorm: BatchNorm (the tiny preset's) keeps per-rank batch statistics, so ranks legitimately differ
    return tiny_config(cache, model={**TINY_MODEL, "dropout": 0.0, "norm": "group"}, deterministic=False, epochs=1)


def test_two_gloo_ranks_match_one_process(tmp_path):
    cache = make_tiny_cache(tmp_path)  # 16 training windows: no padding by DistributedSampler
    config = _config(cache)
    mp.spawn(_rank, args=(2, _free_port(), config, str(tmp_path / "ddp"), str(tmp_path)), nprocs=2, join=True)
    rank0 = torch.load(tmp_path / "rank0.pt")
    rank1 = torch.load(tmp_path / "rank1.pt")
    assert_same_weights(rank0, rank1, exact=True)
    saved = torch.load(tmp_path / "ddp" / "last.pt", map_location="cpu", weights_only=False)
    assert saved["world_size"] == 2 and saved["micro_batch"] == 4 and saved["step"] == 2
    assert_same_weights(saved["model"], rank0, exact=True)

    single = train(config, tmp_path / "single")
    assert single["accumulation"] == 2
    assert_same_weights({k: v for k, v in single["model"].state_dict().items()}, rank0, exact=False)
