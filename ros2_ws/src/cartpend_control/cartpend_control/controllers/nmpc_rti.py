r"""``nmpc_rti``: the ``nmpc`` problem solved by real-time iteration, well inside a 5 ms period.

The optimal control problem is ``nmpc``'s (:mod:`cartpend_control.mpc.tracking`, docs/swingup.md): the
same reference (a plan and its TVLQR cost-to-go, then upright; passed in), the same N
intervals (one control period, then ``interval``), the same RK4 prediction of the project model,
weights, force bound and soft rail with its exact L1 penalty.  What differs is how it is solved:

* **Real-time iteration** (Diehl, Bock, Schloeder 2005): one Gauss-Newton SQP step per control
  period instead of IPOPT to convergence.  The linearisation point is the previous solution
  shifted by one period; the problem moves by one period between calls, so one step per period
  tracks the solution (the SQP contraction and the problem's drift in time are of the same order).
* **Condensing** by hand: with the knot states eliminated through the linearised dynamics
  ``dx_{k+1} = A_k dx_k + B_k du_k + d_k`` (d_k the shooting defects), the QP in the N force steps
  (and N rail slacks) is dense and small: 2N variables, 2N rows.  The Gauss-Newton Hessian of the
  least-squares cost is ``2 G' W G + 2 diag(w R)``, positive definite; the slacks carry the L1
  penalty as a linear term (and a 1e-3 quadratic term so that every Hessian is regular).
* **Preparation / feedback split**: everything that does not need the new state (the shift, the
  N sensitivities ``(Phi_k, A_k, B_k)`` of the RK4 flow, the condensed Hessian, the gradient's and
  the rail rows' affine dependence on ``dx_0 = x - xbar_0``) is computed right after a force is
  returned, for the next period.  When the state arrives only ``g = g_0 + G_x dx_0``, the rail
  rows' right-hand side, the dense QP and the expansion to the new knot states remain.
* **Code generation**: the preparation (one CasADi MX Function over SX sensitivities) is generated
  as C, compiled with the system C compiler (``cc``/``gcc``, -O2) once and loaded as a CasADi
  ``external`` (:func:`cartpend_control.numerics.codegen.compile_function`; the shared object is
  cached, keyed by a SHA-256 of the generated source, so a changed plant or horizon compiles anew).
  ``nmpc_rti.compiled: false`` evaluates the same Function in CasADi's virtual machine (slower, no
  compiler needed).
* **One call per phase**: both Functions are called through CasADi's zero-copy buffers bound to
  numpy arrays (a few microseconds per call instead of tens of microseconds for argument
  conversion).

The model's twelve lumped constants are an input of the preparation: ``set_model`` changes the
prediction without a rebuild, and with ``nmpc_rti.identify`` the controller estimates them during
the swing-up (:mod:`cartpend_control.estimation.identify`), with the loop's delay (``identify_delay``):
the problem then starts that long after the state's stamp (``latency``, estimated).

The QP solver (``nmpc_rti.qp_solver``) is one of CasADi's dense QP interfaces: ``qpoases``
(default; primal active set) or ``daqp`` (dual active set, faster here).

Cold start (the first call after ``reset``, or after a fault): the guess is the reference with the
measured state as its first knot, and up to ``initial_iterations`` SQP steps are taken at that state
(until the step is below 1e-9).  A call at the same reference step as the previous call (a frozen
state in a test, or a repeated stamp) re-linearises at the last solution without shifting: repeated
calls at a frozen (t, x) are SQP iterations to the optimum of that one problem, IPOPT's solution.

A QP that does not return a finite point within the bounds (1e-6) is a failed solve, handled as in
``nmpc``: counted (``solver_failures``), the force is the shifted previous solution's (computed for
this very period), and after ``max_failures`` failures in a row 0 N (phase ``fault``) and a cold
start at the next success.  No rclpy.
"""
from __future__ import annotations

import math
import time
from typing import Any, Mapping, NamedTuple

import numpy as np

from cartpend_sim.model.params import PlantParams

from ..base import Param
from ..estimation.identify import PredictionErrorEstimator
from ..mpc.tracking import PROBLEM_PARAMS, TrackingMPC
from ..numerics.casadi_model import rk4_flow
from ..numerics.codegen import Buffered, compile_function, fzeros
from ..planning.plan import Reference

__all__ = ["NMPCRTI", "RTIInfo", "QP_SOLVERS"]

