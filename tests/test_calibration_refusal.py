"""A calibration refusal is a record of its own: re-estimating a recording that holds one gives the
same orientations and poses as without it (re-estimation and the foot contact act on calibration
records only)."""

from __future__ import annotations

import numpy as np

from margsuit.server.acquisition.simulator import Simulator, SimulatorParams
from margsuit.server.recording.mcap_io import decode_json, message_type_of_key, open_recording
from margsuit.server.recording.reestimate import Reestimation
from margsuit.server.recording.recorder import _File
from margsuit.server.transport import bus, messages
from margsuit.skeleton.calibration import Calibration
from margsuit.skeleton.segments import SEGMENTS

RATE_HZ = 100.0


def write_recording(path: str, with_refusal: bool, with_calibration: bool = True) -> None:
    """Two seconds of the simulated wearer's raw samples, a heading reset at 1 s, and (optionally)
    a refused calibration at 0.5 s and 1.5 s, written through the recorder's file writer."""
    block = Simulator(SimulatorParams(rate_hz=RATE_HZ), seed=3).next_block(int(2.0 * RATE_HZ))
    file = _File(path, {})
    imu = {name: file.channel(bus.imu_key("suit0", name), messages.ImuSample) for name in SEGMENTS}
    calibration = file.channel(bus.calibration_key("suit0"), messages.CalibrationRecord)
    refusals = file.channel(bus.calibration_refusal_key("suit0"), messages.CalibrationRefusal)
    record = Calibration.identity().with_heading_reset(np.tile([0.92388, 0.0, 0.0, 0.38268], (15, 1))).to_dict()
    for row, t_s in enumerate(block.t_s):
        t_ns = 1_000_000_000 + int(round(t_s * 1e9))
        for index, name in enumerate(SEGMENTS):
            sample = messages.ImuSample(t_ns, row, tuple(block.gyr[row, index].tolist()), tuple(block.acc[row, index].tolist()),
                                        tuple(block.mag[row, index].tolist()),
                                        sensor=index)
            file.write(imu[name], t_ns, t_ns, messages.encode(sample))
        if with_calibration and row == 100:
            data = messages.CalibrationRecord(t_ns, row, "heading_reset", record, request_id="viewer-1")
            file.write(calibration, t_ns, t_ns, messages.encode(data))
        if with_refusal and row in (50, 150):
            refusal = messages.CalibrationRefusal(t_ns, row, "npose", "the wearer was moving during the npose: pelvis (7 deg)",
                                                  request_id="viewer-2")
            file.write(refusals, t_ns, t_ns, messages.encode(refusal))
    file.finish()


def reestimated(path: str) -> list:
    """Every re-estimated orientation and pose of a recording, as arrays."""
    with open_recording(path) as recording:
        reestimation = Reestimation.of(recording)
        frames = [reestimation.run(block) for block in recording.blocks()] + [reestimation.finish()]
    columns = ("sample_t_ns", "segment", "q", "cov_trace", "pose_t_ns", "q_E_B", "positions", "angles")
    return [np.concatenate([getattr(frame, name) for frame in frames]) for name in columns]


def same(a: list, b: list) -> bool:
    return all(x.shape == y.shape and np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b))


def test_a_refusal_is_recorded_with_its_schema_and_changes_no_reestimation(tmp_path):
    plain, refused = str(tmp_path / "plain.mcap"), str(tmp_path / "refused.mcap")
    write_recording(plain, with_refusal=False)
    write_recording(refused, with_refusal=True)
    assert message_type_of_key(bus.calibration_refusal_key("suit0")) is messages.CalibrationRefusal
    with open_recording(refused) as recording:
        recording.scan()
        kept = [decode_json(m) for m in recording.messages() if m.topic.endswith("/calibration_refusal")]
    assert [r.reason for r in kept] == ["the wearer was moving during the npose: pelvis (7 deg)"] * 2
    expected, got = reestimated(plain), reestimated(refused)
    assert len(expected[4]) >= 150  # poses
    assert same(got, expected)
    # The recorded calibration does act on the re-estimation: the comparison above can tell.
    write_recording(str(tmp_path / "uncalibrated.mcap"), with_refusal=False, with_calibration=False)
    assert not same(reestimated(str(tmp_path / "uncalibrated.mcap")), expected)
