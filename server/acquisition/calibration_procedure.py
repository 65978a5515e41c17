"""The guided sensor calibration of a whole suit at once, as a state machine fed with samples.

    still  -> every sensor lies still for ``still_s``: gyroscope offsets, accelerometer check
    turn   -> every sensor is turned through all orientations, pausing a second in several of
              them: magnetometer coverage of the sphere and still orientations, per sensor
    done   -> the fits (sensor_fits), each accepted or refused with its reason

It knows nothing of clocks, buses or terminals: ``feed`` the samples of a sensor, call ``step``
now and then (the phases follow the samples' own time), read ``progress()`` for the display and
``result()`` at the end. ``margsuit calibrate-sensors`` drives it live; the tests and the
benchmark drive it with the simulator's samples directly.
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass

import msgspec
import numpy as np

from margsuit.server.acquisition import sensor_fits as fits
from margsuit.server.acquisition.sensor_calibration import SensorCalibration, SensorCorrection

STILL, TURN, DONE = "still", "turn", "done"
TRIM_S = 0.1  # s dropped at both ends of a still stretch (the motion fading in and out)
ORIENTATION_STILL_S = 0.6  # s of stillness that count as a held orientation
LIVE_MAG_SAMPLES = 1500  # samples the live coverage looks at per sensor (evenly picked)
LIVE_RADIUS_UT = (15.0, 200.0)  # uT, a sphere fit outside this is not yet the earth's field
LIVE_CENTRE_MOVE = 0.1  # share of the radius the live centre may move and keep the cells reached before
COVERAGE_DONE = 0.8  # live coverage at which a sensor needs no more turning (the fit needs MAG_COVERAGE_MIN)

PROMPTS = {
    STILL: "Keep every sensor still (lay them down) for {still_s:g} s",
    TURN: "Turn every sensor slowly through all orientations; pause about a second in at least "
          f"{fits.ACC_ORIENTATIONS_MIN} different ones",
    DONE: "Done",
}


@dataclass(frozen=True)
class ProcedureParams:
    still_s: float = 3.0  # s every sensor must first lie still
    still_timeout_s: float = 30.0  # s after the first sample before turning starts without a still sensor
    turn_timeout_s: float = 120.0  # s of turning after which the fits are made with what there is
    field_ut: float | None = None  # uT, the local field; None: the median size of the suit's fitted ellipsoids


class SensorProgress(msgspec.Struct):
    """What the display shows of one sensor."""

    index: int  # hub index
    segment: str
    samples: int = 0
    still_s: float = 0.0  # s of its current still stretch (still phase)
    gyr_done: bool = False  # its gyroscope offset is measured
    coverage: float = 0.0  # 0..1 of the sphere, live
    covered: list[bool] = []  # per cell of sensor_fits.CELLS
    orientations: int = 0  # distinct still orientations held so far
    needs: str = ""  # what it still needs, "" when nothing


class Progress(msgspec.Struct):
    """``margsuit/<suit>/calibrate_sensors``: the procedure as it goes (JSON; for the page, not recorded)."""

    phase: str  # "still", "turn" or "done"
    prompt: str
    elapsed_s: float  # s of sensor time since the phase began
    timeout_s: float  # s the phase lasts at most
    sensors: list[SensorProgress]
    result: list[str] = []  # one line per sensor once done
    output: str = ""  # the file written, once written; "interrupted" when nothing was

    @property
    def waiting_for(self) -> list[str]:
        return [s.segment for s in self.sensors if s.needs]


def progress_key(suit: str) -> str:
    return f"margsuit/{suit}/calibrate_sensors"


class _Sensor:
    def __init__(self, index: int, segment: str) -> None:
        self.index, self.segment = index, segment
        self.chunks: list[np.ndarray] = []  # (n, 10): t_s, gyr, acc, mag
        self.data = np.zeros((0, 10))
        self.gyr_offset: np.ndarray | None = None
        self.acc_at_rest = math.nan
        self.still_s = 0.0
        self.turn_start = 0  # row where the turning began
        self.coverage = 0.0
        self.covered = np.zeros(len(fits.CELLS), dtype=bool)
        self.still_means: np.ndarray = np.zeros((0, 3))
        self.orientations = 0
        self.acc_shortfall = ""
        self.still = np.zeros(0, dtype=bool)  # per row of data: inside a still stretch
        self.centre: np.ndarray | None = None  # the live coverage's centre estimate (uT)

    def gather(self) -> None:
        """Take in the fed chunks and extend the still mask (only its tail can change)."""
        if not self.chunks:
            return
        old = len(self.data)
        self.data = np.vstack([self.data, *self.chunks])
        self.chunks.clear()
        window = max(2, int(round(fits.STILL_WINDOW_S * self.rate_hz)))
        # A sample's stillness depends on the samples within a window of it: those more than a
        # window before the old end are settled; recompute from two windows before it.
        start = max(0, old - 2 * window)
        fresh = fits.still_mask(self.data[start:, 1:4], self.data[start:, 4:7], self.rate_hz)
        keep = 0 if start == 0 else start + window
        self.still = np.concatenate([self.still[:keep], fresh[keep - start:]])

    @property
    def rate_hz(self) -> float:
        t = self.data[-200:, 0]
        return 1.0 / float(np.median(np.diff(t))) if len(t) > 2 else 100.0


class CalibrationProcedure:
    """The procedure for the sensors of one suit; ``sensors``: hub index -> segment."""

    def __init__(self, sensors: dict[int, str], params: ProcedureParams = ProcedureParams(), source: str = "") -> None:
        self.params = params
        self.source = source
        self.sensors = {index: _Sensor(index, segment) for index, segment in sorted(sensors.items())}
        self.phase = STILL
        self.phase_start_s: float | None = None
        self.now_s = 0.0  # sensor time of the newest sample, s
        self._result: SensorCalibration | None = None

    # ---- input ----

    def feed(self, index: int, t_s, gyr, acc, mag) -> None:
        """Samples of one sensor: times (n,) in s and (n, 3) arrays; mag NaN for a 6-axis sensor."""
        sensor = self.sensors.get(index)
        if sensor is None or self.phase == DONE:
            return
        t_s = np.atleast_1d(np.asarray(t_s, dtype=float))
        mag = np.full((len(t_s), 3), np.nan) if mag is None else np.reshape(mag, (-1, 3))
        rows = np.column_stack([t_s, np.reshape(gyr, (-1, 3)), np.reshape(acc, (-1, 3)), mag])
        sensor.chunks.append(rows)
        self.now_s = max(self.now_s, float(t_s[-1]))
        if self.phase_start_s is None:
            self.phase_start_s = float(t_s[0])

    # ---- the phases ----

    def step(self) -> str:
        """Take in what was fed; move to the next phase when the samples say so. Returns the phase."""
        if self.phase == DONE:
            return DONE
        for sensor in self.sensors.values():
            sensor.gather()
        if self.phase_start_s is None:
            return self.phase
        elapsed = self.now_s - self.phase_start_s
        if self.phase == STILL:
            for sensor in self.sensors.values():
                self._step_still(sensor)
            heard = [s for s in self.sensors.values() if len(s.data)]
            ready = all(s.gyr_offset is not None for s in self.sensors.values())
            if ready or (elapsed >= self.params.still_timeout_s and heard):
                self._begin(TURN)
        elif self.phase == TURN:
            for sensor in self.sensors.values():
                self._step_turn(sensor)
            if all(not self._needs(s) for s in self.sensors.values()) or elapsed >= self.params.turn_timeout_s:
                self.finish()
        return self.phase

    def _begin(self, phase: str) -> None:
        self.phase = phase
        self.phase_start_s = self.now_s
        for sensor in self.sensors.values():
            sensor.turn_start = len(sensor.data)

    def _step_still(self, sensor: _Sensor) -> None:
        if sensor.gyr_offset is not None or len(sensor.data) < 3:
            return
        gyr, acc = sensor.data[:, 1:4], sensor.data[:, 4:7]
        rate = sensor.rate_hz
        mask = sensor.still
        runs = fits.still_runs(mask, 1)
        last = runs[-1] if runs and runs[-1][1] == len(mask) else None
        sensor.still_s = 0.0 if last is None else (last[1] - last[0]) / rate
        if sensor.still_s >= self.params.still_s:
            trim = int(round(TRIM_S * rate))
            rows = slice(last[0] + trim, last[1] - trim)
            sensor.gyr_offset = gyr[rows].mean(axis=0)
            sensor.acc_at_rest = float(np.linalg.norm(acc[rows].mean(axis=0)))

    def _step_turn(self, sensor: _Sensor) -> None:
        data = sensor.data
        if len(data) < 3:
            return
        mag = data[:, 7:10]
        mag = mag[np.isfinite(mag).all(axis=1)]
        if len(mag) >= fits.MAG_SAMPLES_MIN // 2:
            picked = mag[np.linspace(0, len(mag) - 1, min(len(mag), LIVE_MAG_SAMPLES)).astype(int)]
            centre, radius = fits.sphere_fit(picked)
            if not LIVE_RADIUS_UT[0] <= radius <= LIVE_RADIUS_UT[1] or np.ptp(picked, axis=0).max() < radius:
                # Not the earth's field (a still sensor's noise, a sixth of a turn): no centre to take directions from yet.
                sensor.centre, sensor.covered[:] = None, False
            else:
                reached = fits.cell_counts(fits._directions(picked, centre)) >= fits.CELL_SAMPLES
                if sensor.centre is not None and np.linalg.norm(centre - sensor.centre) < LIVE_CENTRE_MOVE * radius:
                    # Cells once reached stay reached while the centre holds (a display that loses ground
                    # while the user turns misleads); the final fit judges the coverage afresh.
                    reached |= sensor.covered
                sensor.centre, sensor.covered = centre, reached
            sensor.coverage = float(np.mean(sensor.covered))
        sensor.still_means = self._still_means(sensor)
        sensor.orientations = len(fits.distinct_orientations(sensor.still_means)) if len(sensor.still_means) else 0
        sensor.acc_shortfall = fits.accelerometer_shortfall(sensor.still_means)

    def _still_means(self, sensor: _Sensor) -> np.ndarray:
        """Mean specific force of every still stretch long enough to count as a held orientation."""
        acc = sensor.data[:, 4:7]
        rate = sensor.rate_hz
        trim = int(round(TRIM_S * rate))
        runs = fits.still_runs(sensor.still, int(round(ORIENTATION_STILL_S * rate)))
        return np.array([acc[a + trim : b - trim].mean(axis=0) for a, b in runs]).reshape(-1, 3)

    def _needs(self, sensor: _Sensor) -> str:
        if self.phase == STILL:
            if not len(sensor.data):
                return "no samples yet"
            return "" if sensor.gyr_offset is not None else "keep still"
        if not len(sensor.data):
            return "no samples"
        if sensor.coverage < COVERAGE_DONE:
            return f"turn it more ({100 * sensor.coverage:.0f} % of the sphere)"
        if sensor.orientations < fits.ACC_ORIENTATIONS_MIN:
            return f"hold it still in more orientations ({sensor.orientations} of {fits.ACC_ORIENTATIONS_MIN})"
        if sensor.acc_shortfall:
            return sensor.acc_shortfall.split(":")[0]  # e.g. "the x axis was not held both up and down"
        return ""

    # ---- output ----

    def progress(self) -> Progress:
        elapsed = 0.0 if self.phase_start_s is None else self.now_s - self.phase_start_s
        timeout = {STILL: self.params.still_timeout_s, TURN: self.params.turn_timeout_s}.get(self.phase, 0.0)
        sensors = [
            SensorProgress(index=s.index, segment=s.segment, samples=len(s.data) + sum(map(len, s.chunks)),
                           still_s=round(s.still_s, 2), gyr_done=s.gyr_offset is not None,
                           coverage=round(s.coverage, 3), covered=s.covered.tolist(), orientations=s.orientations,
                           needs="" if self.phase == DONE else self._needs(s))
            for s in self.sensors.values()
        ]
        lines = [] if self._result is None else [_summary(c) for c in self._result.sensors.values()]
        return Progress(self.phase, PROMPTS[self.phase].format(still_s=self.params.still_s), round(elapsed, 2),
                        timeout, sensors, result=lines)

    def finish(self) -> SensorCalibration:
        """Make the fits with what was fed (at once, whatever the phase) and end the procedure."""
        if self._result is None:
            for sensor in self.sensors.values():
                sensor.gather()
            field_ut = self.params.field_ut
            if field_ut is None:
                # One local field for the whole suit: the median size of the sensors' own ellipsoids.
                sizes = [fit.radius_ut for fit in (self._fit_magnetometer(s, None) for s in self.sensors.values())
                         if fit is not None and not fit.refused]
                field_ut = float(np.median(sizes)) if sizes else None
            corrections = {index: self._fit(sensor, field_ut) for index, sensor in self.sensors.items()}
            fields = [c.mag_field_ut for c in corrections.values() if not c.mag_refused]
            self._result = SensorCalibration(
                corrections,
                created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                source=self.source,
                field_ut=float(np.median(fields)) if fields else math.nan,
            )
            self.phase = DONE
        return self._result

    def result(self) -> SensorCalibration | None:
        return self._result

    def _fit_magnetometer(self, sensor: _Sensor, field_ut: float | None):
        mag = sensor.data[:, 7:10]
        if not len(mag) or not np.isfinite(mag).all(axis=1).any():
            return None
        return fits.fit_ellipsoid(mag, field_ut)

    def _fit(self, sensor: _Sensor, field_ut: float | None) -> SensorCorrection:
        correction = SensorCorrection(index=sensor.index, segment=sensor.segment)
        changes: dict = {}
        if not len(sensor.data):
            return _replace(correction, gyr_refused="no samples", acc_refused="no samples", mag_refused="no samples")
        if sensor.gyr_offset is not None:
            changes.update(gyr_offset=sensor.gyr_offset, acc_at_rest=sensor.acc_at_rest)
        else:
            changes.update(gyr_refused=f"never still for {self.params.still_s:g} s: lay the sensor down and keep it still")
        acc = fits.fit_accelerometer(self._still_means(sensor))
        changes.update(acc_residual=acc.residual, acc_orientations=acc.orientations)
        if acc.refused:
            changes.update(acc_refused=acc.refused)
        else:
            changes.update(acc_offset=acc.offset, acc_matrix=acc.correction)
        fit = self._fit_magnetometer(sensor, field_ut)
        if fit is None:
            changes.update(mag_refused="no magnetometer (a 6-axis sensor)")
        else:
            changes.update(mag_residual_ut=fit.residual_ut, mag_coverage=round(fit.coverage, 3))
            if fit.refused:
                changes.update(mag_refused=fit.refused)
            else:
                changes.update(mag_hard_iron=fit.hard_iron, mag_matrix=fit.correction, mag_field_ut=fit.field_ut)
        return _replace(correction, **changes)


def _replace(correction: SensorCorrection, **changes) -> SensorCorrection:
    import dataclasses

    return dataclasses.replace(correction, **changes)


def _summary(c: SensorCorrection) -> str:
    """One line of what became of a sensor's fits."""
    parts = []
    parts.append(f"gyro {np.degrees(np.linalg.norm(c.gyr_offset)):.2f} deg/s" if not c.gyr_refused
                 else f"gyro REFUSED: {c.gyr_refused}")
    if not c.acc_refused:
        parts.append(f"acc offset {np.linalg.norm(c.acc_offset):.3f} m/s^2, residual {c.acc_residual:.3f} "
                     f"({c.acc_orientations} orientations)")
    else:
        at_rest = f" (reads {c.acc_at_rest:.2f} m/s^2 at rest)" if math.isfinite(c.acc_at_rest) else ""
        parts.append(f"acc REFUSED: {c.acc_refused}{at_rest}")
    if not c.mag_refused:
        parts.append(f"mag hard iron {np.linalg.norm(c.mag_hard_iron):.1f} uT, residual {c.mag_residual_ut:.2f} uT, "
                     f"coverage {100 * c.mag_coverage:.0f} %")
    else:
        parts.append(f"mag REFUSED: {c.mag_refused}")
    return f"{c.segment} ({c.index}): " + "; ".join(parts)
