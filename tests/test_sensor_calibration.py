"""The sensor calibration file and its application: TOML round trip, apply_sensor_calibration,
and the workers applying the calibration a source announces on a real Zenoh bus."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from conftest_browser import wait_until
from margsuit.estimator import make_bank
from margsuit.server.acquisition.sensor_calibration import (
    CalibrationAnnouncer,
    CalibrationsInForce,
    SensorCalibration,
    SensorCorrection,
    apply_sensor_calibration,
)
from margsuit.server.acquisition.simulator import Simulator, SimulatorParams
from margsuit.server.pipeline.worker import Worker
from margsuit.server.transport import bus, messages
from margsuit.skeleton.segments import SEGMENTS

from margsuit.errors import UserError


def calibration_of_truth(seed: int = 0, noise: bool = True) -> SensorCalibration:
    """The exact inverse of a sim:raw suit's errors (what a perfect calibration would hold)."""
    errors = Simulator(SimulatorParams(raw=True, noise=noise), seed=seed).sensor_truth()
    sensors = {
        index: SensorCorrection(
            index=index, segment=name, gyr_offset=errors.gyr_offset[index], acc_offset=errors.acc_offset[index],
            acc_matrix=np.diag(1.0 / errors.acc_scale[index]), mag_hard_iron=errors.hard_iron[index],
            mag_matrix=np.linalg.inv(errors.soft_iron[index]),
        )
        for index, name in enumerate(SEGMENTS)
    }
    return SensorCalibration(sensors, created="2026-12-19T00:00:00+00:00", source="truth", field_ut=50.0)


def test_the_toml_file_round_trips_every_number_and_keeps_refusals(tmp_path):
    calibration = calibration_of_truth()
    refused = SensorCorrection(index=20, segment="head", sensor_id="A7", gyr_offset=np.array([0.01, 0.0, -0.02]),
                               mag_refused="covers 31 % of the sphere", acc_refused="2 distinct still orientations")
    calibration = SensorCalibration({**calibration.sensors, 20: refused}, calibration.created, calibration.source, 50.0)
    path = tmp_path / "cal.toml"
    calibration.to_toml(path)
    assert not (tmp_path / "cal.toml.partial").exists()
    again = SensorCalibration.from_toml(path)
    assert again.id == calibration.id and again.to_dict() == calibration.to_dict()
    assert again.sensors[20].sensor_id == "A7" and again.sensors[20].mag_refused == "covers 31 % of the sphere"
    assert again.refusals() == ["head (20) accelerometer: 2 distinct still orientations",
                                "head (20) magnetometer: covers 31 % of the sphere"]


