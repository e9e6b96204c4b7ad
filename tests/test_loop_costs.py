"""What the 1 kHz loops no longer pay for (issue 9): deferred quantiles in checkpoints, the O(1)
late-memory test, telemetry padding, the protocol's fast path, the channel's wake-ups, the status
rate in a hold, the npz written in pieces, and the heap/GIL settings before a loop. Each checks the
new code gives what the old did."""

from __future__ import annotations

import gc
import heapq
import io
import math
import os
import sys
import threading
import time
import types
from collections import deque

import numpy as np
import pytest
from teleop.shared.core.impairments import Impairment, ImpairmentConfig
from teleop.shared.core.metrics import summary_stats
from teleop.shared.core.playout import RECENT_KEY, Stats, resolve_quantiles
from teleop.shared.core.protocol import DecodeError, MasterSample, decode, encode
from teleop.shared.runtime.rt import GcPauses, PeriodStats, prepare_loop
from teleop.shared.runtime.telemetry import TelemetryBuffer, unpack


def test_deferred_quantiles_resolve_to_the_same_summary() -> None:
    rng = np.random.default_rng(1)
    s = Stats(window=500)
    p = PeriodStats(1e-3, window=300)
    for i, x in enumerate(rng.normal(size=2000)):
        s.add(float(x))
        p.record(i * 1e-3, i * 1e-3 + abs(x) * 1e-4, i * 1e-3 + 2e-4)
    for now, later in ((s.summary(), s.summary(defer=True)), (p.summary(), p.summary(defer=True))):
        parked = later.get("period_error_ms", later)
        assert parked["median"] is None and RECENT_KEY in parked
        doc = {"a": [later], "b": {"c": later}}
        resolve_quantiles(doc)
        assert doc["a"][0] == now and RECENT_KEY not in parked
        assert list(doc["a"][0]) == list(now)  # the same key order in the JSON
    assert Stats().summary(defer=True)["median"] is None  # empty: nothing parked, nothing to do
    imp = Impairment(ImpairmentConfig(delay_s=0.02), seed=1)
    for seq in range(1, 50):
        imp.process(seq, seq * 1e-3, seq * 1e-3 + 1e-4, seq * 1e-3)
    deferred = imp.stats(defer=True)
    assert RECENT_KEY in deferred["delay"]
    resolve_quantiles(deferred)
    assert deferred["delay"].pop("window") == 10_000 and imp.stats()["delay"].pop("window") == 100_000
    assert deferred == {**imp.stats(), "delay": {k: v for k, v in imp.stats()["delay"].items() if k != "window"}}
    ref = summary_stats(imp._delays.recent())  # the same numbers (the streamed mean sums in order)
    assert deferred["delay"] == pytest.approx(ref, rel=1e-12)


def test_late_recently_is_the_old_scan() -> None:
    from teleop.shared.core.supervisor import LinkSupervisor, SupervisorConfig

    rng = np.random.default_rng(2)
    for resume in (1, 3, 20):
        sup = LinkSupervisor(SupervisorConfig(resume_samples=resume), Ts=0.001, role="slave")
        for n in range(3000):
            if rng.random() < 0.05:
                sup.note_late(n, int(rng.integers(1, 4)))
            horizon = sup.cfg.late_memory_s / sup.Ts
            old = sum(1 for m in sup._late_at if n - m <= horizon) >= max(2, sup.cfg.resume_samples)
            assert sup.late_recently(n) == old, (resume, n)


def test_telemetry_pads_columns_some_rows_lack() -> None:
    buf = TelemetryBuffer("slave", 0.001, every=100)
    rows = [{"x_s": 0.0, "clock_offset": 1.0}, {"x_s": 1.0}, {"x_s": 2.0}, {"x_s": 3.0, "clock_offset": 2.0},
            {"x_s": 4.0}]
    for n, r in enumerate(rows):
        assert buf.add(n, r) is None
    t = unpack(buf.take())
    assert t.cols == {"x_s": [0.0, 1.0, 2.0, 3.0, 4.0], "clock_offset": [1.0, None, None, 2.0, None]}


@pytest.mark.parametrize("value, reason", [(math.nan, "non_finite"), (math.inf, "non_finite"),
                                           (1e9, "out_of_range"), (True, "wrong_type"), ("1", "wrong_type")])
