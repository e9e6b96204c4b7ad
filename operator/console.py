"""The operator console's web server (issue 21): the page (operator/console.html) and its WebSocket,
on a thread of its own with its own asyncio loop, beside the operator's real-time loop.

The loop and the server share three things, each one attribute replaced whole (no lock on the loop's
path, no call across threads from it): the newest hand sample and the time of the last let-go (the
server writes, the loop reads at its tick), and the newest state for the page (the loop writes, the
server's senders read at up to SEND_HZ). Events go through a bounded deque.

WebSocket messages are JSON text (docs/console.md). Everything from a page is untrusted: a message that
is binary, larger than MAX_MSG, malformed, over the rate limit, out of the rail or from a view-only
page is counted under its reason in `refused` and dropped; none reaches the coupling, whose force is
saturated anyway (core/hand.py). The first page to connect has control; a later one is view-only until
the controlling page has let go and it claims control.

Across machines: a bind other than loopback needs TLS (the deployment's certificate and key) and the
one-time token printed at start (`?token=` in the URL); on loopback the token is optional.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import ipaddress
import json
import math
import secrets
import ssl
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from ..shared.core.hand import HAND_CODE, CouplingConfig, HandSample
from ..shared.core.impairments import NetSetting
from ..shared.core.playout import Stats

PAGE = Path(__file__).with_name("console.html")
MAX_MSG = 1024          # bytes: a hand sample is about 80
RATE_HZ = 240.0         # messages per second per page (4x a 60 Hz page) ...
BURST = 120             # ... with this burst
SEND_HZ = 60.0          # states to each page at most this often
HAND_LOG = 400_000      # hand samples kept for parts/console_hands.npz (about 1.9 h at 60 Hz, 16 MB)
REASONS = ("binary", "oversized", "malformed", "flood", "outside_rail", "old_seq", "not_in_control",
           "bad_net", "net_refused", "claim_refused", "bad_token", "unknown_type", "internal")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    with contextlib.suppress(ValueError):
        return ipaddress.ip_address(host).is_loopback
    return False


class _Bucket:
    """Token bucket: RATE_HZ sustained, BURST at once."""

    def __init__(self) -> None:
        self.tokens, self.t = float(BURST), time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(BURST, self.tokens + (now - self.t) * RATE_HZ)
        self.t = now
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True


class ConsoleServer:
    """The page and the WebSocket. `hello` is the page's configuration (docs/console.md); on_net(dir,
    NetSetting) asks the channel for a live change and returns None or why not; on_stop ends the run."""

    def __init__(self, cfg: CouplingConfig, hello: dict, bind: str = "127.0.0.1", port: int = 8770,
                 token: str | None = None, tls: tuple[Path, Path] | None = None,
                 on_net: Callable[[str, NetSetting], str | None] | None = None,
                 on_stop: Callable[[], None] | None = None) -> None:
        if not is_loopback(bind) and (tls is None or token is None):
            raise ValueError(f"--console-bind {bind}: a console reachable from other machines needs TLS "
                             "(--console-cert/--console-key, the deployment's certificates) and a token; or keep "
                             "the default 127.0.0.1 and use an SSH tunnel (docs/console.md)")
        self.cfg, self.hello, self.bind, self.port, self.token, self.tls = cfg, hello, bind, port, token, tls
        self.on_net, self.on_stop = on_net, on_stop
        self.hand: HandSample | None = None      # written here, read by the loop
        self.letgo_t = -math.inf                 # monotonic time of the last let-go
        self.state: dict | None = None           # written by the loop, read by the senders
        self.events: deque[dict] = deque(maxlen=64)
        self._event_seq = 0
        self.refused: dict[str, int] = dict.fromkeys(REASONS, 0)  # keys fixed: a copy never races a resize
        self.accepted = 0
        self.draw_latency_ms = Stats()           # master state to the page's drawing of it
        self.drawn: dict | None = None           # the last {n, x_m, px} a controlling page drew
        # every accepted hand sample (arrival monotonic and wall, x, page ts, seq), the most recent
        # HAND_LOG: parts/console_hands.npz, what the person's page actually sent
        self.hand_log: deque[tuple[float, float, float, float, int]] = deque(maxlen=HAND_LOG)
        self.pages = 0
        self.control: Any = None                 # the controlling connection
        self._seq: dict[Any, int] = {}
        self.url = ""
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="console", daemon=True)

    # ---- the loop's side -------------------------------------------------------------------------
    def publish(self, state: dict) -> None:
        self.state = state

    def event(self, kind: str, text: str, t: float) -> None:
        self._event_seq += 1
        self.events.append({"type": "event", "kind": kind, "text": text, "t": t, "seq": self._event_seq})

    # ---- life ------------------------------------------------------------------------------------
    def start(self, timeout: float = 10.0) -> str:
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            raise RuntimeError(f"the console could not listen on {self.bind}:{self.port}: {self._error}")
        return self.url

    def close(self) -> None:
        if self._loop is not None and self._stop is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)

    def summary(self) -> dict:
        return {"url": self.url.split("?")[0], "pages": self.pages, "accepted": self.accepted,
                "refused": {k: v for k, v in dict(self.refused).items() if v},
                "draw_latency_ms": self.draw_latency_ms.summary()}

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as e:  # noqa: BLE001 - reported to start(), never raised into the loop
            self._error = e
            self._ready.set()

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        ctx = None
        if self.tls is not None:
            ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
            ctx.load_cert_chain(str(self.tls[0]), str(self.tls[1]))
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with serve(self._handler, self.bind, self.port, process_request=self._http, ssl=ctx,
                         max_size=64 * MAX_MSG, max_queue=64, ping_interval=5, ping_timeout=10,
                         open_timeout=5, close_timeout=1) as server:
            port = server.sockets[0].getsockname()[1]
            host = self.bind if ":" not in self.bind else f"[{self.bind}]"
            self.url = f"{'https' if ctx else 'http'}://{host}:{port}/" + (f"?token={self.token}" if self.token else "")
            self._ready.set()
            await self._stop.wait()

    # ---- HTTP: the page, and the door ------------------------------------------------------------
    def _token_ok(self, path: str) -> bool:
        if self.token is None:
            return True
        return parse_qs(urlsplit(path).query).get("token", [""])[0] == self.token

    def _http(self, connection: Any, request: Any) -> Any:
        path = urlsplit(request.path).path
        if not self._token_ok(request.path):
            self.refused["bad_token"] += 1
            return connection.respond(http.HTTPStatus.FORBIDDEN, "a token is needed: use the URL teleop printed\n")
        if path == "/ws":
            return None  # the WebSocket handshake goes on
        if path in ("/", "/index.html"):
            from websockets.datastructures import Headers
            from websockets.http11 import Response

            body = PAGE.read_bytes()
            return Response(200, "OK", Headers([("Content-Type", "text/html; charset=utf-8"),
                                                ("Content-Length", str(len(body))), ("Cache-Control", "no-store"),
                                                ("Connection", "close")]), body)
        return connection.respond(http.HTTPStatus.NOT_FOUND, "not found\n")

    # ---- WebSocket ---------------------------------------------------------------------------------
    async def _handler(self, ws: Any) -> None:
        self.pages += 1
        # a later page is view-only unless the controlling page's hand has let go (it then takes over)
        role = "control" if self.control is None or self._hand_free() else "view"
        if role == "control":
            self.control = ws
        await ws.send(json.dumps({"type": "hello", "role": role, "cfg": self.hello}))
        sender = asyncio.create_task(self._sender(ws, role))
        bucket = _Bucket()
        try:
            with contextlib.suppress(Exception):  # a broken connection is a closed page
                async for msg in ws:
                    self._on_message(ws, msg, bucket)
        finally:
            sender.cancel()
            self._seq.pop(ws, None)
            if self.control is ws:
                self.control = None
                self.letgo_t = time.monotonic()  # a closed page lets go

    async def _sender(self, ws: Any, hello_role: str) -> None:
        last_n, last_ev, last_role = None, 0, hello_role  # a change after the hello is always said
        with contextlib.suppress(Exception):
            while True:
                await asyncio.sleep(1.0 / SEND_HZ)
                role = "control" if self.control is ws else "view"
                if role != last_role:
                    await ws.send(json.dumps({"type": "role", "role": role}))
                last_role = role
                for ev in list(self.events):
                    if ev["seq"] > last_ev:
                        await ws.send(json.dumps(ev))
                        last_ev = ev["seq"]
                st = self.state
                if st is not None and st["n"] != last_n:
                    last_n = st["n"]
                    await ws.send(json.dumps({**st, "role": role}))

    def _on_message(self, ws: Any, msg: Any, bucket: _Bucket) -> None:
        if isinstance(msg, bytes):
            self.refused["binary"] += 1
            return
        if len(msg) > MAX_MSG:
            self.refused["oversized"] += 1
            return
        if not bucket.take():
            self.refused["flood"] += 1
            return
        try:
            m = json.loads(msg)
        except ValueError:
            self.refused["malformed"] += 1
            return
        if not isinstance(m, dict) or not isinstance(m.get("type"), str):
            self.refused["malformed"] += 1
            return
        try:
            why = self._dispatch(ws, m)
        except Exception as e:  # noqa: BLE001 - a fault of ours is counted and said, the page stays connected
            why = "internal"
            if not self.refused["internal"]:
                print(f"teleop operator: console message {m.get('type')!r} failed: {e!r}", file=sys.stderr, flush=True)
        if why:
            self.refused[why] += 1
        else:
            self.accepted += 1

    def _dispatch(self, ws: Any, m: dict) -> str | None:
        kind, in_control = m["type"], self.control is ws
        if kind == "drawn":
            return self._drawn(m, in_control)
        if kind == "claim":
            if in_control or not (self.control is None or self._hand_free()):
                return "claim_refused"
            self.control = ws
            return None
        if kind not in ("hand", "letgo", "net", "stop"):
            return "unknown_type"
        if not in_control:
            return "not_in_control"
        if kind == "hand":
            return self._hand(ws, m)
        if kind == "letgo":
            self.letgo_t = time.monotonic()
            return None
        if kind == "stop":
            if self.on_stop is not None:
                self.on_stop()
            return None
        return self._net(m)

    def _hand_free(self) -> bool:
        """The hand has let go (the run's latest state says so): control may pass to another page."""
        return self.state is not None and self.state.get("hand") == "free"

    def _hand(self, ws: Any, m: dict) -> str | None:
        x, seq, ts = m.get("x"), m.get("seq"), m.get("ts", math.nan)
        if (isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x)
                or isinstance(seq, bool) or not isinstance(seq, int) or not isinstance(ts, int | float)):
            return "malformed"
        if not self.cfg.rail_min <= x <= self.cfg.rail_max:
            return "outside_rail"
        if seq <= self._seq.get(ws, -1):
            return "old_seq"
        self._seq[ws] = seq
        self.hand = h = HandSample(float(x), time.monotonic(), seq, float(ts))
        self.hand_log.append((h.t, time.time(), h.x, h.ts_ms, h.seq))
        return None

    def _net(self, m: dict) -> str | None:
        direction = m.get("dir")
        if direction not in ("ms", "sm"):
            return "bad_net"
        try:
            setting = NetSetting.from_msg(m)
        except ValueError as e:
            self.event("net_refused", f"{direction}: {e}", 0.0)
            return "bad_net"
        why = self.on_net(direction, setting) if self.on_net is not None else "no live network control in this run"
        if why:
            self.event("net_refused", f"{direction}: {why}", 0.0)
            return "net_refused"
        return None

    def _drawn(self, m: dict, in_control: bool) -> str | None:
        lat, n, x, px = m.get("lat_ms"), m.get("n"), m.get("x_m"), m.get("px")
        vals = (lat, n, x, px)
        if any(isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) for v in vals):
            return "malformed"
        if -1e3 < lat < 6e4:  # a page on another machine's clock can say anything: kept only when sane
            self.draw_latency_ms.add(float(lat))
        if in_control:
            self.drawn = {"n": int(n), "x_m": float(x), "px": float(px)}
        return None


