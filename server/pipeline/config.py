"""What a run is asked to do (RunConfig), checked before anything starts (``validate``)."""

from __future__ import annotations

import os
import socket
from dataclasses import dataclass, field

from margsuit.server.transport import bus, security
from margsuit.server.transport.security import BusSecurity
from margsuit.skeleton.defaults import DEFAULT_HEIGHT_M, DEFAULT_ROOT

from margsuit.errors import UserError

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN_TLS = "tls/127.0.0.1:7447"  # with --credentials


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
    listen: str | None = None  # None: DEFAULT_LISTEN, or DEFAULT_LISTEN_TLS with credentials
    seed: int = 0
    filter_name: str = "marins"
    calibrate: str | None = None  # "npose" | "tpose" | "npose+tpose" | "npose+forward_bend" | None
    calibration: str | None = None  # TOML file: loaded at start when it exists, saved on every calibration
    body: str | None = None  # TOML body model (segment lengths)
    height_m: float = DEFAULT_HEIGHT_M  # wearer's height when no body file is given
    mapping: str | None = None  # serial source: "0=pelvis,1=torso,..." hub index -> segment
    speed: float = 1.0  # replay source only
    loop: bool = False  # replay source only
    priority: str = "auto"  # stage scheduling: auto | realtime | normal (server/pipeline/scheduling.py)
    root: str = DEFAULT_ROOT  # the avatar's root: by foot contact ("feet") or standing over the origin ("fixed")
    sensor_calibration: str | None = None  # TOML file of calibrate-sensors: applied to the samples before the filters
    credentials: str | None = None  # bus.toml (or its folder) of the server role: TLS and access control
    insecure: bool = False  # plain TCP beyond loopback, a viewer on a non-loopback host: the user said so
    record_dir: str | None = None  # where record_start commands may write (None: the working folder at start)

    def __post_init__(self) -> None:
        if self.listen is None:
            self.listen = DEFAULT_LISTEN_TLS if self.credentials else DEFAULT_LISTEN
        if self.record_dir is None:
            self.record_dir = os.getcwd()

    def security(self) -> BusSecurity:
        """The bus security of every session of the run (its credentials loaded: UserError names a bad file)."""
        return security.security_from(self.credentials, self.insecure)

    @property
    def suit_ids(self) -> list[str]:
        return [f"suit{i}" for i in range(self.suits)]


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


def load_sensor_calibration(path: str | None):
    """The sensor calibration of ``--sensor-calibration`` (UserError names a bad file), or None."""
    if not path:
        return None
    from margsuit.server.acquisition.sensor_calibration import SensorCalibration

    return SensorCalibration.from_toml(path)


def config_metadata(config: RunConfig) -> dict[str, str]:
    return {key: str(value) for key, value in vars(config).items()}


def validate(config: RunConfig) -> None:
    """Check the user's options before anything starts; UserError names the problem."""
    from margsuit.server.acquisition.service import parse_source_spec

    spec = parse_source_spec(config.source)
    if config.sensor_calibration:
        if spec.kind == "replay":
            raise UserError("--sensor-calibration applies to live sources; for a recording use "
                            "margsuit reestimate IN.mcap -o OUT.mcap --sensor-calibration FILE.toml")
        load_sensor_calibration(config.sensor_calibration)
    if config.mapping:
        from margsuit.server.acquisition.service import parse_mapping

        parse_mapping(config.mapping)
    if spec.kind == "replay":
        from margsuit.server.recording.replay import check_replayable

        check_replayable(spec.path, config.speed)
    if spec.kind == "serial":
        from margsuit.server.acquisition.serial_source import check_port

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
        check_writable(config.record)
        if spec.kind == "replay" and os.path.exists(config.record) and os.path.samefile(config.record, spec.path):
            raise UserError(f"--record {config.record} is the recording being replayed: it would be overwritten; record to another file")
    if not 0.5 < config.height_m < 2.8:
        raise UserError(f"--height must be the wearer's height in metres (got {config.height_m})")
    if config.body:
        _check_readable(config.body)
    if config.calibration:
        check_writable(config.calibration, "save the calibration to")

    load_body_and_calibration(config.body, config.height_m, config.calibration)  # fail now, not in a child
    bus.check_endpoint(config.listen)
    for endpoint in config.connect:
        bus.check_endpoint(endpoint)
    if config.credentials and security.load_credentials(config.credentials).role != "server":
        raise UserError(f"--credentials {config.credentials} are a worker's: `run` needs the server's (DIR/server)")
    security.check_exposure([config.listen], config.connect, config.security())
    check_record_dir(config.record_dir)
    if not config.headless:
        check_viewer_host(config.host, config.insecure)
        check_http_port(config.host, config.port)


def viewer_exposed(host: str) -> bool:
    """Whether a viewer served on ``host`` is reachable from other machines."""
    return not security.is_loopback(f"tcp/{host}:0")


def check_viewer_host(host: str, insecure: bool) -> None:
    """UserError for a viewer on a non-loopback host without ``--insecure``: it has no login."""
    if viewer_exposed(host) and not insecure:
        raise UserError(f"--host {host} opens the viewer to the network, and it has no login: anyone who reaches it "
                        "could start recordings and calibrate; add --insecure to serve it there anyway, or keep the "
                        "default 127.0.0.1 (and reach it through an SSH tunnel)")


def viewer_notice(host: str, port: int) -> str:
    """What the log and the page say of a viewer served beyond loopback (``--insecure``), or ""."""
    if not viewer_exposed(host):
        return ""
    return (f"--insecure: this viewer (http://{host}:{port}) has no login: anyone on the network who reaches it can "
            "watch and command this run")


def check_record_dir(path: str) -> None:
    if not os.path.isdir(path):
        raise UserError(f"--record-dir {path} is not a folder")
    if not os.access(path, os.W_OK):
        raise UserError(f"--record-dir {path} is not writable")


def _check_readable(path: str) -> None:
    try:
        with open(path, "rb"):
            pass
    except OSError as error:
        raise UserError(f"cannot read {path}: {error.strerror}") from None


def check_writable(path: str, what: str = "record to") -> None:
    """UserError unless ``path`` can be made as a file: not a folder, in a folder that exists and is writable."""
    if os.path.isdir(path):
        raise UserError(f"cannot {what} {path}: it is a folder; give a file name")
    directory = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(directory):
        raise UserError(f"cannot {what} {path}: folder {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise UserError(f"cannot {what} {path}: folder {directory} is not writable")


def check_http_port(host: str, port: int) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        # as the viewer's own server binds (asyncio sets SO_REUSEADDR): connections of a run that
        # just stopped, still in TIME_WAIT, do not make the port look taken
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as error:
            raise UserError(f"http port {host}:{port} is not available ({error.strerror}); choose another with --port") from None

