"""How the benchmarks under bench/ time a call: CUDA events on the GPU, wall clock on the CPU."""

from __future__ import annotations

import statistics
import time

import torch


def time_ms(fn, cuda: bool, repeats: int, warmup: int) -> dict:
    """``fn()`` called ``warmup`` times, then timed ``repeats`` times (each call on CUDA between
    two events, synchronised at the end): median, quartiles and minimum in ms."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
        else:
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    q = statistics.quantiles(times, n=4) if len(times) >= 2 else [times[0]] * 3
    return {"median_ms": statistics.median(times), "p25_ms": q[0], "p75_ms": q[2],
            "min_ms": times[0], "repeats": len(times)}


def capture(fn):
    """``fn`` captured in a CUDA graph after a warm-up on a side stream (PyTorch's recipe);
    returns (the graph's replay, fn's outputs of the capture)."""
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(side):
        for _ in range(3):
            fn()
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = fn()
    return graph.replay, out
