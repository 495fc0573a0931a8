"""Output-error identification of plant parameters from logs, with Fisher intervals.

Free parameters are log-factors on the model's values, p = p_model exp(z). Every log is
fitted by multiple shooting: the states at every row (for long logs, at every
:data:`SHOOTING_ROWS`-th row and the last: :data:`NODE_BUDGET`) are unknown nodes, each
row's state follows from its interval's node by RK4 steps of the plant (the row's voltage
held), the nodes are tied by equality constraints, and the objective is the sum of squared
residuals of the measured columns at every row, each divided by its noise variance. The
step and its Jacobian are compiled C (cached per structure, free set and fixed values),
the intervals run on every core. IPOPT solves it with exact first derivatives and the
generalised Gauss-Newton Hessian (the residuals' J'J, without the constraints' curvature).
The noise SD of each column is first guessed from the data's second differences, then
estimated from the residuals; the fit is redone (twice at most, the same NLP with new
weights) while a weight changes by more than a factor 2. No SD is taken below 1e-6 of its
column's spread (exact data).

Uncertainty is the Gauss-Newton Fisher information of z at the optimum with every node
marginalised (one sparse factorisation of the shooting problem's KKT matrix, so an arm whose
open loop is unstable over the log does not overflow it); intervals are exp(z +- 1.96 sd)
(positive, asymmetric in p). Free values are bounded to a factor :data:`FACTOR_BOUND` of
the model's (what keeps an unidentifiable fit finite). A Fisher matrix whose scaled smallest
eigenvalue is below :data:`RANK_TOL` of its largest is rank deficient: the eigenvectors
there are reported as unidentifiable combinations of log-parameters. Where the Fisher
matrix at the starting values is already rank deficient (a structural symmetry, e.g. km, R
and L of a joint without a current measurement), the fit holds those combinations at the
model's values (a penalty of weight :data:`HOLD_WEIGHT`).
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from fracjoint.codegen.build import QUICK, compiled_with_jacobian
from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant, rk4_step
from fracjoint.derive.errors import InputError
from fracjoint.derive.model import ACTUATOR_KEYS, LINK_KEYS

from ..core.logs import Log

RANK_TOL = 1e-9
FACTOR_BOUND = 100.0  # a free value stays within this factor of the model's
SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
FREE_ACTUATOR = tuple(k for k in ACTUATOR_KEYS if k != "v_max")
Z95 = 1.959963984540054
#: Shooting nodes: one at every row while the logs have at most NODE_BUDGET states in all
#: (the robust form: a measured state is an unknown, its residual linear); beyond, one every
#: SHOOTING_ROWS rows, so the KKT system stays small (MUMPS' ordering of the Panda's 10 s log
#: with a node at every row, 350 000 states, ran past 10 minutes). Intervals are less robust
#: where states go unmeasured: a two-joint fit from q alone diverged with 3 rows per node.
NODE_BUDGET = 120_000
SHOOTING_ROWS = 10
HOLD_WEIGHT = 1e4  # the fit's weight on a held combination (the data's is about 1)


@dataclass(frozen=True)
class Param:
    """One free value: model section, key and joint (``actuators.K[0]``)."""

    section: str
    key: str
    joint: int

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}[{self.joint}]"


def parse_params(model, texts: list[str], free: bool = True) -> list[Param]:
    """Parameters from their names: ``Jm`` (every joint), ``K[1]`` or ``links.m[0]``.

    Parameters
    ----------
    model : Model or SpatialModel
        The model whose values they are.
    texts : list of str
        The names; a bad one is an InputError naming it.
    free : bool
        Whether they are to be fitted: a free value must start positive (the fit is in
        log p).

    Returns
    -------
    list of Param
        Without repeats, in the order named.
    """
    keys = {("actuators", k) for k in FREE_ACTUATOR}
    if model.structure.kind == "planar":
        keys |= {("links", k) for k in LINK_KEYS}
    out: list[Param] = []
    for text in texts:
        head, _, index = text.strip().partition("[")
        section, _, key = head.rpartition(".")
        match = [s for s, k in keys if k == key and section in ("", s)]
        joints = range(model.n)
        if index:
            joints = [int(index[:-1])] if index[:-1].isdigit() and index.endswith("]") else []
        if not match or any(j >= model.n for j in joints) or not joints:
            raise InputError("command line", text, "an actuator key (Jm, Bm, K, km, R, L, kb) "
                             "or, planar, a link key (links.l, lc, m, I), with an optional "
                             f"joint index [0..{model.n - 1}]")
        out += [Param(match[0], key, j) for j in joints if Param(match[0], key, j) not in out]
    for par in out if free else ():
        if getattr(model, par.key)[par.joint] <= 0:
            raise InputError(model.source, par.name, "a positive starting value (free values "
                             "are log-parametrised; fix it with --fixed instead)",
                             getattr(model, par.key)[par.joint])
    return out


def with_values(model, params: list[Param], values) -> object:
    """A model with some values replaced.

    Parameters
    ----------
    model : Model or SpatialModel
        The model.
    params : list of Param
        Where the values go.
    values : sequence of float
        One per parameter.

    Returns
    -------
    Model or SpatialModel
        ``model`` with ``values`` at ``params``.
    """
    changes: dict[str, list[float]] = {}
    for par, v in zip(params, values, strict=True):
        changes.setdefault(par.key, list(getattr(model, par.key)))[par.joint] = float(v)
    return model.replace(**changes)


@dataclass
class Identification:
    """The fit: estimates, uncertainty, noise and residual figures (see :meth:`to_json`)."""

    model: object
    params: list[Param]
    estimate: np.ndarray
    sd_log: np.ndarray  # SD of log p; NaN where unidentifiable
    correlation: np.ndarray
    noise: dict[str, float]
    fit: dict[str, dict[str, float]]
    nullspace: list[dict[str, float]]
    iterations: int
    wall_s: float
    start: np.ndarray  # the model's values
    status: str  # IPOPT's return status
    traces: list[dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]  # per log: column ->
    # (t, measured, fitted), the fitted signal from the estimates (the report's figures)

    @property
    def identifiable(self) -> bool:
        return not self.nullspace

    def warnings(self) -> list[str]:
        at_bound = [p.name for p, z in zip(self.params, np.log(self.estimate / self.start),
                                          strict=True) if abs(z) > 0.999 * np.log(FACTOR_BOUND)]
        return ([f"IPOPT ended with {self.status}: the estimates are not a converged fit"]
                * (self.status not in SOLVED)
                + [f"at the bound (a factor {FACTOR_BOUND:g} from the model's value): "
                   + ", ".join(at_bound)] * bool(at_bound)) + [
            f"not identifiable from these data: the combination "
            f"{' + '.join(f'{c:+.3g} log {k}' for k, c in d.items())} (a direction the "
            f"data do not see; fix some of these or measure more)" for d in self.nullspace]

    def ci95(self) -> np.ndarray:
        return self.estimate[:, None] * np.exp(np.outer(self.sd_log, [-Z95, Z95]))

    def to_json(self) -> dict:
        def num(v: float):
            return None if not np.isfinite(v) else float(v)

        ci = self.ci95()
        return {"parameters": {p.name: {"estimate": float(e), "std": num(e * s),
                                        "sd_log": num(s), "ci95": [num(ci[i, 0]), num(ci[i, 1])]}
                               for i, (p, e, s) in enumerate(zip(self.params, self.estimate,
                                                                 self.sd_log, strict=True))},
                "correlation": {"names": [p.name for p in self.params],
                                "matrix": [[num(v) for v in row] for row in self.correlation]},
                "noise": self.noise, "fit": self.fit, "identifiable": self.identifiable,
                "warnings": self.warnings(), "nullspace": self.nullspace,
                "iterations": self.iterations, "wall_s": self.wall_s}


def slowest_time_constant(model) -> float:
    """The actuators' slowest time constant: a log shorter than this cannot show the
    actuator respond.

    Parameters
    ----------
    model : Model or SpatialModel
        Its actuator values.

    Returns
    -------
    float
        The largest of L/R (electrical) and Jm/Bm (mechanical) over the joints, in seconds.
    """
    return float(max(np.max(np.asarray(model.L) / np.asarray(model.R)),
                     np.max(np.asarray(model.Jm) / np.asarray(model.Bm))))


def identify(model, logs: list[Log], params: list[Param]) -> Identification:
    """Fit some of a model's values to logs (output error; see the module docstring).

    Parameters
    ----------
    model : Model or SpatialModel
        The starting values, and the values held fixed.
    logs : list of Log
        Experiments fitted together; one shorter than :func:`slowest_time_constant` is
        refused (InputError on its ``t``).
    params : list of Param
        The free values (:func:`parse_params`).

    Returns
    -------
    Identification
        Estimates, Fisher standard errors, correlations, noise, fit, warnings.
    """
    tau = slowest_time_constant(model)
    for log in logs:
        if log.t[-1] - log.t[0] < tau:
            raise InputError(log.source, f"t (line {log.t.size + 1})", "a log at least as long "
                             f"as the actuators' slowest time constant, {tau:.3g} s (L/R or "
                             "Jm/Bm)", f"{log.t[-1] - log.t[0]:.3g} s")
    start = time.perf_counter()
    problem = _Problem(model, logs, params)
    sigma = {c: _noise_guess(y) for log in logs for c, y in log.measured.items()}
    problem.pinned = _uncertainty(problem.fisher(problem.nodes(problem.x_sim), sigma), [])[3]
    w, iters = problem.solve(sigma, problem.nodes(problem.x_init))
    for _ in range(2):
        new = problem.noise(w)
        exact = all(new[c] == _noise_floor(y) for log in logs for c, y in log.measured.items())
        if exact or all(0.5 < new[c] / sigma[c] < 2 for c in sigma):
            break
        sigma = new
        w, it = problem.solve(sigma, w)
        iters += it
    sigma = problem.noise(w)
    z = w[: len(params)]
    estimate = problem.p_free0 * np.exp(z)
    fisher = problem.fisher(w, sigma)
    sd, corr, null, _ = _uncertainty(fisher, [p.name for p in params])
    return Identification(with_values(model, params, estimate), params, estimate, sd, corr,
                          sigma, problem.fit(w), null, iters, time.perf_counter() - start,
                          problem.p_free0, problem.status, problem.traces(w))


def _noise_guess(y: np.ndarray) -> float:
    """White noise's SD from second differences (a smooth signal's are far smaller)."""
    d2 = np.diff(y, 2)
    mad = np.median(np.abs(d2 - np.median(d2))) * 1.4826
    return max(float(mad / np.sqrt(6)), _noise_floor(y))


def _noise_floor(y: np.ndarray) -> float:
    """The smallest SD a column is given (exact data): 1e-6 of its spread."""
    return 1e-6 * max(float(np.std(y)), 1e-12)


class _Problem:
    """The multiple-shooting NLP over w = [z, the nodes of every log], built once; the noise
    SDs (weights) and the held combinations are its parameters, so a refit reuses it."""

    def __init__(self, model, logs: list[Log], params: list[Param]):
        self.logs, n = logs, model.n
        self.nx, self.nz = layout.state(n).size, len(params)
        lay_p, self.lay_x = layout.plant_params(model.structure), layout.state(n)
        idx = [lay_p.index(p.key, p.joint) for p in params]
        self.p_free0 = model.params()[idx]
        self.step = _compiled_step(model, idx)
        self.rows = [[(c, self.lay_x.index(c.rsplit("_", 1)[0], int(c.rsplit("_", 1)[1]) - 1))
                      for c in log.measured] for log in logs]
        self.columns = [(li, c, r) for li, rows in enumerate(self.rows) for c, r in rows]
        self.total = sum(y.size for log in logs for y in log.measured.values())  # residuals
        self.pinned = np.zeros((self.nz, 0))  # null directions of z held at 0 in the fit
        self.x_sim: list[np.ndarray] = []  # the simulations from the model's values
        self.x_init = [self._initial_states(li, log) for li, log in enumerate(logs)]
        states = self.nx * sum(log.t.size for log in logs)
        self.interval = 1 if states <= NODE_BUDGET else SHOOTING_ROWS
        self.node_rows = [np.r_[0:log.t.size - 1:self.interval, log.t.size - 1] for log in logs]
        self._build()

    def _initial_states(self, li: int, log: Log) -> np.ndarray:
        """A simulation with the model's values from the measured first row (kept in
        ``x_sim``), the measured columns then replaced by the measurements (nx x N)."""
        x0 = np.zeros(self.nx)
        for c, r in self.rows[li]:
            x0[r] = log.measured[c][0]
        run = self.step.mapaccum(log.t.size - 1)
        xs = np.column_stack([x0, np.array(run(x0, log.u[:-1].T, np.zeros(self.nz), log.dt))])
        if not np.all(np.isfinite(xs)):
            xs = np.tile(x0[:, None], (1, log.t.size))
        self.x_sim.append(xs.copy())
        for c, r in self.rows[li]:
            xs[r] = log.measured[c]
        return xs

    def nodes(self, states: list[np.ndarray]) -> np.ndarray:
        """w at z = 0 from every row's states (one nx x N array per log)."""
        return np.concatenate([np.zeros(self.nz), *(x[:, rows].ravel(order="F")
                                                    for x, rows in zip(states, self.node_rows,
                                                                       strict=True))])

    def _shoot(self, log: Log, X, z):
        """Every row's states from the nodes X (every ``interval``-th row and the last)."""
        full, rest = divmod(log.t.size - 1, self.interval)
        U, parts = log.u[:-1].T, [X[:, 0]]
        if full:
            run = self.step.mapaccum(self.interval).map(full, "thread", os.cpu_count() or 1)
            parts.append(run(X[:, :full], U[:, :full * self.interval], z, log.dt))
        if rest:
            parts.append(self.step.mapaccum(rest)(X[:, full], U[:, full * self.interval:], z,
                                                  log.dt))
        return ca.horzcat(*parts)

    def _build(self) -> None:
        """The NLP: f = 1/2 sum_c (weight_c sum_rows e^2) + 1/2 |P z|^2, g = the nodes'
        defects; the generalised Gauss-Newton Hessian J'J of the scaled residuals, without
        the constraints' curvature (the fit's residuals are small)."""
        nx, nz = self.nx, self.nz
        self.size = nz + sum(nx * rows.size for rows in self.node_rows)
        w = ca.MX.sym("w", self.size)
        weight = ca.MX.sym("weight", len(self.columns))
        hold = ca.MX.sym("hold", nz, nz)  # rows: held combinations of z (scaled), else 0
        z, at, states, g, e = w[:nz], nz, [], [], []
        for log, rows in zip(self.logs, self.node_rows, strict=True):
            X = ca.reshape(w[at: at + nx * rows.size], nx, rows.size)
            at += nx * rows.size
            states.append(self._shoot(log, X, z))
            g.append(ca.vec(X[:, 1:] - states[-1][:, rows[1:]]))
        for k, (li, c, r) in enumerate(self.columns):
            e.append(ca.sqrt(weight[k]) * (states[li][r, :].T - self.logs[li].measured[c]))
        e = ca.vertcat(*e)
        jr = ca.jacobian(e, w)
        gauss_newton = ca.mtimes(jr.T, jr)
        held = ca.mtimes(hold.T, hold)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ca.vertcat(*g).numel())
        pz = ca.vertcat(weight, ca.vec(hold))
        hess = ca.Function("ggn_hessian", [w, pz, lam_f, lam_g],
                           [lam_f * ca.triu(ca.diagcat(held, ca.MX(self.size - nz,
                                                                   self.size - nz))
                                            + gauss_newton)],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        nlp = {"x": w, "p": pz, "f": 0.5 * (ca.sumsqr(e) + ca.sumsqr(hold @ z)),
               "g": ca.vertcat(*g)}
        opts = {"print_time": False, "hess_lag": hess,
                "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-10, "max_iter": 100,
                          "mu_strategy": "adaptive"}}
        self.solver = ca.nlpsol("identify", "ipopt", nlp, opts)
        self._residual_jacobian = ca.Function("residual_jacobian", [w, pz], [jr])
        self._states = ca.Function("states", [w], states)

    def _parameters(self, sigma: dict[str, float], scale: float) -> np.ndarray:
        """The NLP's parameters: weights 1/(scale sigma^2), the held combinations."""
        hold = np.zeros((self.nz, self.nz))
        if self.pinned.size:
            basis = self.pinned / np.linalg.norm(self.pinned, axis=0)
            hold[: basis.shape[1]] = HOLD_WEIGHT * basis.T
        weights = [1 / (scale * sigma[c] ** 2) for _, c, _ in self.columns]
        return np.concatenate([weights, hold.ravel(order="F")])

    def solve(self, sigma: dict[str, float], w0: np.ndarray) -> tuple[np.ndarray, int]:
        bound = np.full(self.size, np.inf)
        bound[: self.nz] = np.log(FACTOR_BOUND)
        sol = self.solver(x0=w0, p=self._parameters(sigma, self.total), lbg=0, ubg=0, lbx=-bound,
                          ubx=bound)
        stats = self.solver.stats()
        self.status = stats["return_status"]
        w = np.array(sol["x"]).ravel()
        if not np.all(np.isfinite(w)):
            raise InputError(self.logs[0].source, "data", "logs the model can fit (IPOPT: "
                             f"{self.status}); check the voltages' columns and units")
        return w, int(stats["iter_count"])

    def states(self, w: np.ndarray) -> list[np.ndarray]:
        """Every row's states, per log, from w."""
        return [np.array(x) for x in self._states.call([w])]

    def _residuals(self, w: np.ndarray):
        states = self.states(w)
        for li, c, r in self.columns:
            yield self.logs[li], c, self.logs[li].measured[c] - states[li][r]

    def traces(self, w: np.ndarray) -> list[dict]:
        """Per log: column -> (t, measured, fitted)."""
        out = [{} for _ in self.logs]
        for log, c, e in self._residuals(w):
            out[self.logs.index(log)][c] = (log.t, log.measured[c], log.measured[c] - e)
        return out

    def noise(self, w: np.ndarray) -> dict[str, float]:
        """Each column's noise SD from its residuals (degrees of freedom shared by size)."""
        dof = self.nz + self.nx * len(self.logs)
        return {c: max(float(np.sqrt(np.sum(e**2) / (e.size * (1 - dof / self.total)))),
                       _noise_floor(log.measured[c]))
                for log, c, e in self._residuals(w)}

    def fit(self, w: np.ndarray) -> dict[str, dict[str, float]]:
        out = {}
        for log, c, e in self._residuals(w):
            y = log.measured[c]
            tss = float(np.sum((y - y.mean()) ** 2))
            out[c] = {"rms": float(np.sqrt(np.mean(e**2))),
                      "r2": float(1 - np.sum(e**2) / tss) if tss > 0 else float("nan")}
        return out

    def fisher(self, w: np.ndarray, sigma: dict[str, float]) -> np.ndarray:
        """Gauss-Newton information of z at w, every node marginalised, as a sum of squares
        R'R: column k of R holds the residuals' change when z_k moves by one and the nodes
        follow at least squares on the linearised defects (one sparse KKT factorisation; no
        product of step Jacobians along the log, which an unstable arm makes overflow, and
        a structural null direction stays null to rounding squared)."""
        p = self._parameters(sigma, 1.0)
        jr = _sparse(self._residual_jacobian(w, p))
        g = _sparse(self.solver.get_function("nlp_jac_g")(w, p)[1])
        nz = self.nz
        jz, jx, gz, gx = jr[:, :nz], jr[:, nz:], g[:, :nz], g[:, nz:]
        kkt = scipy.sparse.bmat([[jx.T @ jx, gx.T], [gx, None]], "csc")
        rhs = scipy.sparse.vstack([jx.T @ jz, gz]).toarray()
        follow = -scipy.sparse.linalg.splu(kkt).solve(rhs)[: jx.shape[1]]
        r = jz.toarray() + jx @ follow
        return r.T @ r