def test_the_fast_path_still_refuses_what_it_did(value: object, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        encode(MasterSample(seq=1, k=1, t_send=1.0, x_m=value, v_m=0.0, F_h=0.0, F_e_felt=0.0))  # type: ignore[arg-type]
    good = MasterSample(seq=2, k=2, t_send=1.5, x_m=-0.25, v_m=3, F_h=0.0, F_e_felt=-1.0)
    back = decode(encode(good))
    assert back == MasterSample(seq=2, k=2, t_send=1.5, x_m=-0.25, v_m=3.0, F_h=0.0, F_e_felt=-1.0)
    assert type(back.v_m) is float
    with pytest.raises(DecodeError):
        decode(encode(good).replace(b"\xa1k\x02", b"\xa1k\xcb\x40\x00\x00\x00\x00\x00\x00\x00"))  # k = 2.0


class _CountingCondition(threading.Condition):
    notified = 0

    def notify(self, n: int = 1) -> None:
        type(self).notified += 1
        super().notify(n)


def test_the_channel_wakes_its_forwarder_only_when_the_earliest_release_moves() -> None:
    from teleop.channel.emulator import Direction
    from teleop.shared.core.protocol import Decoder

    d = Direction.__new__(Direction)
    d.Ts, d.cap, d._n, d.pending_max, d.max_k = 0.001, 4096, 0, 0, 0
    d.heap, d.refused = [], {"future_t_send": 0, "pending_full": 0}
    d.dropped_k, d.duplicated_k = deque(maxlen=10), deque(maxlen=10)
    d.decoder = Decoder()
    d.imp = Impairment(ImpairmentConfig(delay_s=0.02), seed=1)
    d.cv = _CountingCondition()
    now = time.monotonic()  # channel time (offset 0: the sender's stamps are in it too)

    def arrive(k: int, t_send: float) -> None:
        payload = encode(MasterSample(seq=k, k=k, t_send=t_send, x_m=0.0, v_m=0.0, F_h=0.0, F_e_felt=0.0))
        Direction._on_sample(d, types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: payload)))

    for k in range(1, 6):  # a constant delay: each release comes after the earliest waiting one
        arrive(k, now + k * 1e-3)
    assert len(d.heap) == 5 and _CountingCondition.notified == 1  # only the first, into an empty heap
    arrive(6, now - 0.01)  # sent earlier than all of them (a reordering): its release is the earliest
    assert _CountingCondition.notified == 2 and heapq.nsmallest(1, d.heap)[0][3] == 6


def test_status_rate_in_a_hold_is_every_tick_at_20_hz_and_every_10_ms_at_1_khz() -> None:
    from teleop.shared.runtime.node import RoleRun

    slow, fast = types.SimpleNamespace(Ts=0.05), types.SimpleNamespace(Ts=0.001)
    assert [RoleRun.status_due(slow, n, True) for n in range(5)] == [True] * 5
    assert [n for n in range(100) if RoleRun.status_due(slow, n, False)] == list(range(0, 100, 10))
    assert [n for n in range(200) if RoleRun.status_due(fast, n, True)] == list(range(0, 200, 10))


def test_npz_written_in_pieces_is_what_np_savez_writes(tmp_path) -> None:
    from teleop.shared.runtime.node import _write_npz

    rng = np.random.default_rng(4)
    arrays = {"x_s": rng.normal(size=60_000), "state": np.zeros(3), "empty": np.zeros(0), "k": np.arange(5)}
    _write_npz(tmp_path / "slave.npz", arrays)
    ref = io.BytesIO()
    np.savez(ref, **arrays)
    ref.seek(0)
    got, want = np.load(tmp_path / "slave.npz"), np.load(ref)
    assert got.files == want.files
    for k in want.files:
        assert got[k].dtype == want[k].dtype
        np.testing.assert_array_equal(got[k], want[k])
    assert [p.name for p in tmp_path.iterdir()] == ["slave.npz"]  # the temp file was renamed


def test_prepare_loop_freezes_the_heap_and_scales_the_switch_interval() -> None:
    before = sys.getswitchinterval()
    try:
        assert prepare_loop(0.001) == pytest.approx(1e-4) and sys.getswitchinterval() == pytest.approx(1e-4)
        assert gc.get_freeze_count() > 1000
        assert prepare_loop(0.05) == pytest.approx(5e-3)
        assert prepare_loop(10.0) == pytest.approx(5e-3)
    finally:
        gc.unfreeze()
        sys.setswitchinterval(before)


