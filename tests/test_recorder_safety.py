"""What a record_start from the bus may touch, and that every flush reaches the disk (real sessions)."""

from __future__ import annotations

import os
import threading

import msgspec
import pytest

from margsuit.errors import UserError
from margsuit.server.recording.mcap_io import open_recording
from margsuit.server.recording.recorder import RecorderService
from margsuit.server.transport import bus, messages

from test_recording import StateWatcher, command, simulated_messages, wait_matched, wait_until


@pytest.fixture
def sessions():
    endpoint = bus.free_tcp_endpoint()
    with bus.open_session(listen=[endpoint]) as server, bus.open_session(connect=[endpoint], listen=[]) as client:
        yield server, client


@pytest.mark.parametrize("name", ["../escape.mcap", "/tmp/margsuit-absolute.mcap", "inside/deeper.mcap", "..",
                                  "a\x00b.mcap", "", "..\\escape.mcap"])
def test_a_record_start_outside_the_recording_folder_is_refused_with_the_reason(sessions, tmp_path, name):
    server, client = sessions
    folder = tmp_path / "recordings"
    (folder / "inside").mkdir(parents=True)
    watcher = StateWatcher(client)
    with RecorderService(server, None, {}, record_dir=str(folder)) as recorder:
        command(client, "record_start", path=name)
        state = watcher.wait_for(lambda s: s.error.startswith("record_start refused"))
        assert not state.recording and state.path == name  # the viewer matches its answer by the name it sent
        assert not recorder.recording
        # The recorder goes on: a plain name is recorded, in the folder.
        command(client, "record_start", path="take.mcap")
        state = watcher.wait_for(lambda s: s.recording)
        assert state.path == str(folder / "take.mcap") and state.error == ""
    assert sorted(os.listdir(tmp_path)) == ["recordings"]
    assert sorted(os.listdir(folder)) == ["inside", "take.mcap"] and os.listdir(folder / "inside") == []
    assert not os.path.exists("/tmp/margsuit-absolute.mcap")


def test_a_record_start_does_not_write_through_a_symbolic_link(sessions, tmp_path):
    server, client = sessions
    folder, outside = tmp_path / "recordings", tmp_path / "outside.mcap"
    folder.mkdir()
    (folder / "trap.mcap").symlink_to(outside)  # dangling: an open() would create the file it points to
    watcher = StateWatcher(client)
    with RecorderService(server, None, {}, record_dir=str(folder)):
        command(client, "record_start", path="trap.mcap")
        state = watcher.wait_for(lambda s: s.error != "" or s.recording)
    assert not outside.exists()
    assert not state.recording or state.path != str(folder / "trap.mcap")


class SyncObserver:
    """os.fsync, and what each call synced: the file (from /proc), its size on the file system and, for
    the recording being written, the bytes its writer had handed to the stream by then."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int, int | None]] = []  # (path, size at the sync, stream position)
        self.recorder: RecorderService | None = None
        self.lock = threading.Lock()

    def __call__(self, descriptor: int) -> None:
        path = os.readlink(f"/proc/self/fd/{descriptor}")
        size = os.fstat(descriptor).st_size
        file = self.recorder._file if self.recorder is not None else None  # (the flushing thread holds its lock)
        position = file.stream.tell() if file is not None and file.stream.fileno() == descriptor else None
        os.fsync(descriptor)
        with self.lock:
            self.calls.append((path, size, position))

    def of(self, path: str) -> list[tuple[int, int | None]]:
        with self.lock:
            return [(size, position) for synced, size, position in self.calls if synced == path]


def test_every_flush_syncs_the_file_to_the_disk(sessions, tmp_path):
    server, client = sessions
    path = str(tmp_path / "durable.mcap")
    observer = SyncObserver()
    sample = simulated_messages(1)[1][1]
    with RecorderService(server, path, {}, sync=observer) as recorder:
        observer.recorder = recorder
        assert observer.of(str(tmp_path)), "the folder (the file's name) was not synced"
        imu = bus.publisher(client, bus.imu_key("suit0", "head"))
        wait_matched(imu)
        after_each_message = []  # the size synced by the first flush after each message
        for seq in range(4):
            imu.put(messages.encode(msgspec.structs.replace(sample, seq=seq)))
            wait_until(lambda seq=seq: recorder.messages_written > seq)
            syncs = len(observer.of(path))
            wait_until(lambda syncs=syncs: len(observer.of(path)) > syncs)  # the next periodic flush
            after_each_message.append(observer.of(path)[-1][0])
        imu.undeclare()
    calls = observer.of(path)
    # Each sync came after the flush: every byte the writer had written was in the file.
    assert all(size == position for size, position in calls if position is not None)
    assert sum(position is not None for _, position in calls) >= 4
    assert after_each_message == sorted(set(after_each_message))  # each one saw the newer message
    assert calls[-1][0] == os.path.getsize(path)  # the finished file, synced whole
    with open_recording(path) as recording:
        assert recording.contents.complete and recording.contents.message_count >= 4


def test_a_record_folder_that_is_not_one_is_refused(tmp_path):
    from margsuit.server.pipeline.config import RunConfig, validate

    with pytest.raises(UserError, match="--record-dir .* is not a folder"):
        validate(RunConfig(headless=True, record_dir=str(tmp_path / "missing")))
