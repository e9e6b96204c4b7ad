"""Rerun logging of the monitor (`teleop monitor`, shared/views/monitor.py) and the offline simulator.

The control processes never import this module: they publish telemetry (shared/runtime/telemetry.py) and
the monitor, the one process that imports rerun, logs it into ONE recording. Entity paths,
timelines, styles and the blueprint are fixed here so a live run and ``teleop sim`` write the same
traces. Viewers (native, web hub) run as child processes with their log in a file
(`start_viewer`), bound to 127.0.0.1 unless told otherwise.
"""

from __future__ import annotations

import math
import os
import sys
import time
import warnings
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Self

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from .viewers import Viewer, _has_display, _rerun_executable, probe_url, start_viewer  # noqa: F401 (re-exported)

APP_ID = "teleop-dgpc"
STEP = "step"  # sequence timeline: sample index k
SIM_TIME = "sim_time"  # duration timeline: k * Ts seconds

DIRECTIONS = ("ms", "sm")
ROLES = ("operator", "channel", "slave")
COUNTS = ("late", "lost", "duplicates", "rejected", "channel_dropped", "channel_duplicated")

Rgb = tuple[int, int, int]

# Colors picked for the viewer's dark background; master is blue, slave orange everywhere.
BLUE: Rgb = (64, 156, 255)
ORANGE: Rgb = (255, 140, 26)
GREEN: Rgb = (70, 200, 90)
RED: Rgb = (240, 70, 70)
PURPLE: Rgb = (175, 125, 235)
BROWN: Rgb = (200, 140, 95)
GRAY: Rgb = (165, 165, 165)
YELLOW: Rgb = (230, 205, 40)
TEAL: Rgb = (40, 205, 215)
PINK: Rgb = (240, 120, 200)

_ARROW = {"ms": "m→s", "sm": "s→m"}
_DIR_COLOR = {"ms": BLUE, "sm": ORANGE}  # colored by sender: master blue, slave orange
_COUNT_COLOR = {"late": YELLOW, "lost": RED, "duplicates": PURPLE, "rejected": GRAY,
                "channel_dropped": BROWN, "channel_duplicated": PINK}
_ROLE_COLOR = {"operator": BLUE, "channel": PURPLE, "slave": ORANGE}


def _styles() -> dict[str, tuple[str, Rgb]]:
    s: dict[str, tuple[str, Rgb]] = {
        "/positions/x_m": ("master x_m", BLUE),
        "/positions/x_s": ("slave x_s", ORANGE),
        "/positions/x_m_pred": ("predicted master x̂_m", GREEN),
        "/positions/x_m_delayed": ("master at the slave x_m(t−h)", TEAL),
        "/forces/F_h": ("operator F_h", BLUE),
        "/forces/F_e": ("environment F_e (slave)", ORANGE),
        "/forces/F_e_felt": ("F_e felt (operator)", RED),
        "/tracking/error": ("x_s − x_m", RED),
        "/tracking/prediction_error": ("x_m − x̂_m", GREEN),
        "/tracking/rms_error": ("RMS(x_s − x_m) so far", YELLOW),
        "/control/u_s": ("u_s slave command", ORANGE),
        "/control/w": ("w DGPC output", PURPLE),
        "/control/dw": ("Δw DGPC move", BROWN),
        "/control/e": ("e = y_p − y_s", GRAY),
        "/control/e_mm": ("e = y_p − y_s [mm]", GRAY),
        "/supervisor/slave_state": ("slave", ORANGE),
        "/supervisor/operator_state": ("operator", BLUE),
        "/supervisor/felt_gain": ("felt-force gain", RED),
        "/clock/offset": ("offset", TEAL),
        "/clock/bound": ("bound", GRAY),
        "/clock/skew_ppm": ("skew", PINK),
    }
    for d in DIRECTIONS:
        s[f"/network/{d}/delay"] = (f"{_ARROW[d]} delay", _DIR_COLOR[d])
        s[f"/network/{d}/buffer_depth"] = (f"{_ARROW[d]} samples held", _DIR_COLOR[d])
        s[f"/network/{d}/channel_transit"] = (f"{_ARROW[d]} tx→rx at the monitor", _DIR_COLOR[d])
        for c in COUNTS:
            s[f"/network/{d}/{c}"] = (f"{_ARROW[d]} {c}", _COUNT_COLOR[c])
    for r in ROLES:
        s[f"/timing/{r}/period_error_ms"] = (r, _ROLE_COLOR[r])
        s[f"/timing/{r}/missed"] = (r, _ROLE_COLOR[r])
    return s


# Entity path -> (legend name, color). The keys are the complete list of trace names.
STYLES: dict[str, tuple[str, Rgb]] = _styles()
ENTITIES: tuple[str, ...] = tuple(STYLES)


# step lines: integer-valued series that hold between samples
STEPPED = {f"/network/{d}/{c}" for d in DIRECTIONS for c in ("buffer_depth", *COUNTS)} | {
    f"/timing/{r}/missed" for r in ROLES} | {"/supervisor/slave_state", "/supervisor/operator_state"}