@pytest.mark.parametrize("text, message", [
    ("not = [toml", "is not valid TOML"),
    ("[calibration]\nversion = 9\n", "not a margsuit sensor calibration"),
    ("[calibration]\nversion = 1\n", "holds no [[sensor]]"),
    ("[calibration]\nversion = 1\n[[sensor]]\nindex = 300\n", "index must be a hub index"),
    ("[calibration]\nversion = 1\n[[sensor]]\nindex = 1\nmag_matrix = [[1, 0], [0, 1]]\n", "sensor 1: mag_matrix must be 3x3"),
    ("[calibration]\nversion = 1\n[[sensor]]\nindex = 1\nacc_matrix = [[0,0,0],[0,1,0],[0,0,1]]\n", "acc_matrix is singular"),
    ("[calibration]\nversion = 1\n[[sensor]]\nindex = 1\n[[sensor]]\nindex = 1\n", "hub index 1 is given twice"),
])
def test_a_bad_file_is_one_clear_error(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(UserError, match=None) as raised:
        SensorCalibration.from_toml(path)
    assert message in str(raised.value) and str(path) in str(raised.value)


def test_apply_is_vectorised_and_undoes_the_simulated_errors():
    calibration = calibration_of_truth(seed=4, noise=False)
    ideal = Simulator(SimulatorParams(noise=False), seed=4).next_block(400)
    raw = Simulator(SimulatorParams(noise=False, raw=True), seed=4).next_block(400)
    for index, name in ((0, "pelvis"), (5, "hand_l"), (14, "foot_r")):
        by_index = apply_sensor_calibration(calibration, index, raw.gyr[:, index], raw.acc[:, index], raw.mag[:, index])
        by_name = apply_sensor_calibration(calibration, name, raw.gyr[:, index], raw.acc[:, index], raw.mag[:, index])
        for corrected, by_segment, true in zip(by_index, by_name, (ideal.gyr, ideal.acc, ideal.mag)):
            np.testing.assert_array_equal(corrected, by_segment)
            np.testing.assert_allclose(corrected, true[:, index], atol=1e-9)
        assert np.abs(raw.mag[:, index] - ideal.mag[:, index]).max() > 5.0  # there was something to undo
    # one call over rows of several sensors equals the calls per sensor
    rows = np.array([3, 9, 3, 14, 0])
    gyr, acc, mag = raw.gyr[0, rows], raw.acc[0, rows], raw.mag[0, rows]
    together = apply_sensor_calibration(calibration, rows.tolist(), gyr, acc, mag)
    for k, index in enumerate(rows):
        alone = apply_sensor_calibration(calibration, int(index), gyr[k], acc[k], mag[k])
        for a, b in zip(together, alone):
            np.testing.assert_allclose(a[k], b[0], rtol=0, atol=1e-12)
    # a sensor the file does not hold, a 6-axis call, NaN rows
    unknown = apply_sensor_calibration(calibration, 99, gyr, acc, mag)
    for a, b in zip(unknown, (gyr, acc, mag)):
        np.testing.assert_array_equal(a, b)
    assert apply_sensor_calibration(calibration, 2, gyr, acc, None)[2] is None
    nan_rows = apply_sensor_calibration(calibration, 2, np.full((2, 3), np.nan), acc[:2], mag[:2])
    assert np.isnan(nan_rows[0]).all() and np.isfinite(nan_rows[1]).all()


def test_a_late_joiner_gets_the_calibration_in_force_from_the_source(endpoint):
    calibration = calibration_of_truth()
    with bus.open_session(listen=[endpoint]) as source_session, bus.open_session(connect=[endpoint], listen=[]) as late:
        announcer = CalibrationAnnouncer(source_session, ["suit0", "suit1"], calibration, "cal.toml")
        try:
            received = CalibrationsInForce(late)  # after the only announcement: the queryable answers it
            try:
                ids = wait_until(received.ids, 10.0, "the calibration from the source's queryable")
                assert set(ids) == announcer.ids() == {f"suit0:{calibration.id}", f"suit1:{calibration.id}"}
            finally:
                received.close()
        finally:
            announcer.close()


def test_the_worker_filters_the_corrected_samples_and_the_imu_stream_stays_raw(endpoint):
    """A real worker on the bus: its orientations are those of a bank fed with the corrected samples."""
    calibration = calibration_of_truth(seed=2)
    block = Simulator(SimulatorParams(raw=True), seed=2).next_block(300)
    segment, index = "forearm_l", 4
    outputs: dict[int, tuple] = {}
    imu_seen: list[messages.ImuSample] = []
    lock = threading.Lock()

    def on_orientation(sample):
        message = messages.decode(messages.Orientation, sample.payload.to_bytes())
        with lock:
            outputs[message.seq] = message.q

    def on_imu(sample):
        with lock:
            imu_seen.append(messages.decode(messages.ImuSample, sample.payload.to_bytes()))

    stop = threading.Event()
    with bus.open_session(listen=[endpoint]) as worker_session, bus.open_session(connect=[endpoint], listen=[]) as source:
        worker = Worker(worker_session, "marins", worker_id="w-test")
        thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        thread.start()
        subscribers = [source.declare_subscriber(bus.orientation_key("suit0", segment), on_orientation),
                       source.declare_subscriber(bus.imu_key("suit0", segment), on_imu)]
        announcer = CalibrationAnnouncer(source, ["suit0"], calibration, "cal.toml")
        status = bus.publisher(source, bus.status_key("suit0"))
        imu = bus.publisher(source, bus.imu_key("suit0", segment))
        worker_status: list = []
        status_sub = source.declare_subscriber("margsuit/suit0/status", lambda s: worker_status.append(
            messages.decode(messages.Status, s.payload.to_bytes())))
        try:
            health = messages.SensorHealth(segment=segment, sensor=index, rate_hz=100.0, received=0, dropped=0)

            def applied():
                status.put(messages.encode(messages.Status(t_ns=time.time_ns(), seq=0, source="sim:raw", sensors=[health])))
                announcer.publish()
                return any(f"suit0:{calibration.id}" in w.sensor_calibrations and w.segments
                           for s in list(worker_status) for w in s.workers) and imu.matching_status.matching

            wait_until(applied, 15.0, "the worker running the segment and applying the calibration")
            t0 = time.time_ns()
            for k in range(len(block.t_s)):
                imu.put(messages.encode(messages.ImuSample(
                    t0 + k * 10_000_000, k, tuple(block.gyr[k, index].tolist()), tuple(block.acc[k, index].tolist()),
                    tuple(block.mag[k, index].tolist()), 0, index)))
            wait_until(lambda: len(outputs) == len(block.t_s), 20.0, "every orientation")
        finally:
            stop.set()
            thread.join(timeout=10)
            for entity in (*subscribers, status_sub, status, imu):
                entity.undeclare()
            announcer.close()
    gyr, acc, mag = apply_sensor_calibration(calibration, index, block.gyr[:, index], block.acc[:, index], block.mag[:, index])
    bank = make_bank("marins", 1)
    expected = np.array([bank.update(np.array([0]), gyr[k:k + 1], acc[k:k + 1], mag[k:k + 1],
                                     np.array([0.01 if k else 0.0]), np.array([True]))[0][0] for k in range(len(gyr))])
    got = np.array([outputs[k] for k in range(len(gyr))])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    # uncorrected, the same filter ends elsewhere: the correction made the difference
    raw_bank = make_bank("marins", 1)
    for k in range(len(gyr)):
        q_raw = raw_bank.update(np.array([0]), block.gyr[k:k + 1, index], block.acc[k:k + 1, index], block.mag[k:k + 1, index],
                                np.array([0.01 if k else 0.0]), np.array([True]))[0][0]
    assert abs(abs(np.dot(q_raw, got[-1])) - 1.0) > 1e-3
    np.testing.assert_array_equal(np.array([s.mag for s in sorted(imu_seen, key=lambda s: s.seq)]), block.mag[:, index])
