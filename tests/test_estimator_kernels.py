"""The per-call machinery of the bank: packed state, reused workspaces, per-filter kernels.

A filter's result must not depend on which filters share its call (batched matmul, vecdot and
LAPACK run one kernel per filter), nor on a broken neighbour, nor on earlier calls' buffers."""

import numpy as np
import pytest

from margsuit.estimator import FILTER_NAMES, make_bank
from margsuit.estimator import smallmatrix as sm
from margsuit.estimator.marins import CHUNK, PACKED_SIZE, STATE_SIZE, MarinsState

RATE = 100.0  # Hz


def samples(count: int, n: int, seed: int = 0):
    """n sensors turning at different rates: gyr (rad/s), acc (m/s^2), mag (uT), (count, n, 3)."""
    rng = np.random.default_rng(seed)
    time_s = np.arange(count) / RATE
    rate = 0.6 * np.sin(time_s[:, None, None] * rng.uniform(0.2, 1.0, (1, n, 3)) + rng.uniform(0, 6, (1, n, 3)))
    angle = np.cumsum(rate, axis=0) / RATE
    # small rotations about a tilted start: enough to move every filter's state
    acc = np.stack([np.sin(angle[..., 1]), -np.sin(angle[..., 0]), np.cos(angle[..., 0])], axis=-1) * 9.81
    mag = np.stack([np.sin(angle[..., 2]) * 20.0, np.cos(angle[..., 2]) * 20.0, np.full((count, n), -40.0)], axis=-1)
    return rate + rng.normal(0, 0.01, rate.shape), acc + rng.normal(0, 0.05, acc.shape), mag + rng.normal(0, 0.3, mag.shape)


@pytest.mark.parametrize("name", ["marins", "marins-paper"])
def test_forty_filters_in_random_groups_equal_each_filter_alone_bitwise(name):
    n, steps = 40, 40
    gyr, acc, mag = samples(steps, n)
    grouped, alone = make_bank(name, n), make_bank(name, n)
    rng = np.random.default_rng(3)
    for i in range(steps):
        idx = rng.permutation(n)[: rng.integers(1, n + 1)]
        valid = rng.random(len(idx)) < 0.8
        q, rate, trace = grouped.update(idx, gyr[i, idx], acc[i, idx], mag[i, idx], np.full(len(idx), 1 / RATE), valid)
        for row, j in enumerate(idx):
            q1, rate1, trace1 = alone.update([j], gyr[i, j : j + 1], acc[i, j : j + 1], mag[i, j : j + 1], [1 / RATE], valid[row : row + 1])
            assert np.array_equal(q1[0], q[row]) and np.array_equal(rate1[0], rate[row]) and trace1[0] == trace[row]


def test_returned_arrays_are_not_overwritten_by_the_next_call():
    gyr, acc, mag = samples(20, 3)
    bank = make_bank("marins", 3)
    idx = np.arange(3)
    outputs = []
    for i in range(20):
        q, rate, trace = bank.update(idx, gyr[i], acc[i], mag[i], np.full(3, 1 / RATE), np.ones(3, bool))
        outputs.append((q, rate, trace, q.copy(), rate.copy(), trace.copy()))
    for q, rate, trace, q_copy, rate_copy, trace_copy in outputs:
        assert np.array_equal(q, q_copy) and np.array_equal(rate, rate_copy) and np.array_equal(trace, trace_copy)
    assert not np.array_equal(outputs[-1][0], outputs[-2][0])  # the filters did move


def test_a_broken_filter_does_not_change_its_neighbours():
    """A covariance that is not positive definite (here NaN) fails LAPACK's Cholesky for the whole
    stack; that filter is then factorised alone and the others keep their results bitwise."""
    gyr, acc, mag = samples(30, 4)
    healthy, broken = make_bank("marins", 4), make_bank("marins", 4)
    idx = np.arange(4)
    for i in range(10):
        for bank in (healthy, broken):
            bank.update(idx, gyr[i], acc[i], mag[i], np.full(4, 1 / RATE), np.ones(4, bool))
    state = broken.get_state()
    state.covariance[2] = np.nan
    broken.set_state(state)
    for i in range(10, 30):
        q_healthy, _, _ = healthy.update(idx, gyr[i], acc[i], mag[i], np.full(4, 1 / RATE), np.ones(4, bool))
        q_broken, _, _ = broken.update(idx, gyr[i], acc[i], mag[i], np.full(4, 1 / RATE), np.ones(4, bool))
        assert np.array_equal(q_broken[[0, 1, 3]], q_healthy[[0, 1, 3]])
    assert not np.isfinite(q_broken[2]).all()
    broken.reset([2])  # a restart recovers it
    q, _, _ = broken.update([2], gyr[29, 2:3], acc[29, 2:3], mag[29, 2:3], [1 / RATE], [True])
    assert np.isfinite(q).all()


def test_cholesky_whiten_solves_and_isolates_bad_matrices():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, STATE_SIZE, STATE_SIZE))
    a = a @ a.transpose(0, 2, 1) + np.eye(STATE_SIZE)
    b = rng.normal(size=(6, STATE_SIZE, 8))
    expected = np.linalg.solve(np.linalg.cholesky(a), b)
    assert np.allclose(sm.cholesky_whiten(a, b), expected, rtol=0, atol=1e-12)
    bad = a.copy()
    bad[1] = -np.eye(STATE_SIZE)  # not positive definite: clamped, finite
    bad[4, 0, 0] = np.nan
    with np.errstate(invalid="ignore"):
        result = sm.cholesky_whiten(bad, b)
    keep = [0, 2, 3, 5]
    assert np.array_equal(result[keep], sm.cholesky_whiten(a[keep], b[keep]))
    assert np.isfinite(result[1]).all() and np.isnan(result[4]).any()


