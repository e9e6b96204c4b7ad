"""The paper's DGPC (dgpc.py) as a bilateral scheme: position-force, the master feels F_e.

Slave half: DGPC.step on the played-out master sample (placement "slave"), or, offline only, the
paper's own placement at the operator (DGPC.step_operator on the slave sample 2h old). Lost samples
are the supervisor's: concealed master samples, the master history rebuilt from each sample's state,
HOLD through DGPC.hold_step, the soft resume through start_resume (its move weight R)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import numpy as np

from ..dgpc import DGPC, NO_LIMITS, ActuatorLimits, DGPCDesign, StepOut
from ..samples import MasterState, SlaveState
from .base import OperatorHalf, SlaveHalf, Spec


class DGPCController(SlaveHalf):
    """Adapter of dgpc.DGPC to the loop; the placement decides which slave data it sees."""

    reference = "prediction"

    def __init__(self, design: DGPCDesign, limits: ActuatorLimits = NO_LIMITS, rebuild_history: bool = True,
                 force_prediction=None, core: DGPC | None = None):
        """core: a DGPC built elsewhere on the same design (dgpc-qp's ConstrainedDGPC); default the paper's."""
        super().__init__(limits, design.cfg.Ts)
        self.c = core if core is not None else DGPC(design, limits, rebuild_history, force_prediction=force_prediction)
        self.placement = design.cfg.placement
        self.rows = design.rows
        self.move_weight = float(design.cfg.R)
        self._soft: tuple[float | None, np.ndarray | None] = (None, None)

    def control(self, n: int, ms: MasterState, X_s: np.ndarray, F_e: float,
                ss_old: SlaveState | None) -> StepOut:
        if self.placement == "slave":
            return self.c.step(ms.x_m, ms.v_m, ms.F_h, ms.F_e_felt, X_s[0], F_e, None)
        return self.c.step_operator(ms.x_m, ms.v_m, ms.F_h, ms.F_e_felt, ss_old.x_s, ss_old.v_s)

    def start_resume(self, R_soft: float, alpha_rate: float, u_budget: float) -> None:
        """The supervisor's rejoin: the DGPC resumes with the gain of R_soft and is governed back to
        the paper's (dgpc.DGPC.start_resume)."""
        if self._soft[0] != R_soft:
            self._soft = (R_soft, self.c.D.gain_row(R_soft))
        self.c.start_resume(self._soft[1], alpha_rate, u_budget)

    def resume_progress(self) -> float:
        return self.c.alpha

    def end_resume(self) -> None:
        self.c.end_resume()

    def hold(self, n: int, ms: MasterState, X_s: np.ndarray, F_e: float, u_cmd: float) -> StepOut:
        if self.placement != "slave":
            raise NotImplementedError("the supervisor's hold needs placement = 'slave'")
        return self.c.hold_step(ms.x_m, ms.v_m, ms.F_h, ms.F_e_felt, X_s[0], X_s[1], F_e, u_cmd)

    def pack(self) -> np.ndarray:
        return self.c.pack()

    def unpack(self, vec: np.ndarray) -> int:
        return self.c.unpack(vec)


class AdaptiveDGPC(SlaveHalf):
    """The DGPC for a playout delay d that changes during the run (issue 22, docs/adaptive-h.md).

    One design per d in [d_min, d_max], all computed at construction (about 2 ms each at Ts = 50 ms:
    `design_ms` has the time of each), and one DGPC per design. set_d(d) hands the running state over
    to d's DGPC before the tick's step, so the switch is bumpless:
      * the master history is not carried: it is rebuilt from each sample's state (rebuild_history);
      * the internal model (11) (y_hat, v_hat), the last w and dw (31) and the command last applied
        (the rate limit's reference) are copied: the internal model does not depend on d;
      * the F_e register gets the 2 d + 1 most recent F_e, kept here for the largest d;
      * a soft resume in progress continues with the new design's soft gain row and the same alpha.
    Needs the slave placement and the history rebuilt (the supervisor enabled)."""

    reference = "prediction"

    def __init__(self, designs: dict[int, DGPCDesign], d0: int, limits: ActuatorLimits = NO_LIMITS,
                 design_ms: dict[int, float] | None = None):
        d_max = max(designs)
        super().__init__(limits, designs[d_max].cfg.Ts)
        self.halves = {d: DGPCController(D, limits) for d, D in designs.items()}
        self.design_ms = design_ms or {}
        self.d = int(d0)
        self.cur = self.halves[self.d]
        self.move_weight = self.cur.move_weight
        self._fe_hist: deque[float] = deque([0.0] * (2 * d_max + 1), maxlen=2 * d_max + 1)  # F_e(n-1), ...
        self._R_soft: float | None = None
        self.switches = 0

    @property
    def c(self) -> DGPC:
        return self.cur.c

    def set_d(self, d: int) -> None:
        """Design d from this tick on (call before control/hold of the tick)."""
        if d == self.d:
            return
        if d not in self.halves:
            raise ValueError(f"d = {d} outside the designed range [{min(self.halves)}, {max(self.halves)}]")
        old, new = self.cur.c, self.halves[d].c
        n = 2 * d + 1
        new.fe[:] = np.fromiter(self._fe_hist, float, len(self._fe_hist))[:n]
        m = min(old.yhat.size, new.yhat.size)
        new.yhat[:m] = old.yhat[:m]
        new.yhat[m:] = old.yhat[m - 1]
        for r in ("vhat", "wprev", "dwprev"):
            getattr(new, r)[:] = getattr(old, r)
        new.u_applied = old.u_applied
        if old.k_soft is not None and self._R_soft is not None:
            self.halves[d].start_resume(self._R_soft, old.alpha_rate, old.u_budget)
            new.alpha = old.alpha
        elif new.k_soft is not None:
            new.end_resume()
        self.cur, self.d = self.halves[d], d
        self.switches += 1

    def control(self, n: int, ms: MasterState, X_s: np.ndarray, F_e: float,
                ss_old: SlaveState | None) -> StepOut:
        self._fe_hist.appendleft(float(F_e))
        return self.cur.control(n, ms, X_s, F_e, ss_old)

    def hold(self, n: int, ms: MasterState, X_s: np.ndarray, F_e: float, u_cmd: float) -> StepOut:
        self._fe_hist.appendleft(float(F_e))
        return self.cur.hold(n, ms, X_s, F_e, u_cmd)

    def start_resume(self, R_soft: float, alpha_rate: float, u_budget: float) -> None:
        self._R_soft = R_soft
        self.cur.start_resume(R_soft, alpha_rate, u_budget)

    def resume_progress(self) -> float:
        return self.cur.resume_progress()

    def end_resume(self) -> None:
        self.cur.end_resume()


def adaptive_designs(scen, d_range: range, clock: Callable[[], float] | None = None
                     ) -> tuple[dict[int, DGPCDesign], dict[int, float]]:
    """The DGPC designed for every d of d_range (the scenario's weights, h = d Ts), and, with a clock
    (the caller's: the core reads none), the time each design took (ms)."""
    from dataclasses import replace

    designs, ms = {}, {}
    for d in d_range:
        t0 = clock() if clock is not None else 0.0
        designs[d] = DGPCDesign(replace(scen.dgpc, h=d * scen.Ts), scen.model)
        if clock is not None:
            ms[d] = (clock() - t0) * 1e3
    return designs, ms


def make_slave(scen, limits: ActuatorLimits) -> DGPCController:
    """The scenario's DGPC; with the supervisor disabled the design before it (pushed history)."""
    from .. import force_predict

    design = DGPCDesign(scen.dgpc, scen.model)
    return DGPCController(design, limits, rebuild_history=scen.supervisor.enabled,
                          force_prediction=force_predict.make(scen.force_predictor, design))


SPEC = Spec(name="dgpc", description="the paper's DGPC: Pi-free open loop (7) + predictive stabilisation (29)",
            make_slave=make_slave, make_operator=lambda scen: OperatorHalf(), design_checked=True)
