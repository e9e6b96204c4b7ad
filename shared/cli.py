"""The `teleop` command line."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from .core.scenario import builtin

    for name, s in builtin().items():
        print(f"{name:20s} {s.description}")
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    from .commands.offline import replay, run_to_dir
    from .runtime.frontdoor import scenario_for, warn

    if args.replay is not None:
        try:
            doc = replay(args.replay, None if args.scenario == "paper-1" else args.scenario, args.controller)
        except ValueError as e:
            print(f"teleop sim: {e}", file=sys.stderr)
            return 2
        print(json.dumps(doc, indent=2))
        return 0

    try:
        scen, notes = scenario_for(args.scenario, args.duration, args.force_csv, args.controller, args.motion)
    except ValueError as e:
        print(f"teleop sim: {e}", file=sys.stderr)
        return 2
    warn("sim", notes)
    try:
        scen = with_playout_h(scen, args.playout_h)
    except ValueError as e:
        print(f"teleop sim: {e}", file=sys.stderr)
        return 2
    if scen.playout.auto and args.channel_config is None:
        print("teleop sim: --playout-h auto needs --channel-config (a channel whose delay can change)", file=sys.stderr)
        return 2
    if args.channel_config is not None:
        from .core.impairments import load_channel_config

        try:
            load_channel_config(args.channel_config, *scen.channel_delays)
        except ValueError as e:
            print(f"teleop sim: {e}", file=sys.stderr)
            return 2
        if scen.dgpc.placement != "slave":
            print(f"teleop sim: --channel-config needs placement = 'slave' (scenario {scen.name!r} has "
                  "'operator'): the supervisor's hold and resume run where the controller has fresh slave data",
                  file=sys.stderr)
            return 2
    out = Path(args.out or f"out/sim-{scen.name}")
    doc = run_to_dir(scen, out, figure=not args.no_figure, recording=not args.no_recording,
                     channel_config=args.channel_config, seed=args.seed)
    keys = ("rms_error_m", "max_error_m", "rms_reference_m", "prediction_floor_rms_m", "rms_lag_m",
            "floor_ratio", "prediction_floor_predicted_rms_m", "floor_ratio_predicted", "stable", "spectral_radius", "max_abs_u_s_N", "max_abs_du_s_N", "max_abs_F_e_felt_N")
    shown = {k: doc[k] for k in keys if k in doc}
    if "supervisor" in doc:
        shown["time_in_state_s"] = {r: v["time_in_state_s"] for r, v in doc["supervisor"].items()}
        shown["events"] = len(doc.get("events", []))
    print(json.dumps(shown, indent=2))
    print(f"wrote {out}/metrics.json" + ("" if args.no_figure else f", {out}/figure.png")
          + ("" if args.no_recording else f", {out}/recording.rrd"))
    return 0


def _cmd_tune(args: argparse.Namespace) -> int:
    from .commands.tune import TuneGrid, main
    from .core.scenario import load

    d = TuneGrid()
    grid = TuneGrid(*(tuple(v) if v is not None else getattr(d, k) for k, v in (
        ("R", args.R), ("Hp", args.Hp), ("Hw", args.Hw), ("Hu", args.Hu), ("delay_ratio", args.delay_ratio),
        ("mass_ratio", args.mass_ratio))))
    doc = main(load(args.scenario), grid, args.out, args.workers, args.force, quiet=args.quiet)
    print(json.dumps({k: doc[k] for k in ("designs", "seconds", "designs_per_s", "workers", "cpu_seconds",
                                           "designs_per_cpu_s", "load_average_1min", "best_nominal", "best_robust",
                                           "paper_nominal")}, indent=2))
    print(f"wrote {args.out}/tune.csv, {args.out}/tune.png, {args.out}/tune.json")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .commands.bench import main as bench_main

    return bench_main(args)


def _cmd_summarize(args: argparse.Namespace) -> int:
    from .commands.summary import assemble, print_table
    from .runtime.frontdoor import scenario_for

    parts = args.out / "parts"
    if args.session is not None:
        code = _collect(args, parts)
        if code:
            return code
    elif args.run is not None:
        print("teleop summarize: --run needs --session NAME (results over Zenoh)", file=sys.stderr)
        return 2
    run: dict = {}
    for role in ("slave", "operator"):  # what the run itself said, for what was not given here
        with contextlib.suppress(OSError, ValueError):
            run = json.loads((parts / f"{role}.json").read_text())
            break
    scenario = args.scenario or run.get("scenario") or "paper-1"
    duration = args.duration if args.duration is not None else run.get("duration_s")
    op_doc: dict = {}
    with contextlib.suppress(OSError, ValueError):
        op_doc = json.loads((parts / "operator.json").read_text())
    # the run's force, controller and operator model: the reference sim's
    scen, _ = scenario_for(scenario, duration, args.force_csv, run.get("controller"), op_doc.get("motion"))
    rid = args.recording_id or run.get("run_id") or "teleop-default"  # one recording id per run: the run's
    s = assemble(args.out, scen, rid, channel=not args.no_channel, self_cpu_label="summarize")
    print_table(s)
    return 0


def _collect(args: argparse.Namespace, parts: Path) -> int:
    """--session NAME: fetch the run's results from the live processes into parts/."""
    from .runtime.results import CollectError, collect
    from .runtime.session import SessionError, SessionOptions, open_session

    try:
        session = open_session(SessionOptions.from_args(args), "summarize")
    except SessionError as e:
        print(f"teleop {e}", file=sys.stderr)
        return 3
    try:
        expect = ("operator", "slave") + (() if args.no_channel else ("channel",))
        rid, stems = collect(session, args.session, parts, args.run, args.timeout, expect=expect)
    except CollectError as e:
        print(f"teleop summarize: {e}", file=sys.stderr)
        return 4
    finally:
        session.close()
    print(f"teleop summarize: run {rid} of session {args.session!r}: {', '.join(stems)} -> {parts}", file=sys.stderr)
    return 0