def log_styles(rec: rr.RecordingStream, paths: Iterable[str]) -> None:
    """Send legend name and color of each known path once, as static data (last write wins)."""
    for p in paths:
        st = STYLES.get(p)
        if st is not None:
            mode = "StepAfter" if p in STEPPED else None
            rec.log(p, rr.SeriesLines(names=st[0], colors=[st[1]], widths=1.5, interpolation_mode=mode),
                    static=True)


# ---------------------------------------------------------------------------------------- blueprint


def _view(name: str, paths: Iterable[str], *, window_s: float | None,
          legend: rrb.Corner2D | str | None = "LeftTop", y: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    ranges = None
    if window_s is not None:
        # Scrolling window that follows the time cursor (live view).
        ranges = rrb.VisibleTimeRange(
            SIM_TIME,
            start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window_s),
            end=rrb.TimeRangeBoundary.cursor_relative(),
        )
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=list(paths),
        axis_x=rrb.TimeAxis(link="LinkToGlobal"),  # zoom/pan in time together
        axis_y=rrb.ScalarAxis(range=y, zoom_lock=False) if y is not None else None,
        # a single series is named by its panel title: no legend to cover the data
        plot_legend=rrb.PlotLegend(corner=legend or "LeftTop", visible=legend is not None),
        time_ranges=ranges,
    )


COUNTER_PATHS = tuple(f"/network/{d}/{c}" for d in DIRECTIONS for c in COUNTS)


def _scene_column(rg: dict[str, tuple[float, float]]) -> rrb.Vertical:
    """Left: the spatial scene (fixed bounds: the scenario's workspace, monitor_core.Workspace) over the
    scenario, metrics and events."""
    return rrb.Vertical(
        rrb.Spatial2DView(name="Scene [m]: master (top rail) and slave (bottom rail)", origin="/scene",
                          visual_bounds=scene_bounds(rg)),
        rrb.Horizontal(
            rrb.TextDocumentView(name="Scenario", origin="/scenario"),
            rrb.TextDocumentView(name="Metrics", origin="/metrics"),
            name="Text",
        ),
        rrb.TextLogView(name="Events", origin="/events"),
        row_shares=[2.4, 2.8, 1.3],  # the scene's frame is wide and low: the text gets the height
        name="Scene",
    )


def scene_bounds(rg: Mapping[str, tuple[float, float]]) -> rrb.VisualBounds2D:
    """The scene's visual bounds: ``scene_x`` and ``scene_y`` of the ranges (metres), else ±0.75 x ±0.45 m."""
    return rrb.VisualBounds2D(x_range=rg.get("scene_x", (-0.75, 0.75)), y_range=rg.get("scene_y", (-0.45, 0.45)))


def _physics_column(w: float | None, rg: dict[str, tuple[float, float]]) -> rrb.Vertical:
    """Middle: positions with the delayed master, forces, tracking error, control."""
    return rrb.Vertical(
        _view("Positions [m]", ["/positions/x_m", "/positions/x_m_delayed", "/positions/x_s",
                                "/positions/x_m_pred"], window_s=w, legend="LeftBottom", y=rg.get("positions")),
        _view("Forces [N]", ["/forces/F_h", "/forces/F_e", "/forces/F_e_felt"], window_s=w, legend="LeftBottom",
              y=rg.get("forces")),
        _view("Tracking error [m]", ["/tracking/error", "/tracking/prediction_error", "/tracking/rms_error"],
              window_s=w, legend="LeftBottom", y=rg.get("tracking")),
        rrb.Horizontal(
            _view("Slave command u_s, DGPC w [N]", ["/control/u_s", "/control/w"], window_s=w, legend="LeftBottom",
                  y=rg.get("u_s")),
            _view("DGPC move Δw", ["/control/dw"], window_s=w, legend=None),
            _view("Model error e [mm]", ["/control/e_mm"], window_s=w, legend=None, y=(-1.0, 1.0)),
            name="Control",
        ),
        row_shares=[3.0, 2.0, 2.0, 1.6],
        name="Teleoperation",
    )