def test_gc_pauses_counts_times_and_keeps_the_long_ones() -> None:
    """GcPauses on a scripted clock: per-generation count / total / max, the pauses of >= 1 ms kept
    (the latest KEEP) with their end time after the epoch; then installed for real, a forced full
    collection of a heap of cycles is seen as one generation-2 pause of the length measured around it."""
    t = [100.0]
    p = GcPauses(clock=lambda: t[0])
    for g, dur, collected in ((0, 0.0002, 5), (1, 0.0015, 40), (0, 0.0001, 0), (2, 0.004, 900)):
        p("start", {"generation": g})
        t[0] += dur
        p("stop", {"generation": g, "collected": collected})
        t[0] += 0.01
    s = p.summary(epoch=100.0)
    assert s["collections"] == [2, 1, 1]
    assert s["total_ms"] == pytest.approx([0.3, 1.5, 4.0]) and s["max_ms"] == pytest.approx([0.2, 1.5, 4.0])
    assert [(e["generation"], e["ms"], e["collected"]) for e in s["long"]] == [(1, 1.5, 40), (2, 4.0, 900)]
    assert s["long"][0]["t_s"] == pytest.approx(0.0102 + 0.0015) and s["t_from"] == "epoch"
    for _ in range(GcPauses.KEEP + 5):
        p("start", {"generation": 0})
        t[0] += 0.002
        p("stop", {"generation": 0, "collected": 0})
    assert len(p.summary()["long"]) == GcPauses.KEEP and p.n[0] == 2 + GcPauses.KEEP + 5
    wall = [5000.0]  # timed on one clock, stamped with another (the channel: wall-clock epoch)
    q = GcPauses(clock=lambda: t[0], stamp=lambda: wall[0])
    q("start", {"generation": 1})
    t[0] += 0.003
    wall[0] -= 3600.0  # a wall-clock step during the collection changes the stamp, not the pause
    q("stop", {"generation": 1, "collected": 7})
    assert q.summary(epoch=1000.0)["long"] == [{"t_s": 400.0, "generation": 1, "ms": 3.0, "collected": 7}]

    real = GcPauses().install()
    try:
        assert gc.callbacks.count(real) == 1 and real.install() is real and gc.callbacks.count(real) == 1
        junk = []
        for _ in range(200_000):
            a: list = []
            a.append(a)  # a cycle: only the collector frees it
            junk.append(a)
        del junk, a
        n2 = real.n[2]  # allocating them may have run collections of its own
        t0 = time.monotonic()
        gc.collect()
        outer = time.monotonic() - t0
    finally:
        real.remove()
    assert real not in gc.callbacks
    assert real.n[2] == n2 + 1, real.n
    end, g, dt, collected = real.long[-1]
    assert g == 2 and 0.001 <= dt <= outer and t0 < end <= t0 + outer, (real.long[-1], t0, outer)


