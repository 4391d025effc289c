"""nbf.data.streams against numpy: the same streams and values, bit for bit."""

import numpy as np
import pytest

from nbf.data.streams import Generator, stream_states

P6 = np.array([0.2, 0.25, 0.2, 0.1, 0.1, 0.15])
P3 = np.array([0.6, 0.2, 0.2])
# every shape of call the GPU engine's planner makes, and a few it leaves to numpy
CALLS = (lambda r: r.uniform(-15, 10), lambda r: r.uniform(0.3, 1.0), lambda r: r.uniform(),
         lambda r: r.uniform(-np.pi, np.pi), lambda r: r.uniform(0.7, 1.3, 3),
         lambda r: r.uniform(0.12, 0.4, 2), lambda r: r.uniform(0, 320, (2, 2)),
         lambda r: r.uniform(np.zeros(3), np.full(3, 180.0), (4, 3)),
         lambda r: r.uniform(np.array([0.0, 0.0, 35.0]), np.array([180.0, 230.0, 245.0]),
                             (10, 3)),
         lambda r: r.uniform(np.zeros((2, 3)), np.ones((2, 3)), (5, 2, 3)),
         lambda r: r.uniform(np.zeros(3), np.ones(3)),  # no size: numpy's
         lambda r: r.uniform(np.zeros(3), np.ones(1), (2, 3)),  # shapes that differ: numpy's
         lambda r: r.uniform(np.float64(0.5), 2.0), lambda r: r.choice(6, p=P6),
         lambda r: r.choice(3, size=5, p=P3), lambda r: r.choice(3, p=P3.tolist()),
         lambda r: r.choice(4), lambda r: r.choice(5, 2, replace=False, p=np.full(5, 0.2)),
         lambda r: r.integers(0, 7), lambda r: r.integers(1, 3),
         lambda r: r.normal(0, 6.0, 3), lambda r: r.normal(0, 7.0))


def test_the_generator_draws_numpys_values():
    # each call must give numpy's value, type and dtype, and leave the stream where numpy's
    # leaves it (the next draw agrees too)
    for seed in range(300):
        ref, mine = np.random.default_rng([5, seed]), Generator(np.random.PCG64([5, seed]))
        for call in CALLS:
            a, b = call(ref), call(mine)
            assert type(a) is type(b) and np.asarray(a).dtype == np.asarray(b).dtype
            assert np.array_equal(a, b)
        assert ref.random() == mine.random()


def test_the_generator_keeps_numpys_errors():
    rng = Generator(np.random.PCG64(0))
    with pytest.raises(ValueError, match="sum to 1"):
        rng.choice(3, p=np.array([0.5, 0.5, 0.5]))
    with pytest.raises(ValueError):
        rng.choice(3, p=np.array([0.5, 0.5]))
    with pytest.raises(OverflowError):
        rng.uniform(np.zeros(2), np.array([1.0, np.inf]), (3, 2))


@pytest.mark.parametrize("columns", [
    lambda i: [0, i],  # the engine's render stream: [seed, index]
    lambda i: [11, i, 1, 4],  # its augmentation stream: [seed, index, 1, epoch]
    lambda i: [7, i, 1, 5, 9],  # more entropy than SeedSequence's pool
    lambda i: [i],  # one word
    lambda i: [2**40, i],  # a seed of two words
    lambda i: [3, i + 2**32],  # an index of two words: numpy's own seeding
])
def test_stream_states_are_default_rngs(columns):
    idx = np.concatenate([np.arange(3000), [2**31, 2**32 - 1]])
    cols = columns(idx)
    states = stream_states(cols)
    rows = np.stack([np.broadcast_to(np.asarray(c, np.int64), idx.shape) for c in cols], 1)
    assert len(states) == len(idx)
    for row, state in zip(rows.tolist(), states):
        assert np.random.default_rng(row).bit_generator.state == state, row
    # one generator, its state set per row, draws each row's stream (its 32-bit buffer reset)
    rng = Generator(np.random.PCG64(0))
    for b in (0, 7, 2999):
        rng.integers(0, 9)  # leaves half a word buffered
        rng.bit_generator.state = states[b]
        ref = np.random.default_rng(rows[b].tolist())
        assert rng.integers(0, 9, 4).tolist() == ref.integers(0, 9, 4).tolist()
        assert rng.random() == ref.random()


def test_stream_states_reject_what_numpy_rejects():
    with pytest.raises(ValueError):
        stream_states([0, np.array([3, -1])])