#: dense QP solvers of CasADi that this controller can use
QP_SOLVERS = ("qpoases", "daqp")
#: the regularising Hessian entry of a rail slack (cost units per m^2, against the penalty's 1e4 per
#: m: it moves the optimum by about 1e-7 of a slack); daqp, a dual method, fails with 1e-6 and less
#: when the rail binds (measured), qrqp (not offered) fails there even with 1e-3
_SLACK_HESSIAN = 1e-3
#: a QP solution further than this outside a bound or row is a failed solve
_FEASIBILITY_TOL = 1e-6
#: cold start: SQP steps end once the largest step (N, m, rad, m/s, rad/s) is below this
_CONVERGED_STEP = 1e-9
#: QP data beyond this magnitude come from a diverged linearisation point (arms spinning far from
#: the reference, the RK4 prediction blown up; measured largest entry along the nominal swing-up
#: 2.8e6, in failed Monte Carlo runs 1.3e7): a failed solve, never handed to the QP solver
#: (qpOASES stopped working for good after data of 1e18)
DIVERGED = 1e12
class RTIInfo(NamedTuple):
    """What the last call did."""

    ok: bool              # every QP of the call returned a finite point within the bounds
    iterations: int       # SQP steps in the call (1 in steady state)
    feedback_time: float  # wall time from the state to the force (the QP and its data), s
    preparation_time: float  # wall time of the preparation for the next period, s
    step: float           # largest change of a force / knot state in the last SQP step


