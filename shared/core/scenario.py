"""Scenarios: built-in by name, or a TOML file (see docs/scenarios.md)."""

from __future__ import annotations

import tomllib
import types
import typing
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .adaptive import PlayoutConfig
from .dgpc import ActuatorLimits, DGPCConfig
from .force_predict import ForcePredictorConfig
from .forces import ForceProfile
from .hand import CouplingConfig
from .human import OperatorConfig
from .models import MechParams, PlantParams
from .supervisor import SupervisorConfig

Controller = str  # a name of controllers.NAMES (the registry)


@dataclass(frozen=True)
class PDGains:
    """Baseline: slave PD on the delayed master position and velocity (no prediction)."""

    Kp: float = 60.0
    Kd: float = 20.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    duration: float = 40.0
    dgpc: DGPCConfig = field(default_factory=DGPCConfig)
    plant: PlantParams = field(default_factory=PlantParams)   # the true plants
    model: PlantParams = field(default_factory=PlantParams)   # the controller's model of them
    delay_ms: float = 1.0   # true master -> slave delay (s)
    delay_sm: float = 1.0   # true slave -> master delay (s)
    # the channel's emulated one-way delay stays this far below delay_ms / delay_sm unless a channel
    # config says otherwise: room for the processes' own transport within h (docs/one-khz.md, "Margin, pinning and priorities")
    transport_margin: float = 0.0
    controller: Controller = "dgpc"
    force: ForceProfile = field(default_factory=lambda: ForceProfile.named("paper"))
    pd: PDGains = field(default_factory=PDGains)
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)          # slave actuator
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)  # loss, gaps, dead peers
    force_predictor: ForcePredictorConfig = field(default_factory=ForcePredictorConfig)  # F_h over (26)
    operator: OperatorConfig = field(default_factory=OperatorConfig)  # force profile or an arm on a motion
    console: CouplingConfig = field(default_factory=CouplingConfig)  # a person's hand (teleop console)
    # per-controller overrides, {name: {key: value}} (TOML [controller_params.NAME]); each scheme checks its own
    controller_params: dict[str, dict[str, Any]] = field(default_factory=dict)
    playout: PlayoutConfig = field(default_factory=PlayoutConfig)  # [playout]: h constant or "auto" (issue 22)

    @property
    def Ts(self) -> float:
        return self.dgpc.Ts

    @property
    def steps(self) -> int:
        return round(self.duration / self.Ts)

    def samples(self, delay: float) -> int:
        return round(delay / self.Ts)

    @property
    def channel_delays(self) -> tuple[float, float]:
        """The channel's default emulated delays (m->s, s->m): delay_ms / delay_sm less the transport
        margin. The playout still releases at delay_ms / delay_sm, so the loop is the same."""
        return self.delay_ms - self.transport_margin, self.delay_sm - self.transport_margin

    def playout_d(self, direction: str) -> int:
        """The playout delay (periods) a direction starts with: [playout] h when a number, else the
        scenario's delay_ms / delay_sm (with "auto": clamped to [h_min, h_max])."""
        h = self.delay_ms if direction == "ms" else self.delay_sm
        p = self.playout
        if p.auto:
            h = min(max(h, p.h_min), p.h_max)
        elif p.h is not None:
            h = float(p.h)
        return self.samples(h)

    def _check_auto(self) -> list[str]:
        """What "auto" needs: the DGPC's slave half (the one that switches design), its history rebuilt."""
        if not self.playout.auto:
            return []
        problems = []
        if self.controller != "dgpc":
            problems.append(f'[playout] h = "auto" switches the DGPC\'s design only; controller = '
                            f'{self.controller!r} runs with a constant h: give [playout] h a number or use dgpc')
        if self.dgpc.placement != "slave":
            problems.append('[playout] h = "auto" needs dgpc.placement = "slave"')
        if not self.supervisor.enabled:
            problems.append('[playout] h = "auto" needs the supervisor enabled (the master history rebuilt)')
        if self.force_predictor.enabled:
            problems.append('[playout] h = "auto" does not carry the force predictor across a switch: disable '
                            "[force_predictor] or give h a number")
        if self.playout.h_min < self.Ts:
            problems.append(f"[playout] h_min = {self.playout.h_min} must be >= Ts = {self.Ts} (d >= 1)")
        return problems

    def validate(self) -> None:
        self.playout.validate(self.Ts)
        self.dgpc.validate()
        self.plant.validate()
        self.model.validate()
        self.limits.validate()
        self.supervisor.validate()
        self.force_predictor.validate()
        problems = []
        if not self.duration > 0:
            problems.append(f"duration = {self.duration} must be > 0")
        for name in ("delay_ms", "delay_sm"):
            v = getattr(self, name)
            if v < 0 or abs(v / self.Ts - round(v / self.Ts)) > 1e-9:
                problems.append(f"{name} = {v} s must be a non-negative multiple of Ts = {self.Ts} s")
        problems += self._check_auto()
        m = self.transport_margin
        if not (m >= 0 and m <= min(self.delay_ms, self.delay_sm)):
            problems.append(f"transport_margin = {m} s must be between 0 and min(delay_ms, delay_sm) = "
                            f"{min(self.delay_ms, self.delay_sm)} s")
        from . import controllers

        self.operator.validate()
        self.console.validate()
        if not controllers.registered(self.controller):
            problems.append(f"controller = {self.controller!r}: use one of {', '.join(controllers.NAMES)}")
        for name in self.controller_params:
            if not controllers.registered(name):
                problems.append(f"[controller_params.{name}]: no such controller; use one of "
                                f"{', '.join(controllers.NAMES)}")
        if not problems:
            try:  # the scheme's own parameters, refused here rather than at its first step
                controllers.spec(self.controller).check(self)
            except ValueError as exc:
                problems.append(str(exc))
        if problems:
            raise ValueError(f"scenario {self.name!r}: " + "; ".join(problems))


