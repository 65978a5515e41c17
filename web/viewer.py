"""The browser viewer: avatars, panel and live plots, fed only by the Zenoh bus.

Zenoh callbacks store the newest message of each stream; one render thread draws from the
newest pose at most ``max_render_hz`` times a second (never once per sample). Every scene node
and GUI element lives on the viser server (not per client), so several browsers see the same
state and a reloaded page comes back to it.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import io
import logging
import math
import os
import socket
import threading
import time
from collections.abc import Sequence

import msgspec
import numpy as np
import viser
import zenoh

from margsuit.estimator import quaternion
from margsuit.server.transport import bus, messages
from margsuit.errors import UserError
from margsuit.server.pipeline.pose_service import CALIBRATION_WINDOW_S, SECOND_POSE_TIMEOUT_S
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.segments import INDEX, SEGMENTS
from margsuit.web import panel, shapes

log = logging.getLogger(__name__)
logging.getLogger("websockets").setLevel(logging.WARNING)  # viser's server logs every connection at INFO

SUIT_SPACING = 1.2  # m between avatars, side by side along y
COLORS = {"center": (150, 150, 165), "left": (40, 110, 235), "right": (235, 105, 35)}
SILENT_COLOR = (210, 40, 40)
JOINT_COLOR = (45, 45, 50)
SPEEDS = ("0.25", "0.5", "1", "2", "4", "max")  # "max" = speed 0, as fast as possible
# Calibration menu label -> the pose service's calibration (the two-pose one: hold the T-pose after the N-pose).
CALIBRATION_CHOICES = {"N-pose": "npose", "T-pose": "tpose", "N-pose, then T-pose": "npose+tpose"}
PLOT_HZ = 10.0  # plot refresh, Hz
PANEL_HZ = 2.0  # panel text refresh, Hz
FOLLOW_HZ = 10.0  # camera follow of walking avatars, Hz
FOLLOW_STEP_M = 0.01  # the camera moves once the avatars have moved this far
AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")
FLOOR_LENGTH_M = 8.0  # along x; the floor moves with the avatars in whole sections (1 m), so they never walk off it
FLOOR_SECTION_M = 1.0
ANSWER_SLACK_S = 3.0  # s beyond the pose service's own windows before a command counts as unanswered
RECORD_ANSWER_S = 3.0  # s a record_start/stop waits for the recorder's RecordState


def _root_of(pose: messages.Pose | None) -> np.ndarray:
    """A pose's pelvis position, or the mean of its joints without a pelvis; zero without a pose."""
    if pose is None or not pose.positions:
        return np.zeros(3)
    if "pelvis" in pose.segments:
        return np.asarray(pose.positions[pose.segments.index("pelvis")], dtype=float)
    return np.mean(pose.positions, axis=0)


@dataclasses.dataclass
class _SuitView:
    """Scene handles and newest messages of one suit."""

    name: str
    offset: np.ndarray  # where the avatar stands in the scene, m
    frames: dict[str, viser.FrameHandle] = dataclasses.field(default_factory=dict)
    shapes: dict[str, viser.MeshHandle] = dataclasses.field(default_factory=dict)
    joints: dict[str, viser.MeshHandle] = dataclasses.field(default_factory=dict)
    built_ends: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    label: viser.LabelHandle | None = None
    pose: messages.Pose | None = None
    poses_received: int = 0
    rendered_seq: int | None = None
    first_pose_framed: bool = False
    status: messages.Status | None = None
    status_received_s: float = 0.0
    workers: dict[str, messages.Status] = dataclasses.field(default_factory=dict)
    silent: frozenset[str] = frozenset()
    calibration: messages.CalibrationRecord | None = None  # newest from the pose service
    calibration_received_s: float = 0.0  # time.monotonic() of its arrival


@dataclasses.dataclass
class _Pending:
    """A command that waits for its answer on the bus (calibration record, record state)."""

    what: str  # for the panel: "calibrate (N-pose)", "heading reset", "record_start", ...
    suits: list[str]
    sent_s: float  # time.monotonic()
    deadline_s: float
    path: str = ""  # record_start: the file asked for


