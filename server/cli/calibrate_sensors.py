"""margsuit calibrate-sensors: the guided gyroscope, accelerometer and magnetometer calibration of
every sensor of a suit at once, written to a TOML file for ``run --sensor-calibration``.

The source (``sim:raw``: a simulated wearer who follows the prompts; ``serial:PORT``: a hub)
publishes its samples on a Zenoh session of this process; the procedure
(server/acquisition/calibration_procedure.py) reads them from it, says on the terminal and on
``margsuit/<suit>/calibrate_sensors`` (which the page of web/sensor_calibration.py shows) what
to do and how far every sensor is, and at the end fits every sensor. The file is written whole
at the end or not at all (Ctrl-C: exit 130, an existing file is left as it was). Exit 0 when
every fit was accepted, 1 when a fit was refused (the file holds the others and the reasons).
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import sys
import threading
import time

from margsuit.server.pipeline.config import check_writable

from margsuit.errors import UserError

log = logging.getLogger("margsuit.calibrate")

INTERRUPTED_EXIT = 130
STEP_PERIOD_S = 0.5  # s between steps of the procedure (and progress messages)
PLAIN_PROGRESS_S = 5.0  # s between progress lines when the output is not a terminal


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", required=True,
                        help="sim:raw (a simulated wearer with uncalibrated sensors), sim, or serial:PORT[@BAUD]")
    parser.add_argument("-o", "--output", required=True, metavar="FILE.toml", help="the calibration file to write")
    parser.add_argument("--mapping", metavar="INDEX=SEGMENT,...",
                        help="serial source: which hub index is on which segment (default: DESIGN.md's order)")
    parser.add_argument("--field-ut", type=float, metavar="UT",
                        help="local magnetic field strength, uT (e.g. from the World Magnetic Model); default: the "
                             "simulator's field for a simulated source, else the median size of the suit's fitted ellipsoids")
    parser.add_argument("--still", type=float, default=3.0, metavar="S",
                        help="s every sensor must first lie still (default 3)")
    parser.add_argument("--timeout", type=float, default=120.0, metavar="S",
                        help="s of turning after which the fits are made with what there is (default 120)")
    parser.add_argument("--rate", type=float, default=100.0, help="simulator sample rate, Hz (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0; the same seed is the same suit)")
    parser.add_argument("--headless", action="store_true", help="no browser page, the terminal only")
    parser.add_argument("--host", default="127.0.0.1", help="page host (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="page http port (default 8080)")


def main(args: argparse.Namespace) -> int:
    from margsuit.server.acquisition.calibration_procedure import ProcedureParams
    from margsuit.server.acquisition.service import (
        default_mapping,
        parse_mapping,
        parse_source_spec,
    )

    spec = parse_source_spec(args.source)
    if spec.kind == "replay":
        raise UserError("calibrate-sensors needs live sensors: --source sim:raw, sim or serial:PORT")
    mapping = parse_mapping(args.mapping) if args.mapping else default_mapping()
    check_writable(args.output, "write")
    if spec.kind == "serial":
        from margsuit.server.acquisition.serial_source import check_port

        check_port(spec.port)
    if not args.rate > 0:
        raise UserError(f"--rate must be positive (got {args.rate})")
    if args.field_ut is not None and not 5.0 <= args.field_ut <= 200.0:
        raise UserError(f"--field-ut must be the local field in uT, 5..200 (the earth's is 25-65; got {args.field_ut})")
    if not args.still > 0 or not args.timeout > 0:
        raise UserError("--still and --timeout must be positive")
    if not args.headless:
        from margsuit.server.pipeline.config import check_http_port

        check_http_port(args.host, args.port)
    field_ut = args.field_ut
    if field_ut is None and spec.kind == "sim":
        from margsuit.server.acquisition.simulator import SimulatorParams

        field_ut = SimulatorParams().field_ut  # the simulated place's local field, as a user looks theirs up
    params = ProcedureParams(still_s=args.still, turn_timeout_s=args.timeout, field_ut=field_ut)
    if not args.verbose:
        # The sensors' comings and goings are the acquisition's log; the prompts and progress are ours.
        logging.getLogger("margsuit.acquisition").setLevel(logging.WARNING)
    return Calibrate(args, spec, mapping, params).run()


class Calibrate:
    """One run of the command: source thread, procedure, terminal, page."""

    def __init__(self, args, spec, mapping: dict[int, str], params) -> None:
        from margsuit.server.acquisition.calibration_procedure import (
            CalibrationProcedure,
        )

        self.args, self.spec, self.mapping = args, spec, mapping
        self.suit = "suit0"
        self.procedure = CalibrationProcedure(mapping, params, source=str(spec))
        self.inbox: collections.deque = collections.deque()
        self.stop = threading.Event()
        self.source_error: BaseException | None = None
        self.terminal = TerminalDisplay(sys.stdout)

    def run(self) -> int:
        from margsuit.server.transport import bus

        with bus.open_session(listen=[]) as session:
            page = None
            subscriber = bus.subscriber(session, f"margsuit/{self.suit}/imu/*", self._on_sample)
            progress = bus.publisher(session, _progress_key(self.suit))
            source = threading.Thread(target=self._source, args=(session,), name="margsuit-source", daemon=True)
            seq = 0
            try:
                if not self.args.headless:
                    from margsuit.web.sensor_calibration import SensorCalibrationPage

                    page = SensorCalibrationPage(session, self.suit, host=self.args.host, port=self.args.port)
                    page.start()
                    self.terminal.line(f"calibration page on {page.url}")
                source.start()
                field = self.procedure.params.field_ut
                self.terminal.line(f"calibrating {len(self.mapping)} sensors from {self.spec} (local field "
                                   f"{f'{field:g} uT' if field else 'from the fits'}); Ctrl-C stops without writing "
                                   f"{self.args.output}")
                phase = None
                while True:
                    if self.stop.wait(STEP_PERIOD_S) or self.source_error is not None:
                        break
                    self._drain()
                    now_phase = self.procedure.step()
                    state = self.procedure.progress()
                    if now_phase != phase:
                        phase = now_phase
                        self.terminal.prompt(state.prompt)
                    if now_phase == "done":
                        break
                    self.terminal.progress(state)
                    progress.put(_encode(state, seq))
                    seq += 1
                if self.source_error is not None:
                    raise self.source_error
                calibration = self.procedure.result()
                if calibration is None:
                    raise UserError(f"{self.spec} stopped before the calibration finished: nothing written")
                calibration.to_toml(self.args.output)
                state = self.procedure.progress()
                state.output = self.args.output
                progress.put(_encode(state, seq))
                for line in state.result:
                    self.terminal.line("  " + line)
                refusals = calibration.refusals()
                self.terminal.line(f"wrote {self.args.output} ({len(calibration.sensors)} sensors, id {calibration.id})"
                                   + (f"; {len(refusals)} fits refused, not applied:" if refusals else "; every fit accepted"))
                for line in refusals:
                    self.terminal.line("  refused: " + line)
                if refusals:
                    self.terminal.line(f"apply it with: margsuit run --sensor-calibration {self.args.output} "
                                       "(refused parts stay uncorrected); or calibrate again")
                else:
                    self.terminal.line(f"apply it with: margsuit run --sensor-calibration {self.args.output}")
                if page is not None:
                    page.wait_shown(seq)
                return 1 if refusals else 0
            except KeyboardInterrupt:
                self.terminal.line(f"interrupted: no calibration written ({self.args.output} "
                                   f"{'left as it was' if os.path.exists(self.args.output) else 'not created'})")
                try:
                    state = self.procedure.progress()
                    state.output = "interrupted"
                    progress.put(_encode(state, seq))
                except Exception:
                    pass
                return INTERRUPTED_EXIT
            finally:
                self.stop.set()
                source.join(timeout=5.0) if source.is_alive() else None
                subscriber.undeclare()
                progress.undeclare()
                if page is not None:
                    page.close()

    def _source(self, session) -> None:
        from margsuit.server.acquisition.service import run_acquisition

        params = None
        if self.spec.kind == "sim":
            from margsuit.server.acquisition.simulator import SimulatorParams

            # The simulated wearer follows the prompts: still first, then every sensor turned.
            params = SimulatorParams(raw=self.spec.raw, calibration_turns="all")
        try:
            run_acquisition(session, self.spec, [self.suit], self.args.rate, self.args.seed, self.stop,
                            mapping=self.mapping, simulator_params=params)
        except BaseException as error:  # noqa: BLE001 - handed to the main thread, which raises it
            self.source_error = error
        finally:
            if not self.stop.is_set() and self.source_error is None:
                self.source_error = UserError(f"{self.spec} stopped before the calibration finished: nothing written")

    def _on_sample(self, sample) -> None:
        self.inbox.append(sample.payload.to_bytes())

    def _drain(self) -> None:
        import numpy as np
        from margsuit.server.transport import messages

        rows: dict[int, list] = {}
        while self.inbox:
            try:
                s = messages.decode(messages.ImuSample, self.inbox.popleft())
            except Exception:
                continue
            mag = s.mag if s.mag is not None and not s.flags & messages.FLAG_MAG_INVALID else (np.nan,) * 3
            rows.setdefault(s.sensor, []).append((s.t_ns * 1e-9, *s.gyr, *s.acc, *mag))
        for index, values in rows.items():
            data = np.array(values)
            self.procedure.feed(index, data[:, 0], data[:, 1:4], data[:, 4:7], data[:, 7:10])


def _progress_key(suit: str) -> str:
    from margsuit.server.acquisition.calibration_procedure import progress_key

    return progress_key(suit)


def _encode(state, seq: int) -> bytes:
    import msgspec

    return msgspec.json.encode(state)


class TerminalDisplay:
    """Prompts as lines; progress as one line rewritten in place on a terminal, every few seconds elsewhere."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self._open_line = False
        self._last_plain = 0.0

    def line(self, text: str) -> None:
        if self._open_line:
            self.stream.write("\n")
            self._open_line = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def prompt(self, text: str) -> None:
        self.line(f">>> {text}")

    def progress(self, state) -> None:
        text = progress_line(state)
        if self.tty:
            width = max(20, os.get_terminal_size(self.stream.fileno()).columns - 1) if self.tty else 200
            self.stream.write("\r" + text[:width].ljust(width))
            self.stream.flush()
            self._open_line = True
        elif time.monotonic() - self._last_plain >= PLAIN_PROGRESS_S:
            self._last_plain = time.monotonic()
            self.line(text)


def progress_line(state) -> str:
    """'[turn 12 s of 120] 11/15 sensors done; still to turn: head 45 %, hand_l 30 %'."""
    sensors = state.sensors
    ready = sum(1 for s in sensors if not s.needs)
    head = f"[{state.phase} {state.elapsed_s:.0f} s of {state.timeout_s:.0f}] {ready}/{len(sensors)} sensors done"
    waiting = [s for s in sensors if s.needs]
    if not waiting:
        return head
    more = f", and {len(waiting) - 6} more" if len(waiting) > 6 else ""
    waiting = waiting[:6]
    if state.phase == "still":
        return head + "; still moving: " + ", ".join(f"{s.segment} {s.still_s:.1f} s" for s in waiting) + more
    return head + "; still to turn: " + ", ".join(
        f"{s.segment} {100 * s.coverage:.0f} %" + (f" ({s.orientations} held)" if s.coverage >= 0.8 else "")
        for s in waiting) + more
