"""The stage processes of a run: each one Zenoh session (connected to the run's endpoint) doing one
job (source, worker, pose service, recorder), announced by a liveliness token once it is ready.
A stage ignores Ctrl-C and SIGTERM: the supervisor stops the stages in order."""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import signal
import socket
import sys
import threading
import time
from typing import Any, Callable

from margsuit.server.pipeline import scheduling
from margsuit.server.pipeline.config import DEFAULT_LISTEN, RunConfig, load_body_and_calibration
from margsuit.server.transport import bus, messages
from margsuit.server.transport.security import PLAIN, BusSecurity

from margsuit.errors import UserError

log = logging.getLogger("margsuit.run")

STAGE_TOKENS = "margsuit/@pool/stage/*"


FREEZE_AFTER_S = (2.0, 8.0)  # s after a stage starts, see _keep_collections_short  # after the source stops, time for the last samples to reach the pose and the file


USER_ERROR_EXIT = 2  # a stage that stopped on a UserError exits with this (the command line's code for one)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class SharedFlag:
    """A flag shared between the parent and its stage processes (stop requests, readiness).

    A multiprocessing.Event cannot be used for this: setting it waits for every process asleep
    in ``wait()`` to wake, so a process killed (kill -9, or SIGTERM from ``timeout``) while
    waiting would hang the one that sets it. This is one shared byte, read without a lock; seen
    from a stage, it is also set when the parent is gone. Same interface as threading.Event.
    """

    POLL_S = 0.02

    def __init__(self, context) -> None:
        self._flag = context.RawValue("b", 0)
        self._parent = os.getpid()

    def set(self) -> None:
        self._flag.value = 1

    def is_set(self) -> bool:
        if self._flag.value:
            return True
        # In a stage: a parent that died (kill -9) never sets the flag; stop anyway.
        return os.getpid() != self._parent and os.getppid() != self._parent

    def wait(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.is_set():
            remaining = self.POLL_S if deadline is None else min(self.POLL_S, deadline - time.monotonic())
            if remaining <= 0:
                return False
            time.sleep(remaining)
        return True


def stage_listen_endpoint(endpoint: str) -> str:
    """Where a stage listens: on the interface of the run's own endpoint, any port.

    Peers tell each other their listening locators (gossip) and then connect directly; a stage
    that listened on loopback only would be unreachable from a worker on another machine.
    """
    protocol, _, address = endpoint.partition("/")
    host = address.rpartition(":")[0] or "127.0.0.1"
    return f"{protocol}/{host}:0"


def stage_token(name: str) -> str:
    return f"margsuit/@pool/stage/{name}"


def stage_main(name: str, target: Callable[..., None], kwargs: dict[str, Any], stop, ready, verbose: bool,
           policy: str = "normal") -> None:
    """Entry of every stage process: Ctrl-C and SIGTERM go to the parent, which stops us in order."""
    got = scheduling.apply(policy)  # before any thread is started, so that all of them inherit it
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # discards one held since the start
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # blocked by the parent for our start-up
    _keep_collections_short()
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format=f"%(asctime)s %(levelname)s {name}: %(message)s",
        datefmt="%H:%M:%S",
    )
    if got != policy:
        logging.getLogger(f"margsuit.{name}").warning("%s: asked for %s scheduling, runs at %s", name, policy, got)
    try:
        target(stop=stop, ready=ready, **kwargs)
    except UserError as error:
        # The user's mistake (a serial port that went away or cannot be opened): one line, no traceback.
        print(f"margsuit run: error: {error}", file=sys.stderr, flush=True)
        sys.exit(USER_ERROR_EXIT)
    except Exception:
        logging.getLogger(f"margsuit.{name}").exception("%s stopped on an error", name)
        raise


def _keep_collections_short() -> None:
    """Move what a stage set up into the permanent GC generation once it has started.

    A full collection over the modules and buffers of a stage takes 10-20 ms here, long enough to
    show up in the pipeline's p99 latency; frozen objects are not scanned again. Called twice,
    after start-up and once the stage runs, since stages import and allocate lazily.
    """
    for delay_s in FREEZE_AFTER_S:
        timer = threading.Timer(delay_s, gc.freeze)
        timer.daemon = True
        timer.start()


