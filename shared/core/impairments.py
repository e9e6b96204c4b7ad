"""Network impairment model of the channel, one instance per direction.

Pure and reproducible: every time is an argument, randomness comes from a seeded numpy Generator.
The channel calls process() for each sample it receives and forwards one copy at each returned time.
"""

from __future__ import annotations

import math
import tomllib
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np

from .playout import Stats

JITTER_KINDS = ("none", "uniform", "normal", "pareto")
LOSS_KINDS = ("none", "bernoulli", "gilbert_elliott")

# Parameters each kind takes: (required, optional).
_JITTER_PARAMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "none": ((), ()),
    "uniform": (("half_width_s",), ()),
    "normal": (("sigma_s",), ()),
    "pareto": (("scale_s", "shape"), ()),
}
_LOSS_PARAMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "none": ((), ()),
    "bernoulli": (("p",), ()),
    "gilbert_elliott": (("p_gb", "p_bg"), ("loss_good", "loss_bad")),
}


def _err(path: str, problem: str, fix: str) -> ValueError:
    return ValueError(f"impairment config: '{path}' {problem}; {fix}")


def _check_range(path: str, v: float, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False) -> None:
    if not math.isfinite(v):
        raise _err(path, f"is {v}", "give a finite number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise _err(path, f"is {v}", f"it must be {'>' if lo_open else '>='} {lo}")
    if hi is not None and v > hi:
        raise _err(path, f"is {v}", f"it must be <= {hi}")


def _check_prob(path: str, v: float) -> None:
    _check_range(path, v, 0.0, 1.0)


def _check_unused(path: str, kind: str, params: Mapping[str, tuple[tuple[str, ...], tuple[str, ...]]],
                  values: Mapping[str, float], defaults: Mapping[str, float]) -> None:
    used = set(params[kind][0]) | set(params[kind][1])
    for name, v in values.items():
        if name not in used and v != defaults[name]:
            takes = ", ".join(sorted(used)) or "no parameters"
            raise _err(f"{path}.{name}", f"is not used by kind '{kind}'", f"remove it ('{kind}' takes {takes})")


@dataclass(frozen=True)
class JitterConfig:
    """Random delay added to delay_s. uniform: +/- half_width_s; normal: N(0, sigma_s) truncated so
    the total delay stays >= 0; pareto: Lomax (Pareto II) scale_s * ((1-U)^(-1/shape) - 1) >= 0,
    added on top (mean scale_s / (shape - 1) for shape > 1)."""

    kind: str = "none"
    half_width_s: float = 0.0
    sigma_s: float = 0.0
    scale_s: float = 0.0
    shape: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in JITTER_KINDS:
            raise _err("jitter.kind", f"is {self.kind!r}", f"use one of {', '.join(JITTER_KINDS)}")
        values = {"half_width_s": self.half_width_s, "sigma_s": self.sigma_s, "scale_s": self.scale_s,
                  "shape": self.shape}
        _check_unused("jitter", self.kind, _JITTER_PARAMS, values, dict.fromkeys(values, 0.0))
        if self.kind == "uniform":
            _check_range("jitter.half_width_s", self.half_width_s, 0.0)
        elif self.kind == "normal":
            _check_range("jitter.sigma_s", self.sigma_s, 0.0)
        elif self.kind == "pareto":
            _check_range("jitter.scale_s", self.scale_s, 0.0, lo_open=True)
            _check_range("jitter.shape", self.shape, 0.0, lo_open=True)


@dataclass(frozen=True)
class LossConfig:
    """bernoulli: each sample lost with probability p. gilbert_elliott: two-state Markov chain
    (starts good); per sample, lost with loss_good/loss_bad according to the current state, then
    the state moves good->bad with p_gb, bad->good with p_bg. Mean bad-state run: 1/p_bg samples."""

    kind: str = "none"
    p: float = 0.0
    p_gb: float = 0.0
    p_bg: float = 0.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in LOSS_KINDS:
            raise _err("loss.kind", f"is {self.kind!r}", f"use one of {', '.join(LOSS_KINDS)}")
        values = {"p": self.p, "p_gb": self.p_gb, "p_bg": self.p_bg, "loss_good": self.loss_good,
                  "loss_bad": self.loss_bad}
        defaults = {"p": 0.0, "p_gb": 0.0, "p_bg": 0.0, "loss_good": 0.0, "loss_bad": 1.0}
        _check_unused("loss", self.kind, _LOSS_PARAMS, values, defaults)
        for name in ("p", "p_gb", "p_bg", "loss_good", "loss_bad"):
            _check_prob(f"loss.{name}", values[name])


@dataclass(frozen=True)
class DuplicateConfig:
    """With probability p a second copy is forwarded extra_delay_s after the first."""

    p: float = 0.0
    extra_delay_s: float = 0.0

    def __post_init__(self) -> None:
        _check_prob("duplicate.p", self.p)
        _check_range("duplicate.extra_delay_s", self.extra_delay_s, 0.0)


@dataclass(frozen=True)
class ImpairmentConfig:
    """One direction of the channel. Defaults: a perfect link (no delay, no loss).

    outages: [start, end) windows in seconds of sender time relative to the model's start time t0.
    trace_file: per-sample delays that replace delay_s + jitter (see load_trace).
    """

    delay_s: float = 0.0
    jitter: JitterConfig = field(default_factory=JitterConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    duplicate: DuplicateConfig = field(default_factory=DuplicateConfig)
    reorder: bool = True
    outages: tuple[tuple[float, float], ...] = ()
    trace_file: str | None = None

    def __post_init__(self) -> None:
        _check_range("delay_s", self.delay_s, 0.0)
        if not isinstance(self.reorder, bool):
            raise _err("reorder", f"is {self.reorder!r}", "use true or false")
        if self.jitter.kind == "uniform" and self.jitter.half_width_s > self.delay_s:
            raise _err("jitter.half_width_s", f"({self.jitter.half_width_s}) exceeds delay_s ({self.delay_s})",
                       "make half_width_s <= delay_s so the delay stays >= 0")
        for i, w in enumerate(self.outages):
            if len(w) != 2:
                raise _err(f"outages[{i}]", f"is {list(w)}", "give [start, end] in seconds")
            _check_range(f"outages[{i}][0]", w[0], 0.0)
            _check_range(f"outages[{i}][1]", w[1], w[0], lo_open=True)
        if self.trace_file is not None and (self.delay_s != 0.0 or self.jitter.kind != "none"):
            raise _err("trace_file", "replaces delay_s and jitter", "remove delay_s and jitter, or remove trace_file")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None, base_dir: str | Path | None = None) -> ImpairmentConfig:
        """Build from plain data (parsed TOML/JSON). Unknown keys are refused.

        A relative trace_file is resolved against base_dir (the config file's folder) when given;
        the trace is loaded once here so a bad file fails at startup.
        """
        d = {} if d is None else d
        if not isinstance(d, Mapping):
            raise _err("<top>", f"is a {type(d).__name__}", "give a table/dict of settings")
        allowed = ("delay_s", "jitter", "loss", "duplicate", "reorder", "outages", "trace_file")
        _refuse_unknown("", d, allowed)
        kw: dict[str, Any] = {}
        if "delay_s" in d:
            kw["delay_s"] = _as_float("delay_s", d["delay_s"])
        if "jitter" in d:
            kw["jitter"] = JitterConfig(**_kind_section("jitter", d["jitter"], _JITTER_PARAMS))
        if "loss" in d:
            kw["loss"] = LossConfig(**_kind_section("loss", d["loss"], _LOSS_PARAMS))
        if "duplicate" in d:
            dup = d["duplicate"]
            if not isinstance(dup, Mapping):
                raise _err("duplicate", f"is {dup!r}", "give a table like {p = 0.01, extra_delay_s = 0.002}")
            _refuse_unknown("duplicate", dup, ("p", "extra_delay_s"))
            kw["duplicate"] = DuplicateConfig(**{k: _as_float(f"duplicate.{k}", v) for k, v in dup.items()})
        if "reorder" in d:
            if not isinstance(d["reorder"], bool):
                raise _err("reorder", f"is {d['reorder']!r}", "use true or false")
            kw["reorder"] = d["reorder"]
        if "outages" in d:
            kw["outages"] = _outages(d["outages"])
        if d.get("trace_file") is not None:
            tf = d["trace_file"]
            if not isinstance(tf, str | Path) or not str(tf):
                raise _err("trace_file", f"is {tf!r}", "give a file path as a string")
            path = Path(tf)
            if base_dir is not None and not path.is_absolute():
                path = Path(base_dir) / path
            kw["trace_file"] = str(path)
        cfg = cls(**kw)
        if cfg.trace_file is not None:
            load_trace(cfg.trace_file)
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """Plain data such that from_dict(to_dict()) == self; only the parameters in use."""
        def section(obj: Any, params: Mapping[str, tuple[tuple[str, ...], tuple[str, ...]]]) -> dict:
            names = params[obj.kind][0] + params[obj.kind][1]
            return {"kind": obj.kind} | {n: getattr(obj, n) for n in names}

        out: dict[str, Any] = {
            "delay_s": self.delay_s,
            "jitter": section(self.jitter, _JITTER_PARAMS),
            "loss": section(self.loss, _LOSS_PARAMS),
            "duplicate": {"p": self.duplicate.p, "extra_delay_s": self.duplicate.extra_delay_s},
            "reorder": self.reorder,
            "outages": [list(w) for w in self.outages],
        }
        if self.trace_file is not None:
            out["trace_file"] = self.trace_file
        return out


def _refuse_unknown(path: str, d: Mapping[str, Any], allowed: Sequence[str]) -> None:
    for key in d:
        if key not in allowed:
            where = f"{path}.{key}" if path else str(key)
            raise _err(where, "is not a known key", f"allowed here: {', '.join(allowed)}")


def _as_float(path: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _err(path, f"is {v!r}", "give a number")
    return float(v)


def _kind_section(path: str, v: Any, params: Mapping[str, tuple[tuple[str, ...], tuple[str, ...]]]) -> dict:
    kinds = ", ".join(params)
    if isinstance(v, str):  # shorthand: jitter = "none"
        v = {"kind": v}
    if not isinstance(v, Mapping):
        raise _err(path, f"is {v!r}", f"give a table with 'kind' ({kinds}) and its parameters")
    kind = v.get("kind")
    if kind not in params:
        raise _err(f"{path}.kind", f"is {kind!r}", f"use one of {kinds}")
    required, optional = params[kind]
    _refuse_unknown(path, v, ("kind",) + required + optional)
    for name in required:
        if name not in v:
            raise _err(f"{path}.{name}", f"is missing (kind '{kind}' needs {', '.join(required)})",
                       f"add {name}")
    return {"kind": kind} | {k: _as_float(f"{path}.{k}", x) for k, x in v.items() if k != "kind"}


def _outages(v: Any) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, Sequence) or isinstance(v, str):
        raise _err("outages", f"is {v!r}", "give a list of [start, end] pairs in seconds")
    out = []
    for i, w in enumerate(v):
        if not isinstance(w, Sequence) or isinstance(w, str) or len(w) != 2:
            raise _err(f"outages[{i}]", f"is {w!r}", "give [start, end] in seconds")
        out.append((_as_float(f"outages[{i}][0]", w[0]), _as_float(f"outages[{i}][1]", w[1])))
    return tuple(out)


@dataclass(frozen=True)
class Trace:
    first_seq: int
    delays: np.ndarray  # seconds, >= 0

    def delay(self, seq: int) -> float:
        # Cycled: the trace repeats with its own length as period.
        return float(self.delays[(seq - self.first_seq) % len(self.delays)])


def load_trace(path: str | Path) -> Trace:
    """Read a delay trace. Two formats, '#' comments and blank lines ignored:

    - one delay per line (seconds), optional header line 'delay_s'; sample seq uses line seq % n;
    - CSV 'seq,delay_s' with a header; seq must increase by 1 from row to row; sample seq uses the
      row (seq - first_seq) % n.
    """
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except OSError as e:
        raise _err("trace_file", f"({p}) cannot be read: {e.strerror}", "check the path") from None
    rows = [(i + 1, ln.strip()) for i, ln in enumerate(lines)]
    rows = [(n, ln) for n, ln in rows if ln and not ln.startswith("#")]
    if not rows:
        raise _err("trace_file", f"({p}) has no delays", "put one delay per line or seq,delay_s rows")
    header = [c.strip() for c in rows[0][1].split(",")]
    with_seq = header == ["seq", "delay_s"]
    if with_seq or header == ["delay_s"]:
        rows = rows[1:]
    elif any(c[:1].isalpha() for c in header):
        raise _err("trace_file", f"({p}) line {rows[0][0]}: header {rows[0][1]!r} is not understood",
                   "use 'seq,delay_s' or 'delay_s' or no header")
    seqs: list[int] = []
    delays: list[float] = []
    for n, ln in rows:
        cols = [c.strip() for c in ln.split(",")]
        try:
            if with_seq:
                if len(cols) != 2:
                    raise ValueError
                seqs.append(int(cols[0]))
                d = float(cols[1])
            else:
                if len(cols) != 1:
                    raise ValueError
                d = float(cols[0])
        except ValueError:
            want = "seq,delay_s" if with_seq else "one delay in seconds"
            raise _err("trace_file", f"({p}) line {n}: {ln!r} is not valid", f"each row must be {want}") from None
        if not math.isfinite(d) or d < 0:
            raise _err("trace_file", f"({p}) line {n}: delay {d} is invalid", "delays must be finite and >= 0")
        if with_seq and len(seqs) > 1 and seqs[-1] != seqs[-2] + 1:
            raise _err("trace_file", f"({p}) line {n}: seq {seqs[-1]} does not follow {seqs[-2]}",
                       "list consecutive seq values")
        delays.append(d)
    if not delays:
        raise _err("trace_file", f"({p}) has a header but no delays", "add rows")
    return Trace(seqs[0] if with_seq else 0, np.asarray(delays, dtype=float))


class _Uniforms:
    """Buffered U[0, 1) draws from one Generator (scalar calls are slow)."""

    def __init__(self, rng: np.random.Generator, block: int = 1024) -> None:
        self._rng, self._block = rng, block
        self._buf = np.empty(0)
        self._i = 0

    def next(self) -> float:
        if self._i >= len(self._buf):
            self._buf = self._rng.random(self._block)
            self._i = 0
        self._i += 1
        return float(self._buf[self._i - 1])


_STD_NORMAL = NormalDist()


class Impairment:
    """Seeded impairment of one direction.

    Work per sample is O(1) whatever arrives (a flood of forged samples included): `reordered`
    counts a sample whose first release is earlier than that of a sample with a lower seq that
    arrived before it. An earlier release r' > r >= t_arrival is necessarily still in flight, so no
    list of in-flight copies is kept: when seq is the highest seen the check is against the latest
    release of all earlier arrivals (exact); otherwise against the last REORDER_RECENT arrivals.

    Each received sample consumes a fixed number of draws from independent streams (delay, loss,
    duplicate) whatever its fate, so e.g. enabling loss does not change the delays drawn.
    """

    REORDER_RECENT = 64

    def __init__(self, config: ImpairmentConfig, seed: int, t0: float = 0.0, history: int = 100_000) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.config = config
        self.seed = seed
        self.t0 = float(t0)
        self.offset = 0.0
        self._trace = load_trace(config.trace_file) if config.trace_file is not None else None
        s_delay, s_loss, s_dup = np.random.SeedSequence(seed).spawn(3)
        self._u_delay = _Uniforms(np.random.default_rng(s_delay))
        self._u_loss = _Uniforms(np.random.default_rng(s_loss))
        self._u_dup = _Uniforms(np.random.default_rng(s_dup))
        self._bad = False  # Gilbert-Elliott state; starts good
        self._last_release = -math.inf
        # reorder detection in O(1): the latest first release and the highest seq seen so far, and the
        # last REORDER_RECENT (seq, first release) for an arrival whose seq is not the highest
        self._max_release = -math.inf
        self._max_seq = -1
        self._recent: deque[tuple[int, float]] = deque(maxlen=self.REORDER_RECENT)
        # streamed: n, mean, min, max over the run, median and p99 over the `history` most recent
        # (a deque summarised whole took O(history) under the channel's lock at every checkpoint)
        self._delays = Stats(window=history)
        self.received = self.forwarded = self.dropped_loss = self.dropped_outage = 0
        self.duplicated = self.reordered = self.clamped = 0
        self._changes: list[tuple[int, ImpairmentConfig]] = []  # live changes to come, by step
        self.applied: list[tuple[int, ImpairmentConfig]] = []   # ... and those applied (from k on)

    def set_clock_offset(self, offset: float) -> None:
        """offset = channel_clock - sender_clock, added to t_send to get channel time."""
        if not math.isfinite(offset):
            raise ValueError(f"offset must be finite, got {offset}")
        self.offset = float(offset)

    def set_start_time(self, t0: float) -> None:
        """Origin of the outage windows, in sender time."""
        self.t0 = float(t0)

    def schedule(self, k: int, config: ImpairmentConfig) -> None:
        """A live change (the console's network sliders): samples of step k and later are impaired
        with `config`. Applied in `process` by step index, so the channel and the offline link switch
        at the same sample whatever the arrival times; the random streams go on unchanged."""
        if config.trace_file != self.config.trace_file:
            raise ValueError("a live change cannot add or remove a delay trace")
        self._changes.append((int(k), config))
        self._changes.sort(key=lambda c: c[0])

    def _draw_delay(self, seq: int) -> float:
        u = self._u_delay.next()
        if self._trace is not None:
            return self._trace.delay(seq)
        j, base = self.config.jitter, self.config.delay_s
        if j.kind == "uniform":
            return base + j.half_width_s * (2.0 * u - 1.0)
        if j.kind == "normal":
            if j.sigma_s == 0.0:
                return base
            # Inverse-CDF sampling of N(base, sigma) truncated to [0, inf): one draw, no rejection loop.
            lo = _STD_NORMAL.cdf(-base / j.sigma_s)
            q = min(max(lo + u * (1.0 - lo), 1e-300), 1.0 - 1e-16)
            return max(0.0, base + j.sigma_s * _STD_NORMAL.inv_cdf(q))
        if j.kind == "pareto":
            return base + j.scale_s * ((1.0 - u) ** (-1.0 / j.shape) - 1.0)
        return base

    def _draw_loss(self) -> bool:
        u_state, u_loss = self._u_loss.next(), self._u_loss.next()
        c = self.config.loss
        if c.kind == "bernoulli":
            return u_loss < c.p
        if c.kind == "gilbert_elliott":
            lost = u_loss < (c.loss_bad if self._bad else c.loss_good)
            self._bad = u_state >= c.p_bg if self._bad else u_state < c.p_gb
            return lost
        return False

    def process(self, seq: int, t_send: float, t_arrival: float, t_nominal: float | None = None,
                k: int | None = None) -> list[float]:
        """Channel-clock times at which to forward copies of this sample ([] = dropped).

        t_send is the sender's timestamp (sender clock), t_arrival the channel's receive time.
        The delay is applied from t_send + offset; a release already in the past is clamped to
        t_arrival. k: the sample's step (for the live changes; seq when not given). Call in
        arrival order.
        """
        if not (math.isfinite(t_send) and math.isfinite(t_arrival)):
            raise ValueError(f"t_send and t_arrival must be finite, got {t_send}, {t_arrival}")
        while self._changes and self._changes[0][0] <= (seq if k is None else k):
            self.config = self._changes[0][1]
            self.applied.append(self._changes.pop(0))
        self.received += 1
        delay = self._draw_delay(seq)
        lost = self._draw_loss()
        dup = self._u_dup.next() < self.config.duplicate.p
        # outage windows judge the sample's nominal send time when the caller knows it (the channel:
        # t0 + (k - 1) Ts), so a window edge on the tick grid is not decided by sub-ms stamp jitter
        rel = (t_nominal if t_nominal is not None else t_send) - self.t0
        if any(a <= rel < b for a, b in self.config.outages):
            self.dropped_outage += 1
            return []
        if lost:
            self.dropped_loss += 1
            return []
        t = t_send + self.offset + delay
        if t < t_arrival:
            self.clamped += 1
            t = t_arrival
        times = [t]
        if dup:
            self.duplicated += 1
            times.append(t + self.config.duplicate.extra_delay_s)
        if not self.config.reorder:
            times = [max(x, self._last_release) for x in times]
        self._last_release = max(self._last_release, times[-1])
        r0 = times[0]
        if seq > self._max_seq:
            overtakes = self._max_release > r0
            self._max_seq = seq
        else:
            overtakes = any(s < seq and r > r0 for s, r in self._recent)
        self.reordered += overtakes
        self._max_release = max(self._max_release, r0)
        self._recent.append((seq, r0))
        self._delays.add(times[0] - (t_send + self.offset))
        self.forwarded += len(times)
        return times

    def stats(self, defer: bool = False) -> dict[str, Any]:
        """Counters; received == forwarded - duplicated + dropped_loss + dropped_outage. defer: the
        delay's median and p99 are left to playout.resolve_quantiles (Stats.summary)."""
        return {
            "received": self.received,
            "forwarded": self.forwarded,
            "dropped_loss": self.dropped_loss,
            "dropped_outage": self.dropped_outage,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "clamped": self.clamped,
            "delay": self._delays.summary(defer),
        }


NET_LIMITS = {"delay_s": (0.0, 5.0), "jitter_s": (0.0, 1.0), "loss": (0.0, 0.9)}  # the sliders' ranges


@dataclass(frozen=True)
class NetSetting:
    """One direction's live network setting (the console's sliders): a base one-way delay, a uniform
    jitter of +/- jitter_s around it, a Bernoulli loss. Everything else of the direction's config
    (duplicates, reorder, outages) stays as the channel config set it."""

    delay_s: float
    jitter_s: float = 0.0
    loss: float = 0.0

    @classmethod
    def of(cls, cfg: ImpairmentConfig) -> NetSetting:
        j = cfg.jitter.half_width_s if cfg.jitter.kind == "uniform" else 0.0
        p = cfg.loss.p if cfg.loss.kind == "bernoulli" else 0.0
        return cls(cfg.delay_s, j, p)

    @classmethod
    def from_msg(cls, m: Mapping[str, Any]) -> NetSetting:
        """From a control message's fields; ValueError (one line) when out of NET_LIMITS."""
        vals = {}
        for name, (lo, hi) in NET_LIMITS.items():
            v = m.get(name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"{name} = {v!r}: give a number in [{lo}, {hi}]")
            vals[name] = float(v)
        if vals["jitter_s"] > vals["delay_s"]:
            raise ValueError(f"jitter_s = {vals['jitter_s']} exceeds delay_s = {vals['delay_s']}: the delay must stay >= 0")
        return cls(**vals)

    def apply(self, base: ImpairmentConfig) -> ImpairmentConfig:
        """base with this delay, jitter and loss (ValueError when base keeps its delays in a trace,
        or has a loss model other than Bernoulli that a slider would silently replace)."""
        if base.trace_file is not None:
            raise ValueError("this direction's delays come from a trace file: the delay cannot be set live")
        if base.loss.kind == "gilbert_elliott":
            raise ValueError("this direction has a Gilbert-Elliott loss: the loss cannot be set live")
        jitter = JitterConfig("uniform", half_width_s=self.jitter_s) if self.jitter_s > 0 else JitterConfig()
        loss = LossConfig("bernoulli", p=self.loss) if self.loss > 0 else LossConfig()
        return replace(base, delay_s=self.delay_s, jitter=jitter, loss=loss)

    def to_dict(self) -> dict[str, float]:
        return {"delay_s": self.delay_s, "jitter_s": self.jitter_s, "loss": self.loss}


def load_channel_config(path: Path | None, delay_ms: float, delay_sm: float) -> dict[str, ImpairmentConfig]:
    """The channel config file: tables [ms] and [sm] (docs/channel.md); None gives constant delays.
    Used by the channel process, `teleop run` (checked before any process starts) and `teleop sim`."""
    if path is None:
        return {"ms": ImpairmentConfig(delay_s=delay_ms), "sm": ImpairmentConfig(delay_s=delay_sm)}
    try:
        data = tomllib.loads(Path(path).read_text())
    except OSError as e:
        raise ValueError(f"channel config {path}: cannot read ({e.strerror})") from e
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"channel config {path}: not valid TOML ({e})") from e
    unknown = set(data) - {"ms", "sm"}
    if unknown:
        raise ValueError(f"channel config {path}: unknown table(s) {sorted(unknown)}; use [ms] and [sm]")
    out = {}
    for d, default in (("ms", delay_ms), ("sm", delay_sm)):
        table = dict(data.get(d, {"delay_s": default}))
        try:
            out[d] = ImpairmentConfig.from_dict(table, base_dir=Path(path).parent)
        except ValueError as e:
            raise ValueError(f"channel config {path} [{d}]: {e}") from e
    return out