def _num(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


class ConsoleHand:
    """The operator station's operator when a person drives it through the console: human.Operator's
    interface (force(n, X_m), intended(n)) over the coupling (core/hand.py), and the page's state."""

    def __init__(self, server: ConsoleServer, coupling: Any, u_max: float) -> None:
        self.server, self.coupling, self.u_max = server, coupling, u_max
        self.pointer_latency_ms = Stats()   # page's Date.now() at the send -> the tick that used it
        self.last: Any = None
        self.slave: Any = None              # the last slave sample played out
        self.saturations = 0
        self._sat_n = -(10**9)  # the last step the command was at its limit
        self.events_done = 0

    def force(self, n: int, X_m: Any) -> float:
        hand = self.server.hand
        self.last = ht = self.coupling.tick(n, time.monotonic(), hand, self.server.letgo_t, X_m)
        if ht.moved and hand is not None and math.isfinite(hand.ts_ms):  # a new position: its age at the tick
            lat = time.time() * 1e3 - hand.ts_ms
            if -1e3 < lat < 6e4:  # another machine's clock can say anything: kept only when sane
                self.pointer_latency_ms.add(lat)
        return ht.F_h

    def intended(self, n: int) -> float:
        return self.last.x_hand if self.last is not None else math.nan

    def after_tick(self, n: int, t: float, X_next: Any, F_h: float, F_felt: float, slave: Any, sup: str,
                   net: dict) -> list[dict]:
        """Publish the state of step n + 1 to the pages; the events to record (hand, saturation)."""
        if slave is not None:
            self.slave = slave
        s = self.slave
        u_sat = s is not None and abs(s.u_s) >= self.u_max * (1 - 1e-6)
        events = self.coupling.events[self.events_done:]
        self.events_done = len(self.coupling.events)
        quiet = n - self._sat_n > round(1.0 / self.coupling.Ts)  # a new episode after 1 s unsaturated
        if u_sat:
            self._sat_n = n
        if u_sat and quiet:
            self.saturations += 1
            events = [*events, {"n": n, "kind": "actuator_limit",
                                "text": f"the slave's command is at its limit ({self.u_max:g} N): a person is "
                                        "faster than the actuator"}]
        ht = self.last
        self.server.publish({
            "type": "state", "n": n + 1, "t": round(t, 6), "t_wall": time.time(), "x_m": float(X_next[0]),
            "v_m": float(X_next[1]), "x_hand": _num(ht.x_hand), "F_h": float(F_h), "F_felt": float(F_felt),
            "x_s": None if s is None else float(s.x_s), "F_e": None if s is None else float(s.F_e),
            "u_s": None if s is None else float(s.u_s), "u_sat": bool(u_sat), "hand": ht.state, "sup": sup,
            "net": net, "ended": False})
        for ev in events:
            self.server.event(ev["kind"], ev["text"], t)
        return events

    def summary(self) -> dict:
        return {**self.server.summary(), "pointer_latency_ms": self.pointer_latency_ms.summary(),
                "actuator_limit_episodes": self.saturations, "hand_events": len(self.coupling.events)}


class StationConsole:
    """The console wired to one operator run: the server, the hand, the live network requests, the
    stop button, the page's state after every tick, the events into the run's results."""

    NET_LEAD_S = 0.1  # a network change applies this far ahead of the step it is asked at

    def __init__(self, op: Any) -> None:
        from ..shared.core.hand import Coupling
        from ..shared.core.impairments import NET_LIMITS, load_channel_config
        from ..shared.runtime.node import publish_net

        self._publish_net = publish_net
        node, args, scen = op.node, op.node.args, op.node.scen
        self.op, self.node = op, node
        self.cfg = scen.console
        self.net_cfg = load_channel_config(getattr(args, "channel_config", None), *scen.channel_delays)
        self.net = {k: NetSetting.of(c).to_dict() for k, c in self.net_cfg.items()}
        self.net_seq = 0
        tls = (args.console_cert, args.console_key) if args.console_cert and args.console_key else None
        # a one-time token of this run whenever the page may be reached from elsewhere (TLS, another bind)
        token = None if is_loopback(args.console_bind) and tls is None else secrets.token_urlsafe(16)
        hello = {"rail": [self.cfg.rail_min, self.cfg.rail_max], "K_c": self.cfg.K_c, "B_c": self.cfg.B_c,
                 "F_max": self.cfg.F_max, "u_max": scen.limits.u_max_N, "stale_s": self.cfg.stale_s,
                 "fade_s": self.cfg.fade_s, "key_speed": self.cfg.key_speed, "Ts": scen.Ts,
                 "viewer_url": args.viewer_url, "net": self.net,
                 "net_limits": {k: list(v) for k, v in NET_LIMITS.items()}, "net_control": not args.direct,
                 "env": {"K_e": scen.plant.env.K, "x_e": 0.0}, "controller": scen.controller,
                 "duration_s": scen.duration}
        self.server = ConsoleServer(self.cfg, hello, args.console_bind, args.console_port, token, tls,
                                    on_net=self.on_net, on_stop=self.on_stop)
        self.hand = ConsoleHand(self.server, Coupling(self.cfg, scen.Ts), scen.limits.u_max_N)
        self.url = self.server.start()
        self.n = 0
        print(f"teleop operator: console at {self.url}", file=sys.stderr, flush=True)
        if node.out is not None:
            (Path(node.out) / "console.json").write_text(json.dumps({"url": self.url}) + "\n")

    def on_net(self, direction: str, setting: NetSetting) -> str | None:
        node, st = self.node, self.node.run_start
        if st is None:
            return "the run has not started yet"
        if node.args.direct:
            return "no channel in this run (--direct)"
        if st.netctl != "operator":
            return "the run's leader did not give this console the network controls"
        try:
            new = setting.apply(self.net_cfg[direction])
        except ValueError as e:
            return str(e)
        k = self.n + 2 + math.ceil(self.NET_LEAD_S / node.scen.Ts)
        self.net_seq += 1
        self._publish_net(node.session, node.keys, st, "operator", self.net_seq, k, direction, setting.to_dict(),
                          node.auth)
        self.net_cfg[direction] = new
        self.net = {**self.net, direction: setting.to_dict()}
        text = (f"{direction}: delay {setting.delay_s:g} s, jitter +/-{setting.jitter_s:g} s, loss {setting.loss:g} "
                f"asked from step {k}")
        node.event("net_request", text, n=self.n)
        self.server.event("net_request", text, self.n * node.scen.Ts)
        return None

    def on_stop(self) -> None:
        self.op.stopped_by_person = True
        self.node.event("console_stop", "stopped from the console", n=self.n)
        self.node.stop.set()

    def after_tick(self, n: int, slave: Any, sup: str) -> None:
        op = self.op
        self.n = n
        tr = op.tr
        for ev in self.hand.after_tick(n, (n + 1) * op.Ts, op.master.X, tr["F_h"][n], tr["F_e_felt"][n], slave,
                                       sup, self.net):
            self.node.event(ev["kind"], ev["text"], n=ev["n"])
        tr["hand"][n] = HAND_CODE[self.hand.last.state]

    def summary(self) -> dict:
        return {**self.hand.summary(), "net_requests": self.net_seq}

    def close(self) -> None:
        import numpy as np

        log = np.array(list(self.server.hand_log), float).reshape(-1, 5)
        if self.node.out is not None:
            np.savez(Path(self.node.out) / "console_hands.npz", t_mono=log[:, 0], t_wall=log[:, 1], x=log[:, 2],
                     ts_ms=log[:, 3], seq=log[:, 4])
        st = self.server.state
        if st is not None:
            self.server.publish({**st, "ended": True, "n": st["n"] + 1})
            time.sleep(3.0 / SEND_HZ)  # the pages see the end
        self.server.close()
