"""``margsuit run``: the live pipeline, one process per stage.

    source --imu--> worker pool (K processes) --orientation--> pose service --pose--> viewer
                                 recorder <-- every margsuit/** message

The main process listens on a Zenoh endpoint; every stage is a child process whose session
connects to it (peers then mesh by gossip). Stages start in order: recorder, pose service and
workers first, each announcing itself with a liveliness token; the source starts once it sees
them, so that the first samples are not lost. Ctrl-C, SIGTERM or ``--duration`` stops the source
first, lets the pipeline drain, then stops the rest; the recording is finished; exit code 0. A
worker stage that dies is started again (WORKER_RESTARTS); another stage that fails ends the run
with exit code 2 (a UserError, one line) or 1.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from margsuit import __version__
from margsuit.server import bus, messages, scheduling
from margsuit.skeleton.segments import SEGMENTS
from margsuit.errors import UserError

log = logging.getLogger("margsuit.run")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
STAGE_TOKENS = "margsuit/@pool/stage/*"
DRAIN_S = 0.5
FREEZE_AFTER_S = (2.0, 8.0)  # s after a stage starts, see _keep_collections_short  # after the source stops, time for the last samples to reach the pose and the file
WORKER_RESTARTS = 5  # a worker stage that dies is started again this many times (a crash loop is not hidden)
USER_ERROR_EXIT = 2  # a stage that stopped on a UserError exits with this (the command line's code for one)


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


@dataclass
class RunConfig:
    """Everything ``run`` needs, from the command line (or a test)."""

    source: str = "sim"
    suits: int = 1
    rate_hz: float = 100.0  # per sensor
    workers: int = 2
    record: str | None = None
    headless: bool = False
    duration_s: float | None = None
    host: str = "127.0.0.1"
    port: int = 8080
    connect: list[str] = field(default_factory=list)
    listen: str = DEFAULT_LISTEN
    seed: int = 0
    filter_name: str = "marins"
    calibrate: str | None = None  # "npose" | "tpose" | "npose+tpose" | "npose+forward_bend" | None
    calibration: str | None = None  # TOML file: loaded at start when it exists, saved on every calibration
    body: str | None = None  # TOML body model (segment lengths)
    height_m: float = 1.75  # wearer's height when no body file is given
    mapping: str | None = None  # serial source: "0=pelvis,1=torso,..." hub index -> segment
    speed: float = 1.0  # replay source only
    loop: bool = False  # replay source only
    priority: str = "auto"  # stage scheduling: auto | realtime | normal (server/scheduling.py)
    root: str = "feet"  # the avatar's root: by foot contact ("feet") or standing over the origin ("fixed")

    @property
    def suit_ids(self) -> list[str]:
        return [f"suit{i}" for i in range(self.suits)]


# ---- child processes ----


def _child(name: str, target: Callable[..., None], kwargs: dict[str, Any], stop, ready, verbose: bool,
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


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _stop_signals_held_for_children():
    """Processes started inside hold Ctrl-C and SIGTERM until ``_child`` ignores them.

    A terminal's Ctrl-C (and ``timeout``, a service manager) signals the whole process group; a
    stage still importing when it came died with a KeyboardInterrupt traceback (or silently, on
    SIGTERM). The signal mask of this thread is inherited through the spawn's fork and exec: the
    stage starts with them blocked, so they wait, and ``_child`` discards them. Only this thread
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