MARGIN_1K = 0.01  # s: the 1 kHz built-ins' transport_margin (10 periods)


def _paper1() -> Scenario:
    return Scenario("paper-1", "Paper simulation 1: h = 1 s both ways, (Hw,Hp,Hu,R,Q) = (5,10,6,0.25,1)")


def builtin() -> dict[str, Scenario]:
    p1 = _paper1()
    nominal = PlantParams()
    dgpc_1k = replace(p1.dgpc, Ts=0.001, Hw=250, Hp=500, Hu=300, R=0.25 * 50**6)
    sup_1k = replace(p1.supervisor, max_conceal=20, resume_samples=20)
    s = {
        "paper-1": p1,
        "paper-2": replace(p1, name="paper-2", dgpc=replace(p1.dgpc, R=1.0), delay_ms=2.0, delay_sm=2.0,
                           description="Paper simulation 2: true delays 2 s, controller designed for 1 s, "
                                       "(5,10,6,1,1)"),
        "model-error-plus": replace(p1, name="model-error-plus", plant=nominal.scaled_slave(1.5, 1.5),
                                    description="True slave mass and damping +50 % of the controller's model"),
        "model-error-minus": replace(p1, name="model-error-minus", plant=nominal.scaled_slave(0.5, 0.5),
                                     description="True slave mass and damping -50 % of the controller's model"),
        "paper-1-operator": replace(p1, name="paper-1-operator",
                                    dgpc=replace(p1.dgpc, placement="operator"),
                                    description="paper-1 with the paper's placement: DGPC at the operator"),
    }
    # the paper's placement off-nominal (docs/placement.md: where it is fragile, and why)
    for n in ("paper-2", "model-error-plus", "model-error-minus"):
        s[f"{n}-operator"] = replace(s[n], name=f"{n}-operator", dgpc=replace(s[n].dgpc, placement="operator"),
                                     description=s[n].description + "; DGPC at the operator (paper's placement)")
    s |= {
        "paper-1-pd": replace(p1, name="paper-1-pd", controller="pd",
                              description="Baseline: slave PD tracking the delayed master (no prediction)"),
        "paper-1-openloop": replace(p1, name="paper-1-openloop", controller="openloop",
                                    description="Baseline: Pi-free open loop (7) alone, no DGPC"),
        "fast": replace(p1, name="fast", duration=8.0, dgpc=replace(p1.dgpc, h=0.25), delay_ms=0.25,
                        delay_sm=0.25, force=ForceProfile.named("sine"),
                        description="Short run for tests: h = 0.25 s, sine force"),
        # 1 kHz (docs/one-khz.md): the paper's horizons and weight scaled to the same time spans, Hw, Hp,
        # Hu = 0.25, 0.5, 0.3 s, and R = 0.25 (50 ms / 1 ms)^6 (per-sample w: the same trade-off in
        # continuous time, so the same tracking poles); the supervisor counts 20 missed periods (20 ms).
        # The channel emulates h - 10 ms: h covers the network and the processes' own transport, whose
        # stalls reached 7 ms in the runs it was chosen from (rarer ones of 13-47 ms came later;
        # docs/one-khz.md, "Margin, pinning and priorities"); at 20 Hz the period of slack (50 ms)
        # covers them with no margin.
        "paper-1-1khz": replace(p1, name="paper-1-1khz", duration=60.0, dgpc=dgpc_1k, supervisor=sup_1k,
                                transport_margin=MARGIN_1K,
                                description="paper-1 at 1 kHz: Ts = 1 ms, h = 1 s (d = 1000), "
                                            "(Hw,Hp,Hu,R,Q) = (250,500,300,3.90625e9,1); network 0.99 s"),
        "lan-1khz": replace(p1, name="lan-1khz", duration=60.0, dgpc=replace(dgpc_1k, h=0.02), delay_ms=0.02,
                            delay_sm=0.02, supervisor=sup_1k, transport_margin=MARGIN_1K,
                            description="1 kHz over a LAN: Ts = 1 ms, h = 20 ms (d = 20), paper-1-1khz's tuning; "
                                        "network 10 ms"),
    }
    return s