def _diagnostics_column(w: float | None, counters: Iterable[str]) -> rrb.Tabs:
    """Right, two tabs. "Network" (shown): one-way delay, the counters that moved, the supervisor's state.
    "Developer": samples held in the jitter buffers, period error and missed deadlines, the clock
    estimate (noise at this scale for anyone but a developer)."""

    def net(kind: str) -> list[str]:
        return [f"/network/{d}/{kind}" for d in DIRECTIONS]

    moved = [c for c in COUNTER_PATHS if c in set(counters)]
    user: list[rrb.Container | rrb.View] = [_view("One-way delay [s]", net("delay"), window_s=w, legend="LeftBottom")]
    if moved:
        user.append(_view("Counts (the ones that moved)", moved, window_s=w, legend="LeftTop"))
    user.append(_view("Supervisor: 0 track 1 conceal 2 hold 3 resume",
                      ["/supervisor/slave_state", "/supervisor/operator_state"], window_s=w, legend="LeftTop",
                      y=(-0.2, 3.2)))
    dev = [
        _view("Jitter buffer: samples held", net("buffer_depth"), window_s=w, legend="LeftBottom"),
        _view("Period error [ms]", [f"/timing/{r}/period_error_ms" for r in ROLES], window_s=w, legend="LeftTop"),
        _view("Missed deadlines", [f"/timing/{r}/missed" for r in ROLES], window_s=w, legend="LeftTop"),
        _view("Clock offset / bound [s]", ["/clock/offset", "/clock/bound"], window_s=w, legend="LeftBottom"),
        _view("Clock skew [ppm]", ["/clock/skew_ppm"], window_s=w, legend=None),
    ]
    return rrb.Tabs(rrb.Vertical(*user, name="Network"), rrb.Vertical(*dev, name="Developer"), active_tab=0,
                    name="Network & timing")


def blueprint(window_s: float | None = None, counters: Iterable[str] = (),
              ranges: Mapping[str, tuple[float, float]] | None = None) -> rrb.Blueprint:
    """Viewer layout (docs/rerun.md): left the spatial scene over the scenario, metrics and events;
    middle the physics (positions with the delayed master, forces, tracking error, control);
    right two tabs: "Network" (delay, the counters that moved, supervisor) and "Developer" (samples held,
    timing, clock).

    ``window_s``: show only the last ``window_s`` seconds before the time cursor (live use); None
    shows the whole run. ``counters``: the counter paths to show (the monitor passes those that
    moved, re-sending the blueprint when one starts to). ``ranges``: fixed y ranges by panel key
    ("positions", "forces", "tracking", "u_s") where the scenario bounds them, and the scene's fixed
    visual bounds "scene_x", "scene_y" (the workspace, monitor_core.Workspace).
    """
    w = window_s
    rg = dict(ranges or {})
    scene = _scene_column(rg)
    physics = _physics_column(w, rg)
    diagnostics = _diagnostics_column(w, counters)
    return rrb.Blueprint(
        rrb.Horizontal(scene, physics, diagnostics, column_shares=[2.2, 3.0, 2.0]),
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed", play_state="following"),  # live: track newest
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


# ---------------------------------------------------------------------------------------- recording


def default_rrd_path(recording_id: str, role: str | None = None) -> Path:
    """Headless fallback file; one per process so processes sharing a recording id don't overwrite."""
    base = Path(os.environ.get("TELEOP_RRD_DIR", "recordings"))
    return base / f"{recording_id}-{role or os.getpid()}.rrd"


def _viewer_urls(rec: rr.RecordingStream, connect: str | None, spawn: bool, spawn_port: int) -> list[str]:
    """The gRPC URLs to stream to: ``connect``, and the native viewer spawned on ``spawn_port``."""
    urls: list[str] = []
    if connect:
        urls.append(connect)
    if spawn:
        if not _has_display():
            raise RuntimeError(
                "spawn=True but there is no display (DISPLAY/WAYLAND_DISPLAY unset): the viewer cannot start "
                "and the data would be dropped. Use save=PATH, connect=URL or serve_web=True instead."
            )
        # Spawning is skipped if a viewer already listens on the port: processes can share it.
        rr.spawn(port=spawn_port, connect=False, recording=rec, hide_welcome_screen=True,
                 executable_path=_rerun_executable())
        url = f"rerun+http://127.0.0.1:{spawn_port}/proxy"
        if url not in urls:
            urls.append(url)
    return urls


def open_recording(
    recording_id: str,
    *,
    save: Path | None = None,
    connect: str | None = None,
    spawn: bool = False,
    serve_web: bool = False,
    send_blueprint: bool = True,
    role: str | None = None,
    spawn_port: int = 9876,
    grpc_port: int = 9877,
    web_port: int = 9090,
    bind: str = "127.0.0.1",
    window_s: float | None = None,
    log_dir: Path | None = None,
) -> rr.RecordingStream:
    """A RecordingStream (not the global one) in application ``teleop-dgpc`` with the given id.

    Sinks, any combination: ``save`` (.rrd file), ``connect`` (gRPC URL of a viewer or of ``rerun --serve-web``,
    e.g. ``rerun+http://127.0.0.1:9876/proxy``), ``spawn`` (native viewer on ``spawn_port``; needs a display),
    ``serve_web`` (a `rerun --serve-web` child on ``bind``: gRPC server on ``grpc_port`` and web viewer on
    ``web_port``, its log in ``log_dir``/viewer.log; the URL is printed; it lives as long as this process). With no sink at all the data goes to ``default_rrd_path(recording_id, role)``
    so a headless run never silently drops it. ``window_s`` is passed to ``blueprint`` (live scrolling view).
    """
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    sinks: list[rr.FileSink | rr.GrpcSink | rr.GrpcServerSink] = []
    if save is not None:
        save = Path(save)
        save.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(save))
    sinks.extend(rr.GrpcSink(u) for u in _viewer_urls(rec, connect, spawn, spawn_port))
    web_url = None
    if serve_web:  # the rerun executable as a child: it honours bind (the SDK's web server does not)
        viewer = start_viewer("web", Path(log_dir or ".") / "viewer.log", bind=bind, grpc_port=grpc_port,
                              web_port=web_port)
        sinks.append(rr.GrpcSink(viewer.grpc_url))
        web_url = viewer.web_url
        import atexit

        atexit.register(viewer.stop)
    if not sinks:
        path = default_rrd_path(recording_id, role)
        path.parent.mkdir(parents=True, exist_ok=True)
        print(f"rerun: no viewer or file requested; saving to {path}", file=sys.stderr)
        sinks.append(rr.FileSink(path))
    rec.set_sinks(*sinks)
    if web_url is not None:
        print(f"rerun: web viewer at {web_url}", file=sys.stderr)
    if send_blueprint:
        rec.send_blueprint(blueprint(window_s))
    return rec


