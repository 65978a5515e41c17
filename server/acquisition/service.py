"""The acquisition service: simulated or serial sensors -> ``margsuit/<suit>/imu/<segment>``.

``run_acquisition`` blocks until ``stop`` is set. It publishes ``Status`` on
``margsuit/<suit>/status`` at once and then at 2 Hz (one SensorHealth per sensor, so that
the worker pool discovers the segments), ``ImuSample`` per sensor sample, and for the
simulator the true orientation as ``Truth`` on ``margsuit/<suit>/truth/<segment>``.
"""

from __future__ import annotations

import collections
import logging
import re
import threading
import time
from dataclasses import dataclass

from margsuit.server.acquisition.channels import (
    STATUS_PERIOD_S,
    declare_channels,
    publish_status,
    undeclare,
)
from margsuit.server.acquisition.health import SATURATION_FLAGS
from margsuit.server.transport import messages
from margsuit.skeleton.segments import SEGMENTS

from margsuit.errors import UserError

log = logging.getLogger("margsuit.acquisition")

DEFAULT_BAUD = 921600  # 15 sensors x 100 Hz of binary frames need ~580 kbit/s
MAX_BAUD = 2**31 - 1  # termios takes the rate as a C int
SIMULATION_BLOCK_S = 0.5  # s of samples simulated per numpy call (the per-call cost dominates small blocks)
MAX_LAG_S = 1.0  # s behind schedule before the simulator drops samples to catch up

_SERIAL = re.compile(r"^serial:(?P<port>[^@]+)(@(?P<baud>[^@]*))?$")


@dataclass(frozen=True)
class SourceSpec:
    """Where samples come from: ``sim``, ``sim:raw``, ``serial:PORT[@BAUD]`` or ``replay:FILE.mcap``."""

    kind: str  # "sim", "serial" or "replay"
    port: str = ""
    baud: int = DEFAULT_BAUD
    path: str = ""
    raw: bool = False  # sim:raw: simulated sensors with uncalibrated errors (simulator.SensorErrors)

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.port}"
        if self.kind == "replay":
            return f"replay:{self.path}"
        return "sim:raw" if self.raw else "sim"


def parse_source_spec(text: str) -> SourceSpec:
    """Parse ``--source``; UserError names a bad or unknown spec."""
    text = text.strip()
    if text == "sim":
        return SourceSpec("sim")
    if text == "sim:raw":
        return SourceSpec("sim", raw=True)
    if text.startswith("serial:"):
        match = _SERIAL.match(text)
        if match is None or not match["port"].strip():
            raise UserError(f"bad source {text!r}: expected serial:PORT[@BAUD], e.g. serial:/dev/ttyUSB0@921600")
        baud_text = match["baud"]
        baud = DEFAULT_BAUD
        if baud_text is not None:
            if not baud_text.isdigit() or not 0 < int(baud_text) <= MAX_BAUD:
                raise UserError(f"bad baud rate {baud_text!r} in {text!r}: expected a positive integer, e.g. @921600")
            baud = int(baud_text)
        return SourceSpec("serial", port=match["port"], baud=baud)
    if text.startswith("replay:"):
        path = text[len("replay:"):]
        if not path:
            raise UserError(f"bad source {text!r}: expected replay:FILE.mcap")
        return SourceSpec("replay", path=path)
    raise UserError(f"unknown source {text!r}: expected sim, sim:raw, serial:PORT[@BAUD] or replay:FILE.mcap")


def default_mapping() -> dict[int, str]:
    """Hub index -> segment in DESIGN.md's order."""
    return dict(enumerate(SEGMENTS))


def parse_mapping(text: str) -> dict[int, str]:
    """``"0=pelvis,2=head"`` (hub index = segment) -> mapping; UserError names a bad entry."""
    mapping: dict[int, str] = {}
    for entry in (part.strip() for part in text.split(",")):
        if not entry:
            continue
        index, equals, segment = entry.partition("=")
        if not equals or not index.strip().isdigit():
            raise UserError(f"sensor mapping entry {entry!r}: expected INDEX=SEGMENT, e.g. 0=pelvis")
        if int(index) in mapping:
            raise UserError(f"sensor mapping: hub index {int(index)} is given twice")
        mapping[int(index)] = segment.strip()
    return check_mapping(mapping)


