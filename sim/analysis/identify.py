"""Output-error identification of plant parameters from logs, with Fisher intervals.

Free parameters are log-factors on the model's values, p = p_model exp(z). Every log is
fitted by multiple shooting with a node at every row: the states X_k are unknowns tied by
one RK4 step of the plant per row (the row's voltage held), and the objective is the sum
of squared residuals of the measured columns, each divided by its noise variance. IPOPT
solves it with CasADi's exact first derivatives and the generalised Gauss-Newton Hessian
(the objective's, without the constraints' curvature). The noise SD of each column is first guessed
from the data's second differences, then estimated from the residuals; the fit is redone
(twice at most) while a weight changes by more than a factor 2. No SD is taken below 1e-6
of its column's spread (exact data).

Uncertainty is the Gauss-Newton Fisher information at the optimum, of z and every log's
initial state, from single-shooting sensitivities along the fitted trajectory. The
parameters' covariance is the z block of its inverse (the initial states marginalised);
intervals are exp(z +- 1.96 sd) (positive, asymmetric in p). Free values are bounded to a
factor :data:`FACTOR_BOUND` of the model's (what keeps an unidentifiable fit finite).
A Fisher matrix whose scaled smallest eigenvalue is below :data:`RANK_TOL` of its largest
is rank deficient: the eigenvectors there are reported as unidentifiable combinations of
log-parameters. Where the Fisher matrix at the starting values is already rank deficient
(a structural symmetry, e.g. km, R and L of a joint without a current measurement), the fit
holds those combinations at the model's values.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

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
    w0 = np.concatenate([np.zeros(len(params)), *(x.ravel(order="F") for x in problem.x_init)])
    at_start = np.concatenate([np.zeros(len(params)), *(x.ravel(order="F")
                                                        for x in problem.x_sim)])
    problem.pinned = _uncertainty(problem.fisher(at_start, sigma), len(params), [])[3]
    w, iters = problem.solve(sigma, w0)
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
    sd, corr, null, _ = _uncertainty(fisher, len(params), [p.name for p in params])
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
    """The multiple-shooting NLP over [z, X of every log], and what is evaluated at w."""

    def __init__(self, model, logs: list[Log], params: list[Param]):
        self.ca, self.model, self.logs, self.params = ca, model, logs, params
        n, plant = model.n, derive_plant(model.structure)
        self.nx, self.nz = layout.state(n).size, len(params)
        lay_p, self.lay_x = layout.plant_params(model.structure), layout.state(n)
        idx = [lay_p.index(p.key, p.joint) for p in params]
        self.p_free0 = model.params()[idx]
        sel = np.zeros((lay_p.size, self.nz))
        sel[idx, range(self.nz)] = 1.0
        x, u, z = ca.SX.sym("x", self.nx), ca.SX.sym("u", n), ca.SX.sym("z", self.nz)
        p = ca.DM(model.params()) * ca.exp(ca.DM(sel) @ z)
        h = ca.SX.sym("h")
        xn = rk4_step(plant.ode)(x, u, p, ca.SX.zeros(n), h)
        self.step = ca.Function("F", [x, u, z, h], [xn])
        self.sens = ca.Function("dF", [x, u, z, h], [ca.jacobian(xn, x), ca.jacobian(xn, z)])
        self.rows = [[(c, self.lay_x.index(c.rsplit("_", 1)[0], int(c.rsplit("_", 1)[1]) - 1))
                      for c in log.measured] for log in logs]
        self.x_sim: list[np.ndarray] = []  # the simulations from the model's values
        self.x_init = [self._initial_nodes(log) for log in logs]
        self.pinned = np.zeros((self.nz, 0))  # null directions of z held at 0 in the fit

    def _initial_nodes(self, log: Log) -> np.ndarray:
        """A simulation with the model's values from the measured first row (kept in
        ``x_sim``), the measured columns then replaced by the measurements (nx x N)."""
        x0 = np.zeros(self.nx)
        for c, r in self.rows[self.logs.index(log)]:
            x0[r] = log.measured[c][0]
        run = self.step.mapaccum(log.t.size - 1)
        xs = np.column_stack([x0, np.array(run(x0, log.u[:-1].T, np.zeros(self.nz), log.dt))])
        if not np.all(np.isfinite(xs)):
            xs = np.tile(x0[:, None], (1, log.t.size))
        self.x_sim.append(xs.copy())
        for c, r in self.rows[self.logs.index(log)]:
            xs[r] = log.measured[c]
        return xs

    def _split(self, w):
        out, at = [], self.nz
        for log in self.logs:
            out.append(w[at: at + self.nx * log.t.size].reshape((self.nx, log.t.size), order="F")
                       if isinstance(w, np.ndarray) else
                       self.ca.reshape(w[at: at + self.nx * log.t.size], self.nx, log.t.size))
            at += self.nx * log.t.size
        return out

    def solve(self, sigma: dict[str, float], w0: np.ndarray) -> tuple[np.ndarray, int]:
        ca = self.ca
        size = self.nz + sum(self.nx * log.t.size for log in self.logs)
        w = ca.MX.sym("w", size)
        z, f, g = w[: self.nz], 0, []
        total = sum(y.size for log in self.logs for y in log.measured.values())
        for log, rows, X in zip(self.logs, self.rows, self._split(w), strict=True):
            m = self.step.map(log.t.size - 1)
            g.append(ca.vec(X[:, 1:] - m(X[:, :-1], log.u[:-1].T, z, log.dt)))
            for c, r in rows:
                f += ca.sumsqr((X[r, :].T - log.measured[c]) / sigma[c]) / (2 * total)
        if len(self.pinned):  # combinations the data cannot see stay at the model's values
            g.append(ca.DM(self.pinned.T) @ z)
        opts = {"print_time": False, "hess_lag": self._hessian(w, sigma, total),
                "ipopt": {"print_level": 0, "sb": "yes", "tol": 1e-12, "max_iter": 100}}
        solver = ca.nlpsol("identify", "ipopt", {"x": w, "f": f, "g": ca.vertcat(*g)}, opts)
        bound = np.full(size, np.inf)
        bound[: self.nz] = np.log(FACTOR_BOUND)
        sol = solver(x0=w0, lbg=0, ubg=0, lbx=-bound, ubx=bound)
        stats = solver.stats()
        self.status = stats["return_status"]
        w = np.array(sol["x"]).ravel()
        if not np.all(np.isfinite(w)):
            raise InputError(self.logs[0].source, "data", "logs the model can fit (IPOPT: "
                             f"{self.status}); check the voltages' columns and units")
        return w, int(stats["iter_count"])

    def _hessian(self, w, sigma: dict[str, float], total: int):
        """The generalised Gauss-Newton Hessian: the objective's (constant, diagonal), without
        the constraints' curvature (the fit's residuals are small)."""
        ca = self.ca
        diag, at = np.zeros(w.numel()), self.nz
        for log, rows in zip(self.logs, self.rows, strict=True):
            for c, r in rows:
                diag[at + r: at + self.nx * log.t.size: self.nx] = 1 / (sigma[c] ** 2 * total)
            at += self.nx * log.t.size
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", w.numel() - self.nz - self.nx * len(self.logs)
                          + self.pinned.shape[1])
        hess = lam_f * ca.DM(ca.Sparsity.diag(w.numel()), diag)
        return ca.Function("ggn_hessian", [w, ca.MX.sym("p", 0), lam_f, lam_g], [hess],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])

    def _residuals(self, w: np.ndarray):
        for log, rows, X in zip(self.logs, self.rows, self._split(w), strict=True):
            for c, r in rows:
                yield log, c, log.measured[c] - X[r]

    def traces(self, w: np.ndarray) -> list[dict]:
        """Per log: column -> (t, measured, fitted)."""
        out = [{} for _ in self.logs]
        for log, c, e in self._residuals(w):
            out[self.logs.index(log)][c] = (log.t, log.measured[c], log.measured[c] - e)
        return out

    def noise(self, w: np.ndarray) -> dict[str, float]:
        """Each column's noise SD from its residuals (degrees of freedom shared by size)."""
        total = sum(y.size for log in self.logs for y in log.measured.values())
        dof = self.nz + self.nx * len(self.logs)
        return {c: max(float(np.sqrt(np.sum(e**2) / (e.size * (1 - dof / total)))),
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
        """Gauss-Newton information of [z, x0 of each log] along the fitted trajectories."""
        nz, nx = self.nz, self.nx
        size = nz + nx * len(self.logs)
        info = np.zeros((size, size))
        z = w[:nz]
        for li, (log, rows, X) in enumerate(zip(self.logs, self.rows, self._split(w),
                                                strict=True)):
            N = log.t.size
            A, B = self.sens.map(N - 1)(X[:, :-1], log.u[:-1].T, z, log.dt)
            A = np.array(A).reshape(nx, nx, N - 1, order="F").transpose(2, 0, 1)
            B = np.array(B).reshape(nx, nz, N - 1, order="F").transpose(2, 0, 1)
            cols = [*range(nz), *range(nz + li * nx, nz + (li + 1) * nx)]
            S = np.zeros((N, nx, nz + nx))
            S[0, :, nz:] = np.eye(nx)
            for k in range(N - 1):
                S[k + 1] = A[k] @ S[k]
                S[k + 1, :, :nz] += B[k]
            block = sum(S[:, r, :].T @ S[:, r, :] / sigma[c] ** 2 for c, r in rows)
            info[np.ix_(cols, cols)] += block
        return info


def _uncertainty(info: np.ndarray, nz: int, names: list[str]):
    """SDs of z (NaN where unidentifiable), their correlation, the null directions by name
    (``names``) and as the columns of a matrix."""
    xx = info[nz:, nz:]
    schur = info[:nz, :nz] - info[:nz, nz:] @ np.linalg.pinv(xx, rcond=1e-14) @ info[nz:, :nz]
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