class _Traces:
    """The chosen sensor's recent samples, for the plots."""

    def __init__(self, capacity: int) -> None:
        self.imu: collections.deque = collections.deque(maxlen=capacity)  # (t_s, gyr, acc, mag)
        self.cov: collections.deque = collections.deque(maxlen=capacity)  # (t_s, cov_trace)
        self.error: collections.deque = collections.deque(maxlen=capacity)  # (t_s, degrees)
        self.truth: dict[int, np.ndarray] = {}  # seq -> true q_E_S, awaiting its estimate
        self.estimates: dict[int, np.ndarray] = {}  # seq -> estimated q_E_S, awaiting truth
        self.origin_ns: int | None = None
        self.changed = False

    def seconds(self, t_ns: int) -> float:
        if self.origin_ns is None:
            self.origin_ns = t_ns
        return (t_ns - self.origin_ns) * 1e-9

    def match(self, seq: int, t_ns: int) -> None:
        """Record the error of an estimate once its truth (same sample seq) is known."""
        if seq in self.truth and seq in self.estimates:
            angle = quaternion.angle_between(self.estimates.pop(seq), self.truth.pop(seq))
            self.error.append((self.seconds(t_ns), float(np.degrees(angle))))
        for pending in (self.truth, self.estimates):
            while len(pending) > 256:
                pending.pop(next(iter(pending)))


