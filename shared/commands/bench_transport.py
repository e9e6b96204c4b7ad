"""`teleop bench --transport`: one-way hop latency between two Python processes, measured in one run.

(a) bare UDP on 127.0.0.1: a ping-pong between this process and an echo process (the floor);
(b) bare Zenoh: the same ping-pong as put/subscribe between two client sessions (express publishers)
    through a third process, a Python router session (tcp/127.0.0.1): the way `teleop run` connects;
(c) our processes: `teleop run` with a channel that adds no delay (delay_s = 0 both ways) and a
    playout delay of one period, so operator -> router -> channel -> router -> slave (and back) is the
    transport and the processes' own work; the receivers' reconstructed one-way delay
    (t_arrival - t_send, the same machine clock) from summary.json, per direction;
(d) the same with `--links direct`: operator -> channel -> slave as Zenoh peers, no router hop.

(a) and (b) are paced at the period of (c) (a ping every Ts, absolute deadlines), so that every hop
starts from the same sleeping processes as in (c); each side stamps its send with time.time() and the
receiver stamps the arrival, so each direction's one-way delay is measured directly (same clock), not
as half a round trip. Payloads are 80 bytes, like our msgpack samples. The first WARMUP hops are
dropped.

The machine is shared: run() waits (up to max_wait_s) for the 1-minute load average to fall below
wait_load before it measures, and reports the load at each measurement.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

WARMUP = 20
PAYLOAD = 80
_FMT = "<qd"  # seq, t_send


def _pack(seq: int, t: float) -> bytes:
    return struct.pack(_FMT, seq, t).ljust(PAYLOAD, b"\0")


def _unpack(b: bytes) -> tuple[int, float]:
    return struct.unpack_from(_FMT, b)


def _stats_ms(x: list[float] | np.ndarray) -> dict:
    a = np.asarray(x, float) * 1e3
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "min": float(a.min()), "max": float(a.max())}


def _sleep_until(t: float) -> None:
    dt = t - time.time()
    if dt > 0:
        time.sleep(dt)


def _child(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "teleop.shared.commands.bench_transport", *args],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def _finish(p: subprocess.Popen, timeout: float = 20.0) -> dict:
    """Tell a child to stop (close its stdin) and read the JSON line it prints."""
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    lines = [ln for ln in (out or "").splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


def _wait_stdin_closed() -> None:
    sys.stdin.read()


# ---- (a) UDP -------------------------------------------------------------------------------------------

def _udp_echo() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    print(s.getsockname()[1], flush=True)
    delays: list[float] = []
    stop = threading.Event()

    def serve() -> None:
        s.settimeout(0.2)
        while not stop.is_set():
            try:
                b, addr = s.recvfrom(2048)
            except TimeoutError:
                continue
            t_arr = time.time()
            seq, t_send = _unpack(b)
            delays.append(t_arr - t_send)
            s.sendto(_pack(seq, time.time()), addr)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    _wait_stdin_closed()
    stop.set()
    th.join()
    print(json.dumps({"delays": delays}), flush=True)
    return 0


def bare_udp(hops: int, interval_s: float) -> dict:
    p = _child(["udp-echo"])
    try:
        port = int(p.stdout.readline())
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.settimeout(1.0)
        back, rtt, lost = [], [], 0
        t0 = time.time() + 0.1
        for i in range(hops):
            _sleep_until(t0 + i * interval_s)
            t = time.time()
            s.sendto(_pack(i, t), ("127.0.0.1", port))
            try:
                b = s.recv(2048)
            except TimeoutError:
                lost += 1
                continue
            t_arr = time.time()
            seq, t_send = _unpack(b)
            if seq == i:
                back.append(t_arr - t_send)
                rtt.append(t_arr - t)
        s.close()
    finally:
        fwd = _finish(p).get("delays", [])
    return _report(fwd, back, rtt, lost, hops)


def _report(fwd: list[float], back: list[float], rtt: list[float], lost: int, hops: int) -> dict:
    fwd, back, rtt = fwd[WARMUP:], back[WARMUP:], rtt[WARMUP:]
    both = np.concatenate([fwd, back]) if fwd or back else np.zeros(0)
    return {"a_to_b_ms": _stats_ms(fwd), "b_to_a_ms": _stats_ms(back), "one_way_both_ms": _stats_ms(both),
            "half_rtt_ms": _stats_ms(np.asarray(rtt) / 2), "hops": hops, "lost": lost}


# ---- (b) Zenoh ------------------------------------------------------------------------------------------

def _session(mode: str, endpoint: str):
    from ..runtime.session import SessionOptions, open_session

    if mode == "router":
        return open_session(SessionOptions(mode="router", listen=[endpoint], multicast_scouting=False), "bench-router")
    return open_session(SessionOptions(mode="client", connect=[endpoint], multicast_scouting=False), "bench-client")


def _zenoh_router(endpoint: str) -> int:
    with _session("router", endpoint):
        print("ready", flush=True)
        _wait_stdin_closed()
    print("{}", flush=True)
    return 0


def _zenoh_echo(endpoint: str, prefix: str) -> int:
    delays: list[float] = []
    with _session("client", endpoint) as z:
        pub = z.declare_publisher(f"{prefix}/b2a", express=True)

        def on_sample(sample) -> None:
            t_arr = time.time()
            seq, t_send = _unpack(sample.payload.to_bytes())
            delays.append(t_arr - t_send)
            pub.put(_pack(seq, time.time()))

        sub = z.declare_subscriber(f"{prefix}/a2b", on_sample)
        print("ready", flush=True)
        _wait_stdin_closed()
        sub.undeclare()
        pub.undeclare()
    print(json.dumps({"delays": delays}), flush=True)
    return 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bare_zenoh(hops: int, interval_s: float) -> dict:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    prefix = f"bench/{os.getpid()}"
    router = _child(["zenoh-router", endpoint])
    echo = None
    fwd: list[float] = []
    try:
        if router.stdout.readline().strip() != "ready":
            raise RuntimeError("bench: the Zenoh router process did not start")
        echo = _child(["zenoh-echo", endpoint, prefix])
        if echo.stdout.readline().strip() != "ready":
            raise RuntimeError("bench: the Zenoh echo process did not start")
        replies: queue.SimpleQueue = queue.SimpleQueue()
        back, rtt, lost = [], [], 0
        with _session("client", endpoint) as z:
            pub = z.declare_publisher(f"{prefix}/a2b", express=True)
            sub = z.declare_subscriber(f"{prefix}/b2a", lambda s: replies.put((time.time(), s.payload.to_bytes())))
            time.sleep(0.5)  # declarations propagate through the router
            t0 = time.time() + 0.1
            for i in range(hops):
                _sleep_until(t0 + i * interval_s)
                t = time.time()
                pub.put(_pack(i, t))
                try:
                    while True:
                        t_arr, b = replies.get(timeout=1.0)
                        seq, t_send = _unpack(b)
                        if seq == i:
                            back.append(t_arr - t_send)
                            rtt.append(t_arr - t)
                            break
                except queue.Empty:
                    lost += 1
            sub.undeclare()
            pub.undeclare()
    finally:
        if echo is not None:
            fwd = _finish(echo).get("delays", [])
        _finish(router)
    return _report(fwd, back, rtt, lost, hops)


# ---- (c) our processes ---------------------------------------------------------------------------------

def _ours_files(folder: Path, Ts: float, duration: float) -> tuple[Path, Path]:
    scen = folder / "hop.toml"
    scen.write_text(f'base = "paper-1"\nname = "hop"\ndescription = "transport hop: h = Ts, no channel delay"\n'
                    f"duration = {duration}\ndelay_ms = {Ts}\ndelay_sm = {Ts}\n\n[dgpc]\nTs = {Ts}\nh = {Ts}\n")
    chan = folder / "zero.toml"
    chan.write_text("[ms]\ndelay_s = 0.0\n\n[sm]\ndelay_s = 0.0\n")
    return scen, chan


def ours(duration: float, Ts: float, out: Path | None = None, links: str = "router") -> dict:
    """`teleop run` over a zero-delay channel with h = Ts; the one-way delays from summary.json.
    links: the samples through the router (two Zenoh hops) or direct between peers (`--links`)."""
    with tempfile.TemporaryDirectory(prefix="teleop-hop-") as tmp:
        folder = Path(tmp)
        scen, chan = _ours_files(folder, Ts, duration)
        run_dir = out if out is not None else folder / "run"
        cmd = [sys.executable, "-c", "import sys; from teleop.shared.cli import main; sys.exit(main())",
               "run", "--scenario", str(scen), "--channel-config", str(chan), "--playout-h", str(Ts),
               "--out", str(run_dir), "--overwrite", "--quiet", "--links", links]
        t0 = time.time()
        p = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=duration + 180)
        wall = time.time() - t0
        summ = run_dir / "summary.json"
        if not summ.exists():
            return {"error": f"teleop run exited {p.returncode} without summary.json",
                    "stderr_tail": p.stderr[-2000:], "command": " ".join(cmd[3:])}
        s = json.loads(summ.read_text())
        legs = {}
        try:  # the channel's own view: forward time - t_send, i.e. sender -> router -> channel and its queue
            ch = json.loads((run_dir / "parts" / "channel.json").read_text())["directions"]
            for d in ("ms", "sm"):
                legs[d] = _stats_ms(list(ch[d]["applied_delay_by_k"].values()))
        except (OSError, KeyError, ValueError):
            pass
        timing = {}
        for role in ("operator", "slave"):
            try:
                t = json.loads((run_dir / "parts" / f"{role}.json").read_text())["timing"]
                timing[role] = {"missed_deadlines": t.get("missed_deadlines"),
                                "period_error_ms": {k: t["period_error_ms"].get(k) for k in ("median", "p99", "max")}}
            except (OSError, KeyError, ValueError):
                pass
    res: dict = {"command": "teleop " + " ".join(cmd[3:]), "exit": p.returncode, "wall_s": wall,
                 "first_leg_to_channel_forward_ms": legs, "loop_timing": timing}
    for d in ("ms", "sm"):
        x = s.get(d, {})
        st = x.get("delay_s") or {}
        off = x.get("clock_offset_s")
        r = {k: (None if st.get(k) is None else st[k] * 1e3) for k in ("median", "p99", "min", "max", "mean")}
        r["n"] = st.get("n")
        r["clock_offset_ms"] = None if off is None else off * 1e3
        for k in ("sent", "released", "late", "lost"):
            r[k] = x.get(k)
        ch = x.get("channel") or {}
        if "forward_error_ms" in ch:
            r["channel_forward_error_ms"] = ch["forward_error_ms"]
        res[d] = r
    return res


# ---- the whole measurement ------------------------------------------------------------------------------

def wait_for_load(limit: float, max_wait_s: float, poll_s: float = 30.0) -> dict:
    t0 = time.time()
    hist = [os.getloadavg()[0]]
    while limit > 0 and hist[-1] >= limit and time.time() - t0 < max_wait_s:
        time.sleep(min(poll_s, max(0.0, max_wait_s - (time.time() - t0))))
        hist.append(os.getloadavg()[0])
    return {"limit": limit, "waited_s": time.time() - t0, "load_1min": hist[-1], "below_limit": hist[-1] < limit,
            "checks": len(hist)}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _cpu_times() -> tuple[float, float]:
    """(busy, total) jiffies of all CPUs from /proc/stat (0, 0 where there is none)."""
    try:
        with open("/proc/stat") as f:
            v = [float(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0.0, 0.0
    idle = v[3] + (v[4] if len(v) > 4 else 0.0)  # idle + iowait
    return sum(v) - idle, sum(v)


def _phase(out: dict, key: str, fn, *args) -> None:
    """out[key] = fn(*args), with the load before and the machine's CPU busy fraction during it (all
    processes, ours included: 2 cores, so our 3-4 processes alone make up to ~0.1-0.3)."""
    out[f"load_at_{key}"] = _load()
    b0, t0 = _cpu_times()
    out[key] = fn(*args)
    b1, t1 = _cpu_times()
    out[key]["machine_cpu_busy"] = round((b1 - b0) / (t1 - t0), 3) if t1 > t0 else None


def run(hops: int | None = None, interval_s: float = 0.05, duration_s: float = 60.0, wait_load: float = 1.5,
        max_wait_s: float = 1200.0) -> dict:
    """(a), (b) paced at interval_s (= the Ts of (c)), hops each (default: duration_s / interval_s), then (c)
    for duration_s; the added latency of (c) over (b) per direction."""
    hops = hops or round(duration_s / interval_s)
    out: dict = {"what": __doc__.split("\n\n")[0], "payload_bytes": PAYLOAD, "interval_s": interval_s,
                 "hops": hops, "warmup_dropped": WARMUP, "cpu_count": os.cpu_count()}
    out["load_wait"] = wait_for_load(wait_load, max_wait_s)
    _phase(out, "a_udp", bare_udp, hops, interval_s)
    _phase(out, "b_zenoh", bare_zenoh, hops, interval_s)
    _phase(out, "c_ours", ours, duration_s, interval_s)
    _phase(out, "d_ours_direct", ours, duration_s, interval_s, None, "direct")
    out["load_end"] = _load()
    b = out["b_zenoh"]
    for key, c in (("c_minus_b_ms", out["c_ours"]), ("d_minus_b_ms", out["d_ours_direct"])):
        added = {}
        for d, bd in (("ms", "a_to_b_ms"), ("sm", "b_to_a_ms")):
            if d in c and c[d].get("median") is not None and b[bd].get("n"):
                added[d] = {k: c[d][k] - b[bd][k] for k in ("median", "p99")}
        if "ms" in c and "sm" in c and b["one_way_both_ms"].get("n"):
            added["vs_both_directions_of_b"] = {
                d: {k: c[d][k] - b["one_way_both_ms"][k] for k in ("median", "p99")} for d in ("ms", "sm")}
        out[key] = added
    return out


def main(argv: list[str]) -> int:
    role = argv[0]
    if role == "udp-echo":
        return _udp_echo()
    if role == "zenoh-router":
        return _zenoh_router(argv[1])
    if role == "zenoh-echo":
        return _zenoh_echo(argv[1], argv[2])
    raise SystemExit(f"bench_transport: unknown role {role!r}")


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
