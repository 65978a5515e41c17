"""Heading error of a walking suit: ideal sensors, sim:raw sensors uncalibrated, and calibrated.

The simulated person walks the simulator's program (N-pose, walk, turn, walk back, squat, arms,
turn, rest) for ``--duration`` s; the 15 sensors go through the ``marins`` filter offline
(``make_bank``, one call per sample for all 15). Three suits, same motion, same noise:

    (a) sim       ideal sensors (the simulator's small residual biases only)
    (b) sim:raw   realistic errors: hard iron up to 1.5x the field, soft iron up to 10 %,
                  gyroscope offsets up to 3 deg/s, accelerometer offsets up to 0.3 m/s^2 and
                  scale errors up to 3 %; uncalibrated
    (c) sim:raw   corrected with the calibration of calibrate-sensors (apply_sensor_calibration)

The calibration is the one ``margsuit calibrate-sensors --source sim:raw`` makes: the same
procedure (server/acquisition/calibration_procedure.py) fed offline with the same seed's
calibration routine, or, with ``--calibration FILE.toml``, a file the command wrote (same seed).
Heading error as in bench_estimator_accuracy.py: e = q_est * conj(q_true), 2 atan|e_z / e_w|,
in degrees, its mean over the sensors and the samples after the first ``--settle`` s.
Targets (issue 17): (c) at most 1.2x (a), and (b) at least 5x (c).

    python benchmarks/bench_sensor_calibration.py [--duration 60] [--seed 0] [--calibration FILE.toml]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from margsuit.estimator import make_bank
from margsuit.estimator import quaternion as quat
from margsuit.server.acquisition.calibration_procedure import CalibrationProcedure, ProcedureParams
from margsuit.server.acquisition.sensor_calibration import SensorCalibration, apply_sensor_calibration
from margsuit.server.acquisition.simulator import SimulatedBlock, Simulator, SimulatorParams
from margsuit.skeleton.segments import SEGMENTS

RATE_HZ = 100.0


def simulate(params: SimulatorParams, seed: int, seconds: float) -> SimulatedBlock:
    simulator = Simulator(params, seed=seed)
    return simulator.next_block(int(round(seconds * params.rate_hz)))


def calibrate_offline(seed: int, field_ut: float) -> tuple[SensorCalibration, float]:
    """What calibrate-sensors --source sim:raw does, without the real-time pacing: (calibration, s of routine)."""
    simulator = Simulator(SimulatorParams(rate_hz=RATE_HZ, raw=True, calibration_turns="all"), seed=seed)
    procedure = CalibrationProcedure(dict(enumerate(SEGMENTS)), ProcedureParams(field_ut=field_ut), source="sim:raw")
    block_size = int(RATE_HZ / 2)
    while procedure.step() != "done":
        block = simulator.next_block(block_size)
        for index in range(len(SEGMENTS)):
            procedure.feed(index, block.t_s, block.gyr[:, index], block.acc[:, index], block.mag[:, index])
    return procedure.result(), procedure.now_s


def estimate(gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray) -> np.ndarray:
    """q_E_S (n, 15, 4) of the marins filter, one bank of 15 updated per sample."""
    count, sensors = gyr.shape[:2]
    bank = make_bank("marins", sensors)
    index = np.arange(sensors)
    dt = np.full(sensors, 1.0 / RATE_HZ)
    valid = np.ones(sensors, dtype=bool)
    q = np.empty((count, sensors, 4))
    for k in range(count):
        q[k], _, _ = bank.update(index, gyr[k], acc[k], mag[k], dt if k else np.zeros(sensors), valid)
    return q


def heading_error_deg(q_estimate: np.ndarray, q_truth: np.ndarray) -> np.ndarray:
    e = quat.multiply(quat.normalize(q_estimate), quat.conjugate(q_truth))
    return np.degrees(2.0 * np.arctan(np.abs(e[..., 3] / e[..., 0])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="s of walking session (default 60)")
    parser.add_argument("--seed", type=int, default=0, help="the suit and the person (default 0, as calibrate-sensors)")
    parser.add_argument("--settle", type=float, default=2.0, help="s at the start left out of the mean (default 2)")
    parser.add_argument("--calibration", metavar="FILE.toml", help="a file of calibrate-sensors --source sim:raw --seed SEED")
    args = parser.parse_args()

    started = time.perf_counter()
    field_ut = SimulatorParams().field_ut
    if args.calibration:
        calibration, how = SensorCalibration.from_toml(args.calibration), f"from {args.calibration}"
    else:
        calibration, routine_s = calibrate_offline(args.seed, field_ut)
        how = f"calibrate-sensors' procedure on {routine_s:.0f} s of the sim:raw calibration routine"
    refusals = calibration.refusals()
    print(f"calibration {calibration.id} ({how}); {len(refusals)} fits refused")
    for line in refusals:
        print("  refused:", line)

    ideal = simulate(SimulatorParams(rate_hz=RATE_HZ), args.seed, args.duration)
    raw = simulate(SimulatorParams(rate_hz=RATE_HZ, raw=True), args.seed, args.duration)
    assert np.array_equal(ideal.q_E_S, raw.q_E_S)  # the same motion
    count = len(raw.t_s)
    corrected = [np.empty_like(raw.gyr), np.empty_like(raw.acc), np.empty_like(raw.mag)]
    for index in range(len(SEGMENTS)):
        rows = apply_sensor_calibration(calibration, index, raw.gyr[:, index], raw.acc[:, index], raw.mag[:, index])
        for target, values in zip(corrected, rows):
            target[:, index] = values

    settled = raw.t_s >= args.settle
    results = {}
    for name, (gyr, acc, mag) in {
        "(a) sim, ideal sensors": (ideal.gyr, ideal.acc, ideal.mag),
        "(b) sim:raw, uncalibrated": (raw.gyr, raw.acc, raw.mag),
        "(c) sim:raw, calibrated": tuple(corrected),
    }.items():
        error = heading_error_deg(estimate(gyr, acc, mag), raw.q_E_S)[settled]
        results[name] = float(error.mean())
        per_sensor = error.mean(axis=0)
        print(f"{name:28s} mean heading error {results[name]:7.2f} deg  (sensors {per_sensor.min():.2f}-"
              f"{per_sensor.max():.2f}, p95 {np.percentile(error, 95):.2f})")
    a, b, c = results.values()
    print(f"(c) / (a) = {c / a:.2f}  (target <= 1.2: {'met' if c <= 1.2 * a else 'NOT met'})")
    print(f"(b) / (c) = {b / c:.1f}  (target >= 5: {'met' if b >= 5 * c else 'NOT met'})")
    print(f"{count} samples x 15 sensors x 3 suits, {args.duration:g} s session, seed {args.seed}; "
          f"{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