def _sparse(m: ca.DM) -> scipy.sparse.csc_matrix:
    sp = m.sparsity()
    return scipy.sparse.csc_matrix((np.array(m.nonzeros()), sp.row(), sp.colind()),
                                   shape=m.shape)


def _compiled_step(model, free: list[int]) -> ca.Function:
    """One RK4 step of the plant (x, u, z, h) -> x_next with p = p_model exp(z) at ``free``,
    compiled with its Jacobian. The free values' starting values are an input of the C, the
    fixed ones constants in it (symbolic, a 7-joint robot's link values would make its 9 MB
    of C 15 MB and its compile several times longer), so the library is cached per structure,
    free set and fixed values."""
    n, plant = model.n, derive_plant(model.structure)
    nx, nz, values = layout.state(n).size, len(free), model.params()
    sel = np.zeros((values.size, nz))
    sel[free, range(nz)] = 1.0
    fixed = values.copy()
    fixed[free] = 0.0
    x, u, z, start, h = (ca.SX.sym(k, m) for k, m in (("x", nx), ("u", n), ("z", nz),
                                                      ("start", nz), ("h", 1)))
    p = ca.DM(fixed) + ca.DM(sel) @ (start * ca.exp(z))
    xn = rk4_step(plant.ode)(x, u, p, ca.SX.zeros(n), h)
    digest = hashlib.sha1(sel.tobytes() + fixed.tobytes()).hexdigest()[:8]
    name = f"fj_identify_{model.structure.kind}{n}_{digest}"
    compiled = compiled_with_jacobian(ca.Function(name, [x, u, z, start, h], [xn]), QUICK)
    xm, um, zm, hm = (ca.MX.sym(k, m) for k, m in (("x", nx), ("u", n), ("z", nz), ("h", 1)))
    return ca.Function("step", [xm, um, zm, hm], [compiled(xm, um, zm, values[free], hm)])


def _uncertainty(schur: np.ndarray, names: list[str]):
    """From the information of z: SDs (NaN where unidentifiable), their correlation, the
    null directions by name (``names``) and as the columns of a matrix."""
    nz = schur.shape[0]
    d = np.sqrt(np.maximum(np.diag(schur), 1e-300))
    vals, vecs = np.linalg.eigh(schur / np.outer(d, d))
    small = vals < RANK_TOL * vals.max()
    null, basis = [], vecs[:, small] / d[:, None]
    for v in vecs[:, small].T:
        v = v / d
        v = v / np.abs(v).max()
        null.append({name: float(round(c, 4))
                     for name, c in zip(names, v, strict=False) if abs(c) > 0.05})
    inv = (vecs[:, ~small] / vals[~small]) @ vecs[:, ~small].T / np.outer(d, d)
    sd = np.sqrt(np.maximum(np.diag(inv), 0))
    touched = np.abs(vecs[:, small]).max(axis=1) > 1e-3 if small.any() else np.zeros(nz, bool)
    sd[touched] = np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = inv / np.outer(sd, sd)
    np.fill_diagonal(corr, 1.0)
    return sd, corr, null, basis