def source_stage(connect, listen, spec: str, suits, rate_hz, seed, speed, loop, mapping, wait_for: list[str], stop, ready,
                 calibrate: str | None = None, estimators_timeout_s: float | None = 10.0) -> None:
    from margsuit.server.acquisition import default_mapping, parse_mapping, parse_source_spec, run_acquisition

    parsed = parse_source_spec(spec)
    mapping = parse_mapping(mapping) if mapping else None
    with bus.open_session(connect=connect, listen=listen) as session:
        _wait_for_tokens(session, wait_for, stop, timeout_s=15.0)
        if parsed.kind != "replay":
            segments = list((mapping if parsed.kind == "serial" and mapping else default_mapping()).values())
            endpoint = connect[0].replace("0.0.0.0", "<this machine's address>")
            _wait_for_estimators(session, suits, segments, stop, timeout_s=estimators_timeout_s, endpoint=endpoint)
        token = _announce(session, "source", ready)
        try:
            if parsed.kind == "replay":
                from margsuit.server.replay import run_replay

                run_replay(session, parsed.path, speed=speed, loop=loop, stop=stop)
            else:
                # The simulated wearer holds the second pose that a two-pose calibration asks for.
                second = calibrate.partition("+")[2] if calibrate else ""
                params = None
                if second and parsed.kind == "sim":
                    from margsuit.server.simulator import SimulatorParams

                    params = SimulatorParams(second_pose=second)
                run_acquisition(session, parsed, suits, rate_hz, seed, stop, mapping=mapping, simulator_params=params)
        finally:
            token.undeclare()


def worker_stage(connect, listen, filter_name, index, stop, ready) -> None:
    from margsuit.server.worker import Worker

    with bus.open_session(connect=connect, listen=listen) as session:
        worker = Worker(session, filter_name, worker_id=f"{socket.gethostname()}-w{index}-{os.getpid()}")
        token = _announce(session, f"worker{index}", ready)
        try:
            worker.run(stop)
        finally:
            token.undeclare()


def pose_stage(connect, listen, calibrate, calibration_path, body_path, height_m, root, stop, ready) -> None:
    from margsuit.server.pose_service import PoseService

    body, calibration = load_body_and_calibration(body_path, height_m, calibration_path)
    with bus.open_session(connect=connect, listen=listen) as session, PoseService(
        session, body, calibration, calibrate_at_start=calibrate, calibration_path=calibration_path, root=root
    ):
        token = _announce(session, "pose", ready)
        stop.wait()
        token.undeclare()


def recorder_stage(connect, listen, path, metadata, stop, ready) -> None:
    from margsuit.server.recorder import RecorderService

    with bus.open_session(connect=connect, listen=listen) as session, RecorderService(session, path, metadata):
        token = _announce(session, "recorder", ready)
        stop.wait()
        token.undeclare()


def _wait_for_estimators(session, suits: list[str], segments: list[str], stop, timeout_s: float | None,
                         endpoint: str = DEFAULT_LISTEN) -> None:
    """Announce the expected sensors and wait until workers report running each of them.

    Workers learn the sensors from status messages and subscribe then; without this wait the
    first samples of a session would reach the recorder but not the filters. A matching
    subscriber alone does not show it: the recorder's ``margsuit/**`` matches every key. So this
    waits for the workers' own status (their segments) and for their subscriptions to reach us.
    ``timeout_s=None`` (``--workers 0``): wait for remote workers as long as it takes, saying so.
    """
    from margsuit.server.messages import SensorHealth, Status

    expected = {f"{suit}/{name}" for suit in suits for name in segments}
    running: dict[str, set[str]] = {}  # worker -> the segments its last status names

    def on_status(sample) -> None:
        try:
            status = messages.decode(Status, sample.payload.to_bytes())
        except Exception:
            return
        for health in status.workers:
            running[health.worker] = set(health.segments)

    status_sub = session.declare_subscriber("margsuit/*/status", on_status)
    status_publishers = {suit: bus.publisher(session, bus.status_key(suit)) for suit in suits}
    probes = [bus.publisher(session, bus.imu_key(suit, name)) for suit in suits for name in segments]
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    next_message = time.monotonic() + 2.0
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            for suit, publisher in status_publishers.items():
                sensors = [SensorHealth(segment=name, sensor=i, rate_hz=0.0, received=0, dropped=0) for i, name in enumerate(segments)]
                publisher.put(messages.encode(Status(t_ns=time.time_ns(), seq=0, source="starting", sensors=sensors)))
            covered = expected & set().union(*list(running.values()))
            if covered == expected and all(probe.matching_status.matching for probe in probes):
                return
            if deadline is None and time.monotonic() >= next_message:
                log.info("waiting for estimator workers (%d of %d sensors covered, %d workers): start "
                         "`margsuit worker --connect %s` on this or another machine", len(covered), len(expected),
                         len(running), endpoint)
                next_message = time.monotonic() + 5.0
            time.sleep(0.05)
        if not stop.is_set():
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


