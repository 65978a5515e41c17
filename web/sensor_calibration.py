"""The page of ``margsuit calibrate-sensors``: what to do now, and every sensor's coverage of the sphere.

It reads the procedure's progress from the bus (``margsuit/<suit>/calibrate_sensors``) and shows
one sphere per sensor, laid out like the body (head on top, left arm on the left, ...): its 64
cells are grey (amber while it is being turned) until the sensor's field has pointed through them,
then green; its label says its share of the sphere and what it still needs ("turn", "hold still", "ok"). The panel says the prompt, the
phase's time and, at the end, the result of every fit and the file written.
"""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time

import msgspec
import numpy as np
import viser

from margsuit.errors import UserError
from margsuit.server.acquisition.calibration_procedure import Progress, progress_key
from margsuit.server.acquisition.sensor_fits import CELLS

log = logging.getLogger("margsuit.web")

SPHERE_RADIUS_M = 0.11
GREY, GREEN, AMBER = (170, 170, 170), (40, 170, 70), (230, 150, 30)
# Where each segment's sphere sits (x right, z up, metres), roughly a body seen from the front.
LAYOUT = {
    "head": (0.0, 1.5), "torso": (0.0, 1.2), "pelvis": (0.0, 0.9),
    "upper_arm_l": (-0.35, 1.3), "forearm_l": (-0.6, 1.1), "hand_l": (-0.85, 0.9),
    "upper_arm_r": (0.35, 1.3), "forearm_r": (0.6, 1.1), "hand_r": (0.85, 0.9),
    "thigh_l": (-0.22, 0.6), "shank_l": (-0.3, 0.3), "foot_l": (-0.38, 0.0),
    "thigh_r": (0.22, 0.6), "shank_r": (0.3, 0.3), "foot_r": (0.38, 0.0),
}
LAYOUT_SCALE = 1.6  # spreads the layout so that the spheres stand apart
LINGER_S = 3.0  # s the page stays up after the result, so that it can be read there too