class NMPCRTI(TrackingMPC):
    """``nmpc``'s problem by real-time iteration (module doc): one Gauss-Newton SQP step per
    period on the condensed QP, preparation (compiled C) and feedback split.

    Attributes (besides :class:`cartpend_control.mpc.tracking.TrackingMPC`'s)
    ----------
    last_solve : RTIInfo     of the last call (None before the first)
    compiled : bool          the preparation runs as compiled C (else CasADi's virtual machine)
    """

    name = "nmpc_rti"
    PARAMS = {
        **PROBLEM_PARAMS,
        "qp_solver": Param("qpoases", "", "dense QP solver of the condensed problem",
                           kind="str", choices=QP_SOLVERS),
        "compiled": Param(True, "", "generate C code of the preparation and compile it with the C "
                          "compiler (cached); false: CasADi's virtual machine", kind="bool"),
        "iterations": Param(1, "", "SQP steps per period (1: real-time iteration)",
                            kind="int", low=1, high=100),
        "initial_iterations": Param(30, "", "most SQP steps at a cold start (the first call, "
                                    "after a fault), at the measured state", kind="int", low=1,
                                    high=1000),
        "identify": Param(False, "", "identify the plant's lumped constants during the swing-up "
                          "(prediction error over windows, cartpend_control.estimation.identify) and predict "
                          "with them", kind="bool"),
        "identify_window": Param(10, "", "control periods per identification window", kind="int",
                                 low=1, high=100),
        "identify_prior": Param(0.3, "", "relative standard deviation of the identification's prior "
                                "(the design plant)", low=0.0, low_open=True),
        "identify_delay": Param(True, "", "with identify: estimate the loop's delay too (prior "
                                "mean: latency; at most one period) and start the problem after it",
                                kind="bool"),
        "identify_delay_sd": Param(lambda p, dt: 0.5 * dt, "s", "standard deviation of the "
                                   "identification's prior on the delay (default: half a period)",
                                   low=0.0, low_open=True),
        "identify_sigma": Param([0.5e-3, 1e-3, 1e-3, 5e-3, 20e-3, 20e-3], "m, rad, rad, m/s, rad/s, rad/s",
                                "standard deviation of the measured state's noise (the "
                                "identification's weights)", kind="vector", length=6, low=0.0,
                                low_open=True),
    }

    def __init__(self, plant: PlantParams, params: Mapping[str, Any], *, dt: float,
                 force_limit: float, rail_length: float | None = None, reference: Reference):
        super().__init__(plant, params, dt=dt, force_limit=force_limit, rail_length=rail_length,
                         reference=reference)
        pr = self.params
        self.compiled = bool(pr["compiled"])
        prepare, feedback = self._build()
        if self.compiled:
            prepare = compile_function(prepare, self.name)
        N, nz = self._N, self._nz
        F = fzeros
        # the solution (feedback's result, the preparation's argument) and the linearisation point
        self._X, self._U = F(6, N + 1), F(N)
        self._Xb, self._Ub = F(6, N + 1), F(N)
        # the reference of the prepared step, and the shift flag
        self._Xr, self._Ur, self._P, self._shift = F(6, N + 1), F(N), F(6, 6), F(1)
        # the condensed QP's data
        self._qp = [F(nz, nz), F(nz), F(nz, 6), F(N, N), F(N, 6), F(N), F(6 * N, N), F(6 * N, 6),
                    F(6 * N), F(nz, 6 * N)]
        self._x0, self._ok, self._step = F(6), F(1), F(1)
        self._dXr, self._dUr = F(6, N), F(N)
        self._K = F(12)
        self._K[:] = self.model_constants
        self._prepare = Buffered(prepare, [self._X, self._U, self._Xr, self._Ur, self._P,
                                            self._shift, self._K], [self._Xb, self._Ub] + self._qp)
        self._bind_feedback(feedback)
        self.estimator = None
        if pr["identify"]:
            delay = pr["latency"] if pr["identify_delay"] else None
            self.estimator = PredictionErrorEstimator(
                plant, dt=self.dt, sigma=pr["identify_sigma"], prior=pr["identify_prior"],
                window=pr["identify_window"], delay=delay, delay_sd=pr["identify_delay_sd"],
                delay_max=self.dt, compiled=self.compiled)
        self.reset(0.0, np.zeros(6))
        self._t0 = None          # until reset() is called, the first call resets at its own t and x

    def _bind_feedback(self, feedback) -> None:
        self._feedback = Buffered(feedback, [self._x0, self._Xb, self._Ub] + self._qp
                                   + [self._dXr, self._dUr], [self._X, self._U, self._ok, self._step])

    # -- the two Functions -----------------------------------------------
    def _build(self):
        import casadi as ca

        N, dt = self._N, self.dt
        rail = math.isfinite(self.rail_half)
        nz = 2 * N if rail else N
        self._nz = nz
        xs, us, ks = ca.SX.sym("x", 6), ca.SX.sym("u"), self._ks

        def f(x, u):                     # the model with its constants an argument (set_model)
            return self._fk(x, u, ks)

        def sensitivities(length):
            xn = rk4_flow(f, xs, us, length)
            return ca.Function("sens", [xs, us, ks], [xn, ca.jacobian(xn, xs), ca.jacobian(xn, us)])

        flow_dt = ca.Function("flow_dt", [xs, us, ks], [rk4_flow(f, xs, us, dt)])
        sens_first = sensitivities(dt)
        sens_rest = sensitivities(float(self.lengths[1]))

        # --- preparation: shift (optional), linearise, condense
        X = ca.MX.sym("X", 6, N + 1)
        U = ca.MX.sym("U", N)
        Xr = ca.MX.sym("Xr", 6, N + 1)
        Ur = ca.MX.sym("Ur", N)
        P = ca.MX.sym("P", 6, 6)
        shift = ca.MX.sym("shift")
        K = ca.MX.sym("K", 12)
        # shifted by one period: knot k (k >= 1) lies dt into the old interval k (intervals 2..N are
        # at least dt long), the last knot dt past the old horizon; the first knot is the old
        # prediction one period ahead (replaced by the measured state in the feedback)
        Xs = flow_dt.map(N + 1)(X, ca.horzcat(U.T, U[N - 1]), K)
        if self._stride == 1:
            Us = ca.vertcat(U[1:], U[N - 1])
        else:
            Us = ca.vertcat(U[1], U[1:])
        Xb = ca.if_else(shift, Xs, X)
        Ub = ca.if_else(shift, Us, U)
        s0 = sens_first(Xb[:, 0], Ub[0], K)
        sm = sens_rest.map(N - 1)(Xb[:, 1:N], Ub[1:].T, K)
        A = [s0[1]] + ca.horzsplit(sm[1], 6)
        B = [s0[2]] + ca.horzsplit(sm[2], 1)
        D = ca.horzcat(s0[0], sm[0]) - Xb[:, 1:]            # shooting defects
        # dx_k = Phi_k dx_0 + G_k du + c_k  (k = 1..N)
        Phi, G, c = ca.MX.eye(6), ca.MX(6, N), ca.MX(6, 1)
        Phis, Gs, cs = [], [], []
        for k in range(N):
            Phi = A[k] @ Phi
            G = A[k] @ G + ca.horzcat(ca.MX(6, k), B[k], ca.MX(6, N - k - 1))
            c = A[k] @ c + D[:, k]
            Phis.append(Phi)
            Gs.append(G)
            cs.append(c)
        Gall, Phall, call = ca.vertcat(*Gs), ca.vertcat(*Phis), ca.vertcat(*cs)
        w = self.lengths / dt
        W = ca.diagcat(*[ca.MX(ca.DM(w[k] * self._Q)) for k in range(1, N)], P)
        E = ca.vec(Xb[:, 1:] - Xr[:, 1:]) + call              # knot errors at du = 0, dx_0 = 0
        WG = W @ Gall
        wR = ca.DM(w * self._R)
        Hu = 2.0 * (Gall.T @ WG + ca.diag(wR))
        gu = 2.0 * (WG.T @ E + wR * (Ub - Ur))
        Gxu = 2.0 * (WG.T @ Phall)
        rows = list(range(0, 6 * N, 6))                      # q1 of knots 1..N
        G1, R1, qc0 = Gall[rows, :], Phall[rows, :], call[rows] + Xb[0, 1:].T
        Gtu = 2.0 * WG.T                                      # d g / d vec(Xr[:, 1:]) = -Gt
        if rail:
            H = ca.diagcat(Hu, ca.MX(ca.DM.eye(N) * _SLACK_HESSIAN))
            g0 = ca.vertcat(gu, ca.DM.ones(N) * self.params["rail_penalty"])
            Gx = ca.vertcat(Gxu, ca.MX(N, 6))
            Gt = ca.vertcat(Gtu, ca.MX(N, 6 * N))
        else:
            H, g0, Gx, Gt = Hu, gu, Gxu, Gtu
        prepare = ca.Function(
            "nmpc_rti_prepare", [X, U, Xr, Ur, P, shift, K],
            [ca.densify(v) for v in (Xb, Ub, H, g0, Gx, G1, R1, qc0, Gall, Phall, call, Gt)],
            ["X", "U", "Xr", "Ur", "P", "shift", "K"],
            ["Xb", "Ub", "H", "g0", "Gx", "G1", "R1", "qc0", "Gall", "Phall", "call", "Gt"])

        # --- feedback: the QP at the new state, and the new solution
        x0 = ca.MX.sym("x0", 6)
        Xb_ = ca.MX.sym("Xb", 6, N + 1)
        Ub_ = ca.MX.sym("Ub", N)
        H_, g0_, Gx_ = ca.MX.sym("H", nz, nz), ca.MX.sym("g0", nz), ca.MX.sym("Gx", nz, 6)
        G1_, R1_, qc0_ = ca.MX.sym("G1", N, N), ca.MX.sym("R1", N, 6), ca.MX.sym("qc0", N)
        Gall_, Phall_ = ca.MX.sym("Gall", 6 * N, N), ca.MX.sym("Phall", 6 * N, 6)
        call_ = ca.MX.sym("call", 6 * N)
        Gt_ = ca.MX.sym("Gt", nz, 6 * N)
        dXr, dUr = ca.MX.sym("dXr", 6 * N), ca.MX.sym("dUr", N)   # reference now - prepared
        dx0 = x0 - Xb_[:, 0]
        g = g0_ + Gx_ @ dx0 - Gt_ @ dXr
        g_u = -2.0 * wR * dUr
        g = g - (ca.vertcat(g_u, ca.MX(N, 1)) if rail else g_u)
        Fl = self.force_limit
        lbu, ubu = -Fl - Ub_, Fl - Ub_
        if rail:
            qc = qc0_ + R1_ @ dx0
            eye = ca.DM.eye(N)
            Amat = ca.vertcat(ca.horzcat(G1_, -eye), ca.horzcat(G1_, eye))
            lbz = ca.vertcat(lbu, ca.DM.zeros(N))
            ubz = ca.vertcat(ubu, ca.DM.ones(N) * ca.inf)
            rh = self.rail_half
            lba = ca.vertcat(ca.DM.ones(N) * -ca.inf, -rh - qc)
            uba = ca.vertcat(rh - qc, ca.DM.ones(N) * ca.inf)
        else:
            Amat = ca.MX(0, nz)
            lbz, ubz, lba, uba = lbu, ubu, ca.MX(0, 1), ca.MX(0, 1)
        qp = {"h": ca.Sparsity.dense(nz, nz), "a": ca.Sparsity.dense(Amat.shape[0], nz)}
        solver = self.params["qp_solver"]
        opts: dict[str, Any] = {"error_on_fail": False}
        if solver == "qpoases":
            opts.update({"printLevel": "none", "sparse": False, "nWSR": 20 * nz})
        self._qpsol = ca.conic("nmpc_rti_qp", solver, qp, opts)
        z = self._qpsol(h=H_, g=g, a=ca.densify(Amat), lbx=lbz, ubx=ubz, lba=lba, uba=uba)["x"]
        du = z[:N]
        dX = Phall_ @ dx0 + Gall_ @ du + call_
        Xn = Xb_ + ca.horzcat(dx0, ca.reshape(dX, 6, N))
        Un = Ub_ + du
        viol = ca.mmax(ca.vertcat(lbz - z, z - ubz))
        if rail:
            Az = Amat @ z
            viol = ca.fmax(viol, ca.mmax(ca.vertcat(Az - uba, lba - Az)))
        finite = ca.mmin(ca.fabs(z) < 1e20)                   # false for NaN and inf
        ok = ca.logic_and(finite, viol <= _FEASIBILITY_TOL)
        step = ca.fmax(ca.norm_inf(du), ca.norm_inf(dX))
        feedback = ca.Function(
            "nmpc_rti_feedback",
            [x0, Xb_, Ub_, H_, g0_, Gx_, G1_, R1_, qc0_, Gall_, Phall_, call_, Gt_, dXr, dUr],
            [Xn, Un, ok, step])
        return prepare, feedback

    # -- identification --------------------------------------------------
    def _variable_latency(self) -> bool:
        return bool(self.params["identify"] and self.params["identify_delay"])

    def set_model(self, constants) -> None:
        """Predict with these twelve lumped constants from the next preparation on."""
        k = np.asarray(constants, dtype=float).reshape(12)
        if not np.all(np.isfinite(k)):
            raise ValueError(f"{self.name}: model constants must be finite, got {k}")
        self.model_constants[:] = k
        self._K[:] = k

    def reset(self, t0: float, x0: np.ndarray) -> None:
        super().reset(t0, x0)
        self._u_history = [0.0, 0.0]        # the forces returned one and two calls ago
        if self.estimator is not None:
            self.estimator.reset()
            self.set_model(self.estimator.design)
            self.set_latency(self.params["latency"])

    def _observe(self, t: float, x: np.ndarray) -> None:
        # the calls' states and times: offline and in lockstep the measured states on the control
        # grid; in real time (the node) the states predicted to when each force acts, at the
        # times of the calls, so that the delay estimated is what is left after the node's own
        # compensation (a driver applying a command at its next physics step, the transport)
        if self.estimator is None or self._balancing:
            return
        if self.estimator.delay0 is not None:
            # the force commanded over the last period (the last one returned): the estimator
            # delays it by its estimate of the loop's delay
            force = self._u_history[1]
        else:
            # the force that acted over the last period: the one returned two calls ago for the
            # first `latency` of it, then the last one (ZOH, one value: the mean)
            a = self.params["latency"] / self.dt
            force = a * self._u_history[0] + (1.0 - a) * self._u_history[1]
        if self.estimator.add(t, x, force):
            self.set_model(self.estimator.constants())
            if self.estimator.delay0 is not None:
                self.set_latency(self.estimator.delay)

    # -- the iteration -----------------------------------------------------
    def _reset_solver(self) -> None:
        self._warm = False
        self._s_prep = self._s_sol = None
        self.last_solve: RTIInfo | None = None

    def _finite(self) -> bool:
        """Are the state and the prepared QP's data finite?  The QP solver must never see a NaN: a
        qpOASES that was handed one kept returning the linearisation point afterwards (seen: every
        later run of a Monte Carlo at the feed-forward alone), so such a solve fails before it."""
        return bool(np.isfinite(self._x0).all() and np.isfinite(self._Ub).all()
                    and all(np.isfinite(a).all() and np.abs(a).max() < DIVERGED for a in self._qp))

    def _prepare_at(self, s: float, shift: bool) -> None:
        j = int(math.floor(s + 1e-9))
        frac = s - j if s - j > 1e-6 else 0.0
        xr, ur, P = self.reference_at(j, frac)
        self._Xr[...] = xr.T
        self._Ur[...] = ur
        self._P[...] = P
        self._shift[0] = 1.0 if shift else 0.0
        self._prepare.call()
        self._s_prep = s

    def _solve(self, x0, xr, ur, P, s: float) -> float:
        u = self._solve_rti(x0, xr, ur, P, s)
        self._u_history = [self._u_history[1], u]         # what the identification feeds on
        return u

    def _solve_rti(self, x0, xr, ur, P, s: float) -> float:
        started = time.perf_counter()
        m = int(round(s - self._s_sol)) if self._warm else 0
        if self._warm and m > int(self._offsets[-1]):
            self._warm = False           # further than the horizon since the last solution
        if not self._warm:
            # cold start: the reference with the measured state first, SQP steps at this state
            X = xr.T.copy()
            X[:, 0] = x0
            self._X[...] = X
            self._U[...] = np.clip(ur, -self.force_limit, self.force_limit)
            self._prepare_at(s, shift=False)
            steps = int(self.params["initial_iterations"])
        else:
            if m <= 0:
                # the same step again (or an earlier one): linearise the last solution, unshifted
                self._prepare_at(s, shift=False)
            else:
                # m periods since the last solution (the node's call times jitter about its grid):
                # the preparation shifted it by one, shift it by the others
                for _ in range(m - 1):
                    self._X[...] = self._Xb
                    self._U[...] = self._Ub
                    self._prepare_at(s, shift=True)
            steps = int(self.params["iterations"])
        # the reference now against the prepared one (nonzero off the grid: a realtime state's
        # time jitters about the control grid): a correction of the gradient, exact in the QP but
        # for the terminal weight, which stays the prepared one
        self._dXr[...] = xr[1:].T - self._Xr[:, 1:]
        self._dUr[...] = ur - self._Ur
        self._x0[...] = x0
        ok, done, step = True, 0, math.nan
        for it in range(steps):
            if it > 0:
                self._prepare_at(s, shift=False)
                self._dXr[...] = 0.0
                self._dUr[...] = 0.0
            try:
                if not self._finite():
                    raise RuntimeError("non-finite or diverged QP data")
                self._step[0] = math.nan
                self._feedback.call()
                if math.isnan(self._step[0]):
                    # the Function wrote nothing: its QP solver's memory is broken (seen after
                    # qpOASES met data of 1e18); a new QP solver and feedback Function
                    self._bind_feedback(self._build()[1])
                    raise RuntimeError("the feedback did not run")
            except RuntimeError:
                # the QP solver refuses ill-posed data (a non-finite bound or gradient: the
                # linearisation point's RK4 prediction diverged, e.g. arms spinning far from the
                # reference): a failed solve like any other
                ok = False
                done += 1
                break
            done += 1
            step = float(self._step[0])
            if not self._ok[0]:
                ok = False
                break
            if not self._warm and step < _CONVERGED_STEP:
                break
        fed = time.perf_counter()
        if ok:
            u = float(self._U[0])
            self._warm = True
            self._failures_in_row = 0
            self._message = ""
        else:
            self.solver_failures += 1
            self._failures_in_row += 1
            solver = self.params["qp_solver"]
            if not self._warm or self._failures_in_row >= self.params["max_failures"] \
                    or not math.isfinite(float(self._Ub[0])):
                self._phase = "fault"
                self._message = (f"QP ({solver}) failed ({self._failures_in_row} failed solve(s) "
                                 f"in a row, {self.name}.max_failures = "
                                 f"{self.params['max_failures']}): 0 N")
                self._reset_solver()
                self.last_solve = RTIInfo(False, done, fed - started, 0.0, step)
                return 0.0
            self._message = (f"QP ({solver}) failed: the previous solution's force for this "
                             f"period ({self._failures_in_row} failed solve(s) in a row)")
            # the shifted previous solution stands as this period's solution
            self._X[...] = self._Xb
            self._X[:, 0] = x0
            self._U[...] = self._Ub
            u = float(self._Ub[0])
        self.prediction = self._X.T.copy()
        self.plan = self._U.copy()
        # preparation for the next period: the solution shifted by one period, at step j + 1
        self._s_sol = s
        self._prepare_at(s + 1.0, shift=True)
        done_at = time.perf_counter()
        self.last_solve = RTIInfo(ok, done, fed - started, done_at - fed, step)
        return u