_TOP = {"name", "description", "duration", "delay_ms", "delay_sm", "transport_margin", "controller", "base", "dgpc", "plant",
        "model", "force", "pd", "limits", "supervisor", "force_predictor", "operator", "console", "controller_params",
        "playout"}


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _check_type(value: Any, tp: Any, where: str) -> None:
    """TOML values against the dataclass field's type, so a typo is refused with a message instead of a
    traceback deep in the design (Hp = "10", Hp = 10.5). A float field takes an integer (R = 1);
    `X | None` takes X (TOML has no null: leave the key out for the default)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        opts = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(opts) == 1:
            return _check_type(value, opts[0], where)
        return None
    if origin is Literal:
        ok = isinstance(value, str)
    elif tp is bool:
        ok = isinstance(value, bool)
    elif tp is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
    elif tp is str:
        ok = isinstance(value, str)
    else:
        return None
    if not ok:
        raise ValueError(f"{where} = {value!r} must be {_type_name(tp)}")
    return None


def _take(table: dict[str, Any], cls: type, where: str, base: Any) -> Any:
    if not isinstance(table, dict):
        # a bad config is a ValueError everywhere (the CLI turns it into one line and exit code 2)
        raise ValueError(f"scenario TOML {where} = {table!r}: must be a table ([{where}])")  # noqa: TRY004
    allowed = {f.name for f in fields(cls)}
    unknown = set(table) - allowed
    if unknown:
        raise ValueError(f"scenario TOML [{where}]: unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
    hints = typing.get_type_hints(cls)
    for key, value in table.items():
        try:
            _check_type(value, hints[key], f"{where}.{key}")
        except ValueError as exc:
            raise ValueError(f"scenario TOML [{where}]: {exc}") from None
    return replace(base, **table)


_TOP_TYPES: dict[str, Any] = {"name": str, "description": str, "duration": float, "delay_ms": float,
                              "delay_sm": float, "transport_margin": float, "controller": Controller, "base": str}


def _plant(table: dict[str, Any], where: str, base: PlantParams) -> PlantParams:
    if not isinstance(table, dict):
        raise ValueError(f"scenario TOML {where} = {table!r}: must be a table ([{where}.slave] ...)")  # noqa: TRY004
    out = base
    for part, values in table.items():
        if part not in ("master", "slave", "env"):
            raise ValueError(f"scenario TOML [{where}]: unknown section {part!r}; use master, slave or env")
        out = replace(out, **{part: _take(values, MechParams, f"{where}.{part}", getattr(out, part))})
    return out


def from_toml(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"scenario file {path}: cannot read ({exc.strerror})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"scenario file {path}: not valid TOML ({exc})") from exc
    unknown = set(data) - _TOP
    if unknown:
        raise ValueError(f"scenario file {path}: unknown key(s) {sorted(unknown)}; allowed: {sorted(_TOP)}")
    try:
        for key, tp in _TOP_TYPES.items():
            if key in data:
                _check_type(data[key], tp, key)
    except ValueError as exc:
        raise ValueError(f"scenario file {path}: {exc}") from None
    base_name = data.get("base", "paper-1")
    scen = builtin().get(base_name)
    if scen is None:
        raise ValueError(f"scenario file {path}: base = {base_name!r} is not a built-in scenario")
    scen = replace(scen, name=data.get("name", path.stem), description=data.get("description", ""))
    for key in ("duration", "delay_ms", "delay_sm", "transport_margin", "controller"):
        if key in data:
            scen = replace(scen, **{key: data[key]})
    scen = _tables(scen, data, path)
    scen.validate()
    return scen


def _tables(scen: Scenario, data: dict[str, Any], path: Path) -> Scenario:
    """The TOML's tables over the base scenario."""
    if "dgpc" in data:
        scen = replace(scen, dgpc=_take(data["dgpc"], DGPCConfig, "dgpc", scen.dgpc))
    if "pd" in data:
        scen = replace(scen, pd=_take(data["pd"], PDGains, "pd", scen.pd))
    if "limits" in data:
        scen = replace(scen, limits=_take(data["limits"], ActuatorLimits, "limits", scen.limits))
    if "supervisor" in data:
        scen = replace(scen, supervisor=_take(data["supervisor"], SupervisorConfig, "supervisor", scen.supervisor))
    if "force_predictor" in data:
        scen = replace(scen, force_predictor=_take(data["force_predictor"], ForcePredictorConfig, "force_predictor",
                                                   scen.force_predictor))
    if "operator" in data:
        scen = replace(scen, operator=_take(data["operator"], OperatorConfig, "operator", scen.operator))
    if "console" in data:
        scen = replace(scen, console=_take(data["console"], CouplingConfig, "console", scen.console))
    if "controller_params" in data:
        cp = data["controller_params"]
        if not isinstance(cp, dict) or not all(isinstance(v, dict) for v in cp.values()):
            raise ValueError(f"scenario file {path}: [controller_params.NAME] tables only (e.g. "
                             "[controller_params.wave] b = 2.0)")
        scen = replace(scen, controller_params={k: dict(v) for k, v in cp.items()})
    if "playout" in data:
        scen = replace(scen, playout=PlayoutConfig.from_table(data["playout"]))
    if "plant" in data:
        scen = replace(scen, plant=_plant(data["plant"], "plant", scen.plant))
    if "model" in data:
        scen = replace(scen, model=_plant(data["model"], "model", scen.model))
    if "force" in data:
        f = data["force"]
        if not isinstance(f, dict) or set(f) - {"profile", "csv"} or len(f) != 1 or not all(
                isinstance(v, str) for v in f.values()):
            raise ValueError(f"scenario file {path}: [force] takes exactly one of profile = NAME or csv = FILE "
                             "(strings)")
        if "csv" in f:
            csv_path = Path(f["csv"])
            scen = replace(scen, force=ForceProfile.from_csv(csv_path if csv_path.is_absolute()
                                                             else path.parent / csv_path))
        else:
            scen = replace(scen, force=ForceProfile.named(f["profile"]))
    return scen


