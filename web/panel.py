"""Text of the viewer's panel: health table, record and replay lines (pure functions)."""

from __future__ import annotations

from margsuit.server.transport.messages import RecordState, ReplayState, Status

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


def health_markdown(status: Status | None, age_s: float) -> str:
    """A markdown table of an acquisition Status; ``age_s`` is how long ago it arrived."""
    if status is None:
        return "_no status received yet_"
    stale = f" — **STALE**, no status for {age_s:.0f} s" if age_s > STALE_AFTER_S else ""
    lines = [
        f"status from `{status.source}`, {age_s:.1f} s ago{stale}",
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


def workers_markdown(workers: dict[str, Status]) -> str:
    """One line per estimator worker from its latest ``worker:...`` Status."""
    lines = []
    for source in sorted(workers):
        for worker in workers[source].workers:
            lines.append(
                f"- `{worker.worker}` on {worker.host} (pid {worker.pid}): "
                f"{len(worker.segments)} segments, {worker.updates} updates"
            )
    return "\n".join(lines) if lines else "_no worker status_"


def calibration_markdown(what: str, answers: dict, sent_s: float, deadline_s: float, now_s: float) -> str:
    """The outcome of a calibrate or heading reset sent at ``sent_s`` (monotonic s), one line per
    suit. ``answers``: suit -> (newest CalibrationRecord or None, its arrival, monotonic s)."""
    lines = [f"{what} sent {now_s - sent_s:.0f} s ago"]
    for suit, (record, received_s) in answers.items():
        if record is not None and received_s >= sent_s:
            lines.append(f"- {suit}: **done** ({record.method}), {now_s - received_s:.0f} s ago")
        elif now_s < deadline_s:
            lines.append(f"- {suit}: waiting for the pose service…" + (" (hold still)" if what.startswith("calibrate") else ""))
        else:
            lines.append(
                f"- {suit}: **not calibrated**: no answer within {deadline_s - sent_s:.0f} s "
                "(refused, e.g. the wearer moved, or no pose service; see the server log)"
            )
    return "\n".join(lines)


def record_markdown(state: RecordState | None) -> str:
    """What the recorder does, with the file name."""
    if state is None:
        return "_recorder: no state received_"
    if state.error:
        return f"**error:** {state.error}" + (f" (`{state.path}`)" if state.path else "")
    if state.recording:
        return f"**REC** `{state.path}`: {state.messages} messages"
    if state.path:
        return f"stopped; last file `{state.path}` ({state.messages} messages)"
    return "not recording"


def replay_markdown(state: ReplayState) -> str:
    """Position, duration and mode of a replay."""
    speed = "as fast as possible" if state.speed == 0 else f"{state.speed:g}x"
    mode = "playing" if state.playing else "paused"
    loop = ", looping" if state.loop else ""
    return f"`{state.path}`: {state.position_s:.1f} / {state.duration_s:.1f} s, {mode} at {speed}{loop}"
