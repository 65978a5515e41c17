"""The live plots of one chosen sensor: raw MARG samples, the filter's covariance trace and, with
the simulator, the error against the true orientation. Only that sensor's keys are subscribed."""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable

import numpy as np
import viser
import zenoh

from margsuit.estimator import quaternion
from margsuit.server.transport import bus, messages
from margsuit.skeleton.segments import SEGMENTS

AXIS_COLORS = ("#d62728", "#2ca02c", "#1f77b4")
CAPACITY = 4000  # samples kept per trace
COVARIANCE_TITLE = "Covariance trace"


class _Traces:
    """The chosen sensor's recent samples."""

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


def engineering_exponent(largest: float) -> int:
    """The multiple of 3 that brings ``largest`` into [1, 1000): the covariance trace is shown
    as e.g. "×10⁻³" with plain tick numbers (uPlot formats ticks to 3 decimals: 0.0012 reads "0.001")."""
    if not math.isfinite(largest) or largest <= 0:
        return 0
    return 3 * math.floor(math.log10(largest) / 3)


_SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def scaled_title(title: str, exponent: int) -> str:
    return title if exponent == 0 else f"{title} (×10{str(exponent).translate(_SUPERSCRIPT)})"


class Plots:
    """The "Plots" folder: a sensor menu and one chart per quantity, fed from the bus."""

    def __init__(self, server: viser.ViserServer, session: zenoh.Session, decode: Callable, window_s: float) -> None:
        self.server = server
        self.session = session
        self._decode = decode
        self.window_s = window_s
        self._lock = threading.Lock()
        self._traces = _Traces(CAPACITY)
        self._subscribers: list[zenoh.Subscriber] = []
        self._cov_exponent = 0
        self.suit = ""

    def build(self, suit: str) -> None:
        gui = self.server.gui
        with gui.add_folder("Plots"):
            self.segment_choice = gui.add_dropdown("Sensor", SEGMENTS, initial_value="pelvis")
            self.handles = {
                "gyr": self._add("Gyroscope (rad/s)", ("x", "y", "z")),
                "acc": self._add("Accelerometer (m/s²)", ("x", "y", "z")),
                "mag": self._add("Magnetometer (µT)", ("x", "y", "z")),
                "cov": self._add(COVARIANCE_TITLE, ("trace",)),
                "error": self._add("Error against truth (deg)", ("error",), visible=False),
            }
        self.segment_choice.on_update(lambda event: self.follow(self.suit))
        self.follow(suit)

    def _add(self, title: str, names: tuple[str, ...], visible: bool = True) -> viser.GuiUplotHandle:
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

    def follow(self, suit: str) -> None:
        """Plot one sensor of ``suit`` (the Sensor menu's): subscribe its imu, orientation and truth keys only."""
        self.suit = suit
        segment = self.segment_choice.value
        self.close()
        with self._lock:
            self._traces = traces = _Traces(CAPACITY)
        for plot in self.handles.values():
            plot.data = tuple(np.zeros(0) for _ in plot.data)
        self.handles["error"].visible = False
        lock, decode = self._lock, self._decode

        def on_imu(sample: zenoh.Sample) -> None:
            imu = decode(messages.ImuSample, sample)
            if imu is not None:
                with lock:
                    traces.imu.append((traces.seconds(imu.t_ns), imu.gyr, imu.acc, imu.mag))
                    traces.changed = True

        def on_orientation(sample: zenoh.Sample) -> None:
            estimate = decode(messages.Orientation, sample)
            if estimate is not None:
                with lock:
                    traces.cov.append((traces.seconds(estimate.t_ns), estimate.cov_trace))
                    traces.estimates[estimate.seq] = np.asarray(estimate.q)
                    traces.match(estimate.seq, estimate.t_ns)
                    traces.changed = True

        def on_truth(sample: zenoh.Sample) -> None:
            truth = decode(messages.Truth, sample)
            if truth is not None:
                with lock:
                    traces.truth[truth.seq] = np.asarray(truth.q)
                    traces.match(truth.seq, truth.t_ns)
                    traces.changed = True

        declare = self.session.declare_subscriber
        self._subscribers = [
            declare(bus.imu_key(suit, segment), on_imu),
            declare(bus.orientation_key(suit, segment), on_orientation),
            declare(bus.truth_key(suit, segment), on_truth),
        ]

    def render(self) -> None:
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
            keep = t >= t[-1] - self.window_s
            for column, name in ((1, "gyr"), (2, "acc"), (3, "mag")):
                values = np.array([row[column] if row[column] is not None else (np.nan,) * 3 for row in imu])
                self.handles[name].data = (t[keep], *values[keep].T)
        if cov:
            array = np.array(cov)
            keep = array[:, 0] >= array[-1, 0] - self.window_s
            exponent = engineering_exponent(float(np.nanmax(np.abs(array[keep, 1]), initial=0.0)))
            if exponent != self._cov_exponent:  # a new title rebuilds the chart in the page: only on a change of scale
                self._cov_exponent = exponent
                self.handles["cov"].title = scaled_title(COVARIANCE_TITLE, exponent)
            self.handles["cov"].data = (array[keep, 0], array[keep, 1] * 10.0**-exponent)
        if error:
            array = np.array(error)
            keep = array[:, 0] >= array[-1, 0] - self.window_s
            self.handles["error"].data = (array[keep, 0], array[keep, 1])
            if not self.handles["error"].visible:
                self.handles["error"].visible = True

    def close(self) -> None:
        for subscriber in self._subscribers:
            try:
                subscriber.undeclare()
            except zenoh.ZError:
                pass
        self._subscribers = []