def with_overrides(scen: Scenario, controller: str | None = None, motion: str | None = None) -> Scenario:
    """The command line's --controller NAME and --motion NAME (the arm operator on that intended
    motion) over a scenario, validated."""
    if controller is not None:
        scen = replace(scen, controller=controller)
    if motion is not None:
        scen = replace(scen, operator=replace(scen.operator, model="arm", motion=motion))
    if controller is not None or motion is not None:
        scen.validate()
    return scen


def load(name_or_path: str) -> Scenario:
    """A built-in name, or a path to a TOML file."""
    b = builtin()
    if name_or_path in b:
        scen = b[name_or_path]
        scen.validate()
        return scen
    if name_or_path.endswith(".toml") or Path(name_or_path).exists():
        return from_toml(name_or_path)
    raise ValueError(f"unknown scenario {name_or_path!r}: use one of {sorted(b)} or a .toml file")


def replay_scenario(scen: Scenario, F_h: np.ndarray) -> Scenario:
    """The scenario a console run replays offline: the person's F_h of every tick as the force profile
    (a table on the tick grid, so the profile gives back each recorded value exactly), the operator a
    force profile, the duration the recorded steps. The master then sees the same F_h and the same
    felt force as in the run, so the offline run is the distributed one (issue 21, item 3)."""
    F = np.asarray(F_h, float)
    if F.size < 2 or not np.all(np.isfinite(F)):
        raise ValueError("a replay needs at least two recorded steps of finite F_h")
    t = np.arange(F.size) * scen.Ts
    return replace(scen, force=ForceProfile("console", (tuple(t.tolist()), tuple(F.tolist()))),
                   operator=replace(scen.operator, model="force"), duration=F.size * scen.Ts)