# ---------------------------------------------------------------------------------------- columns

_SCALARS = rr.Scalars.descriptor_scalars()


@dataclass(frozen=True, slots=True)
class _Index:
    """TimeColumnLike over a prebuilt arrow array (cheaper than rr.TimeColumn, which converts)."""

    name: str
    array: pa.Array

    def timeline_name(self) -> str:
        return self.name

    def as_arrow_array(self) -> pa.Array:
        return self.array


@dataclass(frozen=True, slots=True)
class _Batch:
    """ComponentBatchLike over a flat float64 arrow array."""

    array: pa.Array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _ts_ns(Ts: float) -> int:
    if not Ts > 0:
        raise ValueError(f"Ts must be positive, got {Ts}")
    return round(Ts * 1e9)


def _indexes(steps: np.ndarray, ts_ns: int) -> list[_Index]:
    # Integer nanoseconds: k * Ts exactly, no float truncation (rr.TimeColumn truncates k*Ts*1e9).
    return [
        _Index(STEP, pa.array(steps, pa.int64())),
        _Index(SIM_TIME, pa.array((steps * ts_ns).view("timedelta64[ns]"), pa.duration("ns"))),
    ]


_OFFSETS: dict[int, pa.Array] = {}


def _offsets(n: int) -> pa.Array:
    # Unit-length rows; cached because converting numpy offsets costs ~15 us per send.
    off = _OFFSETS.get(n)
    if off is None:
        off = _OFFSETS[n] = pa.array(np.arange(n + 1, dtype=np.int32))
    return off


def _send(rec: rr.RecordingStream, path: str, idx: list[_Index], values: np.ndarray) -> None:
    n = len(values)
    col = rr.ComponentColumn(_SCALARS, _Batch(pa.array(values, pa.float64())),
                             offsets=_offsets(n))  # type: ignore[arg-type]  # pa offsets work, cheaper
    rec.send_columns(path, indexes=idx, columns=[col])


def write_traces(rec: rr.RecordingStream, steps: np.ndarray, traces: Mapping[str, np.ndarray], Ts: float,
                 *, chunk_rows: int = 8192, styles: bool = True) -> None:
    """Offline bulk send: ``traces[path][i]`` is the value at step ``steps[i]``. NaN/inf samples are skipped."""
    steps = np.asarray(steps, dtype=np.int64)
    ts_ns = _ts_ns(Ts)
    if styles:
        log_styles(rec, traces)
    for path, raw in traces.items():
        values = np.asarray(raw, dtype=np.float64)
        if values.shape != steps.shape:
            raise ValueError(f"{path}: {values.shape} values for {steps.shape} steps")
        ok = np.isfinite(values)
        k, v = steps[ok], values[ok]
        for i in range(0, len(k), chunk_rows):
            _send(rec, path, _indexes(k[i:i + chunk_rows], ts_ns), v[i:i + chunk_rows])