def _cmd_keygen(args: argparse.Namespace) -> int:
    from .core.auth import keygen

    try:
        print(f"wrote {keygen(args.path)} (mode 0600): copy it to the operator and slave hosts only")
    except FileExistsError:
        print(f"teleop keygen: {args.path} exists; not overwriting a key", file=sys.stderr)
        return 2
    return 0


def _cmd_router(args: argparse.Namespace) -> int:
    from .runtime.session import SessionError, SessionOptions, run_router

    opts = SessionOptions.from_args(args)
    if not opts.listen and opts.config_file is None:
        opts.listen = ["tcp/0.0.0.0:7447"]
    try:
        return run_router(opts)
    except SessionError as e:
        print(f"teleop {e}", file=sys.stderr)
        return 3


class Parser(argparse.ArgumentParser):
    """A bad option value is one line ("teleop run: error: argument --duration: ..."): the line says
    what to change. Other errors (an unknown option or command, a missing argument) keep argparse's
    usage of the subcommand in front."""

    def error(self, message: str) -> NoReturn:
        if message.startswith("argument -"):
            self.exit(2, f"{self.prog}: error: {message}\n")
        super().error(message)


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="teleop", description="DGPC bilateral teleoperation over Zenoh")
    sub = p.add_subparsers(dest="cmd", required=True)  # subparsers are Parsers too

    s = sub.add_parser("scenarios", help="list the built-in scenarios")
    s.set_defaults(func=_cmd_scenarios)
    _add_sim(sub)
    _add_processes(sub)
    _add_summarize(sub)
    _add_tune(sub)
    s = sub.add_parser("keygen", help="a new sample-authentication key file (for --sample-key)")
    s.add_argument("path", type=Path)
    s.set_defaults(func=_cmd_keygen)
    _add_bench(sub)
    _add_compare(sub)
    return p