class SensorCalibrationPage:
    """A viser page on ``host:port`` fed by the procedure's progress on the bus; start() and close()."""

    def __init__(self, session, suit: str = "suit0", host: str = "127.0.0.1", port: int = 8080) -> None:
        self.session, self.suit, self.host, self.requested_port = session, suit, host, port
        self.server: viser.ViserServer | None = None
        self._latest: Progress | None = None
        self._shown: Progress | None = None
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subscriber = None
        self._spheres: dict[str, tuple] = {}  # segment -> (point cloud, label)
        self._decode = msgspec.json.Decoder(Progress).decode
        self.updates = 0  # progress messages rendered

    @property
    def url(self) -> str:
        assert self.server is not None, "the page is not started"
        host = "127.0.0.1" if self.host in ("0.0.0.0", "", "::") else self.host
        return f"http://{host}:{self.server.get_port()}"

    def start(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints its own URL box
            self.server = viser.ViserServer(host=self.host, port=self.requested_port, label="margsuit sensor calibration",
                                            verbose=False)
        if self.requested_port and self.server.get_port() != self.requested_port:
            self.close()
            raise UserError(f"http port {self.host}:{self.requested_port} is not available; choose another with --port")
        server = self.server
        server.scene.set_up_direction("+z")
        # Looking at the layout from the front (-y), all of it in view.
        server.initial_camera.position = (0.0, -3.4, 1.1)
        server.initial_camera.look_at = (0.0, 0.0, 1.0)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        gui = server.gui
        gui.add_markdown("## Sensor calibration")
        self._steps = gui.add_markdown(steps_markdown(None))
        self._prompt = gui.add_markdown("_waiting for the first samples_")
        self._phase = gui.add_progress_bar(0.0, animated=True)
        self._table = gui.add_markdown("")
        self._result = gui.add_markdown("")
        self._subscriber = self.session.declare_subscriber(progress_key(self.suit), self._on_progress)
        self._thread = threading.Thread(target=self._render_loop, name="margsuit-calibration-page", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._subscriber is not None:
            with contextlib.suppress(Exception):
                self._subscriber.undeclare()
            self._subscriber = None
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
            self.server = None

    def wait_shown(self, _seq: int = 0, linger_s: float = LINGER_S) -> None:
        """Let the final state reach the page and stay there ``linger_s`` (the command is about to exit)."""
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and (self._shown is None or not self._shown.output):
            time.sleep(0.05)
        if self.server is not None and self.server.get_clients():
            time.sleep(linger_s)

    def _on_progress(self, sample) -> None:
        try:
            progress = self._decode(sample.payload.to_bytes())
        except msgspec.ValidationError:
            return
        with self._lock:
            self._latest = progress
        self._wake.set()

    def _render_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            with self._lock:
                progress, self._latest = self._latest, None
            if progress is not None and not self._stop.is_set():
                self._render(progress)
                self._shown = progress
                self.updates += 1

    def _render(self, progress: Progress) -> None:
        if progress.output == "interrupted":
            self._prompt.content = "### Interrupted: no calibration written"
        elif progress.output:
            self._prompt.content = f"### Done: wrote `{progress.output}`"
        else:
            self._prompt.content = f"### {progress.prompt}"
        self._steps.content = steps_markdown(progress)
        share = min(1.0, progress.elapsed_s / progress.timeout_s) if progress.timeout_s > 0 else 1.0
        self._phase.value = 100.0 * (1.0 if progress.phase == "done" else share)
        self._table.content = sensor_table(progress)
        self._result.content = "\n".join(f"- {line}" for line in progress.result)
        for sensor in progress.sensors:
            self._draw_sphere(sensor, progress.phase)

    def _draw_sphere(self, sensor, phase: str) -> None:
        x, z = LAYOUT.get(sensor.segment, (1.2 + 0.3 * (sensor.index % 5), 0.3 * (sensor.index // 5)))
        centre = np.array([LAYOUT_SCALE * x, 0.0, LAYOUT_SCALE * z])
        covered = np.asarray(sensor.covered, dtype=bool) if sensor.covered else np.zeros(len(CELLS), dtype=bool)
        colours = np.where(covered[:, None], np.array(GREEN), np.array(GREY)).astype(np.uint8)
        if sensor.needs and phase == "turn":
            colours[~covered] = AMBER  # what is still to be turned through
        text = sphere_label(sensor, phase)
        entry = self._spheres.get(sensor.segment)
        if entry is None:
            cloud = self.server.scene.add_point_cloud(f"/sensors/{sensor.segment}/cells", points=CELLS * SPHERE_RADIUS_M,
                                                      colors=colours, point_size=0.035, position=tuple(centre))
            label = self.server.scene.add_label(f"/sensors/{sensor.segment}/label", text,
                                                position=tuple(centre + [0.0, 0.0, SPHERE_RADIUS_M + 0.03]))
            self._spheres[sensor.segment] = (cloud, label)
        else:
            cloud, label = entry
            cloud.colors = colours
            label.text = text


STEPS = (("still", "Keep every sensor still (lay them down)"),
         ("turn", "Turn every sensor through all orientations, pausing in several"),
         ("done", "Fit every sensor and write the file"))


def steps_markdown(progress: Progress | None) -> str:
    """The three steps, each marked done, now or next."""
    now = [phase for phase, _ in STEPS].index(progress.phase) if progress is not None else -1
    if progress is not None and progress.output:
        now = len(STEPS)
    marks = ["done" if k < now else "**now**" if k == now else "next" for k in range(len(STEPS))]
    return "\n".join(f"{k + 1}. {text}: {mark}" for k, ((_, text), mark) in enumerate(zip(STEPS, marks)))


def sphere_label(sensor, phase: str) -> str:
    """'head 45 % turn', 'head 92 % hold still', 'head 95 % ok': short, the table says the rest."""
    if not sensor.needs:
        what = "ok"
    elif phase == "still":
        what = "keep still"
    elif sensor.needs.startswith("turn"):
        what = "turn"
    elif sensor.needs.startswith("no samples"):
        what = "silent"
    else:
        what = "hold still"  # in more orientations, or with an axis up and down
    return f"{sensor.segment} {100 * sensor.coverage:.0f} % {what}"


def sensor_table(progress: Progress) -> str:
    """The panel's table: one row per sensor, what it lacks first."""
    rows = ["| sensor | # | sphere | held | gyro | needs |", "|:--|--:|--:|--:|:--|:--|"]
    for s in sorted(progress.sensors, key=lambda s: (not s.needs, s.index)):
        rows.append(f"| {s.segment} | {s.index} | {100 * s.coverage:.0f} % | {s.orientations} | "
                    f"{'ok' if s.gyr_done else f'{s.still_s:.1f} s still'} | {s.needs or 'nothing'} |")
    waiting = progress.waiting_for
    head = (f"**still to do: {', '.join(waiting)}**" if waiting and progress.phase != "done"
            else "every sensor done" if progress.phase != "still" else "")
    return head + "\n\n" + "\n".join(rows)
