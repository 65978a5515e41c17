"""The bank API the worker pool codes against: shapes, batching, determinism, NaN, reset, state."""

import numpy as np
import pytest

from margsuit.estimator import FILTER_NAMES, estimate_recording, make_bank
from margsuit.estimator import quaternion as quat

RATE = 100.0  # Hz


def synthetic_motion(count: int, seed: int = 0):
    """A sensor turning smoothly: ideal gyro, accelerometer and magnetometer plus noise."""
    rng = np.random.default_rng(seed)
    time_s = np.arange(count) / RATE
    rate = np.stack([0.8 * np.sin(0.7 * time_s), 0.5 * np.cos(0.3 * time_s), 0.6 * np.sin(0.2 * time_s + 1)], axis=1)
    q = np.empty((count, 4))
    q[0] = quat.from_axis_angle(np.array([1.0, 2.0, 3.0]), np.array(0.7))
    for i in range(1, count):
        q[i] = quat.normalize(quat.multiply(q[i - 1], quat.from_rotation_vector(rate[i - 1] / RATE)))
    gravity = np.array([0.0, 0.0, 9.81])
    field = np.array([0.0, 20.0, -40.0])
    conj = quat.conjugate(q)
    acc = quat.rotate(conj, gravity) + rng.normal(0, 0.05, (count, 3))
    mag = quat.rotate(conj, field) + rng.normal(0, 0.3, (count, 3))
    gyr = rate + rng.normal(0, 0.005, (count, 3))
    return time_s, gyr, acc, mag, q


def test_filter_names_include_the_default_and_the_paper():
    assert "marins" in FILTER_NAMES and "marins-paper" in FILTER_NAMES


def test_unknown_filter_name_is_refused():
    with pytest.raises(ValueError, match="unknown filter"):
        make_bank("kalman-of-the-future")


@pytest.mark.parametrize("name", ["marins", "marins-paper"])
def test_batch_equals_loop_of_single_updates_bitwise(name):
    n, steps = 5, 60
    sensors = [synthetic_motion(steps, seed) for seed in range(n)]
    batch = make_bank(name, n)
    single = make_bank(name, n)
    rng = np.random.default_rng(1)
    for i in range(steps):
        idx = rng.permutation(n)[: rng.integers(1, n + 1)]
        gyr = np.stack([sensors[j][1][i] for j in idx])
        acc = np.stack([sensors[j][2][i] for j in idx])
        mag = np.stack([sensors[j][3][i] for j in idx])
        dt = np.full(len(idx), 1.0 / RATE)
        valid = np.ones(len(idx), bool)
        q, rate, trace = batch.update(idx, gyr, acc, mag, dt, valid)
        for row, j in enumerate(idx):
            q1, rate1, trace1 = single.update(np.array([j]), gyr[row : row + 1], acc[row : row + 1], mag[row : row + 1], dt[:1], valid[:1])
            assert np.array_equal(q1[0], q[row]) and np.array_equal(rate1[0], rate[row]) and trace1[0] == trace[row]
    assert q.shape == (len(idx), 4) and rate.shape == (len(idx), 3) and trace.shape == (len(idx),)


def test_estimate_recording_tracks_synthetic_motion_and_passes_nan_rows():
    time_s, gyr, acc, mag, truth = synthetic_motion(600)
    gyr[300:305] = np.nan
    result = estimate_recording("marins", time_s, gyr, acc, mag)
    assert np.isnan(result.q[300:305]).all()
    finite = np.isfinite(result.q[:, 0])
    assert finite.sum() == 595
    error = np.degrees(quat.angle_between(result.q[finite], truth[finite]))
    assert np.median(error) < 2.0, np.median(error)