@pytest.mark.parametrize("name", FILTER_NAMES)
def test_packed_state_round_trips_through_get_and_set(name):
    gyr, acc, mag = samples(15, 2)
    bank = make_bank(name, 2)
    for i in range(10):
        bank.update([0, 1], gyr[i], acc[i], mag[i], [0.01, 0.01], [True, False])
    state = bank.get_state()
    assert isinstance(state, MarinsState) and state.covariance.shape == (2, STATE_SIZE, STATE_SIZE)
    assert state.pack().shape == (2, PACKED_SIZE)
    copy = make_bank(name, 2)
    copy.set_state(state)
    state.x[:] = 0.0  # the bank holds its own copy
    for i in range(10, 15):
        a = bank.update([1, 0], gyr[i, ::-1], acc[i, ::-1], mag[i, ::-1], [0.01, 0.01], [True, True])
        b = copy.update([1, 0], gyr[i, ::-1], acc[i, ::-1], mag[i, ::-1], [0.01, 0.01], [True, True])
        assert all(np.array_equal(x, y) for x, y in zip(a, b))
    live = bank.state  # views: writing them writes the bank
    live.skipped_time[0] = 0.5
    assert bank.get_state().skipped_time[0] == 0.5


def test_a_batch_larger_than_a_chunk_equals_small_groups_bitwise():
    n, steps = 2 * CHUNK + 100, 4  # more than two chunks of filters per call
    gyr, acc, mag = samples(steps, n, seed=5)
    whole, groups = make_bank("marins", n), make_bank("marins", n)
    rng = np.random.default_rng(9)
    for i in range(steps):
        dt = np.full(n, 1 / RATE)
        q, rate, trace = whole.update(np.arange(n), gyr[i], acc[i], mag[i], dt, np.ones(n, bool))
        order = rng.permutation(n)
        for group in np.array_split(order, 23):
            q1, rate1, trace1 = groups.update(group, gyr[i, group], acc[i, group], mag[i, group], dt[group], np.ones(len(group), bool))
            assert np.array_equal(q1, q[group]) and np.array_equal(rate1, rate[group]) and np.array_equal(trace1, trace[group])


def test_the_public_numpy_fallback_gives_the_same_bits(monkeypatch):
    """Without numpy's private LAPACK module the public wrappers run the same kernels."""
    assert sm._lapack is not None  # this numpy has it: the comparison below means something
    n, steps = 15, 60
    gyr, acc, mag = samples(steps, n, seed=5)
    idx = np.arange(n)

    def run():
        bank = make_bank("marins", n)
        return [bank.update(idx, gyr[i], acc[i], mag[i], np.full(n, 1 / RATE), np.ones(n, dtype=bool))[0].copy()
                for i in range(steps)]

    private = run()
    monkeypatch.setattr(sm, "_lapack", None)
    public = run()
    assert all(np.array_equal(a, b) for a, b in zip(private, public))
    bad = np.stack([np.eye(3), -np.eye(3)])
    lower = sm.cholesky_lower(bad)
    assert np.array_equal(lower[0], np.eye(3)) and np.isnan(lower[1]).all()


def test_solve_is_lapacks_solve():
    """sm.solve is the LAPACK kernel of np.linalg.solve (the same bits), not the elementwise
    elimination (which a later definition of the same name once shadowed it with)."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(50, 4, 4)) + 4.0 * np.eye(4)
    b = rng.normal(size=(50, 4, 1))
    assert np.array_equal(sm.solve(a, b), np.linalg.solve(a, b))
    assert np.allclose(sm.solve_elimination(a, b), np.linalg.solve(a, b), rtol=0, atol=1e-12)


def test_contiguous_slots_step_in_place_and_follow_set_state():
    """Slots a..b-1 in order are stepped in a view of the packed state (no take/put); after
    set_state the views are of the new state, and the result equals the take/put path bitwise."""
    n, steps = 6, 12
    gyr, acc, mag = samples(steps, n, seed=2)
    in_place, gathered = make_bank("marins", n), make_bank("marins", n)
    run = np.arange(1, 5)  # contiguous, in order: the view path
    shuffled = np.array([2, 1, 4, 3])  # the same filters through take/put
    order = np.argsort(shuffled)  # rows of ``shuffled`` in the order of ``run``
    for i in range(steps):
        if i == 6:  # a new state in both: cached views must not write the old array
            state = in_place.get_state()
            state.x[:, 3:] = [1.0, 0.0, 0.0, 0.0]
            in_place.set_state(state)
            gathered.set_state(state)
        a = in_place.update(run, gyr[i, run], acc[i, run], mag[i, run], np.full(4, 1 / RATE), np.ones(4, bool))
        b = gathered.update(shuffled, gyr[i, shuffled], acc[i, shuffled], mag[i, shuffled], np.full(4, 1 / RATE), np.ones(4, bool))
        assert all(np.array_equal(x, y[order]) for x, y in zip(a, b))
    assert np.array_equal(in_place.get_state().pack(), gathered.get_state().pack(), equal_nan=True)  # NaN: field unknown
    assert np.array_equal(in_place.get_state().x[[0, 5]], MarinsState.empty(2, in_place.params).x)  # untouched slots
