"""The filters on a real recording: an excerpt of BROAD trial 01 (see tests/data/README-estimator.md)."""

from pathlib import Path

import numpy as np
import pytest

from margsuit.estimator import estimate_recording, make_bank
from margsuit.estimator import quaternion as quat

EXCERPT = Path(__file__).parent / "data" / "broad_01_slow_rotation_excerpt.npz"


@pytest.fixture(scope="module")
def trial():
    with np.load(EXCERPT) as data:
        trial = {key: data[key] for key in data.files}
    trial["time_s"] = np.arange(len(trial["imu_gyr"])) / float(trial["sampling_rate"])
    return trial


def errors_deg(q, trial):
    """Total, heading, inclination error per sample (the BROAD metric's definitions)."""
    e = quat.multiply(q, quat.conjugate(trial["opt_quat"]))
    total = np.degrees(2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1)))
    heading = np.degrees(2 * np.arctan(np.abs(e[:, 3] / e[:, 0])))
    inclination = np.degrees(2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0, 1)))
    return total, heading, inclination


def rmse(values, mask):
    return float(np.sqrt(np.nanmean(values[mask] ** 2)))


@pytest.fixture(scope="module")
def marins(trial):
    return estimate_recording("marins", trial["time_s"], trial["imu_gyr"], trial["imu_acc"], trial["imu_mag"])


def test_marins_tracks_the_optical_truth_in_enu_with_magnetic_north(trial, marins):
    total, heading, inclination = errors_deg(marins.q, trial)
    moving = trial["movement"].astype(bool)
    assert rmse(total, moving) < 3.0  # measured 2.33 (issue 14's defaults)
    assert rmse(inclination, moving) < 0.5  # measured 0.18
    # at rest before the movement the estimate is steady and already right
    rest = ~moving & (np.arange(len(moving)) < np.argmax(moving))
    assert rmse(total, rest) < 4.0
    settled = np.flatnonzero(rest)[int(trial["sampling_rate"]) :]  # after the first second
    steady = quat.angle_between(marins.q[settled][:-1], marins.q[settled][1:])
    assert np.degrees(steady.max()) < 0.05


def test_real_sensor_filter_beats_the_paper_filter_on_real_data(trial, marins):
    paper = estimate_recording("marins-paper", trial["time_s"], trial["imu_gyr"], trial["imu_acc"], trial["imu_mag"])
    moving = trial["movement"].astype(bool)
    assert rmse(errors_deg(marins.q, trial)[0], moving) < 0.5 * rmse(errors_deg(paper.q, trial)[0], moving)


def test_gyroscope_bias_is_learnt_at_rest(trial):
    moving = trial["movement"].astype(bool)
    first_move = np.argmax(moving)
    gyro_at_rest = trial["imu_gyr"][:first_move].mean(axis=0)
    bank = make_bank("marins", 1)
    dt = 1.0 / float(trial["sampling_rate"])
    for i in range(first_move):
        bank.update([0], trial["imu_gyr"][i : i + 1], trial["imu_acc"][i : i + 1], trial["imu_mag"][i : i + 1], [dt], [True])
    bias = bank.get_state().gyroscope_bias[0]
    assert np.linalg.norm(bias - gyro_at_rest) < 0.2 * np.linalg.norm(gyro_at_rest), (bias, gyro_at_rest)


def test_six_axis_mode_keeps_inclination_and_carries_heading_on_the_gyro(trial):
    count = 4000  # the rest and the first 9 s of movement
    part = {key: trial[key][:count] for key in ("time_s", "imu_gyr", "imu_acc", "opt_quat", "movement")}
    result = estimate_recording("marins", part["time_s"], part["imu_gyr"], part["imu_acc"], None)
    total, heading, inclination = errors_deg(result.q, part)
    moving = part["movement"].astype(bool)
    assert rmse(inclination, moving) < 0.5  # measured 0.15
    # heading starts wherever the sensor's x axis points, and then only drifts slowly
    offset = heading[:10].mean()
    assert np.nanmax(np.abs(heading[moving] - offset)) < 10.0


def test_grouping_of_updates_does_not_change_a_single_bit(trial):
    count = 1500
    gyr, acc, mag = trial["imu_gyr"][:count], trial["imu_acc"][:count], trial["imu_mag"][:count]
    dt = np.diff(trial["time_s"][:count], prepend=0.0)  # the intervals estimate_recording uses
    alone = estimate_recording("marins", trial["time_s"][:count], gyr, acc, mag).q
    # the same sensor as filter 2 of a bank of 4, its neighbours fed other (shifted) data,
    # sometimes updated with them and sometimes alone
    bank = make_bank("marins", 4)
    out = np.empty((count, 4))
    rng = np.random.default_rng(0)
    for i in range(count):
        others = [j for j in (0, 1, 3) if rng.random() < 0.7]
        idx = np.array(others[:1] + [2] + others[1:])
        rows = [(i + 37 * j) % count for j in idx]
        rows[list(idx).index(2)] = i
        q, _, _ = bank.update(idx, gyr[rows], acc[rows], mag[rows], np.full(len(idx), dt[i]), np.ones(len(idx), bool))
        out[i] = q[list(idx).index(2)]
    assert np.array_equal(out, alone)