@contextlib.contextmanager
def stop_signals_held_for_children():
    """Processes started inside hold Ctrl-C and SIGTERM until ``stage_main`` ignores them.

    A terminal's Ctrl-C (and ``timeout``, a service manager) signals the whole process group; a
    stage still importing when it came died with a KeyboardInterrupt traceback (or silently, on
    SIGTERM). The signal mask of this thread is inherited through the spawn's fork and exec: the
    stage starts with them blocked, so they wait, and ``stage_main`` discards them. Only this thread
    blocks them meanwhile: a signal for this process is taken by one of its other threads and
    its Python handler still runs. Multiprocessing's resource tracker, started with the first
    process, unblocks them when it has started: it is started first, outside.
    """
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)


def _announce(session, name: str, ready):
    token = session.liveliness().declare_token(stage_token(name))
    if ready is not None:
        ready.set()
    return token


def source_stage(config: RunConfig, connect: list[str], listen: list[str], wait_for: list[str], stop, ready,
                 estimators_timeout_s: float | None = 10.0) -> None:
    """Publish the samples of ``config.source`` once the stages in ``wait_for`` and the workers are up."""
    from margsuit.server.acquisition.service import (
        default_mapping,
        parse_mapping,
        parse_source_spec,
        run_acquisition,
    )

    from margsuit.server.pipeline.config import load_sensor_calibration

    parsed = parse_source_spec(config.source)
    mapping = parse_mapping(config.mapping) if config.mapping else None
    suits, calibrate = config.suit_ids, config.calibrate
    sensor_calibration = load_sensor_calibration(config.sensor_calibration)
    announcer = None
    with bus.open_session(connect=connect, listen=listen, security=config.security()) as session:
        _wait_for_tokens(session, wait_for, stop, timeout_s=15.0)
        if sensor_calibration is not None and parsed.kind != "replay":
            from margsuit.server.acquisition.sensor_calibration import CalibrationAnnouncer

            # Announced before the first sample; the workers apply it on the way into the filters.
            announcer = CalibrationAnnouncer(session, suits, sensor_calibration, config.sensor_calibration)
            announcer.publish()
            log.info("sensor calibration %s from %s in force (%d sensors)", sensor_calibration.id,
                     config.sensor_calibration, len(sensor_calibration.sensors))
        if parsed.kind != "replay":
            segments = list((mapping if parsed.kind == "serial" and mapping else default_mapping()).values())
            endpoint = connect[0].replace("0.0.0.0", "<this machine's address>")
            if config.credentials:
                endpoint += " --credentials <the studio's worker folder>"
            _wait_for_estimators(session, suits, segments, stop, timeout_s=estimators_timeout_s, endpoint=endpoint,
                                 announcer=announcer)
        token = _announce(session, "source", ready)
        try:
            if parsed.kind == "replay":
                from margsuit.server.recording.replay import run_replay

                run_replay(session, parsed.path, speed=config.speed, loop=config.loop, stop=stop)
            else:
                # The simulated wearer holds the second pose that a two-pose calibration asks for.
                second = calibrate.partition("+")[2] if calibrate else ""
                params = None
                if second and parsed.kind == "sim":
                    from margsuit.server.acquisition.simulator import SimulatorParams

                    params = SimulatorParams(second_pose=second)
                run_acquisition(session, parsed, suits, config.rate_hz, config.seed, stop, mapping=mapping, simulator_params=params)
        finally:
            token.undeclare()
            if announcer is not None:
                announcer.close()


def worker_stage(config: RunConfig, index: int, connect: list[str], listen: list[str], stop, ready) -> None:
    from margsuit.server.pipeline.worker import Worker

    with bus.open_session(connect=connect, listen=listen, security=config.security()) as session:
        worker = Worker(session, config.filter_name, worker_id=f"{socket.gethostname()}-w{index}-{os.getpid()}",
                        unique_check=False)  # a pid in the id: unique
        token = _announce(session, f"worker{index}", ready)
        try:
            worker.run(stop)
        finally:
            token.undeclare()


def pose_stage(config: RunConfig, connect: list[str], listen: list[str], stop, ready) -> None:
    from margsuit.server.pipeline.pose_service import PoseService

    body, calibration = load_body_and_calibration(config.body, config.height_m, config.calibration)
    with bus.open_session(connect=connect, listen=listen, security=config.security()) as session, PoseService(
        session, body, calibration, calibrate_at_start=config.calibrate, calibration_path=config.calibration, root=config.root
    ):
        token = _announce(session, "pose", ready)
        stop.wait()
        token.undeclare()