def check_mapping(mapping: dict[int, str]) -> dict[int, str]:
    """Validate a hub index -> segment mapping; UserError names the problem."""
    seen: dict[str, int] = {}
    for index, segment in mapping.items():
        if not isinstance(index, int) or not 0 <= index <= 255:
            raise UserError(f"sensor mapping: hub index {index!r} is not 0..255")
        if segment not in SEGMENTS:
            raise UserError(f"sensor mapping: unknown segment {segment!r} for hub index {index}; known: {', '.join(SEGMENTS)}")
        if segment in seen:
            raise UserError(f"sensor mapping: segment {segment} is on hub indices {seen[segment]} and {index}")
        seen[segment] = index
    if not mapping:
        raise UserError("sensor mapping is empty")
    return dict(mapping)


def run_acquisition(
    session,
    spec: SourceSpec,
    suits: list[str],
    rate_hz: float,
    seed: int,
    stop: threading.Event,
    mapping: dict[int, str] | None = None,
    simulator_params=None,
) -> None:
    """Publish samples, truth and status until ``stop`` is set.

    ``simulator_params`` (a simulator.SimulatorParams, e.g. with disturbances) overrides the
    simulator's defaults; its rate is replaced by ``rate_hz``.
    """
    if not suits:
        raise UserError("no suit ids given")
    if spec.kind == "sim":
        if not rate_hz > 0:
            raise UserError(f"--rate must be positive (got {rate_hz})")
        if spec.raw:
            import dataclasses

            from margsuit.server.acquisition.simulator import SimulatorParams

            simulator_params = dataclasses.replace(simulator_params or SimulatorParams(), raw=True)
        run_simulation(session, suits, rate_hz, seed, stop, simulator_params)
    elif spec.kind == "serial":
        from margsuit.server.acquisition.serial_source import run_serial

        run_serial(session, spec, suits[0], check_mapping(mapping or default_mapping()), stop)
    else:
        raise UserError(f"source {spec} is not an acquisition source (replay runs in margsuit.server.recording.replay)")


