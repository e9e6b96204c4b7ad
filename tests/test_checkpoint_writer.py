"""Checkpoints are written off the loop thread: the newest wins, the final result is last."""

from __future__ import annotations

import threading
import time

from teleop.shared.runtime.node import _CheckpointWriter


class SlowFiles:
    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.written: list[str] = []
        self.threads: set[str] = set()
        self.started = threading.Event()

    def write(self, doc: dict, traces: dict | None) -> None:
        self.started.set()
        self.threads.add(threading.current_thread().name)
        time.sleep(self.dt)
        if doc.get("boom"):
            raise OSError("disk full")
        self.written.append(doc["id"])


def test_submit_returns_at_once_and_the_newest_pending_wins() -> None:
    f = SlowFiles(0.2)
    w = _CheckpointWriter(f.write)
    t = time.perf_counter()
    w.submit({"id": "a"}, None)
    assert f.started.wait(2)
    for i in "bcd":  # while "a" is being written: b and c are replaced by d
        w.submit({"id": i}, None)
    assert time.perf_counter() - t < 0.1  # the caller (the loop) never waits for a write
    time.sleep(0.6)
    assert f.written == ["a", "d"]
    assert f.threads == {"checkpoint-writer"}
    w.close()


def test_final_comes_after_the_write_in_flight_and_nothing_after_it() -> None:
    f = SlowFiles(0.2)
    w = _CheckpointWriter(f.write)
    w.submit({"id": "ckpt1"}, None)
    assert f.started.wait(2)
    w.submit({"id": "ckpt2"}, None)  # pending when final() comes: dropped
    w.final({"id": "final"}, None)
    time.sleep(0.3)
    w.submit({"id": "late"}, None)  # after final: ignored
    time.sleep(0.3)
    assert f.written == ["ckpt1", "final"]
    w.close()


def test_a_failed_checkpoint_is_counted_and_the_next_one_written() -> None:
    f = SlowFiles(0.01)
    w = _CheckpointWriter(f.write)
    w.submit({"id": "x", "boom": True}, None)
    time.sleep(0.2)
    w.submit({"id": "y"}, None)
    time.sleep(0.2)
    assert w.errors == 1 and f.written == ["y"]
    w.close()
