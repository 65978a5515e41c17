"""Text of the viewer's panel: health table, record and replay lines (pure functions)."""

from __future__ import annotations

import os
import time

from margsuit.server.transport.messages import RecordState, ReplayState, Status
from margsuit.web.state import Answer, Request, SuitState

SILENT_MARK = "**SILENT**"  # plain text: headless and minimal browsers lack emoji fonts
SATURATED_MARK = "*saturated*"
OK_MARK = "ok"


def sensor_mark(silent: bool, saturated: int) -> str:
    """The state column of one sensor: silent beats saturated beats fine."""
    if silent:
        return SILENT_MARK
    if saturated > 0:
        return f"{SATURATED_MARK} ({saturated})"
    return OK_MARK


STALE_AFTER_S = 3.0  # a status older than this means the acquisition stopped reporting


def health_markdown(status: Status | None, age_s: float, recorded: bool = False) -> str:
    """A markdown table of an acquisition Status; ``age_s`` is how long ago it arrived;
    ``recorded``: replayed from a recording (a paused replay sends none: not stale)."""
    if status is None:
        return "_no status received yet_"
    if recorded:
        heading = f"recorded status from `{status.source}`"
    else:
        stale = f" — **STALE**, no status for {age_s:.0f} s" if age_s > STALE_AFTER_S else ""
        heading = f"status from `{status.source}`, {age_s:.1f} s ago{stale}"
    lines = [
        heading,
        "",
        "| segment | # | Hz | drops | CRC | seen (s) | state |",
        "|:--|--:|--:|--:|--:|--:|:--|",
    ]
    for sensor in status.sensors:
        lines.append(
            f"| {sensor.segment} | {sensor.sensor} | {sensor.rate_hz:.0f} | {sensor.dropped} "
            f"| {sensor.crc_errors} | {sensor.last_seen_s:.2f} | {sensor_mark(sensor.silent, sensor.saturated)} |"
        )
    if not status.sensors:
        lines.append("| _none_ | | | | | | |")
    if status.events:
        lines.append("")
        lines.extend(f"- {event}" for event in status.events[-5:])
    return "\n".join(lines)


def workers_markdown(workers: dict[str, Status], recorded: bool = False) -> str:
    """One line per estimator worker from its latest ``worker:...`` Status; ``recorded``: the
    statuses come from a replayed recording, whose workers do not run now."""
    lines = []
    for source in sorted(workers):
        for worker in workers[source].workers:
            where = f"on {worker.host}" if recorded else f"on {worker.host} (pid {worker.pid})"
            lines.append(f"- `{worker.worker}` {where}: {len(worker.segments)} segments, {worker.updates} updates")
    if recorded:
        return "_the recorded session's workers (none runs in a replay):_\n" + "\n".join(lines) if lines else ""
    return "\n".join(lines) if lines else "_no worker status_"


# The pose service's calibration methods, as the panel names them.
METHOD_LABELS = {
    "npose": "N-pose",
    "tpose": "T-pose",
    "npose+tpose": "N-pose, then T-pose",
    "npose+forward_bend": "N-pose, then forward bend",
    "npose+hinges": "N-pose and the facing from the steps",
    "heading_reset": "Heading reset",
    "file": "from the calibration file",
    "identity": "none (each sensor taken as its segment)",
}


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def clock(wall_s: float) -> str:
    """Local wall-clock time of day, to the second: a status line that does not age in place."""
    return time.strftime("%H:%M:%S", time.localtime(wall_s))


def request_markdown(request: Request, answers: dict[str, list[Answer]], now_s: float, steps_s: float, slack_s: float) -> str:
    """What became of a calibrate or heading reset, one line per suit: waiting, refused (with the
    pose service's reason), done, or no answer by the deadline. After an N-pose the wearer is asked
    to walk for ``steps_s`` (the pose service finds the facing from the knees meanwhile)."""
    waiting = now_s < request.deadline_s and any(not answers.get(suit) for suit in request.suits)
    head = f"**{request.label}** at {clock(request.wall_s)}"
    if waiting:
        head += f", waiting up to {max(0.0, request.deadline_s - now_s):.0f} s more"
    lines = [head]
    for suit in request.suits:
        lines.append(f"- {suit}: {_outcome(request, answers.get(suit, []), now_s, steps_s, slack_s)}")
    return "\n".join(lines)


