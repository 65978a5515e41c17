"""``margsuit calibrate-sensors`` and ``run --sensor-calibration`` as the user runs them: real
processes on a pseudo-terminal, a real bus, a real MCAP file, held against the simulator's truth."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from mcap.reader import make_reader

from margsuit.estimator import make_bank
from margsuit.estimator import quaternion as quat
from margsuit.server.acquisition.sensor_calibration import SensorCalibration, apply_sensor_calibration
from margsuit.server.acquisition.simulator import Simulator, SimulatorParams
from margsuit.server.transport import messages
from margsuit.skeleton.segments import SEGMENTS

from conftest import run_on_terminal

pytestmark = pytest.mark.slow


def read_recording(path):
    """(metadata, imu, truth, orientation, sensor calibration records) of a margsuit recording."""
    metadata, imu, truth, orientation, records = {}, {}, {}, {}, []
    with open(path, "rb") as file:
        reader = make_reader(file)
        for record in reader.iter_metadata():
            metadata[record.name] = {key: json.loads(value) for key, value in record.metadata.items()}
        for schema, channel, message in reader.iter_messages():
            parts = channel.topic.split("/")
            stream = parts[2]
            if stream == "imu":
                sample = messages.decode(messages.ImuSample, message.data)
                imu.setdefault(parts[3], {})[sample.t_ns] = sample
            elif stream == "truth":
                truth.setdefault(parts[3], {})[json.loads(message.data)["t_ns"]] = json.loads(message.data)["q"]
            elif stream == "orientation":
                sample = messages.decode(messages.Orientation, message.data)
                orientation.setdefault(parts[3], {})[sample.t_ns] = sample.q
            elif stream == "sensor_calibration":
                assert schema.name == "margsuit.SensorCalibrationRecord"
                records.append(messages.decode(messages.SensorCalibrationRecord, message.data))
    return metadata, imu, truth, orientation, records


def heading_error_deg(q, q_true):
    e = quat.multiply(quat.normalize(np.asarray(q)), quat.conjugate(np.asarray(q_true)))
    return np.degrees(2.0 * np.arctan(np.abs(e[..., 3] / e[..., 0])))


def test_calibrate_sensors_then_run_with_the_calibration(tmp_path, endpoint, run_cli):
    path = tmp_path / "cal.toml"
    output, code, _ = run_on_terminal("calibrate-sensors", "--source", "sim:raw", "-o", path, "--headless", timeout_s=150)
    assert code == 0, output
    assert output.index(">>> Keep every sensor still") < output.index(">>> Turn every sensor") < output.index("wrote")
    assert re.search(r"\[turn \d+ s of 120\] \d+/15 sensors done; still to turn: ", output)  # progress, in place
    assert "every fit accepted" in output
    calibration = SensorCalibration.from_toml(path)
    assert calibration.refusals() == [] and sorted(calibration.sensors) == list(range(15))
    # Against the simulated suit's truth (seed 0, as the command's default): still, then the end.
    simulator = Simulator(SimulatorParams(raw=True, calibration_turns="all"), seed=0)
    simulator.next_block(150)
    still = simulator.sensor_truth()
    for index, c in calibration.sensors.items():
        assert np.linalg.norm(c.mag_hard_iron - still.hard_iron[index]) < 1.0
        assert np.abs(np.linalg.inv(c.mag_matrix) - still.soft_iron[index]).max() < 0.02
        assert np.degrees(np.abs(c.gyr_offset - still.gyr_offset[index])).max() < 0.1

    record = tmp_path / "run.mcap"
    result = run_cli("run", "--source", "sim:raw", "--sensor-calibration", str(path), "--headless", "--duration", "8",
                     "--record", str(record), "--listen", endpoint, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"sensor calibration {calibration.id}" in result.stderr
    metadata, imu, truth, orientation, records = read_recording(record)
    # The calibration in force: in the metadata and on its channel, before the first sample.
    assert metadata["sensor_calibration"]["id"] == calibration.id
    assert metadata["sensor_calibration"]["sensor"] == calibration.to_dict()["sensor"]
    assert records and {r.id for r in records} == {calibration.id}
    first_sample = min(min(samples) for samples in imu.values())
    assert records[0].t_ns <= first_sample
    assert SensorCalibration.from_dict(records[0].calibration).to_dict() == calibration.to_dict()
    live, uncorrected, corrected = [], [], []
    for index, segment in enumerate(SEGMENTS):
        times = sorted(set(orientation[segment]) & set(truth[segment]))
        assert len(times) > 500
        q_true = np.array([truth[segment][t] for t in times])
        half = len(times) // 2
        live.append(heading_error_deg([orientation[segment][t] for t in times], q_true)[half:].mean())
        # imu stays raw: re-estimated uncorrected, the recorded samples give the uncalibrated suit
        samples = [imu[segment][t] for t in times]
        gyr, acc, mag = (np.array([getattr(s, name) for s in samples]) for name in ("gyr", "acc", "mag"))
        for target, rows in ((uncorrected, (gyr, acc, mag)),
                             (corrected, apply_sensor_calibration(calibration, index, gyr, acc, mag))):
            bank = make_bank("marins", 1)
            dt = np.diff(np.array(times), prepend=times[0]) * 1e-9
            q = np.array([bank.update(np.array([0]), rows[0][k:k + 1], rows[1][k:k + 1], rows[2][k:k + 1], dt[k:k + 1],
                                      np.array([True]))[0][0] for k in range(len(times))])
            target.append(heading_error_deg(q, q_true)[half:].mean())
    assert np.mean(live) < 3.0, live
    assert np.mean(uncorrected) > 5 * np.mean(live), (uncorrected, live)
    assert np.mean(corrected) == pytest.approx(np.mean(live), abs=0.5)

    # Re-estimated as a file: with the recorded calibration by default, or with the one given.
    for extra, said in (((), "as recorded"), (("--sensor-calibration", str(path)), str(path))):
        again = tmp_path / f"again{len(extra)}.mcap"
        done = run_cli("reestimate", str(record), "-o", str(again), "--no-progress", *extra, timeout=120)
        assert done.returncode == 0, done.stderr[-3000:]
        metadata, _, _, reestimated, _ = read_recording(again)
        assert metadata["reestimation"]["sensor_calibration"] == said
        assert metadata["sensor_calibration"]["sensor"] == calibration.to_dict()["sensor"]
        errors = []
        for segment in SEGMENTS:
            times = sorted(set(reestimated[segment]) & set(truth[segment]))
            q_true = np.array([truth[segment][t] for t in times])
            errors.append(heading_error_deg([reestimated[segment][t] for t in times], q_true)[len(times) // 2:].mean())
        assert np.mean(errors) == pytest.approx(np.mean(live), abs=0.5), (errors, live)


def test_ctrl_c_leaves_no_half_file_and_the_old_one_as_it_was(tmp_path):
    path = tmp_path / "cal.toml"
    path.write_text("old\n")
    output, code, interrupted = run_on_terminal("calibrate-sensors", "--source", "sim:raw", "-o", path, "--headless",
                                                interrupt_at=rb"Turn every sensor", timeout_s=90)
    assert interrupted and code == 130, output
    assert "interrupted: no calibration written" in output and "left as it was" in output
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.toml"]


@pytest.mark.parametrize("args, message", [
    (["calibrate-sensors", "--source", "sim:cooked", "-o", "{tmp}/c.toml"], "unknown source 'sim:cooked'"),
    (["calibrate-sensors", "--source", "replay:x.mcap", "-o", "{tmp}/c.toml"], "needs live sensors"),
    (["calibrate-sensors", "--source", "sim:raw", "-o", "{tmp}/nowhere/c.toml"], "does not exist"),
    (["calibrate-sensors", "--source", "sim:raw", "-o", "{tmp}"], "it is a folder"),
    (["calibrate-sensors", "--source", "serial:{tmp}/no-such-port", "-o", "{tmp}/c.toml"], "no-such-port"),
    (["calibrate-sensors", "--source", "sim:raw", "-o", "{tmp}/c.toml", "--field-ut", "0.5"], "--field-ut"),
    (["calibrate-sensors", "--source", "sim:raw", "-o", "{tmp}/c.toml", "--mapping", "0=nose"], "unknown segment 'nose'"),
    (["run", "--source", "sim:raw", "--headless", "--sensor-calibration", "{tmp}/missing.toml"], "cannot read sensor calibration"),
    (["run", "--source", "sim:raw", "--headless", "--sensor-calibration", "{tmp}/bad.toml"], "not a margsuit sensor calibration"),
    (["run", "--source", "replay:{tmp}/bad.toml", "--headless", "--sensor-calibration", "{tmp}/bad.toml"], "reestimate"),
])
def test_bad_input_is_one_clear_line_and_exit_2(tmp_path, run_cli, args, message):
    (tmp_path / "bad.toml").write_text("[calibration]\nversion = 0\n")
    result = run_cli(*[a.replace("{tmp}", str(tmp_path)) for a in args])
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], result.stderr
    assert not (tmp_path / "c.toml").exists()