# ---- the supervisor ----


class Pipeline:
    """Starts and stops the stage processes of one run."""

    def __init__(self, config: RunConfig, endpoint: str, verbose: bool = False):
        self.config = config
        self.endpoint = endpoint
        self.verbose = verbose
        self.context = multiprocessing.get_context("spawn")
        self.stop_source = SharedFlag(self.context)
        self.stop_rest = SharedFlag(self.context)
        self.processes: dict[str, multiprocessing.Process] = {}
        self._stages: dict[str, tuple] = {}  # name -> (target, stop flag, kwargs), to start it again
        self.restarts: dict[str, int] = {}  # worker stage -> times started again
        self.exit_code = 0  # of the run: USER_ERROR_EXIT or 1 once a stage other than a worker failed
        self.policy = scheduling.resolve(config.priority, samples_per_s=config.suits * len(SEGMENTS) * config.rate_hz)

    def _spawn(self, name: str, target, stop, **kwargs) -> multiprocessing.Process:
        ready = SharedFlag(self.context)
        process = self.context.Process(
            target=_child, args=(name, target, kwargs, stop, ready, self.verbose, self.policy), name=f"margsuit-{name}",
            daemon=False
        )
        with _stop_signals_held_for_children():
            process.start()
        process.ready = ready  # type: ignore[attr-defined]
        self.processes[name] = process
        self._stages[name] = (target, stop, kwargs)
        return process

    def start(self) -> None:
        c = self.config
        connect = [self.endpoint]
        listen = [stage_listen_endpoint(self.endpoint)]
        waiting = []
        body, calibration = load_body_and_calibration(c.body, c.height_m, c.calibration)
        metadata = {
            "version": __version__,
            "config": _config_metadata(c),
            "body": {"height_m": body.height_m, "lengths": dict(body.lengths)},
            "calibration": calibration.to_dict(),
        }
        self._spawn("recorder", recorder_stage, self.stop_rest, connect=connect, listen=listen, path=c.record, metadata=metadata)
        waiting.append("recorder")
        if c.source.startswith("replay:"):
            # A replay republishes the recorded orientations and poses itself.
            workers = 0
        else:
            workers = c.workers
            self._spawn("pose", pose_stage, self.stop_rest, connect=connect, listen=listen, calibrate=c.calibrate,
                        calibration_path=c.calibration, body_path=c.body, height_m=c.height_m, root=c.root)
            waiting.append("pose")
        for index in range(workers):
            self._spawn(f"worker{index}", worker_stage, self.stop_rest, connect=connect, listen=listen, filter_name=c.filter_name, index=index)
            waiting.append(f"worker{index}")
        self._spawn(
            "source", source_stage, self.stop_source, connect=connect, listen=listen, spec=c.source, suits=c.suit_ids,
            rate_hz=c.rate_hz, seed=c.seed, speed=c.speed, loop=c.loop, mapping=c.mapping, wait_for=waiting,
            calibrate=c.calibrate, estimators_timeout_s=10.0 if workers else None,
        )

    def worker_pids(self) -> dict[str, int]:
        return {name: p.pid for name, p in self.processes.items() if name.startswith("worker")}

    def check(self, reported: set[str]) -> str | None:
        """Log stages that died; return a reason to stop the run, if any."""
        for name, process in self.processes.items():
            if process.exitcode is not None and name not in reported:
                reported.add(name)
                if name.startswith("worker"):
                    self._worker_died(name, process, reported)
                elif name == "source" and process.exitcode == 0:
                    return "the source finished"
                else:
                    self.exit_code = USER_ERROR_EXIT if process.exitcode == USER_ERROR_EXIT else 1
                    return f"the {name} stage stopped (exit code {process.exitcode})"
        return None

    def _worker_died(self, name: str, process, reported: set[str]) -> None:
        """Start a dead worker again: meanwhile the pool's other workers (if any) run its segments."""
        how = f"was killed by signal {-process.exitcode}" if process.exitcode < 0 else f"exited with code {process.exitcode}"
        others = [n for n, p in self.processes.items() if n.startswith("worker") and n != name and p.exitcode is None]
        meanwhile = "the other workers run its segments meanwhile" if others else "no other worker here runs its segments meanwhile"
        count = self.restarts.get(name, 0)
        if count >= WORKER_RESTARTS or self.stop_rest.is_set():
            log.error("%s (pid %s) %s; started %d times already, not again%s", name, process.pid, how, count + 1,
                      "" if others else ": no orientations or poses until a `margsuit worker --connect` joins")
            return
        self.restarts[name] = count + 1
        log.warning("%s (pid %s) %s; starting it again (%s)", name, process.pid, how, meanwhile)
        target, stop, kwargs = self._stages[name]
        self._spawn(name, target, stop, **kwargs)
        reported.discard(name)

    def stop(self) -> None:
        self.stop_source.set()
        source = self.processes.get("source")
        if source is not None:
            source.join(timeout=5)
        time.sleep(DRAIN_S)
        self.stop_rest.set()
        for name, process in self.processes.items():
            process.join(timeout=10)
            if process.is_alive():
                log.warning("%s did not stop; killing it", name)
                process.kill()  # stages ignore SIGTERM (the parent stops them in order)
                process.join(timeout=2)