def _outcome(request: Request, answers: list[Answer], now_s: float, steps_s: float, slack_s: float) -> str:
    follow_up = next((a for a in answers if a.message.method == "npose+hinges"), None)
    first = next((a for a in answers if a.message.method != "npose+hinges"), None)
    if first is None and follow_up is not None:  # a one-pose N-pose replaced while the wearer walked
        first = follow_up
    if first is None:
        if now_s < request.deadline_s:
            return "waiting for the pose service…" + (" hold still" if request.action == "calibrate" else "")
        return (f"**no answer** within {request.deadline_s - request.sent_s:.0f} s: nothing was applied "
                "(is a pose service running? `margsuit run` has one)")
    if first.refused:
        return f"**refused** at {clock(first.wall_s)}: {first.message.reason}"
    if request.action != "calibrate":
        return f"**done** at {clock(first.wall_s)}"
    if request.flow != "npose":
        return f"**done** ({method_label(first.message.method)}) at {clock(first.wall_s)}"
    if follow_up is not None and follow_up is not first:
        if follow_up.refused:
            return f"N-pose taken; **the facing was not found** at {clock(follow_up.wall_s)}: {follow_up.message.reason}"
        return f"**done** (N-pose, and the facing from the steps) at {clock(follow_up.wall_s)}"
    walked_s = now_s - first.received_s
    if walked_s < steps_s + slack_s:
        left = f"{steps_s - walked_s:.0f} s left" if walked_s < steps_s else "looking at them…"
        return (f"N-pose taken. **Now take a few steps** (walk forward and back): the {steps_s:.0f} s after the N-pose "
                f"show which way the wearer faces ({left})")
    return (f"N-pose taken at {clock(first.wall_s)}; no answer about the facing from the steps "
            "(the avatar takes the wearer as facing +x)")


def in_force_markdown(suits: list[SuitState], recorded: bool = False) -> str:
    """The calibration each suit announced last (or a start-up calibration's refusal, if newer)."""
    lines = []
    for suit in suits:
        record, refusal = suit.calibration, suit.unasked_refusal
        if refusal is not None and (record is None or suit.unasked_refusal_wall_s > suit.calibration_wall_s):
            lines.append(f"- {suit.name}: calibration ({method_label(refusal.method)}) **refused** at "
                         f"{clock(suit.unasked_refusal_wall_s)}: {refusal.reason}")
        elif record is not None:
            lines.append(f"- {suit.name}: {method_label(record.method)}, since {clock(suit.calibration_wall_s)}")
    if not lines:
        return ""
    return ("recorded calibration:\n" if recorded else "calibration in force:\n") + "\n".join(lines)


def record_markdown(state: RecordState | None) -> str:
    """What the recorder does: the file's name and the absolute folder it is written in."""
    if state is None:
        return "_recorder: no state received_"
    if state.error:
        return f"**error:** {state.error}" + (f" (`{state.path}`)" if state.path and state.path not in state.error else "")
    if state.recording:
        return f"**REC** `{_name(state.path)}` in folder `{_folder(state.path)}`: {state.messages} messages"
    if state.path:
        return f"stopped; last file `{_name(state.path)}` in folder `{_folder(state.path)}` ({state.messages} messages)"
    return "not recording"


def _name(path: str) -> str:
    return os.path.basename(path)


def _folder(path: str) -> str:
    # The recorder of `margsuit run` runs in a child of this process, from the same working folder.
    return os.path.dirname(os.path.abspath(path))


def replay_markdown(state: ReplayState) -> str:
    """Position, duration and mode of a replay."""
    speed = "as fast as possible" if state.speed == 0 else f"{state.speed:g}x"
    mode = "playing" if state.playing else "paused"
    loop = ", looping" if state.loop else ""
    return f"`{state.path}`: {state.position_s:.1f} / {state.duration_s:.1f} s, {mode} at {speed}{loop}"
