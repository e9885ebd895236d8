"""The shared-memory all-reduce between CPU replicas of one host (u2rle.hostreduce): every
process gets the rank-ordered sum bit for bit, through chunks and both slot sets; a dead
peer is reported, not waited for."""

from __future__ import annotations

import time

import pytest
import torch
import torch.multiprocessing as mp

from u2rle.hostreduce import HostReducer

WORLD = 3
SHAPES = [(5,), (7, 11), (1000,), (3, 4, 5)]  # 1000 float64 values are 8 chunks of a 1 KiB slot


def _contribution(rank: int, shape: tuple[int, ...], dtype: torch.dtype, k: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(1000 * rank + k)
    return (torch.randn(shape, generator=g) * 10 ** (k % 4)).to(dtype)


def _reduce_all(rank: int, reducer: HostReducer, out) -> None:
    reducer.bind(rank)
    got = []
    for k, shape in enumerate(SHAPES):
        for dtype in (torch.float32, torch.float64):
            t = _contribution(rank, shape, dtype, k)
            if k == 1:
                t = t.t()  # a non-contiguous tensor is summed in place all the same
            assert reducer.all_reduce_(t) is t
            got.append(t.numpy().copy())  # plain arrays: torch tensors would travel as shared fds
    out.put((rank, got))


def test_every_replica_gets_the_rank_ordered_sum_bit_for_bit():
    ctx = mp.get_context("spawn")
    reducer = HostReducer(WORLD, ctx, slot_bytes=1024)
    out = ctx.Queue()
    procs = [ctx.Process(target=_reduce_all, args=(r, reducer, out)) for r in range(WORLD)]
    for p in procs:
        p.start()
    results = dict(out.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(timeout=30)
    i = 0
    for k, shape in enumerate(SHAPES):
        for dtype in (torch.float32, torch.float64):
            parts = [_contribution(r, shape, dtype, k) for r in range(WORLD)]
            want = (parts[0] + parts[1]) + parts[2]  # in rank order, as every replica sums
            if k == 1:
                want = want.t()
            for r in range(WORLD):
                assert torch.equal(torch.from_numpy(results[r][i]), want), (r, shape, dtype)
            i += 1


def _wait_alone(reducer: HostReducer, out) -> None:
    reducer.bind(1)
    out.put("started")
    time.sleep(0.5)  # then exits without ever reaching the all-reduce


def test_a_peer_that_stopped_is_reported_within_seconds():
    ctx = mp.get_context("spawn")
    reducer = HostReducer(2, ctx, slot_bytes=64)
    out = ctx.Queue()
    peer = ctx.Process(target=_wait_alone, args=(reducer, out))
    peer.start()
    assert out.get(timeout=60) == "started"
    reducer.bind(0, alive=peer.is_alive)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="peer replica stopped"):
        reducer.all_reduce_(torch.ones(4))
    assert time.monotonic() - t0 < 10
    peer.join(timeout=10)


def test_bad_use_is_refused():
    ctx = mp.get_context("spawn")
    with pytest.raises(ValueError, match="at least 2"):
        HostReducer(1, ctx)
    with pytest.raises(ValueError, match="multiple of 8"):
        HostReducer(2, ctx, slot_bytes=12)
    with pytest.raises(RuntimeError, match="bind"):
        HostReducer(2, ctx, slot_bytes=64).all_reduce_(torch.ones(2))
    with pytest.raises(ValueError, match="rank 2"):
        HostReducer(2, ctx, slot_bytes=64).bind(2)
