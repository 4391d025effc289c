"""numpy's random streams at a lower cost per call, for drawing many small samples in a batch.

A sample of the synthetic engine draws from its own generator,
``np.random.default_rng([seed, index, ...])``, about fifty small draws. Made one at a time, the
generator costs more than its draws: numpy's seeding (``SeedSequence``, then PCG64's) and its
argument handling per call. Here the same streams and values come cheaper:

* :func:`stream_states` seeds a whole batch at once: ``SeedSequence``'s hash of each entropy
  row and PCG64's seeding from it, in integer arithmetic over the batch, giving the state
  ``default_rng(row)`` starts from (one generator then serves every sample, its state set);
* :class:`Generator` is numpy's, with ``uniform`` and ``choice`` with probabilities evaluated
  as numpy evaluates them, without the per-call conversions.

The values are numpy's bit for bit (the tests compare them over many seeds).
"""

from __future__ import annotations

import bisect
from typing import Dict, List, Sequence

import numpy as np

__all__ = ["Generator", "stream_states"]

# numpy.random.SeedSequence's hash constants (pool of 4 words) and PCG64's LCG multiplier
_POOL = 4
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R = 0xCA01F9DD, 0x4973F715
_PCG_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_M32, _M128 = (1 << 32) - 1, (1 << 128) - 1


class Generator(np.random.Generator):
    """``np.random.Generator`` (the same bit generator, stream and values) with two calls made
    cheaper. ``uniform(low, high[, size])`` with scalar bounds (or finite float64 array
    bounds of one shape that ``size`` ends with) is evaluated as numpy evaluates it,
    ``low + (high - low) · random(size)`` in float64, element by element. ``choice(n, size,
    p=p)`` is numpy's search of the normalized cumulative sum of ``p`` for ``random(size)``,
    its table made once per ``p``. Any other call is numpy's own."""

    _SCALARS = (int, float)
    _CDF: Dict[tuple, tuple] = {}  # (n, p's dtype and bytes) -> (cdf array, cdf list)

    def uniform(self, low=0.0, high=1.0, size=None):
        if type(low) in Generator._SCALARS and type(high) in Generator._SCALARS:
            return low + (high - low) * self.random(size)
        if (type(low) is np.ndarray and type(high) is np.ndarray and type(size) is tuple
                and low.dtype == high.dtype == np.float64 and low.shape == high.shape
                and 0 < low.ndim <= len(size) and size[len(size) - low.ndim:] == low.shape):
            span = high - low  # bounds broadcast to ``size``: its elements drawn in C order
            if np.isfinite(span).all():
                return low + span * self.random(size)
        return super().uniform(low, high, size)

    def choice(self, a, size=None, replace=True, p=None, axis=0, shuffle=True):
        if (type(a) is not int or not isinstance(p, np.ndarray) or not replace
                or not (size is None or type(size) is int)):
            return super().choice(a, size, replace, p, axis, shuffle)
        key = (a, p.dtype.str, p.tobytes())
        cdf = Generator._CDF.get(key)
        if cdf is None:
            q = p.astype(np.float64)
            if q.shape != (a,) or not (q >= 0).all() or abs(q.sum() - 1.0) > np.sqrt(
                    np.finfo(np.float64).eps):  # not a distribution: numpy says why
                return super().choice(a, size, replace, p, axis, shuffle)
            c = q.cumsum()
            c /= c[-1]
            cdf = Generator._CDF[key] = (c, c.tolist())
        if size is None:
            return bisect.bisect_right(cdf[1], self.random())
        return cdf[0].searchsorted(self.random(size), side="right")


def stream_states(columns: Sequence) -> List[dict]:
    """The PCG64 states that ``np.random.default_rng([c[b] for c in columns])`` starts from,
    for every row b: ``columns`` are integer arrays [B] (or ints, the same for every row).
    Set one as ``generator.bit_generator.state`` to draw that row's stream.

    Each entropy integer is a 32-bit word when all of its column's values are below 2³²
    (numpy's split of an integer into words); other entropy goes through numpy itself."""
    B = max((len(c) for c in columns if np.ndim(c)), default=1)
    cols = [np.broadcast_to(np.asarray(c, np.int64), (B,)) for c in columns]
    if B == 0:
        return []
    if not all(((c >= 0) & (c <= _M32)).all() for c in cols):
        return [np.random.PCG64([int(c[b]) for c in cols]).state for b in range(B)]
    entropy = [c.astype(np.uint32) for c in cols]
    h = _INIT_A

    def hashmix(v):  # SeedSequence's hashmix, one hash constant for the batch
        nonlocal h
        v = v ^ np.uint32(h)
        h = (h * _MULT_A) & _M32
        v = v * np.uint32(h)
        return v ^ (v >> np.uint32(16))

    def mix(x, y):
        r = np.uint32(_MIX_L) * x - np.uint32(_MIX_R) * y
        return r ^ (r >> np.uint32(16))

    zero = np.zeros(B, np.uint32)
    pool = [hashmix(entropy[i] if i < len(entropy) else zero) for i in range(_POOL)]
    for s in range(_POOL):
        for d in range(_POOL):
            if s != d:
                pool[d] = mix(pool[d], hashmix(pool[s]))
    for s in range(_POOL, len(entropy)):
        for d in range(_POOL):
            pool[d] = mix(pool[d], hashmix(entropy[s]))
    # generate_state(4, uint64): 8 words from the pool, paired little-endian
    h = _INIT_B
    words = []
    for j in range(8):
        v = pool[j % _POOL] ^ np.uint32(h)
        h = (h * _MULT_B) & _M32
        v = v * np.uint32(h)
        words.append(v ^ (v >> np.uint32(16)))
    w = np.stack(words, 1).astype(np.uint64)
    val = w[:, 0::2] | (w[:, 1::2] << np.uint64(32))  # B x 4
    out = []
    for s0, s1, i0, i1 in val.tolist():  # PCG64's seeding: pcg_setseq_128_srandom_r
        inc = ((((i0 << 64) | i1) << 1) | 1) & _M128
        state = ((inc + ((s0 << 64) | s1)) * _PCG_MULT + inc) & _M128
        out.append({"bit_generator": "PCG64", "state": {"state": state, "inc": inc},
                    "has_uint32": 0, "uinteger": 0})
    return out