def test_ring_tail_is_the_most_recent_values_in_order() -> None:
    from teleop.shared.core.playout import ring_tail

    rng = np.random.default_rng(5)
    for size in (1, 7, 64):
        ring, head, ref = np.zeros(size), 0, deque(maxlen=size)
        for n in range(1, 3 * size + 3):
            x = float(rng.normal())
            ring[head], head = x, (head + 1) % size
            ref.append(x)
            for last in (None, 1, size // 2 or 1, size, size + 5):
                want = list(ref) if last is None else list(ref)[-last:]
                assert ring_tail(ring, head, n, last).tolist() == want, (size, n, last)


def test_a_checkpoint_summary_covers_the_deferred_window_the_final_one_all() -> None:
    from teleop.shared.core.playout import DEFERRED_WINDOW

    s = Stats(window=3 * DEFERRED_WINDOW)
    x = np.arange(2 * DEFERRED_WINDOW, dtype=float)
    for v in x:
        s.add(float(v))
    part = resolve_quantiles(s.summary(defer=True))
    assert part["window"] == DEFERRED_WINDOW and part["median"] == np.median(x[-DEFERRED_WINDOW:])
    assert s.summary()["median"] == np.median(x) and s.summary()["window"] == 3 * DEFERRED_WINDOW
    assert part["n"] == s.summary()["n"] and part["max"] == x.max()  # exact over the whole run either way


def test_the_gate_opens_only_between_ticks_with_room_and_gives_up_on_a_stopped_loop() -> None:
    from teleop.shared.runtime.rt import Ticker

    Ts, need = 0.002, 0.0008
    tk = Ticker(time.time() + 0.05, Ts)
    stop = threading.Event()

    def loop() -> None:
        n = 0
        while not stop.is_set():
            tk.wait(n)
            t_end = time.monotonic() + 0.0008  # a tick's work
            while time.monotonic() < t_end:
                pass
            tk.done()
            n += 1

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    time.sleep(0.1)
    rooms = []
    for _ in range(50):
        tk.gate(need)
        rooms.append((tk.between.is_set(), tk._due - time.monotonic()))
    stop.set()
    th.join(1)
    # the GIL may have delayed this thread by up to a switch interval (5 ms) after the check
    assert sum(b and r >= need - 0.0005 for b, r in rooms) >= 45, rooms
    t0 = time.monotonic()
    tk.gate(need, give_up_s=0.05)  # the loop has stopped: its next tick never comes
    assert time.monotonic() - t0 < 1.0


def test_links_auto_is_direct_at_1_khz_and_the_monitor_stays_a_client() -> None:
    import argparse

    from teleop.shared.commands.orchestrate import _child_cmd, resolve_links

    assert resolve_links("auto", 0.001) == "direct" and resolve_links("auto", 0.05) == "router"
    assert resolve_links("router", 0.001) == "router" and resolve_links("direct", 0.05) == "direct"
    a = argparse.Namespace(scenario="lan-1khz", duration=1.0, no_channel=False, playout_h=None, insecure=False,
                           realtime=False, allow_hold=False, force_csv=None, seed=1, channel_config=None,
                           links_resolved="direct")
    from pathlib import Path

    for role in ("operator", "channel", "slave"):
        cmd = _child_cmd(role, a, "tcp/127.0.0.1:7447", "s", Path("/tmp/p"), "rid", None)
        assert cmd[cmd.index("--mode") + 1] == "peer" and cmd[cmd.index("--listen") + 1] == "tcp/127.0.0.1:0"
        assert cmd[cmd.index("--connect") + 1] == "tcp/127.0.0.1:7447"
    mon = _child_cmd("monitor", a, "tcp/127.0.0.1:7447", "s", Path("/tmp/p"), "rid", None)
    assert mon[mon.index("--mode") + 1] == "client" and "--listen" not in mon
    # --pin auto's plan becomes each pinned child's --cpus; the others get none
    a.cpus_plan = {"operator": [0], "slave": [1]}
    for role, want in (("operator", "0"), ("slave", "1"), ("channel", None), ("monitor", None)):
        cmd = _child_cmd(role, a, "tcp/127.0.0.1:7447", "s", Path("/tmp/p"), "rid", None)
        assert (cmd[cmd.index("--cpus") + 1] if "--cpus" in cmd else None) == want, (role, cmd)


def test_the_checkpoint_writer_thread_drops_one_priority_below_the_control_path() -> None:
    from teleop.shared.runtime.rt import lower_this_thread

    out: dict = {}

    def body() -> None:
        out["other"] = lower_this_thread()  # SCHED_OTHER: nothing to lower
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except OSError:
            return
        out["fifo"] = lower_this_thread()
        out["now"] = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)

    t = threading.Thread(target=body)
    t.start()
    t.join(5)
    assert out["other"] is None
    if "fifo" in out:  # root here and in CI; an unprivileged run checks the SCHED_OTHER case only
        assert out["fifo"] == 9 and out["now"] == (os.SCHED_FIFO, 9)


def test_big_traces_go_with_a_checkpoint_at_most_once_per_interval_times_their_mib() -> None:
    from pathlib import Path

    from teleop.shared.runtime.node import Node

    got: list[tuple[int, bool, int | None]] = []
    node = types.SimpleNamespace(
        out=Path("/nonexistent"), CHECKPOINT_S=0.05, _ckpt_t=-math.inf, _traces_t=-math.inf, _traces_n=None,
        _ckpt_ms=[], _n=None,
        _ckpt=types.SimpleNamespace(submit=lambda doc, tr: got.append((doc["steps"], tr is not None,
                                                                        doc.get("traces_steps")))))
    big = {"x": np.zeros(2**19)}  # 4 MiB: at most every 4 x 0.05 s
    for n in range(10):
        assert Node.checkpoint(node, n, lambda defer: {"role": "t"}, lambda: big)
        time.sleep(0.06)
    with_traces = [n for n, t, _ in got if t]
    assert with_traces[0] == 0 and 2 <= len(with_traces) <= 4, got
    assert all(ts == max(w for w in with_traces if w <= n) for n, _, ts in got)  # says which rows are on disk
    small, got[:] = {"x": np.zeros(1000)}, []
    node._traces_t = -math.inf
    for n in range(4):
        node._ckpt_t = -math.inf
        Node.checkpoint(node, n, lambda defer: {"role": "t"}, lambda: small)
        time.sleep(0.06)
    assert [t for _, t, _ in got] == [True] * 4  # under 1 MiB (20 Hz): every checkpoint, as before
