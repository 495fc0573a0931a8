"""`fracjoint operator`: a sampled fractional operator against the exact operator.

Three checks, each written as CSV and PNG: the step response of D^α against
t^(-α)/Γ(1-α); the relaxation y + K D^α y = 1 against its Mittag-Leffler closed form; and
the frequency response against (jω)^α (the continuous filter for rational methods, the
sampled operator for Grünwald–Letnikov).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import InputError
from fracjoint.derive.methods import METHODS, make_operator
from fracjoint.derive.operators import FilterOperator, OperatorSpec, SOEOperator
from fracjoint.derive.rational import DISCRETIZATIONS

from ..core.io import save_figure, write_csv


@dataclass(frozen=True)
class OperatorCase:
    """One inspection: method, order α and the sampling/relaxation settings."""

    method: str
    alpha: float
    spec: OperatorSpec
    dt: float = 1e-3
    T: float = 10.0
    K: float = 1.0


def check_case(case: OperatorCase, source: str = "command line", keys: dict | None = None
               ) -> None:
    """Validate a case; an :class:`InputError` names the offending option."""
    keys = {"method": "--method", "alpha": "--alpha", "band": "--band", "order": "--order",
            "dt": "--dt", "T": "--T", "K": "--K", "memory": "--memory",
            "discretization": "--discretization"} | (keys or {})
    spec = case.spec

    def need(ok: bool, key: str, expected: str, got: object) -> None:
        if not ok:
            raise InputError(source, keys[key], expected, got)

    finite = lambda *v: all(math.isfinite(x) for x in v)  # noqa: E731
    need(case.method in METHODS, "method", f"one of {', '.join(METHODS)}", case.method)
    small, bound = METHODS[case.method].admits(case.alpha)
    need(finite(case.alpha) and case.alpha != 0 and small, "alpha",
         f"a finite order with 0 < |alpha| {bound} for {case.method} "
         "(alpha = 0 is the identity)", case.alpha)
    need(finite(case.dt) and case.dt > 0, "dt", "a finite positive step", case.dt)
    need(finite(case.T) and case.T >= 10 * case.dt, "T", "a finite horizon of at least 10 steps",
         case.T)
    need(finite(case.K) and case.K > 0, "K", "a finite positive gain", case.K)
    lo, hi = spec.band
    need(finite(lo, hi) and 0 < lo < hi, "band", "0 < LO < HI, both finite", [lo, hi])
    need(spec.order >= 1, "order", "an integer N >= 1", spec.order)
    need(finite(spec.memory) and spec.memory >= 2 * case.dt, "memory",
         "a finite memory of at least two steps (seconds)", spec.memory)
    need(spec.discretization in DISCRETIZATIONS, "discretization",
         f"one of {', '.join(DISCRETIZATIONS)}", spec.discretization)


def exact_step(alpha: float, t: np.ndarray) -> np.ndarray:
    """D^α of the unit step: t^(-α) / Γ(1 - α)."""
    from scipy.special import rgamma  # here: a bad case is refused before SciPy loads

    with np.errstate(divide="ignore"):
        value = np.abs(t) ** (-alpha) * rgamma(1 - alpha)
    return np.where(t > 0, value, 0.0 if alpha < 0 else np.inf)


def exact_relaxation(alpha: float, K: float, t: np.ndarray) -> np.ndarray:
    """y + K D^α y = 1 with zero history: E_λ(-K t^λ) for α = -λ < 0, else 1 - E_α(-t^α/K)."""
    from pymittagleffler import mittag_leffler  # here, like SciPy above

    a = abs(alpha)
    z = -(K if alpha < 0 else 1 / K) * t**a
    E = np.real(mittag_leffler(z.astype(complex), a, 1.0))
    return E if alpha < 0 else 1.0 - E


@dataclass
class OperatorResult:
    """Curves and error figures of one case."""

    t: np.ndarray
    step: np.ndarray
    step_exact: np.ndarray
    relax: np.ndarray
    relax_exact: np.ndarray
    w: np.ndarray
    H: np.ndarray
    figures: dict


def evaluate(case: OperatorCase) -> OperatorResult:
    """Run the three checks of ``case`` (validated beforehand by :func:`check_case`)."""
    steps = round(case.T / case.dt) + 1
    t = np.arange(steps) * case.dt
    op = make_operator(case.alpha, case.dt, case.spec, steps)
    step, relax = op.apply(np.ones(steps)), op.relaxation(case.K, steps)
    step_exact, relax_exact = exact_step(case.alpha, t), exact_relaxation(case.alpha, case.K, t)
    # A derivative's exact step response is singular at 0: compare after 1% of the horizon.
    cmp = t >= (0.01 * case.T if case.alpha > 0 else 0.0)

    lo, hi = case.spec.band
    if isinstance(op, FilterOperator):
        w_lo, w_hi, H_of, kind = lo, hi, op.approx.freqresp, "continuous filter"
    else:
        # A short memory of M seconds cannot follow frequencies much below 1/M, nor any
        # sampled operator those near Nyquist: check from 10/M up to a tenth of Nyquist
        # (gl-soe holds its full history over its horizon only: from 10/horizon).
        if isinstance(op, SOEOperator):
            w_lo = max(lo, 10.0 / ((op.fit.horizon - 1) * case.dt))
        else:
            w_lo = lo if op.full else max(lo, 10.0 / ((op.memory_rows + 1) * case.dt))
        w_hi = min(hi, 0.1 * np.pi / case.dt)
        H_of, kind = op.freqresp, "sampled"
    w = np.logspace(np.log10(w_lo) - 1, np.log10(w_hi) + 1, 400)
    if kind == "sampled":
        w = w[w < np.pi / case.dt]
    H = H_of(w)
    band = (w >= w_lo) & (w <= w_hi)
    ratio = H[band] / (1j * w[band]) ** case.alpha
    figures = {
        "step_max_error": float(np.max(np.abs(step - step_exact)[cmp])),
        "relax_max_error": float(np.max(np.abs(relax - relax_exact))),
        "band_mag_max_error_db": float(np.max(np.abs(20 * np.log10(np.abs(ratio))))),
        "band_phase_max_error_deg": float(np.max(np.abs(np.degrees(np.angle(ratio))))),
        "band_checked_rad_s": [float(w_lo), float(w_hi)],
        "frequency_response": kind,
        "state_size": op.memory_rows,
    }
    return OperatorResult(t, step, step_exact, relax, relax_exact, w, H, figures)


def write_outputs(case: OperatorCase, res: OperatorResult, out: Path) -> dict:
    """CSV and PNG files of one case in ``out``; returns the JSON report."""
    import matplotlib  # deferred: matplotlib, only for the figures

    matplotlib.use("Agg")  # before pyplot: no display
    import matplotlib.pyplot as plt

    a = case.alpha
    ideal_db, ideal_deg = 20 * a * np.log10(res.w), np.full(res.w.shape, 90.0 * a)
    mag_db, phase_deg = 20 * np.log10(np.abs(res.H)), np.degrees(np.angle(res.H))
    write_csv(out / "step.csv", {"t": res.t, "approx": res.step, "exact": res.step_exact})
    write_csv(out / "relax.csv", {"t": res.t, "y": res.relax, "exact": res.relax_exact})
    write_csv(out / "bode.csv", {"w": res.w, "mag_db": mag_db, "phase_deg": phase_deg,
                                 "ideal_mag_db": ideal_db, "ideal_phase_deg": ideal_deg})
    title = f"{case.method}, alpha = {a:g}, dt = {case.dt:g} s"
    for name, y, exact, label in [("step", res.step, res.step_exact, "D^alpha of a unit step"),
                                  ("relax", res.relax, res.relax_exact,
                                   f"y + {case.K:g} D^alpha y = 1")]:
        fig, ax = plt.subplots(figsize=(6.4, 3.6))
        ax.plot(res.t, exact, "k-", lw=2.5, alpha=0.35, label="exact")
        ax.plot(res.t, y, "C0-", lw=1.2, label=case.method)
        ax.set(xlabel="t [s]", ylabel=label, title=title)
        if name == "step" and a > 0:
            ax.set_ylim(0, 3 * float(np.nanmax(np.abs(exact[res.t >= 0.01 * case.T]))))
        ax.legend()
        ax.grid(alpha=0.3)
        save_figure(out / f"{name}.png", fig)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6.4, 5.0), sharex=True)
    ax1.semilogx(res.w, ideal_db, "k-", lw=2.5, alpha=0.35, label="(jw)^alpha")
    ax1.semilogx(res.w, mag_db, "C0-", lw=1.2, label=case.method)
    ax2.semilogx(res.w, ideal_deg, "k-", lw=2.5, alpha=0.35)
    ax2.semilogx(res.w, phase_deg, "C0-", lw=1.2)
    for ax in (ax1, ax2):
        for edge in res.figures["band_checked_rad_s"]:
            ax.axvline(edge, color="0.6", ls=":")
        ax.grid(alpha=0.3)
    ax1.set(ylabel="magnitude [dB]", title=title)
    ax2.set(xlabel="w [rad/s]", ylabel="phase [deg]")
    ax1.legend()
    save_figure(out / "bode.png", fig)
    spec = asdict(case.spec)
    return {"method": case.method, "alpha": a, "dt": case.dt, "T": case.T, "K": case.K,
            "band": list(spec["band"]), "order": spec["order"], "memory": spec["memory"],
            "discretization": spec["discretization"], "tolerance": spec["tolerance"],
            **res.figures}


def summary_table(reports: list[dict]) -> str:
    """A Markdown table of the error figures of several cases."""
    head = ("| method | alpha | step max error [s^-alpha] | relaxation max error [-] "
            "| band magnitude error [dB] | band phase error [deg] | checked band [rad/s] "
            "| states (per signal) |\n"
            "|---|---:|---:|---:|---:|---:|---|---:|\n")
    rows = []
    for r in reports:
        lo, hi = r["band_checked_rad_s"]
        rows.append(f"| {r['method']} | {r['alpha']:g} | {r['step_max_error']:.3g} | "
                    f"{r['relax_max_error']:.3g} | {r['band_mag_max_error_db']:.3g} | "
                    f"{r['band_phase_max_error_deg']:.3g} | {lo:.3g} to {hi:.3g} "
                    f"({r['frequency_response']}) | {r['state_size']} |")
    return head + "\n".join(rows) + "\n"
