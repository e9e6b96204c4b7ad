"""A hostile network (issue 8): the decoder's check order pinned, the mailbox's refusals, the
channel's bounded work, and two live `teleop run`s attacked by tests/hostile_client.py (a Zenoh
client in its own process, written from docs/protocol.md): a seeded fuzzer, then a forger that
replays the first run's captures. Exact reject counts by reason, and max_abs_diff_vs_sim_m 0.0."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import msgpack
import pytest
from teleop.shared.core.auth import keygen
from teleop.shared.core.impairments import Impairment, ImpairmentConfig
from teleop.shared.core.playout import ACCEPTED, DUPLICATE, FUTURE_T_SEND, OLD_T_SEND, OUT_OF_WINDOW, Mailbox
from teleop.shared.core.protocol import DecodeError, Decoder, MasterSample, decode, encode

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import hostile_client as hc

CLI = [sys.executable, "-m", "teleop.shared.cli"]
GOOD = {"v": 1, "type": "master", "seq": 1, "k": 2, "t": 12.5, "x": 0.1, "xd": -0.2, "fh": 1.5, "fe": -0.25}


def _map(*pairs: bytes) -> bytes:
    """A msgpack map from already encoded key/value byte strings (to write duplicates and odd keys)."""
    assert len(pairs) % 2 == 0 and len(pairs) // 2 < 16
    return bytes([0x80 | len(pairs) // 2]) + b"".join(pairs)


def _good_pairs() -> list[bytes]:
    out = []
    for k, v in GOOD.items():
        out += [msgpack.packb(k), msgpack.packb(v)]
    return out


def _reason(payload: bytes) -> str:
    try:
        decode(payload)
    except DecodeError as e:
        return e.reason
    return "ok"


# --- the check order of docs/protocol.md, pinned ------------------------------------------------------
@pytest.mark.parametrize("payload, reason", [
    (b"\x00" * 4097, "too_large"),
    # parse errors come before the duplicate check: a repeated key followed by trailing bytes
    (_map(b"\xa1v", b"\x01", b"\xa1v", b"\x01") + b"\xc0", "not_msgpack"),
    (_map(b"\xa1v", b"\x01", b"\xa1v", b"\x01"), "duplicate_key"),
    # an array or map as a key is not_msgpack, wherever it is, before any duplicate
    (_map(b"\xa1v", b"\x01", b"\xa1v", b"\x01", b"\x91\x01", b"\x00"), "not_msgpack"),
    (_map(*_good_pairs()[:16], b"\x81\x01\x02", b"\x00"), "not_msgpack"),
    # key identity in msgpack terms: 1, true and 1.0 are three keys; two NaN keys with the same bits are one
    (_map(*_good_pairs()[:14], b"\x01", b"\x00"), "missing_field"),
    (bytes([0x8B]) + b"".join(_good_pairs()) + b"\x01\x00" + b"\xc3\x00", "ok"),
    (bytes([0x8C]) + b"".join(_good_pairs()) + b"\x01\x00\xc3\x00\xcb" + struct.pack(">d", 1.0) + b"\x00", "ok"),
    (bytes([0x8B]) + b"".join(_good_pairs()) + b"\x01\x00\xd1\x00\x01\x00", "duplicate_key"),  # 1 as int16
    (bytes([0x8B]) + b"".join(_good_pairs()) + (b"\xcb" + struct.pack(">d", math.nan) + b"\x00") * 2, "duplicate_key"),
    (bytes([0x8B]) + b"".join(_good_pairs()) + b"\xca" + struct.pack(">f", 1.5) + b"\x00\xcb" + struct.pack(">d", 1.5)
     + b"\x00", "duplicate_key"),  # float32 widened
    (bytes([0x8A]) + b"".join(_good_pairs()) + b"\xc4\x01v\x00", "ok"),  # bin "v" is not str "v"
    # a duplicate in a nested map of an unknown key counts too
    (bytes([0x8A]) + b"".join(_good_pairs()) + b"\xa1z" + _map(b"\x01", b"\x00", b"\x01", b"\x00"), "duplicate_key"),
    # nesting: 1024 containers in all is the limit (the top map + 1023 arrays)
    (bytes([0x8A]) + b"".join(_good_pairs()) + b"\xa1z" + b"\x91" * 1023 + b"\x00", "ok"),
    (bytes([0x8A]) + b"".join(_good_pairs()) + b"\xa1z" + b"\x91" * 1024 + b"\x00", "not_msgpack"),
    (b"\x93\x01\x02\x03", "not_map"),
    (msgpack.packb({**GOOD, "v": True}), "bad_version"),
    (msgpack.packb({**GOOD, "type": b"master"}, use_bin_type=True), "unknown_type"),
    # field by field: the first failing field in table order gives the reason, whatever the check
    (msgpack.packb({**GOOD, "seq": -1, "k": "2"}), "out_of_range"),
    (msgpack.packb({**GOOD, "k": "2", "t": math.nan}), "wrong_type"),
    (msgpack.packb({k: v for k, v in GOOD.items() if k != "fe"} | {"x": math.inf}), "non_finite"),
    (msgpack.packb({k: v for k, v in GOOD.items() if k != "x"} | {"t": -1.0}), "out_of_range"),
    (msgpack.packb({k: v for k, v in GOOD.items() if k != "x"}), "missing_field"),
    (msgpack.packb({**GOOD, "t": 2.0**32}), "ok"),
    (msgpack.packb({**GOOD, "t": 2.0**32 + 1}), "out_of_range"),
    (msgpack.packb({**GOOD, "x": 2**64 - 1}), "out_of_range"),
])
def test_decoder_check_order(payload, reason):
    assert _reason(payload) == reason


def test_keyed_receivers_report_too_large_first_and_keyless_ones_check_the_envelope():
    from teleop.shared.core.auth import SampleAuth

    seal = SampleAuth(bytes(32)).bind("s", bytes(16), "ms")
    keyed, keyless = Decoder(seal), Decoder()
    big = msgpack.packb({**GOOD, "pad": "x" * 4100})
    assert keyed(seal.seal(big)) is None and keyed(b"TSG2" + b"\x00" * 5000) is None
    assert keyless(seal.seal(big)) is None
    assert dict(keyed.rejected) == {"too_large": 2} and dict(keyless.rejected) == {"too_large": 1}
    # a "TSG2" prefix shorter than the 44-byte header is no envelope: decoded whole (not_msgpack)
    assert keyless(b"TSG2" + b"\x00" * 10) is None and keyless.rejected["not_msgpack"] == 1
    assert keyless(seal.seal(encode(MasterSample(1, 1, 1.0, 0, 0, 0, 0)))) is not None


# --- mailbox: a refused sample takes nothing and marks nothing -----------------------------------------
def test_refused_samples_never_mark_a_step_seen_nor_take_space():
    mb: Mailbox = Mailbox(window=64, start=1, ahead=10, max_future_s=5.0, max_age_s=2.0)
    forged = [MasterSample(1, 3, 100.0, 9.0, 0, 0, 0),   # t_send far ahead
              MasterSample(1, 3, -10.0, 9.0, 0, 0, 0),   # t_send far behind
              MasterSample(1, 11, 1.0, 9.0, 0, 0, 0)]    # k beyond next_k + ahead
    assert [mb.push(s, 1.0) for s in forged] == [FUTURE_T_SEND, OLD_T_SEND, OUT_OF_WINDOW]
    assert mb.depth == 0 and mb.delays.n == 0  # no slot, no delay statistic (min -999,999 s was one)
    genuine = MasterSample(1, 3, 0.8, 0.1, 0, 0, 0)
    assert mb.push(genuine, 1.0) == ACCEPTED and mb.push(genuine, 1.0) == DUPLICATE
    assert mb.take(1, 1.1) is None and mb.take(2, 1.2) is None  # k = 1, 2 lost so far
    # a forged late copy of a lost k is refused before it could turn "lost" into "late"
    assert mb.push(MasterSample(1, 2, 50.0, 9.0, 0, 0, 0), 1.3) == FUTURE_T_SEND
    assert (mb.lost, mb.late) == (2, 0)
    assert mb.take(3, 1.3).sample is genuine
    st = mb.stats()
    assert st["pushed"] == 6 and st["future_t_send"] == 2 and st["old_t_send"] == 1 and st["out_of_window"] == 1


def test_impairment_work_per_sample_does_not_grow_with_what_is_held():
    """20,000 samples with release times 1000 s ahead (the flood that cost 23.8 s of CPU on main)."""
    imp = Impairment(ImpairmentConfig(delay_s=0.25), seed=1)
    t0 = time.process_time()
    for i in range(20_000):
        imp.process(i, 1000.0 + i * 1e-4, 1.0)
    spent = time.process_time() - t0
    assert imp.stats()["forwarded"] == 20_000 and spent < 2.0, spent  # quadratic: minutes


# --- live runs ----------------------------------------------------------------------------------------
DURATION = 16.0


def _run_attacked(tmp: Path, name: str, key: Path, attacks: list[dict], timeout: float = 150) -> dict:
    out = tmp / name
    # the channel delays 50 ms, h = 0.5 s: 450 ms of slack, for a 2-core machine shared with other jobs
    # (loops stalled 300 ms there); the playout makes the delay exactly h whatever the channel's, and
    # the summary's teleop sim runs at the same h, so the run is still exact
    (tmp / "channel.toml").write_text("[ms]\ndelay_s = 0.05\n[sm]\ndelay_s = 0.05\n")
    cmd = CLI + ["run", "--scenario", "fast", "--duration", str(DURATION), "--out", str(out), "--quiet",
                 "--name", name, "--sample-key", str(key), "--channel-config", str(tmp / "channel.toml"),
                 "--playout-h", "0.5"]
    run = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 60
        while not (out / "attach.json").exists():
            assert run.poll() is None and time.time() < deadline, run.communicate()
            time.sleep(0.05)
        (tmp / f"{name}-attacks.json").write_text(json.dumps(attacks))
        report = tmp / f"{name}-report.json"
        att = subprocess.run([sys.executable, str(HERE / "hostile_client.py"), str(out / "attach.json"),
                              str(tmp / f"{name}-attacks.json"), str(report), "--key", str(key)],
                             check=False, capture_output=True, text=True, timeout=timeout)
        stdout, stderr = run.communicate(timeout=timeout)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    assert att.returncode == 0, att.stdout + att.stderr
    assert run.returncode == 0, stdout + stderr
    s = json.loads((out / "summary.json").read_text())
    s["_report"] = json.loads(report.read_text())
    s["_parts"] = {r: json.loads((out / "parts" / f"{r}.json").read_text()) for r in ("operator", "slave", "channel")}
    s["_stderr"] = stderr
    return s


def _clean(s: dict) -> None:
    """The genuine traffic is untouched: every sample released at its tick, exact against teleop sim."""
    for d in ("ms", "sm"):
        assert s[d]["released"] == s[d]["consumed"] and s[d]["late"] == 0 and s[d]["lost"] == 0, (d, s[d])
        assert s[d]["rejected"] == sum(s[d]["rejected_reasons"].values())
        assert s[d]["delay_s"]["min"] > 0 and s[d]["delay_s"]["max"] < 1.0, s[d]["delay_s"]
    assert s["max_abs_diff_vs_sim_m"] == 0.0
    assert s["sealed"] is True and s["insecure"] is False
    assert s["session_name"] and s["router_endpoint"].startswith("tcp/127.0.0.1:")


PER = 300  # payloads per key and category on the sample keys
PER_CTL = 100  # ... on ctl and status


@pytest.fixture(scope="module")
def key(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return keygen(tmp_path_factory.mktemp("hostile") / "deploy.key")  # a provisioned key: both runs share it


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory: pytest.TempPathFactory, key: Path) -> dict:
    tmp = tmp_path_factory.mktemp("fuzz")
    now = time.time()
    items = (hc.fuzz_items(1, PER, ["ms/tx", "ms/rx", "sm/rx"], 40, now)
             + hc.fuzz_items(2, PER_CTL, ["ctl", "status/slave"], 40, now))
    payloads: dict[str, list[str]] = {}
    expect: dict[str, Counter] = {"ms/tx": Counter(), "ms/rx": Counter(), "sm/rx": Counter()}
    cats: Counter = Counter()
    for k, cat, p in items:
        r = _reason(p) if k != "ms/tx" or len(p) <= 4096 + 44 else "too_large"
        if r == "ok" and k != "sm/rx":
            continue  # a valid master sample would be used: not a malformed payload
        if k in expect:
            expect[k][r if r != "ok" else "unexpected_type"] += 1  # a master sample on sm/rx
        cats[cat, r] += 1
        payloads.setdefault(k, []).append(p.hex())
    (tmp / "fuzz.json").write_text(json.dumps(payloads))
    capture = tmp / "capture.json"
    s = _run_attacked(tmp, "fz", key, [
        {"attack": "capture", "file": str(capture), "seconds": 1.0, "after_n": 20, "ctl_file": str(tmp / "ctl.json")},
        {"attack": "fuzz", "file": str(tmp / "fuzz.json"), "rate": 2000, "seed": 3},
    ])
    s["_expect"], s["_n"], s["_capture"], s["_cats"] = expect, {k: len(v) for k, v in payloads.items()}, capture, cats
    return s


def test_fuzzer_against_live_processes_counts_every_reason_and_perturbs_nothing(fuzzed):
    s = fuzzed
    print(f"\nfuzz payloads per key: {s['_n']}; put: {s['_report'][1]['puts']} in {s['_report'][1]['seconds']:.1f} s; "
          f"slave {s['ms']['rejected_reasons']}; operator {s['sm']['rejected_reasons']}; "
          f"channel {s['ms']['channel']['rejected_reasons']}")
    assert min(v for (c, r), v in s["_cats"].items()) >= 1 and len({c for c, _ in s["_cats"]}) == len(hc.CATEGORIES)
    assert sum(s["_n"].values()) > 10_000
    _clean(s)
    assert s["ms"]["rejected_reasons"] == dict(s["_expect"]["ms/rx"])
    assert s["sm"]["rejected_reasons"] == dict(s["_expect"]["sm/rx"])
    assert s["ms"]["channel"]["rejected_reasons"] == dict(s["_expect"]["ms/tx"])
    for role in ("operator", "slave"):
        assert s["_parts"][role]["ctl_rejected"] == {"unsigned": s["_n"]["ctl"]}, s["_parts"][role]["ctl_rejected"]


def test_forged_replayed_foreign_and_future_samples_are_refused_and_the_run_stays_exact(fuzzed, key,
                                                                                        tmp_path_factory):
    captured = json.loads(Path(fuzzed["_capture"]).read_text())
    assert len(captured) > 10  # sealed samples of the first run (same key, another nonce)
    tmp = tmp_path_factory.mktemp("forge")
    attacks = [
        {"attack": "forge", "count": 300, "rate": 2000, "after_n": 20},
        {"attack": "flood_k", "count": 3000, "rate": 2000},
        {"attack": "replay", "file": str(fuzzed["_capture"]), "rate": 2000},
        {"attack": "foreign", "count": 300, "rate": 2000},
        {"attack": "future", "count": 300, "rate": 2000},
        {"attack": "ctl_stop", "count": 50, "rate": 500},
        {"attack": "dup_flood", "count": 3000, "rate": 2000},
        {"attack": "channel_flood", "count": 5000, "rate": 2000},
    ]
    s = _run_attacked(tmp, "fg", key, attacks)
    rep = {r["attack"]: r for r in s["_report"]}
    want: Counter = Counter()
    for r in s["_report"]:
        want.update(r.get("expect", {}).get("slave", {}))
    mi = s["_parts"]["slave"]["master_in"]
    ch = s["_parts"]["channel"]["directions"]["ms"]
    print(f"\nattacks: {[(r['attack'], r.get('puts'), round(r['seconds'], 1)) for r in s['_report']]}\n"
          f"slave refused {s['ms']['rejected_reasons']}, copies {mi['duplicate']} duplicate + {mi['stale']} stale; "
          f"channel {ch['rejected_reasons']}, pending max {ch['pending_max']} (cap {ch['pending_cap']}); "
          f"ctl refused: operator {s['_parts']['operator']['ctl_rejected']}, slave {s['_parts']['slave']['ctl_rejected']}")
    _clean(s)
    assert s["ms"]["rejected_reasons"] == dict(want)
    assert mi["duplicate"] + mi["stale"] == rep["dup_flood"]["puts"]["ms/rx"] > 100
    assert ch["rejected_reasons"] == {"future_t_send": 5000} and ch["pending_max"] < 100
    n_stop = rep["ctl_stop"]["puts"]["ctl"]
    for role in ("operator", "slave"):  # an unsealed stop is unsigned; a sealed one with another nonce is not ours
        assert s["_parts"][role]["ctl_rejected"] == {"unsigned": n_stop // 2, "not_this_run": n_stop // 2}
    assert s["sm"]["rejected"] == 0


def test_forged_ready_replayed_start_and_a_16000_per_s_duplicate_flood_leave_the_run_exact(fuzzed, key,
                                                                                          tmp_path_factory):
    """Issue 23's doors: forged `ready` and clock estimates on the operator's and the slave's status
    keys, the sealed starts of the first run of this session (name "fz", same provisioned key) put
    again, and 5 s of copies of a genuine sample at 16,000 msg/s (today: genuine samples up to 2.8 s
    late, docs/protocol.md). Every refusal counted where it is read, the run exact, nothing late."""
    ctl_caps = json.loads((fuzzed["_capture"].parent / "ctl.json").read_text())
    assert len(ctl_caps) >= 1
    tmp = tmp_path_factory.mktemp("doors")
    attacks = [
        {"attack": "forge_ready", "count": 400, "rate": 1000, "after_n": 20},
        {"attack": "replay_start", "file": str(fuzzed["_capture"].parent / "ctl.json"), "count": 40, "rate": 200},
        {"attack": "dup_flood", "count": 80_000, "rate": 16_000},
    ]
    s = _run_attacked(tmp, "fz", key, attacks)
    rep = {r["attack"]: r for r in s["_report"]}
    orch = json.loads((tmp / "fz" / "parts" / "orchestrator.json").read_text())
    op, sl = s["_parts"]["operator"], s["_parts"]["slave"]
    mi = sl["master_in"]
    print(f"\nattacks: {[(r['attack'], r.get('puts'), round(r['seconds'], 1)) for r in s['_report']]}\n"
          f"teleop run refused status {orch['status_refused']}; operator refused the slave's "
          f"{op['clock_used']['slave_status_refused']}; ctl refused: operator {op['ctl_rejected']}, slave "
          f"{sl['ctl_rejected']}; copies {mi['duplicate']} duplicate + {mi['stale']} stale, "
          f"{mi['copies_dropped_early']} before decoding; ms slack min {s['ms'].get('slack_s', {}).get('min')}")
    _clean(s)
    assert orch["status_refused"] == rep["forge_ready"]["expect"]["orchestrator"]
    assert op["clock_used"]["slave_status_refused"] == rep["forge_ready"]["expect"]["operator_from_slave"]
    assert op["clock_used"]["offset_operator_minus_slave"] != 0.5  # the forged estimate was not used
    n_ctl = rep["replay_start"]["puts"]["ctl"]
    assert op["ctl_rejected"] == sl["ctl_rejected"] == {"stale_start": n_ctl}
    assert mi["duplicate"] + mi["stale"] == rep["dup_flood"]["puts"]["ms/rx"] > 10_000
    assert mi["copies_dropped_early"] > 0.9 * rep["dup_flood"]["puts"]["ms/rx"]


# --- deploy: Zenoh's own limits -----------------------------------------------------------------------
DEPLOY = HERE.parent / "deploy"


def test_hardened_router_config_is_the_router_config_plus_rate_limits():
    base = (DEPLOY / "zenoh" / "mtls" / "router.json5").read_text()
    hard = (DEPLOY / "zenoh" / "mtls" / "router-hardened.json5").read_text()
    body = hard.split("\n", 2)[2]  # after the two header lines
    start, end = body.index("    // ---- rate limits"), body.index("  ],\n  access_control: {")
    assert body[:start] + body[end:] == base
    assert '"samples-in"' in body[start:end] and '"control-in"' in base


def _mtls_sessions(tmp_path, router: str):
    """Certificates from make-certs.sh, and the SessionOptions of a role and of the router (config
    deploy/zenoh/mtls/ROUTER) on one fresh loopback TLS endpoint."""
    from teleop.shared.commands.orchestrate import free_port
    from teleop.shared.runtime.session import SessionOptions

    certs = tmp_path / "certs"
    subprocess.run(["bash", str(DEPLOY / "certs" / "make-certs.sh"), str(certs)], check=True, capture_output=True)
    ep = f"tls/127.0.0.1:{free_port()}"
    mtls = DEPLOY / "zenoh" / "mtls"

    def opts(role: str) -> SessionOptions:
        return SessionOptions(config_file=mtls / f"{role}.json5", connect=[ep], tls_ca=certs / "ca.pem",
                              tls_cert=certs / f"{role}.pem", tls_key=certs / f"{role}-key.pem")

    return opts, SessionOptions(config_file=mtls / router, listen=[ep], tls_ca=certs / "ca.pem",
                                tls_cert=certs / "router.pem", tls_key=certs / "router-key.pem")


def test_a_valid_channel_certificate_cannot_flood_the_slave(tmp_path):
    """The router with deploy/zenoh/mtls/router-hardened.json5: a channel certificate (allowed to put
    on */rx) puts on ms/rx every millisecond for a second; the slave certificate's subscriber gets at
    most the 200 Hz cap. Zenoh keeps that budget per rule and per client connection: a second,
    genuine channel session putting on the same key every 50 ms meanwhile loses nothing (issue 23:
    the flood does not starve it; deploy/README.md section 5)."""
    import threading

    from teleop.shared.runtime.session import open_session

    opts, ropts = _mtls_sessions(tmp_path, "router-hardened.json5")
    got = [0]
    genuine: list[bytes] = []
    lock = threading.Lock()

    def cb(s) -> None:
        b = s.payload.to_bytes()
        with lock:
            if b.startswith(b"genuine"):
                genuine.append(b)
            else:
                got[0] += 1

    with open_session(ropts, "router"), open_session(opts("slave"), "slave") as slave, \
            open_session(opts("channel"), "channel") as channel, open_session(opts("channel"), "channel") as good:
        sub = slave.declare_subscriber("teleop/lim/ms/rx", cb)
        time.sleep(0.5)
        pub = channel.declare_publisher("teleop/lim/ms/rx")
        gpub = good.declare_publisher("teleop/lim/ms/rx")
        t0 = time.monotonic()
        n = sent = 0
        while time.monotonic() - t0 < 1.0:
            pub.put(b"x" * 80)
            n += 1
            if time.monotonic() - t0 >= sent * 0.05:
                gpub.put(b"genuine %d" % sent)
                sent += 1
            time.sleep(0.001)
        elapsed = time.monotonic() - t0
        time.sleep(0.5)
        sub.undeclare()
    print(f"\n{n} puts in {elapsed:.2f} s: {got[0]} reached the slave (cap 200 Hz); the genuine session's "
          f"{len(genuine)} of {sent}")
    assert n > 300 and 20 <= got[0] <= 200 * elapsed + 5
    assert len(genuine) == sent >= 15


def test_the_default_router_config_caps_ctl_and_status_floods_and_not_a_genuine_rate(tmp_path):
    """deploy/zenoh/mtls/router.json5's control-in limits: the operator certificate (allowed on ctl)
    putting on ctl every millisecond for a second gets at most 20 through; the slave certificate's
    status at 100 Hz (every 10 ticks at Ts = 1 ms, what a genuine 1 kHz slave sends) all passes."""
    import threading

    from teleop.shared.runtime.session import open_session

    opts, ropts = _mtls_sessions(tmp_path, "router.json5")
    got = {"ctl": 0, "status": 0}
    lock = threading.Lock()

    def cb(which: str):
        def on(_s) -> None:
            with lock:
                got[which] += 1
        return on

    with open_session(ropts, "router"), open_session(opts("slave"), "slave") as slave, \
            open_session(opts("operator"), "operator") as operator:
        subs = [slave.declare_subscriber("teleop/lim/ctl", cb("ctl")),
                operator.declare_subscriber("teleop/lim/status/slave", cb("status"))]
        time.sleep(0.5)
        ctl, status = operator.declare_publisher("teleop/lim/ctl"), slave.declare_publisher("teleop/lim/status/slave")
        t0 = time.monotonic()
        n = sent = 0
        while time.monotonic() - t0 < 1.0:
            ctl.put(b"x" * 60)
            n += 1
            if time.monotonic() - t0 >= sent * 0.01:
                status.put(b"status %d" % sent)
                sent += 1
            time.sleep(0.001)
        elapsed = time.monotonic() - t0
        time.sleep(0.5)
        for sub in subs:
            sub.undeclare()
    print(f"\n{n} ctl puts in {elapsed:.2f} s: {got['ctl']} passed (cap 20/s); status at 100 Hz: {got['status']} of {sent}")
    assert n > 300 and 5 <= got["ctl"] <= 20 * elapsed + 2
    assert got["status"] == sent >= 80


# --- control messages and keys ------------------------------------------------------------------------
def _node(role: str, auth):
    """A Node without a session: just what _ctl needs."""
    import threading
    import types as _t

    from teleop.shared.core.protocol import Keys
    from teleop.shared.runtime.node import Node

    n = object.__new__(Node)
    n.role, n.auth, n.keys = role, auth, Keys("ctl")
    n.scen = _t.SimpleNamespace(Ts=0.05)
    n._ctl_seal = auth.bind("ctl", b"", "ctl") if auth is not None else None
    n._tx_seal, n._start, n.ctl_rejected = None, None, {}
    n._start_ev, n.stop = threading.Event(), threading.Event()
    n.args = _t.SimpleNamespace(skip_run=[])  # what Node.__init__ sets that _ctl reads
    n.local_epoch = lambda epoch, leader: epoch
    return n


def test_control_messages_only_the_leaders_start_and_stop_are_obeyed():
    from teleop.shared.core.auth import SampleAuth
    from teleop.shared.core.protocol import Keys
    from teleop.shared.runtime.node import _ctl_bytes

    ring = SampleAuth(bytes(range(32)))
    keys = Keys("ctl")
    nonce = bytes(range(16))

    def ctl(msg: dict, auth=ring) -> bytes:
        return _ctl_bytes(keys, msg, auth)

    start = {"cmd": "start", "epoch": time.time() + 0.5, "steps": 100, "leader": "orchestrator", "nonce": nonce,
             "t": time.time()}
    for role in ("slave", "operator"):
        n = _node(role, ring)
        assert n._ctl(ctl({"cmd": "stop"}, auth=None)) == "unsigned"  # the attack of the table
        assert n._ctl(ctl(start, auth=SampleAuth(bytes(32)))) == "bad_mac"  # another key
        assert n._ctl(ctl(start | {"epoch": time.time() - 3600})) == "stale_start"  # an old run's start
        # a copy of this run's start put 11 s ago (a replay: the leader puts a fresh one every 0.5 s),
        # one put 11 s ahead of this clock, a sealed one without its time: outside START_WINDOW_S
        assert n._ctl(ctl(start | {"t": time.time() - 11.0})) == "stale_start"
        assert n._ctl(ctl(start | {"t": time.time() + 11.0})) == "stale_start"
        assert n._ctl(ctl({k: v for k, v in start.items() if k != "t"})) == "stale_start"
        assert n._ctl(ctl(start | {"t": "now"})) == "stale_start"
        assert n._ctl(ctl(start | {"nonce": b"short"})) == "bad_nonce"
        assert n._ctl(ctl({"cmd": "stop", "leader": "orchestrator", "nonce": nonce})) == "not_this_run"  # no start
        assert n._ctl(ctl(start)) is None and n._start.nonce == nonce and n._tx_seal is not None
        assert n._ctl(ctl(start | {"nonce": bytes(16)})) is None and n._start.nonce == nonce  # first start wins
        assert n._ctl(ctl({"cmd": "stop", "leader": "orchestrator", "nonce": bytes(16)})) == "not_this_run"
        assert n._ctl(ctl({"cmd": "stop", "leader": "operator", "nonce": nonce})) == "not_this_run"
        assert not n.stop.is_set()
        assert n._ctl(ctl({"cmd": "stop", "leader": "orchestrator", "nonce": nonce})) is None and n.stop.is_set()
    ch = _node("channel", None)  # keyless: reads the sealed start, cannot verify a sealed stop
    assert ch._ctl(ctl(start)) is None and ch._start.sealed
    assert ch._ctl(ctl({"cmd": "stop", "leader": "orchestrator", "nonce": nonce})) == "unverifiable"
    # the same process never takes one run's start twice (a second node of the same role and session)
    again = _node("slave", ring)
    assert again._ctl(ctl(start | {"t": time.time()})) == "replayed_start" and again._start is None
    plain = _node("channel", None)  # unsealed: a start without its time is taken as before
    nonce2 = bytes(range(1, 17))
    assert plain._ctl(ctl({k: v for k, v in start.items() if k != "t"} | {"nonce": nonce2}, auth=None)) is None
    assert not plain._start.sealed
    assert plain._ctl(ctl({"cmd": "stop", "leader": "orchestrator", "nonce": nonce2}, auth=None)) is None
    assert plain.stop.is_set()


def test_a_key_is_required_unless_insecure(tmp_path, monkeypatch):
    import argparse

    from teleop.shared.commands.orchestrate import add_arguments, check_inputs
    from teleop.shared.core.auth import ENV_KEY
    from teleop.shared.runtime.node import _sample_auth

    monkeypatch.delenv(ENV_KEY, raising=False)
    ns = argparse.Namespace
    with pytest.raises(ValueError, match="no sample key: pass --sample-key FILE .* or --insecure"):
        _sample_auth("slave", ns(insecure=False, sample_key=None))
    assert _sample_auth("channel", ns(insecure=False, sample_key=None)) is None
    assert _sample_auth("operator", ns(insecure=True, sample_key=None)) is None
    k = keygen(tmp_path / "k")
    with pytest.raises(ValueError, match="exclude each other"):
        _sample_auth("operator", ns(insecure=True, sample_key=k))
    monkeypatch.setenv(ENV_KEY, bytes(range(32)).hex())
    assert _sample_auth("slave", ns(insecure=False, sample_key=None)).keys == [bytes(range(32))]
    assert ENV_KEY not in __import__("os").environ  # taken out: the processes it starts do not inherit it
    p = argparse.ArgumentParser()
    add_arguments(p)
    with pytest.raises(ValueError, match="exclude each other"):
        check_inputs(p.parse_args(["--scenario", "fast", "--insecure", "--sample-key", str(k)]))


def test_bench_hostile_measures_refusals_that_really_are_refused():
    from teleop.shared.commands.bench_hostile import channel_costs, receiver_costs

    r = receiver_costs(300)
    for name, v in r.items():
        if name.startswith("accepted"):
            continue
        assert v["accepted"] == 0 and v["depth"] == (1 if name.startswith("duplicate") else 0), (name, v)
        assert 0 < v["median_us"] < 10_000
    c = channel_costs(5000)
    assert c["future_t_send (refused)"]["heap"] == 0
    held = c["plausible t_send (held, then pending_full)"]
    assert held["heap"] == held["cap"] == 4096 and held["pending_full"] == 5000 - 4096
