"""The panel in headless Chromium against a real pose service: each click's answer is the pose
service's own (done, or refused with its reason), an N-pose asks for steps, and a replay offers no
calibration; the recording's folder, the covariance axis and the replay slider read right."""

from __future__ import annotations

import contextlib
import math
import threading
import time

import pytest
from conftest_browser import Inbox, chromium, two_sessions, wait_for_peer, wait_until, waving_pose
from conftest_browser import open_page as open_viewer_page

from margsuit.server.pipeline.pose_service import PoseService
from margsuit.server.recording.recorder import RecorderService
from margsuit.server.transport import bus, messages
from margsuit.skeleton.segments import SEGMENTS
from margsuit.web.controls import ANSWER_SLACK_S
from margsuit.web.viewer import Viewer

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def browser():
    with chromium() as browser:
        yield browser


PERIOD_S = 0.04


class Wearer:
    """Orientations of every segment at 25 Hz of sensor and wall time, from a thread (a modest
    rate: the page under test shares the machine); ``turning``: the pelvis turns 40 deg/s."""

    def __init__(self, session, suit: str = "suit0") -> None:
        self.publishers = [bus.publisher(session, bus.orientation_key(suit, name)) for name in SEGMENTS]
        self.turning = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        tick = 0
        while not self._stop.wait(PERIOD_S):
            tick += 1
            t_ns = 1_000_000_000 + tick * int(PERIOD_S * 1e9)
            angle = math.radians(40.0) * tick * PERIOD_S if self.turning else 0.0
            for index, publisher in enumerate(self.publishers):
                q = (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)) if index == 0 else (1.0, 0.0, 0.0, 0.0)
                publisher.put(messages.encode(messages.Orientation(t_ns, tick, q, (0.0, 0.0, 0.0), 0.01)))

    def __enter__(self) -> Wearer:
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join()
        for publisher in self.publishers:
            publisher.undeclare()


@contextlib.contextmanager
def served(source_label: str = "sim", pose_service: bool = True):
    """A viewer of suit0 and (optionally) a real pose service on one session, a wearer on another."""
    with two_sessions() as (viewer_session, test_session):
        with contextlib.ExitStack() as stack:
            if pose_service:
                stack.enter_context(PoseService(viewer_session))
            viewer = stack.enter_context(
                Viewer(viewer_session, ["suit0"], port=0, source_label=source_label, countdown_s=1.0, max_render_hz=10.0, shadows=False)
            )
            wait_for_peer(viewer_session, test_session, bus.orientation_key("suit0", "pelvis"))
            yield viewer, viewer_session, test_session


def open_page(browser, viewer):
    return open_viewer_page(browser, viewer, wait_for_scene=False, height=900)


def click(page, name):
    page.get_by_role("button", name=name, exact=True).click(no_wait_after=True)


def test_every_heading_reset_the_pose_service_applied_reads_done(browser):
    """The pose service answers within a millisecond, often before the viewer's send returns: each answer counts."""
    with served() as (viewer, _, test_session), Wearer(test_session):
        wait_until(lambda: viewer.state.suits["suit0"].pose is not None, 10.0, "the pose service's first pose")
        page = open_page(browser, viewer)
        try:
            for attempt in range(4):
                click(page, "Heading reset")
                wanted = f"-{attempt + 1}"
                wait_until(lambda wanted=wanted: viewer.controls.request is not None and viewer.controls.request.id.endswith(wanted),
                           15.0, "the request")
                page.get_by_text("suit0: done at").wait_for(timeout=30_000)
                request = viewer.controls.request
                deadline_s = request.deadline_s
                wait_until(lambda deadline_s=deadline_s: time.monotonic() > deadline_s + 0.6, ANSWER_SLACK_S + 2.0, "the answer's deadline")
                assert page.get_by_text("suit0: done at").is_visible(), page.inner_text("body")
                assert not page.get_by_text("no answer").is_visible()
        finally:
            page.close()


def test_a_calibration_refused_because_the_wearer_moved_says_so_on_the_page(browser):
    with served() as (viewer, _, test_session), Wearer(test_session) as wearer:
        wait_until(lambda: viewer.state.suits["suit0"].pose is not None, 10.0, "the pose service's first pose")
        wearer.turning = True
        page = open_page(browser, viewer)
        try:
            click(page, "Calibrate")
            refused = page.get_by_text("suit0: refused at")
            refused.wait_for(timeout=30_000)
            text = refused.inner_text()
            assert "the wearer was moving during the npose: pelvis (" in text and "hold the npose still" in text, text
        finally:
            page.close()


def test_after_an_npose_the_page_asks_for_steps_and_says_when_they_did_not_show_the_facing(browser):
    with served() as (viewer, _, test_session), Wearer(test_session):
        wait_until(lambda: viewer.state.suits["suit0"].pose is not None, 10.0, "the pose service's first pose")
        page = open_page(browser, viewer)
        try:
            click(page, "Calibrate")
            # The prompt lasts the 6 s of steps: read from the panel text every page is sent (a page
            # on a loaded machine may draw it late), then the outcome in the page itself.
            wait_until(lambda: "Now take a few steps" in viewer.controls.calibrate_text.content, 30.0, "the prompt for steps")
            page.get_by_text("suit0: N-pose, since").wait_for(timeout=30_000)  # in force meanwhile
            # The wearer stood still: the pose service kept the N-pose and says why.
            not_found = page.get_by_text("suit0: N-pose taken; the facing was not found at")
            not_found.wait_for(timeout=30_000)
            assert "take a few steps after the N-pose" in not_found.inner_text()
        finally:
            page.close()