def run_simulation(session, suits: list[str], rate_hz: float, seed: int, stop: threading.Event, params=None) -> None:
    """One simulated person per suit, real-time paced; t_ns is the wall time of the sample's slot.

    Each suit keeps a buffer of simulated rows; after each slot at most one suit's buffer is
    refilled with a block, so the numpy work is spread over the slack between slots.
    """
    import dataclasses

    from margsuit.server.acquisition.simulator import Simulator, SimulatorParams

    segments = dict(enumerate(SEGMENTS))
    params = dataclasses.replace(params or SimulatorParams(), rate_hz=rate_hz)
    simulators = [Simulator(params, seed=seed, person=k) for k in range(len(suits))]
    channels = [declare_channels(session, suit, segments, truth=True) for suit in suits]
    # sim:raw: the sensors' errors too, so that a calibration can be held against them
    error_truth = _SensorTruthPublisher(session, suits, simulators) if params.raw else None
    period_ns = round(1e9 / rate_hz)
    block_size = max(1, round(rate_hz * SIMULATION_BLOCK_S))
    buffers: list[collections.deque] = [collections.deque() for _ in suits]

    def refill(k: int) -> None:
        block = simulators[k].next_block(block_size)
        # Plain lists: per-sample encoding then touches no numpy scalars.
        buffers[k].extend(zip(block.q_E_S.tolist(), block.gyr.tolist(), block.acc.tolist(),
                              block.mag.tolist(), block.flags.tolist()))

    encode = messages.encode
    ImuSample, Truth = messages.ImuSample, messages.Truth
    indices = list(range(len(SEGMENTS)))
    try:
        for k in range(len(suits)):
            refill(k)
        start_wall = time.time_ns()
        start_mono = time.monotonic_ns()
        source = "sim:raw" if params.raw else "sim"
        for suit in channels:
            publish_status(suit, source, [f"simulating {len(SEGMENTS)} {'raw ' if params.raw else ''}sensors at {rate_hz:g} Hz"])
        if error_truth is not None:
            error_truth.publish(start_wall)
        next_status = time.monotonic() + STATUS_PERIOD_S
        sample = 0  # index of the next sample slot
        while not stop.is_set():
            delay = (start_mono + sample * period_ns - time.monotonic_ns()) / 1e9
            if delay > 0 and stop.wait(delay):
                return
            if delay < -MAX_LAG_S:
                # Too far behind real time: drop the missed slots.
                missed = int(-delay * 1e9) // period_ns
                for k, suit in enumerate(channels):
                    from_buffer = min(missed, len(buffers[k]))
                    for _ in range(from_buffer):
                        buffers[k].popleft()
                    simulators[k].skip(missed - from_buffer)
                    for index in indices:
                        suit.health.dropped(index, missed)
                sample += missed
                log.warning("simulator %.2f s behind real time: dropped %d samples per sensor", -delay, missed)
                continue
            t_ns = start_wall + sample * period_ns
            for k, suit in enumerate(channels):
                if not buffers[k]:
                    refill(k)
                q_row, gyr_row, acc_row, mag_row, flags_row = buffers[k].popleft()
                for index, imu, truth, wanted in zip(indices, suit.imu, suit.truth, suit.truth_wanted):
                    imu.put(encode(ImuSample(t_ns, sample, gyr_row[index], acc_row[index], mag_row[index],
                                             flags_row[index], index)))
                    if wanted:
                        truth.put(encode(Truth(t_ns, sample, q_row[index])))
                suit.health.received_all(1, time.monotonic())
                if any(flags_row):
                    for index in indices:
                        if flags_row[index] & SATURATION_FLAGS:
                            suit.health.saturated(index)
            sample += 1
            lowest = min(range(len(buffers)), key=lambda k: len(buffers[k]))
            if len(buffers[lowest]) < block_size:
                refill(lowest)
            now = time.monotonic()
            if now >= next_status:
                next_status = max(next_status + STATUS_PERIOD_S, now)
                for suit in channels:
                    publish_status(suit, source, now=now)
                if error_truth is not None:
                    error_truth.publish(start_wall + sample * period_ns)
    finally:
        undeclare(channels)
        if error_truth is not None:
            error_truth.close()


class _SensorTruthPublisher:
    """``margsuit/<suit>/sensor_truth``: the simulated errors of every sensor (sim:raw)."""

    def __init__(self, session, suits: list[str], simulators) -> None:
        from margsuit.server.acquisition.sensor_calibration import sensor_truth_key
        from margsuit.server.transport import bus

        self.simulators = simulators
        self.publishers = [bus.publisher(session, sensor_truth_key(suit)) for suit in suits]
        self.seq = 0

    def publish(self, t_ns: int) -> None:
        for simulator, publisher in zip(self.simulators, self.publishers):
            errors = simulator.sensor_truth()
            rows = [
                messages.SensorErrorTruth(
                    sensor=index, segment=name, hard_iron=tuple(errors.hard_iron[index].tolist()),
                    soft_iron=[tuple(row) for row in errors.soft_iron[index].tolist()],
                    gyr_offset=tuple(errors.gyr_offset[index].tolist()), acc_offset=tuple(errors.acc_offset[index].tolist()),
                    acc_scale=tuple(errors.acc_scale[index].tolist()),
                )
                for index, name in enumerate(SEGMENTS)
            ]
            publisher.put(messages.encode(messages.SensorTruth(t_ns=t_ns, seq=self.seq, sensors=rows)))
        self.seq += 1

    def close(self) -> None:
        for publisher in self.publishers:
            try:
                publisher.undeclare()
            except Exception:  # the session may be closing already
                pass
