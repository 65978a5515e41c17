"""Helpers of the viewer tests: a viewer and a test publisher on two loopback Zenoh sessions.

Not a conftest.py (pytest does not load it by itself): the viewer test files import it.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np

from margsuit.estimator import quaternion
from margsuit.server.transport import bus, messages
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.kinematics import forward_kinematics
from margsuit.skeleton.segments import INDEX, SEGMENTS

BODY = BodyModel.from_height(1.75)
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@contextlib.contextmanager
def chromium() -> Iterator[object]:
    """Debian's headless Chromium through playwright."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def open_page(browser, viewer, wait_for_scene: bool = True, height: int = 500):
    """A new page on the viewer; ``wait_for_scene``: until the avatars' meshes have arrived."""
    page = browser.new_page(viewport={"width": 800, "height": height})
    page.goto(viewer.url)
    if wait_for_scene:
        page.wait_for_function(
            "() => window.__viserMutable && Object.keys(window.__viserMutable.nodeRefFromName).some(n => n.endsWith('/hand_l/shape'))",
            timeout=30_000,
        )
    return page


def wait_until(condition: Callable[[], object], timeout_s: float = 10.0, what: str = "condition") -> object:
    """Poll ``condition`` until it returns something truthy; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def waving_pose(t_s: float, seq: int, segments: tuple[str, ...] = SEGMENTS) -> messages.Pose:
    """The reference pose with the left arm swinging sideways (abduction 30..110 deg)."""
    q_E_B = np.tile([1.0, 0.0, 0.0, 0.0], (len(SEGMENTS), 1))
    abduction = np.radians(70.0 + 40.0 * np.sin(2.0 * t_s))
    arm = quaternion.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(abduction))
    for segment in ("upper_arm_l", "forearm_l", "hand_l"):
        q_E_B[INDEX[segment]] = arm
    positions = forward_kinematics(BODY, q_E_B, BODY.reference_root)
    keep = [INDEX[name] for name in segments]
    return messages.Pose(
        t_ns=int(t_s * 1e9),
        seq=seq,
        segments=list(segments),
        q=q_E_B[keep].tolist(),
        positions=positions[keep].tolist(),
    )


class PosePublisher:
    """Publishes ``waving_pose`` for some suits at ``rate_hz`` from a thread."""

    def __init__(self, session, suits: list[str], rate_hz: float = 50.0) -> None:
        self.publishers = {suit: bus.publisher(session, bus.pose_key(suit)) for suit in suits}
        self.period_s = 1.0 / rate_hz
        self.sent = 0
        self.last: messages.Pose | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        start = time.monotonic()
        while not self._stop.wait(self.period_s):
            pose = waving_pose(time.monotonic() - start, self.sent)
            payload = messages.encode(pose)
            for publisher in self.publishers.values():
                publisher.put(payload)
            self.last = pose
            self.sent += 1

    def __enter__(self) -> PosePublisher:
        self._thread.start()
        return self

    def __exit__(self, *_exc) -> None:
        self._stop.set()
        self._thread.join()
        for publisher in self.publishers.values():
            publisher.undeclare()


@contextlib.contextmanager
def two_sessions() -> Iterator[tuple[object, object]]:
    """(viewer session listening on a free loopback port, test session connected to it)."""
    endpoint = bus.free_tcp_endpoint()
    with bus.open_session(listen=[endpoint]) as viewer_session:
        with bus.open_session(connect=[endpoint], listen=[]) as test_session:
            yield viewer_session, test_session


class Inbox:
    """Collects decoded messages of one type from a subscription, in arrival order."""

    def __init__(self, session, keys: list[str], kind: type) -> None:
        self.items: list[tuple[str, object]] = []
        self._lock = threading.Lock()
        self._kind = kind
        self.subscribers = [session.declare_subscriber(key, self._on_sample) for key in keys]

    def _on_sample(self, sample) -> None:
        message = messages.decode(self._kind, sample.payload.to_bytes())
        with self._lock:
            self.items.append((str(sample.key_expr), message))

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()

    def find(self, predicate: Callable[[str, object], bool]):
        with self._lock:
            return next(((key, item) for key, item in self.items if predicate(key, item)), None)


def wait_for_peer(viewer_session, test_session, key: str, timeout_s: float = 5.0) -> None:
    """Wait until a publisher of the test session on ``key`` has a matching subscriber."""
    publisher = bus.publisher(test_session, key)
    try:
        wait_until(lambda: getattr(publisher.matching_status, "matching", publisher.matching_status), timeout_s, f"a subscriber on {key}")
    finally:
        publisher.undeclare()