class Viewer:
    """The viser viewer of one or more suits; a context manager.

    ``Viewer(session, ["suit0"], port=8080)`` serves http://127.0.0.1:8080; a busy port raises
    UserError (viser would silently move to the next one). ``port=0`` takes any free port.
    """

    def __init__(
        self,
        session: zenoh.Session,
        suits: Sequence[str],
        host: str = "127.0.0.1",
        port: int = 8080,
        source_label: str = "sim",
        *,
        body_height: float = 1.75,  # m, sizes the end segments and capsules
        max_render_hz: float = 60.0,  # Hz, ceiling of scene updates
        countdown_s: float = 3.0,  # s between the calibrate click and the command
        plot_window_s: float = 10.0,  # s of history in the plots
        shadows: bool = True,  # avatars cast shadows on the floor (costly with software WebGL)
        notice: str = "",  # a warning shown at the top of the panel (e.g. served beyond loopback with --insecure)
    ) -> None:
        if not suits:
            raise UserError("the viewer needs at least one suit")
        if not 0 < max_render_hz <= 60:
            raise UserError(f"max_render_hz must be in (0, 60], got {max_render_hz}")
        self.session = session
        self.suit_names = list(suits)
        self.host = host
        self.requested_port = port
        self.source_label = source_label
        self.body_height = body_height
        body = BodyModel.from_height(body_height)
        self._end_offsets = {name: body.ends[INDEX[name]] for name in SEGMENTS}
        self.render_period_s = 1.0 / max_render_hz
        self.countdown_s = countdown_s
        self.plot_window_s = plot_window_s
        self.shadows = shadows
        self.notice = notice
        self.server: viser.ViserServer | None = None
        self.renders = 0  # scene updates done (for tests and benchmarks)
        self.render_errors = 0  # exceptions caught in the render thread (logged)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscribers: list[zenoh.Subscriber] = []
        self._plot_subscribers: list[zenoh.Subscriber] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._command_seq = 0
        self._bad_messages = 0
        n = len(self.suit_names)
        self._suits = {
            name: _SuitView(name, np.array([0.0, (k - (n - 1) / 2) * SUIT_SPACING, 0.0]))
            for k, name in enumerate(self.suit_names)
        }
        self._record_state: messages.RecordState | None = None
        self._replay_state: messages.ReplayState | None = None
        self._replay_shown = False
        self._traces = _Traces(capacity=4000)
        self._countdown: threading.Thread | None = None
        self._followed: np.ndarray | None = None  # the avatars' roots' centre (x, y, 0) the cameras follow
        self._follow_offset = np.zeros(3)  # the cameras' look-at point from that centre
        self._floor: viser.SceneNodeHandle | None = None
        self._calibration_pending: _Pending | None = None
        self._record_pending: _Pending | None = None
        self._record_notice = ""  # a local message (no file name, no recorder) shown until the next click
        self._record_state_received_s = 0.0

    # ----------------------------------------------------------------- lifecycle

    @property
    def port(self) -> int:
        assert self.server is not None, "the viewer is not started"
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "", "::") else self.host
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}"

    def segment_node(self, suit: str, segment: str) -> viser.FrameHandle:
        """The scene node that carries one segment (position = proximal joint, wxyz = q_E_B)."""
        return self._suits[suit].frames[segment]

    def segment_shape(self, suit: str, segment: str) -> viser.MeshHandle | None:
        """The segment's capsule mesh, once a pose has shown its length."""
        return self._suits[suit].shapes.get(segment)

    def __enter__(self) -> Viewer:
        self.start()
        return self

    def __exit__(self, *_exc) -> None:
        self.close()

    def start(self) -> None:
        """Serve the page, subscribe to the bus, start the render thread."""
        self.server = self._open_server()
        try:
            self._build_scene()
            self._build_panel()
            self._subscribe()
            self._thread = threading.Thread(target=self._render_loop, name="margsuit-viewer", daemon=True)
            self._thread.start()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop rendering, undeclare every subscriber and publisher, stop the server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._countdown is not None:
            self._countdown.join(timeout=self.countdown_s + 2.0)
        for subscriber in (*self._subscribers, *self._plot_subscribers):
            _undeclare(subscriber)
        self._subscribers.clear()
        self._plot_subscribers.clear()
        for publisher in self._publishers.values():
            _undeclare(publisher)
        self._publishers.clear()
        if self.server is not None:
            _stop_quietly(self.server)
            self.server = None

    def _open_server(self) -> viser.ViserServer:
        """A ViserServer on exactly the requested port, or a UserError naming it."""
        if self.requested_port != 0 and _port_taken(self.host, self.requested_port):
            raise UserError(
                f"port {self.requested_port} is in use on {self.host}: another viewer may be running; "
                f"pass --port with a free port"
            )
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own URL box; run prints ours
            server = viser.ViserServer(host=self.host, port=self.requested_port, label="margsuit", verbose=False)
        if self.requested_port != 0 and server.get_port() != self.requested_port:
            # viser moves to the next port silently when the bind fails (a race with the check above).
            _stop_quietly(server)
            raise UserError(
                f"port {self.requested_port} is in use on {self.host} (taken while starting); "
                f"pass --port with a free port"
            )
        return server

    # ----------------------------------------------------------------- scene

    def _build_scene(self) -> None:
        server = self.server
        server.scene.set_up_direction("+z")
        width = max(6.0, SUIT_SPACING * len(self._suits) + 4.0)
        self._floor = server.scene.add_grid(
            "/floor",
            width=FLOOR_LENGTH_M,
            height=width,
            plane="xy",
            cell_size=0.25,
            section_size=FLOOR_SECTION_M,
            shadow_opacity=0.2 if self.shadows else 0.0,
        )
        joint_vertices, joint_faces = shapes.sphere_mesh(0.013 * self.body_height)
        for view in self._suits.values():
            server.scene.add_frame(f"/{view.name}", show_axes=False, position=view.offset)
            view.label = server.scene.add_label(
                f"/{view.name}/label", view.name, position=(0.0, 0.0, 1.1 * self.body_height), anchor="bottom-center"
            )
            for segment in SEGMENTS:
                frame = server.scene.add_frame(
                    f"/{view.name}/{segment}",
                    show_axes=False,
                    axes_length=0.12,
                    axes_radius=0.006,
                    visible=False,
                )
                view.frames[segment] = frame
                view.joints[segment] = server.scene.add_mesh_simple(
                    f"/{view.name}/{segment}/joint",
                    joint_vertices,
                    joint_faces,
                    color=JOINT_COLOR,
                    cast_shadow=self.shadows,
                    receive_shadow=self.shadows,
                )
        self._frame_camera(initial=True)

    def _render_loop(self) -> None:
        next_render = time.monotonic()
        next_plot = next_render
        next_panel = next_render
        next_follow = next_render
        while not self._stop.wait(max(0.0, next_render - time.monotonic())):
            now = time.monotonic()
            next_render = max(next_render + self.render_period_s, now)
            try:
                self._render_poses()
                if now >= next_plot:
                    next_plot = now + 1.0 / PLOT_HZ
                    self._render_plots()
                if now >= next_panel:
                    next_panel = now + 1.0 / PANEL_HZ
                    self._render_panel()
                if now >= next_follow:
                    next_follow = now + 1.0 / FOLLOW_HZ
                    self._move_floor()
                    self._follow()
            except Exception:  # keep the viewer alive; a bad frame must not end it
                self.render_errors += 1
                log.exception("viewer render failed")

    def _render_poses(self) -> None:
        """Move every avatar to its newest pose (one update per segment)."""
        with self._lock:
            pending = [(view, view.pose) for view in self._suits.values() if view.pose is not None]
            pending = [(view, pose) for view, pose in pending if pose.seq != view.rendered_seq]
        if not pending:
            return
        with self.server.atomic():
            for view, pose in pending:
                self._render_pose(view, pose)
                view.rendered_seq = pose.seq
        self.renders += 1
        if any(not view.first_pose_framed for view, _ in pending):
            for view, _ in pending:
                view.first_pose_framed = True
            self._frame_camera(initial=True, clients=True)

    def _render_pose(self, view: _SuitView, pose: messages.Pose) -> None:
        q_E_B = np.asarray(pose.q, dtype=np.float64)
        positions = np.asarray(pose.positions, dtype=np.float64)
        ends = shapes.segment_ends(pose.segments, q_E_B, positions, self._end_offsets)
        present = set(pose.segments)
        for i, segment in enumerate(pose.segments):
            frame = view.frames.get(segment)
            if frame is None:
                continue
            if shapes.ends_changed(view.built_ends.get(segment), ends[segment]):
                self._build_segment(view, segment, ends[segment])
            frame.position = positions[i]
            frame.wxyz = q_E_B[i]
            if not frame.visible:
                frame.visible = True
        for segment, frame in view.frames.items():
            if segment not in present and frame.visible:
                frame.visible = False
        if view.label is not None and "pelvis" in present:
            pelvis = positions[pose.segments.index("pelvis")]
            view.label.position = (pelvis[0], pelvis[1], 1.1 * self.body_height)

    def _build_segment(self, view: _SuitView, segment: str, ends: np.ndarray) -> None:
        vertices, faces = shapes.segment_mesh(segment, ends, self.body_height)
        view.shapes[segment] = self.server.scene.add_mesh_simple(
            f"/{view.name}/{segment}/shape",
            vertices,
            faces,
            color=self._segment_color(view, segment),
            cast_shadow=self.shadows,
            receive_shadow=self.shadows,
        )
        view.built_ends[segment] = ends.copy()

    def _segment_color(self, view: _SuitView, segment: str) -> tuple[int, int, int]:
        return SILENT_COLOR if segment in view.silent else COLORS[shapes.side_of(segment)]

    def _centres(self) -> tuple[np.ndarray, np.ndarray]:
        """Where the avatars are on the floor (x, y, 0), m, as drawn (suit offsets included): the
        mean of all their joints (what the framing looks at) and of their roots (what the follow
        tracks: the pelvis, which a swinging limb does not move)."""
        with self._lock:
            poses = [(view.offset, view.pose) for view in self._suits.values()]
        joints = np.mean([offset + (np.mean(pose.positions, axis=0) if pose and pose.positions else 0.0) for offset, pose in poses], axis=0)
        roots = np.mean([offset + _root_of(pose) for offset, pose in poses], axis=0)
        return np.array([joints[0], joints[1], 0.0]), np.array([roots[0], roots[1], 0.0])

    def _frame_camera(self, initial: bool = False, clients: bool = False) -> None:
        """Point the camera at the avatars: for new pages, and optionally for open ones."""
        centre, self._followed = self._centres()
        look_at = centre + np.array([0.0, 0.0, 0.5 * self.body_height])
        self._follow_offset = look_at - self._followed  # the look-at point, from the roots' centre
        spread = SUIT_SPACING * (len(self._suits) - 1) + self.body_height
        distance = 0.8 * spread + 1.4
        position = look_at + np.array([distance, -0.45 * distance, 0.35 * distance])
        if initial:
            self.server.initial_camera.position = position
            self.server.initial_camera.look_at = look_at
            self.server.initial_camera.up = (0.0, 0.0, 1.0)
        if clients:
            for client in self.server.get_clients().values():
                with client.atomic():
                    client.camera.position = position
                    client.camera.look_at = look_at
                    client.camera.up_direction = (0.0, 0.0, 1.0)

    def _move_floor(self) -> None:
        """Keep the floor under walking avatars: its centre on the section (1 m) nearest to theirs,
        so its lines stay where they were on the ground and only its edges move."""
        if self._floor is None:
            return
        centre = np.round(self._centres()[1][:2] / FLOOR_SECTION_M) * FLOOR_SECTION_M
        current = np.asarray(self._floor.position, dtype=float)[:2]
        if not np.allclose(current, centre):
            self._floor.position = (float(centre[0]), float(centre[1]), 0.0)

    def _follow(self) -> None:
        """Avatars that walk (root by foot contact) carry the cameras along: each camera keeps
        its user's orbit (direction and distance) around the avatars' centre. Off: "Follow avatars"."""
        if self._followed is None or not self._follow_box.value:
            return
        _, roots = self._centres()
        if np.hypot(*(roots - self._followed)[:2]) < FOLLOW_STEP_M:
            return
        self._followed = roots
        look_at = roots + self._follow_offset
        camera = self.server.initial_camera
        orbit = np.asarray(camera.position) - np.asarray(camera.look_at)
        camera.position, camera.look_at = look_at + orbit, look_at
        for client in self.server.get_clients().values():
            try:
                orbit = np.asarray(client.camera.position) - np.asarray(client.camera.look_at)
            except AssertionError:  # the page has not reported its camera yet: it opens on initial_camera
                continue
            # Absolute, not a step: a camera the page reports late is not moved twice. (Setting
            # the position moves viser's look-at along; the look-at is set after it.)
            with client.atomic():
                client.camera.position = look_at + orbit
                client.camera.look_at = look_at

    # ----------------------------------------------------------------- panel

    def _build_panel(self) -> None:
        gui = self.server.gui
        self._notice_text = gui.add_markdown(f"**{self.notice}**") if self.notice else None
        self._connection_text = gui.add_markdown(self._connection_markdown())

        with gui.add_folder("Suit"):
            self._suit_choice = gui.add_dropdown("Suit", tuple(self.suit_names), initial_value=self.suit_names[0])
            self._health_text = gui.add_markdown(panel.health_markdown(None, 0.0))
            self._workers_text = gui.add_markdown(panel.workers_markdown({}))

        with gui.add_folder("Calibrate"):
            self._pose_choice = gui.add_dropdown("Pose", tuple(CALIBRATION_CHOICES), initial_value="N-pose")
            self._calibrate_all = gui.add_checkbox("All suits", initial_value=False)
            self._calibrate_button = gui.add_button("Calibrate")
            self._heading_button = gui.add_button("Heading reset")
            self._calibrate_text = gui.add_markdown("")
        self._calibrate_button.on_click(lambda event: self._start_calibration())
        self._heading_button.on_click(lambda event: self._heading_reset())

        with gui.add_folder("Record"):
            self._record_path = gui.add_text("File", initial_value="session.mcap")
            self._record_button = gui.add_button("Start recording")
            self._record_text = gui.add_markdown(panel.record_markdown(None))
        self._record_button.on_click(lambda event: self._toggle_record())

        self._replay_folder = gui.add_folder("Replay", visible=False)
        with self._replay_folder:
            self._play_button = gui.add_button("Play")
            self._speed_choice = gui.add_dropdown("Speed", SPEEDS, initial_value="1")
            self._timeline = gui.add_slider("Position (s)", min=0.0, max=1.0, step=0.1, initial_value=0.0)
            self._loop_box = gui.add_checkbox("Loop", initial_value=False)
            self._replay_text = gui.add_markdown("")
        self._play_button.on_click(lambda event: self._toggle_play())
        self._speed_choice.on_update(self._on_speed)
        self._timeline.on_update(self._on_seek)
        self._loop_box.on_update(self._on_loop)

        with gui.add_folder("View"):
            self._axes_box = gui.add_checkbox("Segment axes", initial_value=False)
            self._follow_box = gui.add_checkbox("Follow avatars", initial_value=True)
            self._frame_button = gui.add_button("Frame avatars")
        self._axes_box.on_update(self._on_axes)
        self._frame_button.on_click(lambda event: self._frame_camera(initial=True, clients=True))

        with gui.add_folder("Plots"):
            self._plot_segment = gui.add_dropdown("Sensor", SEGMENTS, initial_value="pelvis")
            self._plots = {
                "gyr": self._add_plot("Gyroscope (rad/s)", ("x", "y", "z")),
                "acc": self._add_plot("Accelerometer (m/s²)", ("x", "y", "z")),
                "mag": self._add_plot("Magnetometer (µT)", ("x", "y", "z")),
                "cov": self._add_plot("Covariance trace", ("trace",)),
                "error": self._add_plot("Error against truth (deg)", ("error",), visible=False),
            }
        self._suit_choice.on_update(lambda event: self._resubscribe_plots())
        self._plot_segment.on_update(lambda event: self._resubscribe_plots())
        self.server.on_client_connect(self._on_client_connect)
        self.server.on_client_disconnect(lambda client: self._refresh_connection())

    def _add_plot(self, title: str, names: tuple[str, ...], visible: bool = True) -> viser.GuiUplotHandle:
        series = ({"label": "t (s)"},) + tuple(
            {"label": name, "stroke": AXIS_COLORS[k % 3], "width": 1.5} for k, name in enumerate(names)
        )
        return self.server.gui.add_uplot(
            tuple(np.zeros(0) for _ in series),
            series,
            title=title,
            scales={"x": {"time": False}},
            aspect=2.0,
            visible=visible,
        )

    def _connection_markdown(self) -> str:
        clients = len(self.server.get_clients()) if self.server is not None else 0
        with self._lock:
            poses = ", ".join(f"{view.name}: {view.poses_received}" for view in self._suits.values())
        return (
            f"**source** {self.source_label} · **bus** {_bus_links(self.session)} link(s) · **browsers** {clients}  \n"
            f"poses received: {poses}"
        )

    def _on_client_connect(self, client: viser.ClientHandle) -> None:
        # A new page starts on the avatars as they stand now, the camera state known from the
        # start (a page reports its camera a moment later; the follow moves it from this one).
        camera = self.server.initial_camera
        with client.atomic():
            client.camera.position = camera.position
            client.camera.look_at = camera.look_at
            client.camera.up_direction = camera.up
        self._refresh_connection()

    def _refresh_connection(self) -> None:
        if self.server is not None and not self._stop.is_set():
            self._connection_text.content = self._connection_markdown()

    def _render_panel(self) -> None:
        """Refresh the texts: connection, health, record, replay."""
        self._refresh_connection()
        now = time.monotonic()
        with self._lock:
            view = self._suits[self._suit_choice.value]
            status, age, workers = view.status, now - view.status_received_s, dict(view.workers)
            record, replay = self._record_state, self._replay_state
            recolor = [
                (other, segment)
                for other in self._suits.values()
                for segment, mesh in other.shapes.items()
                if mesh.color != self._segment_color(other, segment)
            ]
        self._health_text.content = panel.health_markdown(status, age)
        self._workers_text.content = panel.workers_markdown(workers)
        for other, segment in recolor:
            other.shapes[segment].color = self._segment_color(other, segment)
        self._render_calibration(now)
        self._record_text.content = self._record_markdown(record, now)
        self._record_button.label = "Stop recording" if record is not None and record.recording else "Start recording"
        if replay is not None:
            if not self._replay_shown:
                self._replay_folder.visible = True
                self._replay_shown = True
            self._play_button.label = "Pause" if replay.playing else "Play"
            self._timeline.max = max(replay.duration_s, 0.1)
            self._timeline.value = min(round(replay.position_s, 1), self._timeline.max)
            self._loop_box.value = replay.loop
            self._speed_choice.value = "max" if replay.speed == 0 else _closest_speed(replay.speed)
            self._replay_text.content = panel.replay_markdown(replay)

    def _render_calibration(self, now: float) -> None:
        """What became of the last calibrate / heading reset: per suit, answered, waiting or not answered."""
        pending = self._calibration_pending
        countdown = self._countdown
        if pending is None or (countdown is not None and countdown.is_alive() and countdown is not threading.current_thread()):
            return  # the countdown owns the text until it has sent
        with self._lock:
            answers = {suit: (self._suits[suit].calibration, self._suits[suit].calibration_received_s) for suit in pending.suits}
        self._calibrate_text.content = panel.calibration_markdown(pending.what, answers, pending.sent_s, pending.deadline_s, now)

    def _render_plots(self) -> None:
        traces = self._traces
        with self._lock:
            if not traces.changed:
                return
            traces.changed = False
            imu = list(traces.imu)
            cov = list(traces.cov)
            error = list(traces.error)
        if imu:
            t = np.array([row[0] for row in imu])
            keep = t >= t[-1] - self.plot_window_s
            for column, name in ((1, "gyr"), (2, "acc"), (3, "mag")):
                values = np.array([row[column] if row[column] is not None else (np.nan,) * 3 for row in imu])
                self._plots[name].data = (t[keep], *values[keep].T)
        for rows, name in ((cov, "cov"), (error, "error")):
            if rows:
                array = np.array(rows)
                keep = array[:, 0] >= array[-1, 0] - self.plot_window_s
                self._plots[name].data = (array[keep, 0], array[keep, 1])
        if error and not self._plots["error"].visible:
            self._plots["error"].visible = True

    # ----------------------------------------------------------------- bus in

    def _subscribe(self) -> None:
        declare = self.session.declare_subscriber
        for name in self.suit_names:
            self._subscribers.append(declare(bus.pose_key(name), self._pose_callback(name)))
            self._subscribers.append(declare(bus.status_key(name), self._status_callback(name)))
            self._subscribers.append(declare(bus.calibration_key(name), self._calibration_callback(name)))
        self._subscribers.append(declare(bus.control_key("record"), self._on_record_state))
        self._subscribers.append(declare(bus.control_key("replay"), self._on_replay_state))
        for key in [bus.command_key(name) for name in self.suit_names] + [bus.control_key("command")]:
            self._publishers[key] = bus.publisher(self.session, key)
        self._resubscribe_plots()

    def _decode(self, kind: type, sample: zenoh.Sample):
        try:
            return messages.decode(kind, sample.payload.to_bytes())
        except (msgspec.DecodeError, msgspec.ValidationError) as error:
            self._bad_messages += 1
            if self._bad_messages <= 5:
                log.warning("viewer: bad %s on %s: %s", kind.__name__, sample.key_expr, error)
            return None

    def _pose_callback(self, suit: str):
        view = self._suits[suit]

        def on_pose(sample: zenoh.Sample) -> None:
            pose = self._decode(messages.Pose, sample)
            if pose is None:
                return
            if len(pose.q) != len(pose.segments) or len(pose.positions) != len(pose.segments):
                self._bad_messages += 1
                return
            with self._lock:
                view.pose = pose
                view.poses_received += 1

        return on_pose

    def _status_callback(self, suit: str):
        view = self._suits[suit]

        def on_status(sample: zenoh.Sample) -> None:
            status = self._decode(messages.Status, sample)
            if status is None:
                return
            with self._lock:
                if status.source.startswith("worker"):
                    view.workers[status.source] = status
                else:
                    view.status = status
                    view.status_received_s = time.monotonic()
                    view.silent = frozenset(s.segment for s in status.sensors if s.silent)

        return on_status

    def _calibration_callback(self, suit: str):
        view = self._suits[suit]

        def on_calibration(sample: zenoh.Sample) -> None:
            record = self._decode(messages.CalibrationRecord, sample)
            if record is not None:
                with self._lock:
                    view.calibration = record
                    view.calibration_received_s = time.monotonic()

        return on_calibration

    def _on_record_state(self, sample: zenoh.Sample) -> None:
        state = self._decode(messages.RecordState, sample)
        if state is not None:
            with self._lock:
                self._record_state = state
                self._record_state_received_s = time.monotonic()

    def _on_replay_state(self, sample: zenoh.Sample) -> None:
        state = self._decode(messages.ReplayState, sample)
        if state is not None:
            with self._lock:
                self._replay_state = state

    def _resubscribe_plots(self) -> None:
        """Follow the sensor chosen for the plots: its imu, orientation and truth keys only."""
        suit, segment = self._suit_choice.value, self._plot_segment.value
        for subscriber in self._plot_subscribers:
            _undeclare(subscriber)
        self._plot_subscribers.clear()
        with self._lock:
            self._traces = traces = _Traces(capacity=4000)
        for plot in self._plots.values():
            plot.data = tuple(np.zeros(0) for _ in plot.data)
        self._plots["error"].visible = False

        def on_imu(sample: zenoh.Sample) -> None:
            imu = self._decode(messages.ImuSample, sample)
            if imu is not None:
                with self._lock:
                    traces.imu.append((traces.seconds(imu.t_ns), imu.gyr, imu.acc, imu.mag))
                    traces.changed = True

        def on_orientation(sample: zenoh.Sample) -> None:
            estimate = self._decode(messages.Orientation, sample)
            if estimate is not None:
                with self._lock:
                    traces.cov.append((traces.seconds(estimate.t_ns), estimate.cov_trace))
                    traces.estimates[estimate.seq] = np.asarray(estimate.q)
                    traces.match(estimate.seq, estimate.t_ns)
                    traces.changed = True

        def on_truth(sample: zenoh.Sample) -> None:
            truth = self._decode(messages.Truth, sample)
            if truth is not None:
                with self._lock:
                    traces.truth[truth.seq] = np.asarray(truth.q)
                    traces.match(truth.seq, truth.t_ns)
                    traces.changed = True

        declare = self.session.declare_subscriber
        self._plot_subscribers += [
            declare(bus.imu_key(suit, segment), on_imu),
            declare(bus.orientation_key(suit, segment), on_orientation),
            declare(bus.truth_key(suit, segment), on_truth),
        ]

    # ----------------------------------------------------------------- bus out

    def send(self, key: str, action: str, args: dict | None = None) -> messages.Command:
        """Publish a Command on a key; returns it."""
        with self._lock:
            self._command_seq += 1
            command = messages.Command(t_ns=time.time_ns(), seq=self._command_seq, action=action, args=args or {})
        publisher = self._publishers.get(key)
        if publisher is None:
            raise UserError(f"the viewer does not publish on {key!r}")
        publisher.put(messages.encode(command))
        log.info("viewer: %s %s on %s", action, command.args, key)
        return command

    def _send_to_suits(self, action: str, args: dict) -> list[str]:
        suits = self.suit_names if self._calibrate_all.value else [self._suit_choice.value]
        for suit in suits:
            self.send(bus.command_key(suit), action, args)
        return suits

    def _heading_reset(self) -> None:
        if self._countdown is not None and self._countdown.is_alive():
            return  # the panel shows the countdown; its calibration will replace the heading anyway
        suits = self._send_to_suits("heading_reset", {})
        now = time.monotonic()
        self._calibration_pending = _Pending("heading reset", suits, now, now + ANSWER_SLACK_S)
        self._render_calibration(now)

    def _start_calibration(self) -> None:
        """Count down in the panel, then send calibrate with the chosen pose."""
        if self._countdown is not None and self._countdown.is_alive():
            return
        pose = CALIBRATION_CHOICES.get(self._pose_choice.value, "npose")
        self._countdown = threading.Thread(target=self._count_down, args=(pose,), name="calibrate-countdown", daemon=True)
        self._countdown.start()

    def _count_down(self, pose: str) -> None:
        self._calibrate_button.disabled = True
        try:
            label = next(label for label, value in CALIBRATION_CHOICES.items() if value == pose)
            remaining = self.countdown_s
            while remaining > 0:
                self._calibrate_text.content = f"**Hold the {label}: calibrating in {math.ceil(remaining)} s**"
                step = min(1.0, remaining)
                if self._stop.wait(step):
                    return
                remaining -= step
            suits = self._send_to_suits("calibrate", {"pose": pose})
            now = time.monotonic()
            # The pose service answers with a CalibrationRecord, or refuses in its log only.
            windows = CALIBRATION_WINDOW_S + (SECOND_POSE_TIMEOUT_S if "+" in pose else 0.0)
            self._calibration_pending = _Pending(f"calibrate ({label})", suits, now, now + windows + ANSWER_SLACK_S)
            self._render_calibration(now)
        finally:
            self._calibrate_button.disabled = False

    def _toggle_record(self) -> None:
        now = time.monotonic()
        with self._lock:
            recording = self._record_state is not None and self._record_state.recording
            pending = self._record_pending
            if pending is not None and now < pending.deadline_s:
                return  # a second click before the recorder answered the first (a double click)
            self._record_pending = None
            self._record_notice = ""
        if recording:
            self.send(bus.control_key("command"), "record_stop")
            self._record_pending = _Pending("record_stop", [], now, now + RECORD_ANSWER_S)
        else:
            path = self._record_path.value.strip()
            if not path:
                self._record_notice = "**error:** enter a file name first"
            else:
                self.send(bus.control_key("command"), "record_start", {"path": path})
                self._record_pending = _Pending("record_start", [], now, now + RECORD_ANSWER_S, path=path)
        with self._lock:
            state = self._record_state
        self._record_text.content = self._record_markdown(state, now)

    def _record_markdown(self, state: messages.RecordState | None, now: float) -> str:
        """The recorder's state, or what the viewer knows better: a local error, a command on its way
        or one no recorder answered (``margsuit replay`` has none)."""
        with self._lock:
            pending = self._record_pending
            if pending is not None and _record_answered(pending, state, self._record_state_received_s):
                self._record_pending = pending = None
            if pending is not None and now >= pending.deadline_s:
                self._record_pending = None
                self._record_notice = (
                    f"**error:** no recorder answered {pending.what} within {RECORD_ANSWER_S:.0f} s: nothing is recorded"
                    + (" (`margsuit replay` does not record; `margsuit run --record FILE` does)" if state is None else "")
                )
                pending = None
            notice = self._record_notice
        if notice:
            return notice
        if pending is not None:
            doing = f"starting to record to `{pending.path}`" if pending.what == "record_start" else "stopping the recording"
            return f"{doing}…"
        return panel.record_markdown(state)

    def _toggle_play(self) -> None:
        with self._lock:
            playing = self._replay_state is not None and self._replay_state.playing
        self.send(bus.control_key("command"), "pause" if playing else "play")

    def _on_speed(self, event: viser.GuiEvent) -> None:
        if event.client is not None:  # a user's change, not the panel following the state
            value = 0.0 if event.target.value == "max" else float(event.target.value)
            self.send(bus.control_key("command"), "speed", {"value": value})

    def _on_seek(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.send(bus.control_key("command"), "seek", {"position_s": float(event.target.value)})

    def _on_loop(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.send(bus.control_key("command"), "loop", {"value": bool(event.target.value)})

    def _on_axes(self, event: viser.GuiEvent) -> None:
        for view in self._suits.values():
            for frame in view.frames.values():
                frame.show_axes = bool(event.target.value)


def _record_answered(pending: _Pending, state: messages.RecordState | None, received_s: float) -> bool:
    """Whether a RecordState that came after the command answers it."""
    if state is None or received_s < pending.sent_s:
        return False
    if pending.what == "record_stop":
        return not state.recording
    if state.recording:
        return True
    return bool(state.error) and state.path in (pending.path, os.path.expanduser(pending.path))


def _closest_speed(speed: float) -> str:
    finite = [choice for choice in SPEEDS if choice != "max"]
    return min(finite, key=lambda choice: abs(float(choice) - speed))


def _port_taken(host: str, port: int) -> bool:
    """True when something already listens on host:port."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError:
            return True
    return False


def _stop_quietly(server: viser.ViserServer) -> None:
    with contextlib.redirect_stdout(io.StringIO()):
        server.stop()


def _bus_links(session: zenoh.Session) -> int:
    """Zenoh sessions (peers, routers, clients) this one is connected to."""
    try:
        return len(session.info.transports())
    except (AttributeError, zenoh.ZError):  # transports() is marked unstable in zenoh-python
        return len(session.info.peers_zid()) + len(session.info.routers_zid())


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except zenoh.ZError:
        pass