def load_body_and_calibration(body_path: str | None, height_m: float, calibration_path: str | None):
    """The body model and the starting calibration from their files (UserError names a bad one)."""
    from margsuit.skeleton.body import BodyModel
    from margsuit.skeleton.calibration import Calibration

    body = BodyModel.from_toml(body_path) if body_path else BodyModel.from_height(height_m)
    if calibration_path and os.path.exists(calibration_path):
        calibration = Calibration.from_toml(calibration_path)
    else:
        calibration = Calibration.identity()
    return body, calibration


def _config_metadata(config: RunConfig) -> dict[str, str]:
    return {key: str(value) for key, value in vars(config).items()}


def validate(config: RunConfig) -> None:
    """Check the user's options before anything starts; UserError names the problem."""
    from margsuit.server.acquisition import parse_source_spec

    spec = parse_source_spec(config.source)
    if config.mapping:
        from margsuit.server.acquisition import parse_mapping

        parse_mapping(config.mapping)
    if spec.kind == "replay":
        from margsuit.server.replay import check_replayable

        check_replayable(spec.path, config.speed)
    if spec.kind == "serial":
        from margsuit.server.serial_source import check_port

        check_port(spec.port)
    if config.suits < 1:
        raise UserError(f"--suits must be at least 1 (got {config.suits})")
    if spec.kind == "serial" and config.suits != 1:
        # One hub is one suit (suit0): the others would be waited for, shown empty and never fed.
        raise UserError(f"--suits {config.suits} with a serial source: one hub is one suit; --suits is for the simulator")
    if config.workers < 0:
        raise UserError(f"--workers must be 0 (remote workers only) or more (got {config.workers})")
    if not config.rate_hz > 0:
        raise UserError(f"--rate must be positive (got {config.rate_hz})")
    if config.duration_s is not None and config.duration_s <= 0:
        raise UserError(f"--duration must be positive (got {config.duration_s})")
    from margsuit.skeleton.calibration import FLOWS

    from margsuit.skeleton.posture import ROOTS

    if config.root not in ROOTS:
        raise UserError(f"--root must be {' or '.join(ROOTS)} (got {config.root!r})")
    if config.calibrate is not None and config.calibrate not in FLOWS:
        raise UserError(f"--calibrate must be {', '.join(FLOWS)} or none (got {config.calibrate!r})")
    from margsuit.estimator import FILTER_NAMES

    if config.filter_name not in FILTER_NAMES:
        raise UserError(f"unknown filter {config.filter_name!r}: choose one of {', '.join(FILTER_NAMES)}")
    if config.record:
        _check_writable(config.record)
        if spec.kind == "replay" and os.path.exists(config.record) and os.path.samefile(config.record, spec.path):
            raise UserError(f"--record {config.record} is the recording being replayed: it would be overwritten; record to another file")
    if not 0.5 < config.height_m < 2.8:
        raise UserError(f"--height must be the wearer's height in metres (got {config.height_m})")
    if config.body:
        _check_readable(config.body)
    if config.calibration:
        _check_writable(config.calibration, "save the calibration to")
    load_body_and_calibration(config.body, config.height_m, config.calibration)  # fail now, not in a child
    bus.check_endpoint(config.listen)
    for endpoint in config.connect:
        bus.check_endpoint(endpoint)
    if not config.headless:
        _check_http_port(config.host, config.port)


