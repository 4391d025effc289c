"""Does the GPU engine's painting thread run compiled code, or eagerly?

device_batches paints every group on a thread of its own: the first with compiling allowed
(the engine's functions compile there, counted in the "caller" column), the rest only running
the code compiled so far (synth_gpu._run_only; the "painter" column). If a guard that the
first paint passed fails on later paints (thread-local state, or an input that differs batch
to batch), they run the function eagerly on every call, silently. This counts, per function
and column, the calls and the calls that ran compiled code (inductor, wrapped by a counting
backend), and prints the engine's fallbacks. Expected: on the painting thread, compiled ==
calls for every function but the row-subset ones where a subset of one row appears (dynamic
graphs specialise sizes 0 and 1).

    python experiments/painter_compiled_runs.py --batches 24 --batch 256 --paint-size 512

Add TORCH_LOGS=recompiles to see why the first paint recompiles, if it does.

Two diagnostics, for when the painter's column shows 0 compiled calls:
  --painter-compiles   the painting thread calls the compiled functions themselves (it may
                       trace: never in training), so TORCH_LOGS=recompiles names the guard
                       that the first paint's code fails there;
  --own-thread         no device_batches (no plan workers, no queue): one thread plans and
                       paints every group, the first with compiling allowed, the rest
                       run-only.
"""
import argparse
import collections
import contextlib
import threading
import time

import torch

import nbf.data.synth_gpu as sg
from nbf.data import AugmentConfig, PipelineConfig, SynthConfig
from nbf.data.occlusion import OcclusionConfig

CALLS: collections.Counter = collections.Counter()
COMPILED: collections.Counter = collections.Counter()
COMPILES: collections.Counter = collections.Counter()


def _where() -> str:
    return "painter" if getattr(sg._THREAD, "painter", False) else "caller"


def _counting_compile(real_compile, inductor: bool):
    def compile_(f, dynamic=None):
        name = getattr(f, "__name__", type(f).__name__)

        def backend(gm, example_inputs):
            from torch._inductor.compile_fx import compile_fx

            COMPILES[(_where(), name)] += 1
            fn = compile_fx(gm, example_inputs) if inductor else gm.forward

            def run(*args):
                COMPILED[(_where(), name)] += 1
                return fn(*args)
            return run
        return real_compile(f, dynamic=dynamic, backend=backend)
    return compile_


def _count_calls():
    getattr_ = sg._Kernels.__getattr__

    def counted(self, name):
        fn = getattr_(self, name)

        def call(*args, **kwargs):
            CALLS[(_where(), name)] += 1
            return fn(*args, **kwargs)
        return call
    sg._Kernels.__getattr__ = counted


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, default=24)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--paint-size", type=int, default=512)
    p.add_argument("--workers", type=int, default=8)
    p.add_argument("--placement", default="centre")
    p.add_argument("--device", default="cuda", help="cpu: a smoke test (no painting thread)")
    p.add_argument("--no-inductor", action="store_true", help="run the traced graphs as they are")
    p.add_argument("--painter-compiles", action="store_true",
                   help="the painting thread calls the compiled functions (may trace)")
    p.add_argument("--own-thread", action="store_true",
                   help="one thread paints all: the first group compiling, then run-only")
    a = p.parse_args()
    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig(), occlusion=OcclusionConfig(
                          prob=0.5, size_range=(57, 114), placement=a.placement)))
    real = torch.compile
    sg.torch.compile = _counting_compile(real, not a.no_inductor)
    try:
        engine = sg.SynthPeopleGPU(cfg, a.device, compile=True)
    finally:
        sg.torch.compile = real
    _count_calls()
    if a.painter_compiles:
        engine.ops._run_only = engine.ops._compiled
    lists = ([j * a.batch + k for k in range(a.batch)] for j in range(a.batches))
    t0 = time.perf_counter()
    if a.own_thread:
        n = _own_thread(engine, list(lists), a.paint_size)
    else:
        n = sum(1 for _ in sg.device_batches(engine, lists, workers=a.workers, prefetch=2,
                                             paint_size=a.paint_size))
    if engine.device.type == "cuda":
        torch.cuda.synchronize()
    print(f"{n} batches in {time.perf_counter() - t0:.1f} s; fallbacks: {engine.ops.failed}")
    names = sorted({k for _, k in CALLS})
    print(f"{'function':16s} {'caller calls/compiled/compiles':>32s} "
          f"{'painter calls/compiled/compiles':>34s}")
    for k in names:
        cells = ["/".join(str(c[(w, k2)]) for c, k2 in ((CALLS, k), (COMPILED, _key(k)),
                                                        (COMPILES, _key(k))))
                 for w in ("caller", "painter")]
        print(f"{k:16s} {cells[0]:>32s} {cells[1]:>34s}")


def _own_thread(engine, lists, paint_size: int) -> int:
    """Every group painted on one thread (plans drawn there too, no workers): the first with
    compiling allowed while this thread waits, the rest run-only (the painter flag set after
    it). The counts then say whether code made on a thread holds on that thread."""
    groups = [sum(g, []) for g in sg._group(lists, paint_size)]
    stream = torch.cuda.Stream(engine.device) if engine.device.type == "cuda" else None

    def work():
        for j, idx in enumerate(groups):
            if j == 1:
                sg._THREAD.painter = True
            ctx = torch.cuda.stream(stream) if stream is not None else contextlib.nullcontext()
            with ctx:
                engine.paint(engine.plan(idx))
    t = threading.Thread(target=work)
    t.start()
    t.join()
    return len(lists)


def _key(name: str) -> str:
    """The compiled object's name of a _Kernels entry (its eager function's or class's)."""
    return {"pose": "_Poser", "shade": "_shade_pixels", "recolour": "_recolour",
            "normalize": "normalize_batch", "to2d": "_to2d",
            "crop_keypoints": "_crop_keypoints"}.get(name, name)


if __name__ == "__main__":
    main()