def test_a_replay_offers_no_calibration_and_shows_its_workers_as_recorded(browser):
    with served("replay:take.mcap", pose_service=False) as (viewer, _, test_session):
        commands = Inbox(test_session, ["margsuit/*/command"], messages.Command)
        worker = messages.WorkerHealth("host-w0-4242", 4242, "studio-pc", ["suit0/pelvis", "suit0/torso"], 1234)
        status = messages.Status(time.time_ns(), 1, "worker:host-w0-4242", workers=[worker])
        test_session.put(bus.status_key("suit0"), messages.encode(status))
        test_session.put(bus.pose_key("suit0"), messages.encode(waving_pose(0.0, 0)))
        page = open_page(browser, viewer)
        try:
            page.get_by_text("the recorded session's workers").wait_for(timeout=30_000)
            assert "pid" not in page.get_by_text("host-w0-4242").inner_text()  # no PID of a process that does not run
            for name in ("Calibrate", "Heading reset"):
                assert page.get_by_role("button", name=name, exact=True).is_disabled()
            assert page.get_by_text("A replay shows the recorded calibration").is_visible()
            page.get_by_role("button", name="Heading reset", exact=True).click(force=True, no_wait_after=True)
            time.sleep(1.0)  # a command would have reached the bus by now
            assert commands.items == []
        finally:
            page.close()
            commands.close()


def test_a_recording_names_its_folder_and_a_bare_name_gets_mcap(browser, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a relative name is written here, and the page says where that is
    with served(pose_service=False) as (viewer, _, test_session), RecorderService(test_session):
        page = open_page(browser, viewer)
        try:
            page.get_by_text("not recording").wait_for(timeout=30_000)
            field = page.get_by_role("textbox").last
            field.fill("take")
            field.press("Enter")
            wait_until(lambda: viewer.controls.record_path.value == "take", 5.0, "the file name on the server")
            click(page, "Start recording")
            page.get_by_text(f"REC take.mcap in folder {tmp_path}").wait_for(timeout=30_000)
            click(page, "Stop recording")
            page.get_by_text(f"stopped; last file take.mcap in folder {tmp_path}").wait_for(timeout=30_000)
            assert sorted(p.name for p in tmp_path.iterdir()) == ["take.mcap"]
        finally:
            page.close()


# Tick labels of a page's uPlot chart (drawn on a canvas), and whether each fits the axis' width.
AXIS_LABELS = """(title) => {
    const charts = Object.values(window.__viserTestpoints?.uplots ?? {}).map(u => u.chart);
    const chart = charts.find(c => (c.root.querySelector('.u-title')?.textContent ?? '').startsWith(title));
    if (!chart || !chart.axes[1]._values) return null;
    chart.ctx.font = chart.axes[1].font[0];
    const room = chart.axes[1]._size - chart.axes[1].gap - chart.axes[1].ticks.size;
    return {labels: chart.axes[1]._values.filter(v => v !== ''), fit: chart.axes[1]._values.every(v => chart.ctx.measureText(v).width * devicePixelRatio <= room * devicePixelRatio + 1)};
}"""


def test_the_covariance_axis_reads_a_different_number_at_every_tick(browser):
    with served(pose_service=False) as (viewer, _, test_session):
        publisher = bus.publisher(test_session, bus.orientation_key("suit0", "pelvis"))
        try:
            for seq in range(200):  # a converged filter: the trace moves in its 4th decimal (0.0010 .. 0.0014)
                trace = 1.2e-3 + 0.2e-3 * math.sin(seq / 20)
                publisher.put(messages.encode(messages.Orientation(seq * 10_000_000, seq, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), trace)))
            page = open_page(browser, viewer)
            try:
                page.get_by_text("Covariance trace (×10⁻³)").wait_for(timeout=30_000)
                axis = wait_until(lambda: page.evaluate(AXIS_LABELS, "Covariance trace"), 10.0, "the drawn axis")
                assert len(axis["labels"]) >= 2 and len(set(axis["labels"])) == len(axis["labels"]), axis
                assert axis["fit"], axis
            finally:
                page.close()
        finally:
            publisher.undeclare()


def test_the_replay_slider_ends_at_the_duration_to_a_tenth(browser):
    with served("replay:take.mcap", pose_service=False) as (viewer, _, test_session):
        page = open_page(browser, viewer)
        try:
            state = messages.ReplayState(time.time_ns(), 1, "take.mcap", position_s=2.0, duration_s=32.598389, playing=False,
                                         speed=1.0, loop=False)
            test_session.put(bus.control_key("replay"), messages.encode(state))
            page.get_by_text("2.0 / 32.6 s").wait_for(timeout=30_000)
            slider = page.locator(".mantine-Slider-root")
            slider.get_by_text("32.6", exact=True).wait_for(timeout=30_000)
            assert "32.598389" not in page.inner_text("body")
        finally:
            page.close()