def _check_readable(path: str) -> None:
    try:
        with open(path, "rb"):
            pass
    except OSError as error:
        raise UserError(f"cannot read {path}: {error.strerror}") from None


def _check_writable(path: str, what: str = "record to") -> None:
    if os.path.isdir(path):
        raise UserError(f"cannot {what} {path}: it is a folder; give a file name")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise UserError(f"cannot {what} {path}: folder {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise UserError(f"cannot {what} {path}: folder {directory} is not writable")


def _check_http_port(host: str, port: int) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # as the viewer's own server binds (asyncio sets SO_REUSEADDR): connections of a run that
        # just stopped, still in TIME_WAIT, do not make the port look taken
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as error:
            raise UserError(f"http port {host}:{port} is not available ({error.strerror}); choose another with --port") from None


def run(config: RunConfig, verbose: bool = False, on_started: Callable[[Pipeline], None] | None = None) -> int:
    """Run the live pipeline until Ctrl-C, SIGTERM or the duration; returns the exit code."""
    validate(config)
    stop = threading.Event()
    # Ctrl-C sets the flag too rather than raising KeyboardInterrupt: raised inside a stage's
    # start it cut the data the stage reads (EOFError traceback), and a second Ctrl-C during the
    # drain would have cut the orderly stop short.
    previous = {number: signal.signal(number, lambda *_: stop.set()) for number in STOP_SIGNALS}
    with bus.open_session(connect=config.connect, listen=[config.listen]) as session, \
            bus.watch_connections(session, config.connect, log):
        pipeline = Pipeline(config, config.listen, verbose)
        viewer = None
        try:
            pipeline.start()
            if not config.headless:
                from margsuit.web.viewer import Viewer

                viewer = Viewer(session, config.suit_ids, host=config.host, port=config.port, source_label=config.source,
                                body_height=config.height_m)
                viewer.__enter__()
                log.info("viewer on %s", viewer.url)
            log.info("running %d suit(s) from %s at %g Hz with %d workers (%s scheduling)%s; Ctrl-C stops", config.suits,
                     config.source, config.rate_hz, config.workers, pipeline.policy,
                     f", recording to {config.record}" if config.record else "")
            if on_started is not None:
                on_started(pipeline)
            # --duration counts from the first samples, not from the processes' start-up.
            source_ready = pipeline.processes["source"].ready
            reported: set[str] = set()
            reason = None
            while not stop.is_set() and not source_ready.wait(0.1) and not (reason := pipeline.check(reported)):
                pass
            if reason:
                log.info("stopping: %s", reason)
            deadline = None if config.duration_s is None else time.monotonic() + config.duration_s
            while not stop.is_set() and not reason:
                if deadline is not None and time.monotonic() >= deadline:
                    break
                reason = pipeline.check(reported)
                if reason:
                    log.info("stopping: %s", reason)
                    break
                stop.wait(0.1)
        except KeyboardInterrupt:
            pass
        finally:
            log.info("stopping")
            try:
                pipeline.stop()
            finally:
                if viewer is not None:
                    viewer.__exit__(None, None, None)
                for number, handler in previous.items():
                    signal.signal(number, handler)
    if config.record:
        from margsuit.server.recorder import finished_message

        log.log(*finished_message(config.record))
    return pipeline.exit_code


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--source", default="sim", help="sim | serial:PORT[@BAUD] | replay:FILE.mcap (default sim)")
    parser.add_argument("--suits", type=int, default=1, help="simulated suits (default 1)")
    parser.add_argument("--rate", type=float, default=100.0, help="sample rate per sensor, Hz (default 100)")
    parser.add_argument("--workers", type=int, default=2,
                        help="estimator worker processes (default 2; 0: only workers that join with `margsuit worker --connect`)")
    parser.add_argument("--record", metavar="FILE.mcap", help="record every stream to this MCAP file")
    parser.add_argument("--headless", action="store_true", help="no browser viewer")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--host", default="127.0.0.1", help="viewer host (default 127.0.0.1; 0.0.0.0 opens it to the network)")
    parser.add_argument("--port", type=int, default=8080, help="viewer http port (default 8080)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="join a Zenoh router or another machine")
    parser.add_argument("--listen", default=DEFAULT_LISTEN, metavar="ENDPOINT",
                        help=f"Zenoh endpoint that workers and other machines connect to (default {DEFAULT_LISTEN})")
    parser.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    parser.add_argument("--filter", default="marins", help="estimator filter (default marins)")
    parser.add_argument("--calibrate", default="auto", help="npose | tpose | npose+tpose | npose+forward_bend | none: "
                        "calibrate from the first seconds: stand still in the (first) pose, then hold the second pose "
                        "or, after an N-pose, take a few steps (default: npose for the simulator, none otherwise)")
    parser.add_argument("--calibration", metavar="FILE.toml",
                        help="calibration file: applied at start when it exists, written on every new calibration")
    parser.add_argument("--body", metavar="FILE.toml", help="body model (segment lengths, m)")
    parser.add_argument("--height", type=float, default=1.75, help="wearer's height, m, when no --body (default 1.75)")
    parser.add_argument("--mapping", metavar="INDEX=SEGMENT,...",
                        help="serial source: which hub index is on which segment (default: DESIGN.md's order, 0=pelvis ... 14=foot_r)")
    parser.add_argument("--speed", type=float, default=1.0, help="replay source: speed (0 = as fast as possible)")
    parser.add_argument("--loop", action="store_true", help="replay source: loop")
    parser.add_argument("--priority", default="auto", choices=scheduling.POLICIES,
                        help="stage scheduling: auto (real-time when the OS permits), realtime, normal (default auto)")
    parser.add_argument("--root", default="feet", choices=("feet", "fixed"),
                        help="the avatar's root: feet = walks by foot contact, fixed = stands over the origin (default feet)")


def config_from_args(args: argparse.Namespace) -> RunConfig:
    calibrate = args.calibrate
    if calibrate == "auto":
        calibrate = "npose" if args.source == "sim" else None
    elif calibrate == "none":
        calibrate = None
    return RunConfig(
        source=args.source, suits=args.suits, rate_hz=args.rate, workers=args.workers, record=args.record,
        headless=args.headless, duration_s=args.duration, host=args.host, port=args.port, connect=args.connect,
        listen=args.listen, seed=args.seed, filter_name=args.filter, calibrate=calibrate, speed=args.speed, loop=args.loop,
        calibration=args.calibration, body=args.body, height_m=args.height, mapping=args.mapping,
        priority=args.priority, root=args.root,
    )


def main(args: argparse.Namespace) -> int:
    return run(config_from_args(args), verbose=args.verbose)