def recorder_stage(path: str | None, metadata: dict, connect: list[str], listen: list[str], stop, ready,
                   security: BusSecurity = PLAIN, record_dir: str | None = None) -> None:
    from margsuit.server.recording.recorder import RecorderService

    with bus.open_session(connect=connect, listen=listen, security=security) as session, \
            RecorderService(session, path, metadata, record_dir=record_dir):
        token = _announce(session, "recorder", ready)
        stop.wait()
        token.undeclare()


def _wait_for_estimators(session, suits: list[str], segments: list[str], stop, timeout_s: float | None,
                         endpoint: str = DEFAULT_LISTEN, announcer=None) -> None:
    """Announce the expected sensors and wait until workers report running each of them.

    Workers learn the sensors from status messages and subscribe then; without this wait the
    first samples of a session would reach the recorder but not the filters. A matching
    subscriber alone does not show it: the recorder's ``margsuit/**`` matches every key. So this
    waits for the workers' own status (their segments) and for their subscriptions to reach us.
    ``timeout_s=None`` (``--workers 0``): wait for remote workers as long as it takes, saying so.
    ``announcer`` (a sensor calibration in force): also until every worker says it applies it,
    announcing it again meanwhile (once a second), so that no sample is filtered uncorrected.
    """
    from margsuit.server.transport.messages import SensorHealth, Status

    expected = {f"{suit}/{name}" for suit in suits for name in segments}
    running: dict[str, set[str]] = {}  # worker -> the segments its last status names
    applying: dict[str, set[str]] = {}  # worker -> the sensor calibrations it applies
    wanted_calibrations = announcer.ids() if announcer is not None else set()
    next_announcement = time.monotonic() + 1.0

    def on_status(sample) -> None:
        try:
            status = messages.decode(Status, sample.payload.to_bytes())
        except Exception:
            return
        for health in status.workers:
            running[health.worker] = set(health.segments)
            applying[health.worker] = set(health.sensor_calibrations)

    status_sub = session.declare_subscriber("margsuit/*/status", on_status)
    status_publishers = {suit: bus.publisher(session, bus.status_key(suit)) for suit in suits}
    probes = [bus.publisher(session, bus.imu_key(suit, name)) for suit in suits for name in segments]
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    next_message = time.monotonic() + 2.0
    covered, calibrated = set(), False
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            for suit, publisher in status_publishers.items():
                sensors = [SensorHealth(segment=name, sensor=i, rate_hz=0.0, received=0, dropped=0) for i, name in enumerate(segments)]
                publisher.put(messages.encode(Status(t_ns=time.time_ns(), seq=0, source="starting", sensors=sensors)))
            covered = expected & set().union(*list(running.values()))
            calibrated = all(wanted_calibrations <= applying.get(worker, set())
                             for worker, names in list(running.items()) if names & expected)
            if covered == expected and calibrated and all(probe.matching_status.matching for probe in probes):
                return
            if announcer is not None and not calibrated and time.monotonic() >= next_announcement:
                announcer.publish()
                next_announcement = time.monotonic() + 1.0
            if deadline is None and time.monotonic() >= next_message:
                log.info("waiting for estimator workers (%d of %d sensors covered, %d workers): start "
                         "`margsuit worker --connect %s` on this or another machine", len(covered), len(expected),
                         len(running), endpoint)
                next_message = time.monotonic() + 5.0
            time.sleep(0.05)
        if not stop.is_set():
            if covered == expected and not calibrated:
                log.warning("started before every worker applied the sensor calibration (workers of another version?)")
            else:
                log.warning("started before every sensor had an estimator")
    finally:
        status_sub.undeclare()
        for publisher in (*probes, *status_publishers.values()):
            publisher.undeclare()


def _wait_for_tokens(session, names: list[str], stop, timeout_s: float) -> None:
    """Wait until the stages named have announced themselves (their subscriptions reach us first)."""
    deadline = time.monotonic() + timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        seen = {str(reply.ok.key_expr).rsplit("/", 1)[-1] for reply in session.liveliness().get(STAGE_TOKENS) if reply.ok}
        if set(names) <= seen:
            return
        time.sleep(0.05)
    log.warning("started without %s", sorted(set(names)))