class TraceLogger:
    """Batched logging for a real-time loop.

    ``add`` copies the dict into a buffer (about half a microsecond). Every ``batch`` steps the buffer
    becomes one ``send_columns`` per entity, carrying its samples on both timelines (``step`` and
    ``sim_time = step * Ts``). NaN, inf, None and missing keys are skipped: no sample at that step.

    A send costs some 40-60 us, so sending 20 entities at once is a ~1 ms spike. With ``spread=True``
    (default) the sends of a full batch are spread over the next ``batch`` calls to ``add``
    (ceil(entities / batch) sends per call), so no single step pays for the whole batch; the data
    then reaches the sinks up to one batch later. ``flush()`` sends everything buffered now.

    Not thread-safe: call ``add`` and ``flush`` from the loop's own thread (Rerun's sinks do their
    I/O on their own threads, so nothing here blocks on disk or network). Use a lock if another
    thread must flush. ``close()`` sends the rest and waits for the sinks to write it.
    """

    def __init__(self, rec: rr.RecordingStream, Ts: float, *, batch: int = 20, spread: bool = True,
                 entities: Iterable[str] = (), styles: bool = True) -> None:
        if batch < 1:
            raise ValueError("batch must be >= 1")
        self.rec = rec
        self.batch = batch
        self.spread = spread
        self._ts_ns = _ts_ns(Ts)
        self._styles = styles
        self._styled: set[str] = set()
        self._steps: list[int] = []
        self._rows: list[dict[str, float | None]] = []
        self._queue: list[tuple[str, list[_Index], np.ndarray]] = []  # prepared, not yet sent
        self._per_add = 1
        self.samples_sent = 0
        self.sends = 0
        if styles:
            # Styles for the declared entities now, so the first batch in the loop is not slower.
            self._style(list(entities))

    def _style(self, paths: Iterable[str]) -> None:
        new = [p for p in paths if p not in self._styled]
        if new:
            log_styles(self.rec, new)
            self._styled.update(new)

    def add(self, step: int, values: Mapping[str, float | None]) -> None:
        self._steps.append(step)
        self._rows.append(dict(values))  # copy: the loop may reuse its dict
        if self._queue:
            self._drain(self._per_add)
        if len(self._steps) >= self.batch:
            self._drain(len(self._queue))  # only non-empty if new entities appeared mid-batch
            self._prepare()
            if not self.spread:
                self._drain(len(self._queue))

    def flush(self) -> None:
        """Send every buffered sample now (does not wait for the sinks; see ``close``)."""
        self._drain(len(self._queue))
        self._prepare()
        self._drain(len(self._queue))

    def _prepare(self) -> None:
        if not self._steps:
            return
        steps = np.asarray(self._steps, dtype=np.int64)
        rows = self._rows
        self._steps, self._rows = [], []
        paths = list(dict.fromkeys(chain.from_iterable(rows)))  # first-seen order
        if self._styles:
            self._style(paths)
        nan = math.nan
        # One conversion for the whole batch; None becomes NaN. Columns are entities.
        table = np.array([[r.get(p, nan) for p in paths] for r in rows], dtype=np.float64)
        table = np.ascontiguousarray(table.T)
        ok = np.isfinite(table)
        full = _indexes(steps, self._ts_ns)  # shared by every entity without gaps
        for p, vals, m in zip(paths, table, ok, strict=True):
            if m.all():
                self._queue.append((p, full, vals))
            elif m.any():
                self._queue.append((p, _indexes(steps[m], self._ts_ns), vals[m]))
        self._per_add = max(1, -(-len(self._queue) // self.batch))
        self._queue.reverse()  # pop() from the end keeps first-seen order

    def _drain(self, n: int) -> None:
        q = self._queue
        for _ in range(min(n, len(q))):
            p, idx, vals = q.pop()
            _send(self.rec, p, idx, vals)
            self.samples_sent += len(vals)
            self.sends += 1

    def close(self, timeout_s: float = 10.0) -> bool:
        """Send the rest and wait for the sinks; False if a sink failed (e.g. viewer unreachable).

        Rerun raises from ``flush`` when a gRPC sink never connected; the other sinks (files) still
        have their data, so shutting down a run must not crash on it: warn instead.
        """
        self.flush()
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except RuntimeError as e:
            print(f"rerun: not every sink got the data: {e}", file=sys.stderr)
            return False
        return True

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def bench(n_entities: int = 20, batch: int = 20, n_batches: int = 100, period_s: float = 0.001) -> dict[str, float]:
    """Measure TraceLogger costs in microseconds, writing to a temporary .rrd.

    - ``add_us``: ``add`` that sends nothing (buffering only);
    - ``flush_us``: ``flush`` of ``batch`` steps x ``n_entities`` (spread=False);
    - ``spread_add_us``: ``add`` with spread=True in a loop sleeping ``period_s`` per step (includes sends).
    """
    import tempfile

    paths = list(ENTITIES[:n_entities]) + [f"/bench/e{i}" for i in range(n_entities - len(ENTITIES))]
    rng = np.random.default_rng(0)
    rows = [dict(zip(paths, rng.standard_normal(len(paths)).tolist(), strict=True)) for _ in range(batch)]
    add_s: list[float] = []
    flush_s: list[float] = []
    spread_s: list[float] = []
    clock = time.perf_counter
    with tempfile.TemporaryDirectory() as tmp:
        rec = open_recording("bench", save=Path(tmp) / "bench.rrd", send_blueprint=False)
        log = TraceLogger(rec, period_s, batch=batch + 1, spread=False, entities=paths)
        k = 0
        for _ in range(n_batches):
            for row in rows:
                t0 = clock()
                log.add(k, row)
                add_s.append(clock() - t0)
                k += 1
            t0 = clock()
            log.flush()
            flush_s.append(clock() - t0)
            time.sleep(batch * period_s)  # a real loop sleeps between periods; the sink threads run
        log.close()
        log = TraceLogger(rec, period_s, batch=batch, spread=True, entities=paths)
        for _ in range(n_batches):
            for row in rows:
                t0 = clock()
                log.add(k, row)
                spread_s.append(clock() - t0)
                k += 1
                time.sleep(period_s)
        log.close()
        rec.disconnect()
    a, f, sp = (np.array(x) * 1e6 for x in (add_s, flush_s, spread_s))
    return {
        "entities": n_entities, "batch": batch,
        "add_us_mean": float(a.mean()), "add_us_p99": float(np.percentile(a, 99)),
        "flush_us_median": float(np.median(f)), "flush_us_p99": float(np.percentile(f, 99)),
        "flush_us_per_sample": float(np.median(f) / (batch * n_entities)),
        "spread_add_us_mean": float(sp.mean()), "spread_add_us_p99": float(np.percentile(sp, 99)),
        "spread_add_us_max": float(sp.max()),
    }


# ---------------------------------------------------------------------------------------- reading


@dataclass
class RrdScalars(Mapping[str, np.ndarray]):
    """Scalars read back from an .rrd: a mapping entity path -> values ordered by step.

    ``steps[path]`` and ``sim_time[path]`` (seconds) are aligned with the values.
    """

    values: dict[str, np.ndarray] = field(default_factory=dict)
    steps: dict[str, np.ndarray] = field(default_factory=dict)
    sim_time: dict[str, np.ndarray] = field(default_factory=dict)
    recording_ids: set[str] = field(default_factory=set)
    application_ids: set[str] = field(default_factory=set)
    blueprints: int = 0
    styled: set[str] = field(default_factory=set)  # entities with a static SeriesLines

    def __getitem__(self, key: str) -> np.ndarray:
        return self.values[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.values)

    def __len__(self) -> int:
        return len(self.values)


def has_entities(path: str | Path, entities: tuple[str, ...]) -> bool:
    """Whether the recording in an .rrd file has temporal data on any of `entities`. Streams only those
    entities' chunks (the summary's check of the monitor's file: read_scalars would hold the whole file)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(path)
    for store in reader.recordings():
        if reader.stream(store=store).filter(content=list(entities), is_static=False).to_chunks():
            return True
    return False


def read_scalars(path: str | Path) -> RrdScalars:
    """Read every recording store of an .rrd file; used by tests and offline checks (needs pyarrow)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        # Files from an interrupted collector (`rerun --save` + Ctrl-C) lack a footer; streaming is fine.
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(path)
    out = RrdScalars()
    out.blueprints = len(reader.blueprints())
    parts: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]] = {}
    for store in reader.recordings():
        out.recording_ids.add(store.recording_id)
        out.application_ids.add(store.application_id)
        for chunk in reader.stream(store=store).collect().stream():
            batch = chunk.to_record_batch()
            names = batch.schema.names
            if chunk.is_static:
                if "SeriesLines:names" in names:
                    out.styled.add(chunk.entity_path)
                continue
            if "Scalars:scalars" not in names or STEP not in names:
                continue
            col = batch.column("Scalars:scalars")
            vals = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
            if len(vals) != batch.num_rows:
                raise ValueError(f"{chunk.entity_path}: expected one scalar per row")
            k = batch.column(STEP).to_numpy(zero_copy_only=False).astype(np.int64)
            t = None
            if SIM_TIME in names:
                t = batch.column(SIM_TIME).cast(pa.int64()).to_numpy(zero_copy_only=False) * 1e-9
            parts.setdefault(chunk.entity_path, []).append((k, vals, t))
    for ent, ps in parts.items():
        k = np.concatenate([p[0] for p in ps])
        v = np.concatenate([p[1] for p in ps])
        order = np.argsort(k, kind="stable")
        out.values[ent], out.steps[ent] = v[order], k[order]
        if all(p[2] is not None for p in ps):
            out.sim_time[ent] = np.concatenate([p[2] for p in ps])[order]  # type: ignore[misc]
    return out