def _add_compare(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("compare", help="every bilateral scheme side by side offline: delays x networks x plants "
                                       "x operator inputs (CSV, figures, docs/comparison.md tables)")
    s.add_argument("--quick", action="store_true", help="a subset (delays 0.1 and 1 s, ideal and 10 %% loss, "
                   "paper-1, 20 s runs): under a minute")
    s.add_argument("--controllers", default=None, metavar="A,B", help="comma-separated subset (default: all)")
    s.add_argument("--out", default="out/compare", help="folder for compare.csv, compare.json and the figures")
    s.add_argument("--doc", default=None, metavar="FILE.md",
                   help="also rewrite the tables of this markdown file (docs/comparison.md)")
    s.add_argument("--workers", type=int, default=0, help="processes (default: min(2, CPUs))")
    s.add_argument("--quiet", action="store_true", help="no progress bar (it is drawn only when stderr is a terminal)")
    s.set_defaults(func=_cmd_compare)


def _cmd_compare(args: argparse.Namespace) -> int:
    from .commands.compare import main

    try:
        return main(args)
    except ValueError as e:
        print(f"teleop compare: {e}", file=sys.stderr)
        return 2


def with_playout_h(scen, value: str | None):
    """--playout-h S or auto over the scenario's [playout] h (issue 22); validated."""
    from dataclasses import replace

    if value is None:
        return scen
    if value != "auto":
        try:
            h = float(value)
        except ValueError:
            raise ValueError(f"--playout-h {value!r}: give seconds or auto") from None
        scen = replace(scen, playout=replace(scen.playout, h=h))
    else:
        scen = replace(scen, playout=replace(scen.playout, h="auto"))
    scen.validate()
    return scen


def _add_sim(sub: argparse._SubParsersAction) -> None:
    from .runtime.frontdoor import seconds

    s = sub.add_parser("sim", help="run a scenario offline (the paper reproduction)")
    s.add_argument("--scenario", default="paper-1", help="built-in name or TOML file (default paper-1)")
    s.add_argument("--out", type=Path, help="output folder (default out/sim-<scenario>)")
    s.add_argument("--duration", type=seconds, default=None, help="seconds (default: the scenario's)")
    s.add_argument("--force-csv", type=Path, help="operator force CSV with columns t,F_h (s, N)")
    s.add_argument("--channel-config", type=Path, default=None, metavar="FILE.toml",
                   help="apply the channel's impairments offline ([ms], [sm]; docs/channel.md), seeded as "
                        "`teleop run --channel-config` seeds them")
    s.add_argument("--seed", type=int, default=1, help="seed of the impairment random streams (as teleop run)")
    s.add_argument("--playout-h", default=None, metavar="S|auto",
                   help="playout delay h (s, both directions) or auto: adapted to the measured delay, the DGPC "
                        "re-designed for each h ([playout] in the scenario TOML; docs/adaptive-h.md)")
    s.add_argument("--no-figure", action="store_true", help="write no figure.png")
    s.add_argument("--no-recording", action="store_true", help="write no recording.rrd")
    s.add_argument("--replay", type=Path, default=None, metavar="RUN_DIR",
                   help="replay a `teleop run` folder offline (a console run with its person, the channel's faults "
                        "and live changes) and print how far its x_s is from the run's")
    from .runtime.frontdoor import add_controller_args

    add_controller_args(s)
    s.set_defaults(func=_cmd_sim)


def _add_processes(sub: argparse._SubParsersAction) -> None:
    """operator, channel, slave, monitor, run, router: each module adds its own arguments."""
    from ..channel import emulator
    from ..operator import station
    from ..slave import robot
    from .commands import orchestrate

    for name, mod, text in (("operator", station, "the operator station (master device)"),
                            ("channel", emulator, "the network emulation"),
                            ("slave", robot, "the slave robot running the DGPC")):
        s = sub.add_parser(name, help=text)
        mod.add_arguments(s)
        s.set_defaults(func=mod.run)
    from .views import monitor

    s = sub.add_parser("monitor", help="the live view: subscribes to a session and logs it to Rerun "
                                       "(the only process that imports rerun)")
    monitor.add_arguments(s)
    s.set_defaults(func=monitor.run)
    s = sub.add_parser("run", help="local multi-process run: router, channel, slave, operator")
    orchestrate.add_arguments(s)
    s.set_defaults(func=orchestrate.run)
    s = sub.add_parser("console", help="drive the master yourself from a browser: teleop run --console, with the "
                                       "live Rerun web viewer (docs/console.md)")
    orchestrate.add_arguments(s)
    s.add_argument("--no-web", action="store_true", help="no Rerun web viewer beside the console")
    s.set_defaults(func=_cmd_console)
    s = sub.add_parser("router", help="embedded Zenoh router (for hosts without zenohd)")
    from .runtime.session import SessionOptions

    SessionOptions.add_arguments(s)
    s.set_defaults(func=_cmd_router)


def _cmd_console(args: argparse.Namespace) -> int:
    """`teleop console`: `teleop run --console`, serving the Rerun web viewer unless another view is asked."""
    from .commands import orchestrate

    args.console = True
    if not (args.viewer or args.rerun_url or args.no_web):
        args.serve_web = True
    return orchestrate.run(args)


def _add_summarize(sub: argparse._SubParsersAction) -> None:
    from .runtime.frontdoor import seconds
    from .runtime.session import SessionOptions

    s = sub.add_parser("summarize", help="summary.json, figure and recording from the processes' results "
                                         "(files in DIR/parts, or fetched over Zenoh with --session)")
    s.add_argument("--out", type=Path, required=True,
                   help="folder of the summary; its parts/ holds the processes' results (copied there, or "
                        "fetched into it with --session)")
    s.add_argument("--session", default=None, metavar="NAME",
                   help="fetch the results from the live processes of session NAME over Zenoh (they serve "
                        "them with --serve-results S or --repeat); needs --connect ENDPOINT etc.")
    s.add_argument("--run", default=None, metavar="RUN_ID",
                   help="with --session: this run (default: the newest that the operator and slave both hold)")
    s.add_argument("--timeout", type=seconds, default=10.0, help="with --session: seconds to wait for replies")
    s.add_argument("--scenario", default=None, help="default: the one the run's processes name, else paper-1")
    s.add_argument("--duration", type=seconds, default=None, help="default: the run's")
    s.add_argument("--force-csv", type=Path, default=None, help="the CSV force the run used (--force-csv)")
    s.add_argument("--recording-id", default=None)
    s.add_argument("--no-channel", action="store_true")
    SessionOptions.add_arguments(s)  # --session: how to reach the router (the viewer's certificate will do)
    s.set_defaults(func=_cmd_summarize)


def _numbers(kind: type) -> Callable[[str], list]:
    """An argparse type: a comma-separated list of `kind`s."""
    def parse(text: str) -> list:
        try:
            return [kind(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: a comma-separated list of {kind.__name__}s") from None
    return parse


def _add_tune(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("tune", help="tuning map over (R, Hp, Hw, Hu) x delay and mass mismatch: poles, RMS / floor, "
                                    "max |u_s| (docs/tuning.md)")
    s.add_argument("--scenario", default="paper-1", help="base scenario (its plant, model, h, force, duration)")
    s.add_argument("--R", type=_numbers(float), help="move weights, comma-separated (default: tune.TuneGrid)")
    s.add_argument("--Hp", type=_numbers(int), help="prediction horizons")
    s.add_argument("--Hw", type=_numbers(int), help="first output rows of cost (20)")
    s.add_argument("--Hu", type=_numbers(int), help="control horizons (Hu < Hp is kept)")
    s.add_argument("--delay-ratio", type=_numbers(float), help="true delay / design delay h, both directions")
    s.add_argument("--mass-ratio", type=_numbers(float), help="true slave mass (and damping) / the model's")
    s.add_argument("--force", default=None, help="named force profile (default: the scenario's)")
    s.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    s.add_argument("--out", type=Path, default=Path("out/tune"), help="folder of tune.csv, tune.png, tune.json")
    s.add_argument("--quiet", action="store_true", help="no progress bar (it is drawn only when stderr is a terminal)")
    s.set_defaults(func=_cmd_tune)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("bench", help="benchmarks: DGPC step, whole paper-1 run; --gaps: the offline gap sweep")
    s.add_argument("--repeat", type=int, default=20)
    s.add_argument("--gaps", action="store_true",
                   help="offline sweep: every gap length x every start time, before/after the supervisor "
                        "(docs/safety.md); writes --out/gap_sweep.{json,png}")
    s.add_argument("--scenario", default="paper-1", help="scenario of the gap sweep")
    s.add_argument("--step", type=float, default=0.5, help="grid of gap start times (s)")
    s.add_argument("--out", type=Path, default=Path("out/gap-sweep"), help="folder of the gap sweep")
    s.add_argument("--solvers", action="store_true",
                   help="one DGPC step vs cost (20) minimised each step by OSQP and scipy.optimize.minimize "
                        "(needs the bench extra: pip install -e '.[bench]'); JSON")
    s.add_argument("--solver-steps", type=int, default=None, help="cap on the steps each solver runs per case")
    s.add_argument("--case", default=None, help="--solvers: only the cases whose label contains this")
    s.add_argument("--transport", action="store_true",
                   help="one-way hop latency: bare UDP, bare Zenoh through a Python router, and our processes "
                        "(teleop run over a zero-delay channel, h = Ts), measured in one run; JSON")
    s.add_argument("--hostile", action="store_true",
                   help="what a refused sample costs the receiver (us, by reason) and the channel's heap "
                        "under a flood (issue 8); JSON")
    s.add_argument("--hop-period", type=float, default=0.05,
                   help="--transport: Ts of the teleop run, and the pace of the bare ping-pongs (s)")
    s.add_argument("--hop-duration", type=float, default=60.0, help="--transport: seconds of each measurement")
    s.add_argument("--hops", type=int, default=None, help="--transport: ping-pongs (default: duration / period)")
    s.add_argument("--wait-load", type=float, default=1.5,
                   help="--transport: first wait until the 1-minute load average is below this (0: don't)")
    s.add_argument("--max-wait", type=float, default=1200.0, help="--transport: longest wait for the load (s)")
    s.add_argument("--scaling", action="store_true",
                   help="CPU per process at Ts = 50, 10, 1 ms, and N = 1, 4, 8 concurrent 20 Hz sessions on "
                        "one router, each judged on its summary (late, lost, exactness); JSON")
    s.add_argument("--scaling-duration", type=float, default=20.0, help="--scaling: seconds of each run")
    s.add_argument("--sessions", type=int, nargs="+", default=[1, 4, 8], help="--scaling: session counts")
    s.add_argument("--periods", type=float, nargs="+", default=[0.05, 0.01, 0.001], help="--scaling: periods (s)")
    s.add_argument("--role-args", default="", help="--scaling: extra arguments for every role, e.g. '--realtime'")
    s.add_argument("--qp", action="store_true",
                   help="dgpc (clipped) against dgpc-qp (the limits over the horizon) on saturating profiles: "
                        "RMS, peak forces, time per step against the tick at 20 Hz and 1 kHz; JSON")
    s.add_argument("--quick", action="store_true", help="--qp: shorter runs (6 s at 1 kHz)")
    s.add_argument("--soak", action="store_true",
                   help="long runs with 10 %% loss each way and an outage every few minutes, sampled: RSS, "
                        "threads and open files of every process, result file sizes, the clock bound; "
                        "prints their slopes per minute (issue 23); JSON")
    s.add_argument("--minutes", type=float, default=60.0,
                   help="--soak: minutes of paper-1 at 20 Hz (default 60); lan-1khz runs --khz-minutes")
    s.add_argument("--khz-minutes", type=float, default=None, help="--soak: minutes of lan-1khz (default minutes / 6)")
    s.add_argument("--soak-out", type=Path, default=Path("out/soak"), help="--soak: its runs and samples")
    s.add_argument("--quiet", action="store_true",
                   help="--gaps, --scaling: no progress bar (it is drawn only when stderr is a terminal)")
    s.set_defaults(func=_cmd_bench)


def main(argv: list[str] | None = None, platform: str = sys.platform) -> int:
    import faulthandler
    import signal

    if not platform.startswith("linux"):  # CPU affinity, SCHED_FIFO, network namespaces: one line, no traceback
        print(f"teleop: runs on Linux only (this is {platform}); use a Linux machine, VM or container", file=sys.stderr)
        return 2
    with contextlib.suppress(io.UnsupportedOperation, ValueError, AttributeError):  # no real stderr (tests)
        faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 PID` dumps every thread's stack
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    args.argv = list(argv) if argv is not None else sys.argv[1:]  # --repeat re-runs the command
    if extra:  # the subcommand's usage, not the top-level one: `teleop run --durration 5`
        _subparser(parser, args.cmd).error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as exc:
        msg = " ".join(str(exc).split())  # one line
        print(f"teleop {args.cmd}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _subparser(parser: argparse.ArgumentParser, cmd: str) -> argparse.ArgumentParser:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(cmd, parser)
    return parser


if __name__ == "__main__":
    sys.exit(main())
