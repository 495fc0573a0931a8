"""`fracjoint montecarlo --sobol / --rare / --epsilon`: the sensitivity study, the rare-event
estimate and the randomised-robustness statement, with their files.

Each evaluates its points through the batch layer (local processes or a Dask cluster) in
batches: the whole Sobol design (Saltelli's or the chaos's) at once, one batch per step of
the subset simulation's chains, the plain samples at once. Files are written atomically:
``sobol.json``, ``sobol.png`` and ``sobol_points.csv`` (every point's values and outputs);
``rare.json`` and ``design_point.toml`` (a scenario that reproduces the most probable failure
found); ``robustness.json``."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..analysis import uq
from ..analysis.montecarlo import Distribution, Study, assignments, proportion
from ..core.batch import map_chunks
from ..core.io import save_figure, toml_text, write_csv, write_json, write_text
from ..core.scenario import Scenario

SOBOL_OUTPUTS = uq.CONTINUOUS
RESAMPLES = 1000  # bootstrap resamples of Saltelli's intervals
PCE_RESAMPLES = 200  # of the chaos's: each a refit (±1.96 sd: the sd within about 5%)
DESIGN_POINT = "design_point.toml"

Say = Callable[[str], None]


class _Batches:
    """Evaluates batches of points on the batch layer, counting the runs. Before the first
    batch one point is evaluated here, so that forked local workers start with its caches
    (the loop, the library, the plant's Jacobians)."""

    def __init__(self, points: uq.Points, scheduler: str | None, workers: int | None,
                 progress: bool):
        self.points, self.scheduler, self.workers, self.progress = \
            points, scheduler, workers, progress
        self.runs, self.warm = 0, False

    def validate(self, zs: np.ndarray) -> None:
        map_chunks(_validate_points, self.points, [tuple(z) for z in zs],
                   scheduler=self.scheduler, workers=self.workers, progress=False)

    def __call__(self, zs: np.ndarray) -> list[dict[str, float]]:
        self.runs += len(zs)
        return map_chunks(uq.evaluate_points, self.points, [tuple(z) for z in zs],
                          scheduler=self.scheduler, workers=self.workers,
                          progress=self.progress, unit="run", prepare=self._prepare)

    def _prepare(self) -> None:
        if not self.warm:
            uq.evaluate_points(self.points, [(0.0,) * len(self.points.distributions)])
            self.warm = True


def _validate_points(points: uq.Points, zs: list) -> list[None]:
    """Batch task: build every point's scenario (raises on the first the schema rejects)."""
    for z in zs:
        points.scenario_at(z)
    return [None] * len(zs)


# --- Sobol indices ---------------------------------------------------------------------------

def sobol_study(scenario: Scenario, dists: tuple[Distribution, ...], n: int, seed: int,
                out: Path, method: str = "saltelli", scheduler: str | None = None,
                workers: int | None = None, progress: bool = True, say: Say | None = None
                ) -> dict:
    """First-order and total Sobol indices of every output over the distributions; writes
    ``sobol.json``, ``sobol.png`` and ``sobol_points.csv``.

    ``method`` ``"saltelli"``: Saltelli's design of ``n × (keys + 2)`` runs (``n`` a power
    of two) and SALib's estimators. ``"pce"``: ``n`` runs of a scrambled Sobol design and a
    least-squares polynomial chaos per output (:func:`~fracjoint.sim.analysis.uq.pce_indices`),
    its degree, terms and Q² under ``surrogate``, and a line under ``warnings`` where Q² is
    below 0.9. An output that is not finite at every point (a margin without a crossing) or
    that does not vary is listed under ``skipped`` with the reason.

    Parameters
    ----------
    scenario : Scenario
        The scenario the distributions vary.
    dists : tuple of Distribution
        The sampled keys.
    n : int
        Saltelli's base sample, or the runs of the chaos.
    seed : int
        Seed of the design and the bootstrap.
    out : Path
        Output folder.
    method : str
        ``"saltelli"`` or ``"pce"``.
    scheduler, workers, progress, say
        The batch layer's options and a progress callback.

    Returns
    -------
    dict
        The report written as ``sobol.json`` (with ``wall_s``).
    """
    say = say or (lambda text: None)
    start = time.perf_counter()
    pce = method == "pce"
    z = uq.pce_design(n, len(dists), seed) if pce else uq.sobol_design(n, len(dists), seed)
    batches = _Batches(uq.Points(scenario, dists, SOBOL_OUTPUTS), scheduler, workers, progress)
    say(f"checking {len(z)} points")
    batches.validate(z)
    say(f"evaluating {len(z)} points " + ("(a scrambled Sobol design)" if pce else
                                          f"({n} x ({len(dists)} + 2), Saltelli's design)"))
    rows = batches(z)
    names = [d.label for d in dists]
    finite, skipped = {}, {}
    for key in SOBOL_OUTPUTS:
        y = np.array([r[key] for r in rows], float)
        bad = int(np.sum(~np.isfinite(y)))
        if bad:
            skipped[key] = f"not finite at {bad} of {y.size} points"
        elif np.ptp(y) == 0:
            skipped[key] = "the same at every point"
        else:
            finite[key] = y
    report = {"samples": len(z), "base": None if pce else n, "seed": seed, "method": method}
    if pce:
        say("fitting the polynomial chaos")
        fits = uq.pce_indices(z, finite, names, seed, [d.kind == "uniform" for d in dists],
                              PCE_RESAMPLES) if finite else {}
        outputs = {k: f["indices"] for k, f in fits.items()}
        report["surrogate"], report["warnings"] = surrogate_summary(fits)
    else:
        outputs = {k: uq.sobol_indices(y, names, seed, RESAMPLES) for k, y in finite.items()}
    report |= {"distributions": [d.to_json() for d in dists], "scenario": scenario.source,
               "outputs": outputs, "skipped": skipped, "wall_s": time.perf_counter() - start}
    out = Path(out)
    columns = {name: [v[i] for v in map(batches.points.values, z)]
               for i, name in enumerate(names)}
    write_csv(out / "sobol_points.csv", columns | {k: [r[k] for r in rows]
                                                    for k in SOBOL_OUTPUTS})
    plot_sobol(report, out / "sobol.png")
    write_json(out / "sobol.json", report)
    return report


def surrogate_summary(fits: dict[str, dict]) -> tuple[dict, list[str]]:
    """Each output's chaos (degree, terms, Q²) and a warning for each whose Q² is below
    :data:`~fracjoint.sim.analysis.uq.Q2_FLOOR`.

    Parameters
    ----------
    fits : dict
        :func:`~fracjoint.sim.analysis.uq.pce_indices`'s result.

    Returns
    -------
    tuple of dict and list of str
        ``{OUTPUT: {"degree", "terms", "q2"}}`` and the warnings.
    """
    surrogate = {k: {"degree": f["degree"], "terms": f["terms"], "q2": f["q2"]}
                 for k, f in fits.items()}
    warnings = [f"{k}: Q2 = {f['q2']:.3f} < {uq.Q2_FLOOR:g}, the chaos misses "
                f"{1 - f['q2']:.0%} of the variance, so its indices are unreliable (more "
                "runs, or Saltelli's estimator)" for k, f in fits.items()
                if f["q2"] < uq.Q2_FLOOR]
    return surrogate, warnings


def plot_sobol(report: dict, path: Path) -> None:
    """One panel per output: S1 and ST of each key, with their 95% intervals."""
    import matplotlib  # deferred: matplotlib loads in a second

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred, after the backend is chosen

    outputs = report["outputs"]
    names = [d["keys"] for d in report["distributions"]]
    short = ["+".join(k.split(".")[-1] if k.count(".") < 2 else ".".join(k.split(".")[-2:])
                      for k in keys) for keys in names]
    cols = min(3, max(1, len(outputs)))
    rows = max(1, math.ceil(len(outputs) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 0.35 * len(short) * rows + 1.6),
                             squeeze=False)
    y = np.arange(len(short))
    for ax, (out, idx) in zip(axes.ravel(), outputs.items(), strict=False):
        for shift, key, color in ((-0.18, "S1", "#4c72b0"), (0.18, "ST", "#dd8452")):
            est = np.array([idx[n][key] for n in idx])
            ci = np.array([idx[n][key + "_ci95"] for n in idx])
            ax.barh(y + shift, est, height=0.36, color=color, label=key,
                    xerr=np.abs(ci.T - est), error_kw={"elinewidth": 0.8, "capsize": 2})
        ax.set_yticks(y, short, fontsize=8)
        ax.invert_yaxis()
        ax.axvline(0, color="0.3", lw=0.6)
        ax.set_title(f"{out}: {uq.OUTPUTS[out][0]}", fontsize=9)
        ax.set_xlabel("Sobol index")
    for ax in axes.ravel()[len(outputs):]:
        ax.axis("off")
    axes.ravel()[0].legend(fontsize=8)
    how = "polynomial chaos" if report.get("method") == "pce" else "Saltelli"
    fig.suptitle(f"Sobol indices, {report['samples']} runs, {how} (95% bootstrap intervals)",
                 fontsize=10)
    fig.tight_layout()
    save_figure(path, fig)


def sobol_text(report: dict) -> str:
    """The indices as two Markdown tables, first-order and total, a row per key and a
    column per output, each with its 95% interval (README, terminal)."""
    outputs = report["outputs"]
    names = list(next(iter(outputs.values()))) if outputs else []
    parts = []
    for key, title in (("S1", "First-order"), ("ST", "Total")):
        rows = [f"{title} indices {key} [95% interval]:", "",
                "| key | " + " | ".join(outputs) + " |", "|---|" + "---|" * len(outputs)]
        for name in names:
            cells = [f"{v[name][key]:.3f} [{v[name][key + '_ci95'][0]:.3f}, "
                     f"{v[name][key + '_ci95'][1]:.3f}]" for v in outputs.values()]
            rows.append(f"| `{name}` | " + " | ".join(cells) + " |")
        parts.append("\n".join(rows))
    if report.get("method") == "pce":
        parts.append("Polynomial chaos per output (Q² = 1 − leave-one-out error; the "
                     "intervals leave out the truncation error): " + "; ".join(
                         f"{k} degree {f['degree']}, {f['terms']} terms, Q² {f['q2']:.4f}"
                         for k, f in report["surrogate"].items()) + ".")
        parts += [f"Warning: {w}." for w in report["warnings"]]
    parts += [f"{k}: skipped, {why}." for k, why in report["skipped"].items()]
    return "\n\n".join(parts) + "\n"


# --- rare events -----------------------------------------------------------------------------

def rare_study(scenario: Scenario, dists: tuple[Distribution, ...], event: uq.Event,
               samples: int, seed: int, out: Path, scheduler: str | None = None,
               workers: int | None = None, progress: bool = True, say: Say | None = None
               ) -> dict:
    """P(event) by subset simulation with ``samples`` points per level; writes ``rare.json``
    and, where a failure was found, ``design_point.toml``."""
    say = say or (lambda text: None)
    points = uq.Points(scenario, dists, (event.output,))
    batches = _Batches(points, scheduler, workers, progress=False)

    def severity(zs: np.ndarray) -> np.ndarray:
        say(f"{batches.runs} runs so far; evaluating {len(zs)}")
        return event.severity([r[event.output] for r in batches(zs)])

    start = time.perf_counter()
    result = uq.subset_simulation(severity, len(dists), samples, seed)
    out = Path(out)
    design, scenario_file = None, None
    if result.design_point is not None:
        values = points.values(result.design_point)
        design = assignments(dists, values)
        here = points.scenario_at(result.design_point)
        write_text(out / DESIGN_POINT, scenario_text(
            here, f"The most probable failure found by `fracjoint montecarlo --rare "
            f"'{event.text}'` (seed {seed}): {event.output} = "
            f"{uq.evaluate(here, (event.output,))[event.output]:.6g} here.\n"
            f"Standard-normal distance from the median: "
            f"{float(np.linalg.norm(result.design_point)):.4g}."))
        scenario_file = DESIGN_POINT
    report = {"event": event.text, "estimate": result.estimate, "cov": result.cov,
              "runs": result.runs,
              "method": f"subset simulation ({samples} samples per level, conditional "
                        f"probability {uq.P0:g}, {len(result.levels) + 1} levels)",
              "design_point": design, "scenario_file": scenario_file}
    write_json(out / "rare.json", report)
    return report | {"wall_s": time.perf_counter() - start}


def scenario_text(scenario: Scenario, header: str) -> str:
    """A complete scenario file of ``scenario`` (a relative model file made absolute)."""
    table = {**scenario.table, "model": dict(scenario.table["model"])}
    model = Path(table["model"]["file"])
    if scenario.base is not None and not model.is_absolute() and \
            (scenario.base / model).is_file():
        table["model"]["file"] = str((scenario.base / model).resolve())
    return toml_text(table, header)


# --- randomised robustness -------------------------------------------------------------------

def _evaluate_samples(shared: tuple[Study, tuple[str, ...]], indices: list[int]) -> list[dict]:
    """Batch task: the outputs of the plain Monte Carlo samples ``indices``."""
    study, outputs = shared
    return [uq.evaluate(study.sample(i)[2], outputs) for i in indices]


def robustness_study(study: Study, event: uq.Event, samples: int, delta: float,
                     out: Path, scheduler: str | None = None, workers: int | None = None,
                     progress: bool = True, say: Say | None = None) -> dict:
    """``samples`` independent samples (the plain study's draws) checked for ``event``;
    passed when none fails, which proves P(event) ≤ ln(1/δ)/samples with confidence 1 − δ.
    Writes ``robustness.json``."""
    say = say or (lambda text: None)
    start = time.perf_counter()
    say(f"evaluating {samples} samples for {event.text}")
    rows = map_chunks(_evaluate_samples, (study, (event.output,)), list(range(samples)),
                      scheduler=scheduler, workers=workers, progress=progress, unit="sample")
    failed = [i for i, r in enumerate(rows) if event.severity([r[event.output]])[0] > 0]
    epsilon = uq.proven_epsilon(samples, delta)
    passed = not failed
    statement = (f"no {event.text} in {samples} independent samples: P({event.text}) <= "
                 f"{epsilon:.4g} with confidence {1 - delta:g}" if passed else
                 f"{len(failed)} of {samples} samples have {event.text} (the first: sample "
                 f"{failed[0]}): the design does not pass; P({event.text}) is estimated at "
                 f"{len(failed) / samples:.4g}")
    report = {"event": event.text, "epsilon": epsilon, "delta": delta, "samples": samples,
              "failures": len(failed), "failed_samples": failed[:100], "passed": passed,
              "p_event": proportion(len(failed), samples), "statement": statement,
              "seed": study.seed, "distributions": [d.to_json() for d in study.distributions],
              "scenario": study.scenario.source, "wall_s": time.perf_counter() - start}
    write_json(Path(out) / "robustness.json", report)
    return report