def read_scene_bounds(path: str | Path) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The 2D visual bounds (x_range, y_range) in the .rrd's blueprints, in the order sent (the last one
    is what the viewer shows); tests read the scene's framing back with this."""
    from rerun.chunk import RrdReader

    out = []
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(path)
    for store in reader.blueprints():
        for chunk in reader.stream(store=store).collect().stream():
            batch = chunk.to_record_batch()
            if "VisualBounds2D:range" in batch.schema.names:
                for row in batch.column("VisualBounds2D:range").to_pylist():
                    for r in row or []:
                        out.append((tuple(r["x_range"]), tuple(r["y_range"])))
    return out


# ---------------------------------------------------------------------------------------- demo


def demo_traces(duration_s: float = 40.0, Ts: float = 0.05, h: float = 1.0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Synthetic but plausible traces for every entity (sine-ish master, lagging slave); for viewer checks."""
    rng = np.random.default_rng(1)
    k = np.arange(round(duration_s / Ts) + 1)
    t = k * Ts
    d = round(h / Ts)

    def lag(x: np.ndarray, n: int) -> np.ndarray:
        return np.concatenate([np.zeros(n), x[:-n]]) if n > 0 else x

    def smooth(x: np.ndarray, a: float) -> np.ndarray:
        y = np.empty_like(x)
        acc = 0.0
        for i, xi in enumerate(x):
            acc += a * (xi - acc)
            y[i] = acc
        return y

    ramp = np.clip(t / 3.0, 0, 1)
    x_m = ramp * (0.3 * np.sin(2 * np.pi * 0.08 * t) + 0.1 * np.sin(2 * np.pi * 0.21 * t + 0.7))
    x_s = smooth(lag(x_m, d), 0.35)
    x_m_pred = smooth(lag(x_m, d // 3), 0.6)
    F_h = 2.0 * ramp * np.sign(np.sin(2 * np.pi * 0.05 * t)) + 0.4 * np.sin(2 * np.pi * 0.5 * t)
    F_e = 0.1 * x_s + 0.1 * np.gradient(x_s, Ts)
    u_s = smooth(0.5 * x_s + 2.5 * np.gradient(np.gradient(x_s, Ts), Ts) + 2.5 * np.gradient(x_s, Ts) + F_e, 0.5)
    w = smooth(u_s, 0.8) - 0.3 * x_s  # the DGPC output is not the force command itself
    delay_ms = 1.0 + 0.02 * rng.standard_normal(len(k)).cumsum() / np.sqrt(len(k)) + 0.01 * rng.random(len(k))
    delay_sm = 1.0 + 0.015 * rng.random(len(k)) + 0.03 * (np.sin(2 * np.pi * 0.02 * t) > 0.9)
    tr: dict[str, np.ndarray] = {
        "/positions/x_m": x_m, "/positions/x_s": x_s, "/positions/x_m_pred": x_m_pred,
        "/forces/F_h": F_h, "/forces/F_e": F_e, "/forces/F_e_felt": lag(F_e, round(1.0 / Ts)),
        "/tracking/error": x_s - x_m, "/tracking/prediction_error": x_m - x_m_pred,
        "/control/u_s": u_s, "/control/w": w, "/control/dw": np.diff(w, prepend=0.0),
        "/control/e": 0.002 * np.sin(2 * np.pi * 0.03 * t) + 0.0005 * rng.standard_normal(len(k)),
        "/network/ms/delay": delay_ms, "/network/sm/delay": delay_sm,
        "/network/ms/buffer_depth": np.round(20 + 2 * rng.standard_normal(len(k))),
        "/network/sm/buffer_depth": np.round(20 + 3 * rng.standard_normal(len(k))),
        "/clock/offset": 0.0004 + 0.0001 * np.sin(2 * np.pi * 0.01 * t),
        "/clock/bound": 0.0008 + 0.0002 * np.exp(-t / 5.0),
        "/clock/skew_ppm": 12 + 0.5 * rng.standard_normal(len(k)).cumsum() / np.sqrt(len(k)),
    }
    rates = {"late": 0.01, "lost": 0.005, "duplicates": 0.002, "rejected": 0.001}
    for dr in DIRECTIONS:
        for c, p in rates.items():
            tr[f"/network/{dr}/{c}"] = np.cumsum(rng.random(len(k)) < p).astype(float)
    for r, s in zip(ROLES, (0.3, 0.1, 0.5), strict=True):
        tr[f"/timing/{r}/period_error_ms"] = s * rng.standard_normal(len(k))
        tr[f"/timing/{r}/missed"] = np.cumsum(rng.random(len(k)) < s / 100).astype(float)
    tr["/positions/x_m_pred"][: d // 3] = np.nan  # no prediction before the first packet: a real gap
    return k, tr


def write_demo(path: Path, duration_s: float = 40.0, Ts: float = 0.05, recording_id: str = "demo") -> Path:
    """Write the demo traces to ``path`` (with the blueprint) and return it."""
    k, tr = demo_traces(duration_s, Ts)
    rec = open_recording(recording_id, save=path)
    write_traces(rec, k, tr, Ts)
    rec.flush()
    rec.disconnect()
    return path


def screenshot(rrd: Path, png: Path, *, size: str = "1600x1000", timeout_s: float = 300.0) -> Path:
    """Open ``rrd`` in the native viewer and save what it shows to ``png`` (needs a display, e.g. Xvfb)."""
    import subprocess

    if not _has_display():
        raise RuntimeError("screenshot needs a display: run `Xvfb :99 &` and set DISPLAY=:99")
    env = dict(os.environ, RERUN_APP_ONLY="true")  # no first-run analytics banner
    subprocess.run([_rerun_executable(), str(rrd), "--window-size", size, "--screenshot-to", str(png)],
                   check=True, env=env, timeout=timeout_s, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return png


if __name__ == "__main__":
    print(bench())


def log_events(rec: rr.RecordingStream, events: Iterable[Mapping], Ts: float) -> None:
    """Events (link lost, hold entered/left, saturation, peer lost, clock step, ...) as a text log at
    /events/<role>, on the step and time timelines (n = the step at which the event happened)."""
    for ev in events:
        n = ev.get("n")
        if n is None:
            continue
        rec.set_time(STEP, sequence=int(n))
        rec.set_time(SIM_TIME, duration=int(n) * Ts)
        level = "WARN" if ev.get("kind") in ("hold_entered", "peer_lost", "saturation", "delay_beyond_h",
                                              "clock_step", "wall_clock_step") else "INFO"
        rec.log(f"/events/{ev.get('role', 'unknown')}",
                rr.TextLog(f"{ev.get('kind')}: {ev.get('detail', '')}", level=level))


# ---------------------------------------------------------------------------------------- monitor


_SCENE_COLORS = {"master": BLUE, "slave": ORANGE, "master_received": TEAL, "master_predicted": GREEN}
_SCENE_RADII = {"master": 0.004, "slave": 0.004, "master_received": 0.0015, "master_predicted": 0.0015}


class SceneColumns:
    """The scene's steps of one monitor cycle (monitor_core.scene_items), sent as one send_columns per
    entity: a chunk per entity and cycle instead of one per entity and step (a software-rendered web
    viewer ingests per chunk; per-step logs made it fall minutes behind)."""

    def __init__(self) -> None:
        self.rows: dict[str, list[tuple[int, Mapping]]] = {}

    def add(self, k: int, items: Mapping[str, Mapping]) -> None:
        for ent, it in items.items():
            self.rows.setdefault(ent, []).append((k, it))

    def send(self, rec: rr.RecordingStream, Ts: float, F_ref: float) -> None:
        from .monitor_core import force_color

        ts_ns = _ts_ns(Ts)
        for ent, rows in self.rows.items():
            ks = np.array([k for k, _ in rows], dtype=np.int64)
            idx = _indexes(ks, ts_ns)
            its = [it for _, it in rows]
            kind = its[0]["kind"]
            if kind == "box":
                cols = rr.Boxes2D.columns(centers=[it["center"] for it in its],
                                          half_sizes=[(it["size"][0] / 2, it["size"][1] / 2) for it in its],
                                          labels=[it["label"] for it in its], colors=[_SCENE_COLORS[ent]] * len(its),
                                          radii=[_SCENE_RADII[ent]] * len(its),
                                          show_labels=[ent in ("master", "slave")] * len(its))
            elif kind == "arrows":
                arrows = [a for it in its for a in it["arrows"]]
                if not arrows:
                    continue
                cols = rr.Arrows2D.columns(origins=[a[0] for a in arrows], vectors=[a[1] for a in arrows],
                                           labels=[a[2] for a in arrows],
                                           colors=[BLUE if a[2].startswith("F_h") else RED for a in arrows],
                                           radii=[0.002] * len(arrows),
                                           show_labels=[False] * len(arrows)).partition([len(it["arrows"]) for it in its])
            else:
                cols = rr.LineStrips2D.columns(strips=[it["points"] for it in its],
                                               colors=[force_color(it["F_e"], F_ref) for it in its],
                                               labels=[f"environment F_e {it['F_e']:+.3f} N" for it in its],
                                               radii=[0.002] * len(its), show_labels=[False] * len(its))
            rec.send_columns(f"/scene/{ent}", indexes=idx, columns=cols)
        self.rows = {}


def log_scene_static(rec: rr.RecordingStream, rail: tuple[float, float]) -> None:
    """Rails over ``rail`` = (x_min, x_max) metres and the spring's anchor at the origin (static)."""
    from .monitor_core import RAIL_Y

    strips = [[(rail[0], y), (rail[1], y)] for y in RAIL_Y.values()]
    rec.log("/scene/rails", rr.LineStrips2D(strips, colors=[GRAY, GRAY], radii=0.001), static=True)
    y = RAIL_Y["slave"]
    rec.log("/scene/anchor", rr.LineStrips2D([[(0.0, y - 0.06), (0.0, y + 0.06)]], colors=[GRAY], radii=0.003),
            static=True)


class Columns:
    """Scalars gathered by entity during one monitor cycle, sent as one send_columns each."""

    def __init__(self) -> None:
        self.data: dict[str, tuple[list[int], list[float]]] = {}

    def add(self, path: str, k: int, v: float | None) -> None:
        if v is None or not math.isfinite(v):
            return
        ks, vs = self.data.setdefault(path, ([], []))
        ks.append(k)
        vs.append(float(v))

    def decimate(self, from_k: int, every: int) -> None:
        """Keep, from step from_k on, only the steps that are multiples of `every` (long runs)."""
        for path, (ks, vs) in list(self.data.items()):
            keep = [i for i, k in enumerate(ks) if k < from_k or k % every == 0]
            if len(keep) < len(ks):
                self.data[path] = ([ks[i] for i in keep], [vs[i] for i in keep])

    def send(self, rec: rr.RecordingStream, Ts: float) -> int:
        ts_ns = _ts_ns(Ts)
        n = 0
        for path, (ks, vs) in self.data.items():
            _send(rec, path, _indexes(np.asarray(ks, dtype=np.int64), ts_ns), np.asarray(vs, dtype=np.float64))
            n += len(vs)
        self.data = {}
        return n