def test_reset_restarts_from_the_next_sample_and_state_round_trips():
    time_s, gyr, acc, mag, truth = synthetic_motion(200)
    bank = make_bank("marins", 2)
    for i in range(100):
        bank.update(np.array([0, 1]), gyr[i].repeat(2).reshape(3, 2).T, np.tile(acc[i], (2, 1)), np.tile(mag[i], (2, 1)), np.full(2, 0.01), np.ones(2, bool))
    saved = bank.get_state()
    first = [bank.update(np.array([0, 1]), np.tile(gyr[i], (2, 1)), np.tile(acc[i], (2, 1)), np.tile(mag[i], (2, 1)), np.full(2, 0.01), np.ones(2, bool))[0] for i in range(100, 150)]
    bank.set_state(saved)
    again = [bank.update(np.array([0, 1]), np.tile(gyr[i], (2, 1)), np.tile(acc[i], (2, 1)), np.tile(mag[i], (2, 1)), np.full(2, 0.01), np.ones(2, bool))[0] for i in range(100, 150)]
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    bank.reset([1])
    assert not bank.state.initialised[1] and bank.state.initialised[0]
    q, _, _ = bank.update(np.array([1]), gyr[150:151], acc[150:151], mag[150:151], np.array([5.0]), np.ones(1, bool))
    assert np.degrees(quat.angle_between(q[0], truth[150])) < 5.0


def test_a_nan_sample_is_the_same_as_a_missing_sample_with_a_longer_interval():
    time_s, gyr, acc, mag, truth = synthetic_motion(300)
    gyr_gap = gyr.copy()
    gyr_gap[100:110] = np.nan
    with_nan = estimate_recording("marins", time_s, gyr_gap, acc, mag).q
    keep = np.isfinite(gyr_gap[:, 0])
    without = estimate_recording("marins", time_s[keep], gyr[keep], acc[keep], mag[keep]).q
    assert np.isnan(with_nan[~keep]).all()
    assert np.allclose(with_nan[keep], without, rtol=0, atol=1e-12)


def test_a_long_gap_grows_the_covariance_and_the_filter_recovers():
    time_s, gyr, acc, mag, truth = synthetic_motion(600)
    bank = make_bank("marins", 1)
    traces = []
    for i in range(600):
        dt = 2.0 if i == 300 else 0.01  # two seconds without samples before sample 300
        q, _, trace = bank.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1], [dt], [True])
        traces.append(trace[0])
    assert traces[300] > traces[299] and np.isfinite(traces).all()
    assert np.degrees(quat.angle_between(q[0], truth[-1])) < 3.0


def test_mag_invalid_rows_do_not_use_the_magnetometer():
    time_s, gyr, acc, mag, truth = synthetic_motion(200)
    bank_a = make_bank("marins", 1)
    bank_b = make_bank("marins", 1)
    for i in range(200):
        wrong = mag[i : i + 1] * -3.0  # garbage field, flagged invalid after the first sample
        qa, _, _ = bank_a.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1] if i == 0 else wrong, [0.01], [i == 0])
        qb, _, _ = bank_b.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1] if i == 0 else np.full((1, 3), np.nan), [0.01], [i == 0])
        assert np.array_equal(qa, qb)


@pytest.mark.parametrize("name", ["marins", "marins-paper"])
@pytest.mark.parametrize("unusable_run", [False, True])
def test_after_more_than_a_minute_without_a_sample_the_filter_starts_afresh(name, unusable_run):
    """Gaps of any length (a recording paused for days: 1e7 s overflowed the covariance) or a
    long run of unusable samples: the next sample initialises the filter as a first one does."""
    time_s, gyr, acc, mag, truth = synthetic_motion(200)
    fresh = make_bank(name, 1)
    first = fresh.update([0], gyr[150:151], acc[150:151], mag[150:151], np.array([0.0]), np.ones(1, bool))
    bank = make_bank(name, 1)
    for i in range(50):  # half a second: no rest long enough for a gyroscope bias
        bank.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1], np.array([0.01]), np.ones(1, bool))
    if unusable_run:
        nan = np.full((1, 3), np.nan)
        for _ in range(70):  # 70 s of NaN samples
            assert np.isnan(bank.update([0], nan, acc[:1], mag[:1], np.array([1.0]), np.ones(1, bool))[0]).all()
        gap = np.array([1.0])
    else:
        gap = np.array([1e7])
    with np.errstate(all="raise"):  # no overflow on the way
        q, rate, trace = bank.update([0], gyr[150:151], acc[150:151], mag[150:151], gap, np.ones(1, bool))
    np.testing.assert_allclose(q, first[0], rtol=0, atol=1e-12)
    assert np.isfinite(rate).all() and np.isfinite(trace).all()
    # ... and tracks on from there.
    for i in range(151, 200):
        q, _, _ = bank.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1], np.array([0.01]), np.ones(1, bool))
    assert np.isfinite(q).all()
    if name == "marins":
        assert np.degrees(quat.angle_between(q[0], truth[199])) < 5.0
