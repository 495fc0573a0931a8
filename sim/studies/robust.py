"""`fracjoint tune`: robust design of both controllers over one set, certified and compared.

For each controller: multi-start IPOPT (:mod:`fracjoint.sim.analysis.tune`), then the
nonlinear closed loop of every candidate on the compiled backend at the corners of the set
and at 9 values along each range, with the scenario's own operator; the candidate with the
smallest worst-case e_max wins, and the certificate (:mod:`fracjoint.sim.analysis.certify`)
checks it on a dense grid. The fractional family holds the integer law (λ1 = λ2 = 1), so the
tuned integer controller is always one of the fractional candidates: the fractional result
can never honestly be worse. A brute-force grid search over the same free parameters, with
the same number of closed-loop simulations as the optimiser used, is the baseline.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import InputError

from ..analysis.certify import MIN_POINTS, certify
from ..analysis.margins import Floors
from ..analysis.tune import (
    FREE_KEYS,
    Problem,
    Solution,
    build_problem,
    coupled_check,
    feasible,
    max_disk,
    solve,
    tune,
)
from ..analysis.uncertainty import Box
from ..core.batch import run_batch
from ..core.io import toml_text, write_json, write_text
from ..core.scenario import Scenario, load_scenario
from .proof import prove_design
from .tune_report import design_figures, front_answer, front_figure, report_text, worst_e_max

KINDS = ("fractional", "integer")
# The optimiser asks this much more of every floor than the certificate (a semi-infinite
# problem's optimum sits on its floor at the optimiser's points and may dip below between
# them); where the certificate still finds a dip, the design is re-solved with the next.
HEADROOM = (0.03, 0.1, 0.25)
METRICS = ("e_max", "e_rms", "u_max", "diverged")


def simulate_set(scenario: Scenario, box: Box, points: list[tuple[float, ...]]) -> list[dict]:
    """Compiled nonlinear runs of ``scenario`` at each point: e_max, e_rms, u_max, diverged.

    Parameters
    ----------
    scenario : Scenario
        The scenario (its controller, operator and delay as they are).
    box : Box
        The uncertainty set the points belong to.
    points : list of tuple of float
        Box points, one value per range.

    Returns
    -------
    list of dict
        Per point, in order: ``point`` (by range label), ``e_max``, ``e_rms`` (rad), ``u_max``
        (V) and ``diverged``.
    """
    results = run_batch([scenario.updated(box.assignments(p)) for p in points], "compiled",
                        progress=False)
    return [{"point": box.labelled(p), **{k: r.metrics[k] for k in METRICS}}
            for p, r in zip(points, results, strict=True)]


def gains(scenario: Scenario) -> dict:
    """The controller's gains and orders, as the reports show them.

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    dict
        ``Kp``, ``Ki``, ``K1`` (per-joint lists), ``lambda1`` and ``lambda2``.
    """
    c = scenario.controller
    lam1, lam2 = c.orders
    return {"Kp": c.Kp.tolist(), "Ki": c.Ki.tolist(), "K1": c.K1.tolist(), "lambda1": lam1,
            "lambda2": lam2}


def grid_search(problem: Problem, budget: int) -> dict:
    """The baseline: a grid over the free parameters with ``budget`` rollouts (each grid
    point costs one per sample point), best feasible point by worst J; gains log-spaced over
    [0.01, 10], orders over [0.3, 1]. Where the budget holds fewer points than a grid of
    two per parameter (many joints), a Latin hypercube of that many points (seed 0).

    Parameters
    ----------
    problem : Problem
        The robust-design problem (:func:`~fracjoint.sim.analysis.tune.build_problem`): its
        free parameters, sample points and floors.
    budget : int
        The closed-loop rollouts allowed.

    Returns
    -------
    dict
        ``z`` (the decision vector chosen: of the eight points with the lowest finite worst J
        the first that meets the floors, else the lowest), ``worst_J``, ``points``
        (evaluated), ``per_axis`` (None for the Latin hypercube) and ``feasible``.
    """
    design = problem.design
    points = max(1, budget // len(problem.samples))
    lo = np.array([math.log(0.01) if j is not None else 0.3 for _, j in design.entries()])
    hi = np.array([math.log(10.0) if j is not None else 1.0 for _, j in design.entries()])
    if 2 ** design.size <= points:
        per = math.floor(points ** (1 / design.size))
        axes = [np.linspace(a, b, per) for a, b in zip(lo, hi, strict=True)]
        grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(design.size, -1).T
    else:
        from scipy.stats import qmc  # scipy.stats loads in a second: only where it is needed

        per = None
        grid = lo + (hi - lo) * qmc.LatinHypercube(d=design.size, seed=0).random(points)
    values = np.array([problem.worst(z) for z in grid])
    order = np.argsort(values)
    for i in order[:8]:
        if not np.isfinite(values[i]):
            break
        if problem.meets(coupled_check(problem, grid[i])):
            return {"z": grid[i], "worst_J": float(values[i]), "points": int(grid.shape[0]),
                    "per_axis": per, "feasible": True}
    return {"z": grid[order[0]], "worst_J": float(values[order[0]]),
            "points": int(grid.shape[0]), "per_axis": per, "feasible": False}


def robust_design(scenario: Scenario, box: Box, poses: np.ndarray, floors: Floors,
                  out: Path, kinds: tuple[str, ...] = KINDS, free: tuple[str, ...] = (),
                  seed: int = 0, random_starts: int = 1, points: int = MIN_POINTS,
                  progress: Callable[[str], None] | None = None, digital: bool = True,
                  figures: bool = True, rigorous: bool = False) -> dict:
    """Tune, verify and certify each controller; write the scenarios, figures, report and
    ``tune.json`` to ``out``; return the JSON report. The margins are the coupled loop's,
    of the digital loop as it runs (``simulation.dt``, ``simulation.delay_steps``) unless
    ``digital`` is False. ``rigorous`` also proves each certified design in ball arithmetic
    (:func:`fracjoint.sim.studies.proof.prove_design`, into ``out/rigorous_{kind}``).

    Parameters
    ----------
    scenario : Scenario
        The nominal scenario: plant, trajectory, operator, the paper's gains and the start.
    box : Box
        The uncertainty set.
    poses : ndarray
        Frozen poses along the trajectory (rows; :func:`~.uncertainty.trajectory_poses`).
    floors : Floors
        The margin floors the certificate must find met.
    out : Path
        The output folder.
    kinds : tuple of str
        The controllers tuned, of ``"fractional"`` and ``"integer"``.
    free : tuple of str
        The free gains and orders; empty: all of
        :data:`~fracjoint.sim.analysis.tune.FREE_KEYS`.
    seed : int
        The seed of the optimiser's random starts.
    random_starts : int
        The number of random starts.
    points : int
        The fewest grid points of the certificate (box × poses).
    progress : callable or None
        Called with a line of text at each stage; None: quiet.
    digital : bool
        Margins of the digital loop as it runs (else the continuous loop).
    figures : bool
        Write the figures.
    rigorous : bool
        Also prove each certified design in ball arithmetic.

    Returns
    -------
    dict
        The report written to ``tune.json``: ``box``, ``poses``, ``floors``, ``analysis``,
        ``seed``, ``paper`` (the scenario's gains over the set), ``controllers`` (per kind its
        gains, certificate, simulations, ``worst_e_max``, scenario file, optimiser and grid
        search), ``figures`` and ``wall_s`` (s).
    """
    say = progress or (lambda text: None)
    start = time.perf_counter()
    at = box.samples(9)  # the corners and 9 values along each range
    report: dict = {"box": box.to_json(), "poses": poses.tolist(), "floors": floors.to_json(),
                    "analysis": {"digital": digital, "delay_steps": scenario.delay_steps,
                                 "dt": scenario.dt},
                    "seed": seed, "controllers": {}}
    say("simulating the scenario's own gains over the set")
    paper = {kind: simulate_set(scenario.updated({"controller.kind": kind}), box, at)
             for kind in KINDS}
    report["paper"] = {"gains": gains(scenario), **{
        kind: {"simulation": rows, "worst_e_max": worst_e_max(rows)}
        for kind, rows in paper.items()}}
    chosen: dict[str, Scenario] = {}
    margin_grids: dict[str, np.ndarray] = {}  # the certificates' (set, pose) phase margins
    for kind in sorted(kinds, key=lambda k: k != "integer"):  # integer first: it seeds
        say(f"{kind}: compiling the rollout and its Jacobian")
        problem = build_problem(scenario, kind, free or FREE_KEYS, box, poses,
                                floors.raised(HEADROOM[0]), digital)
        extra = {"scenario's gains": problem.design.encode(problem.base)}
        as_fractional = _integer_law(chosen.get("integer")) if kind == "fractional" else None
        if as_fractional is not None:
            extra["tuned integer (λ1 = λ2 = 1)"] = problem.design.encode(as_fractional)
        t0 = time.perf_counter()
        solutions = tune(problem, seed, random_starts, extra, progress=say)
        optimiser_s = time.perf_counter() - t0
        say(f"{kind}: simulating the candidates over the set")
        candidates = [(s, problem.scenario(s.z)) for s in solutions if feasible(problem, s)]
        if as_fractional is not None:  # the fractional family holds the integer law
            candidates.append((None, as_fractional))
        scored = [(worst_e_max(rows := simulate_set(sc, box, at)), rows, s, sc)
                  for s, sc in candidates]
        if not scored:  # nothing feasible: report the best point found
            best = solutions[0]
            sc = problem.scenario(best.z)
            scored = [(worst_e_max(rows := simulate_set(sc, box, at)), rows, best, sc)]
        scored.sort(key=lambda item: item[0])
        t0 = time.perf_counter()
        rejected = []
        queue, retries = list(scored), list(HEADROOM[1:])
        ranked_first = None  # the best-ranked candidate, reported when none is certified
        while queue:  # the best candidate the certificate accepts
            worst, rows, sol, tuned = queue.pop(0)
            say(f"{kind}: certifying {points} points of the set")
            cert = certify(tuned, box, len(poses), points, floors, digital)
            ranked_first = ranked_first or (worst, rows, sol, tuned, cert)
            if cert.certified:
                break
            rejected.append({"start": "tuned integer (λ1 = λ2 = 1)" if sol is None
                             else sol.start, "status": "-" if sol is None else sol.status,
                             "worst_e_max": worst,
                             "failures": cert.failures[:3], "shortfalls": cert.shortfalls[:3]})
            if cert.stable and sol is not None and retries:
                # stable, but a floor dips below between the optimiser's points: ask more
                headroom = retries.pop(0)
                problem.floors = floors.raised(headroom)
                say(f"{kind}: re-solving with the floors {100 * headroom:.0f}% higher")
                again = solve(problem, sol.z, f"{sol.start}, floors +{100 * headroom:.0f}%")
                solutions.append(again)
                if feasible(problem, again):
                    sc = problem.scenario(again.z)
                    queue.insert(0, (worst_e_max(r := simulate_set(sc, box, at)), r, again, sc))
        if not cert.certified:
            worst, rows, sol, tuned, cert = ranked_first
        certify_s = time.perf_counter() - t0
        problem.floors = floors.raised(HEADROOM[0])  # the baseline meets the floors solved for
        chosen[kind] = tuned
        budget = problem.evaluations["objective"] + problem.evaluations["jacobian"]
        say(f"{kind}: brute-force grid search with the same budget ({budget} rollouts)")
        grid = grid_search(problem, budget)
        grid_rows = simulate_set(problem.scenario(grid["z"]), box, at)
        name = f"tuned_{kind}.toml"
        write_text(out / name, _scenario_text(tuned, kind, box, cert.certified))
        report["controllers"][kind] = {
            "gains": gains(tuned), "certificate": cert.to_json(), "simulation": rows,
            "worst_e_max": worst, "scenario_file": name,
            "optimiser": {"starts": [_solution_json(problem, s) for s in solutions],
                          "chosen": "the tuned integer law itself (λ1 = λ2 = 1)" if sol is None
                          else sol.start,
                          "rejected_by_certificate": rejected,
                          "evaluations": dict(problem.evaluations), "seconds": optimiser_s},
            "certificate_seconds": certify_s,
            "grid_search": {"points": grid["points"], "per_axis": grid["per_axis"],
                            "feasible": grid["feasible"], "gains": gains(
                                problem.scenario(grid["z"])),
                            "worst_e_max": worst_e_max(grid_rows)}}
        margin_grids[kind] = cert.margins_grid
        if rigorous and cert.certified:
            say(f"{kind}: proving the design in ball arithmetic")
            report["controllers"][kind]["rigorous"] = prove_design(
                tuned, box, out / f"rigorous_{kind}", disk=floors.disk or None,
                delay=floors.delay_s or None, digital=digital)
    say("figures and report")
    report["figures"] = design_figures(report, margin_grids, scenario, chosen, box, out) \
        if figures else []
    report["wall_s"] = time.perf_counter() - start
    write_json(out / "tune.json", report)
    write_text(out / "report.md", report_text(report))
    return report


FRONT = (0.1, 0.2, 0.3, 0.4, 0.5)  # disk-margin floors of the front; it goes on up by 0.1


def front(scenario: Scenario, box: Box, poses: np.ndarray, floors: Floors, out: Path,
          kinds: tuple[str, ...] = KINDS, free: tuple[str, ...] = (), seed: int = 0,
          random_starts: int = 1, points: int = MIN_POINTS,
          progress: Callable[[str], None] | None = None, digital: bool = True,
          series: tuple[float, ...] = FRONT, step: float = 0.1) -> dict:
    """Both controllers tuned and certified at a series of disk-margin floors (the other
    floors as given), continued upwards by ``step`` until a floor certifies for neither.

    Writes each point's tune to ``out/disk_F`` and ``front.json``, ``front.png`` to ``out``.
    Then, per controller, the max–min design (:func:`max_min_design`) from its highest
    certified point: ``max_disk``.

    Parameters
    ----------
    scenario : Scenario
        The nominal scenario (as :func:`robust_design`).
    box : Box
        The uncertainty set.
    poses : ndarray
        Frozen poses along the trajectory (rows).
    floors : Floors
        The other floors, kept at every point; its disk floor only chooses where the figures
        are written.
    out : Path
        The output folder.
    kinds : tuple of str
        The controllers tuned.
    free : tuple of str
        The free gains and orders; empty: all.
    seed : int
        The seed of the optimiser's random starts.
    random_starts : int
        The number of random starts.
    points : int
        The fewest grid points of each certificate.
    progress : callable or None
        Called with a line of text at each stage; None: quiet.
    digital : bool
        Margins of the digital loop as it runs (else the continuous loop).
    series : tuple of float
        The disk-margin floors tried first, in order.
    step : float
        The increase of each further floor (continued while one controller certifies and the
        floor stays below 2).

    Returns
    -------
    dict
        As written to ``front.json``: ``floors`` (tried), ``complete``, ``analysis``,
        ``other_floors``, ``controllers`` (per kind one row per floor), ``max_disk`` (per kind
        with a certified point, :func:`max_min_design`), ``answer`` and ``wall_s`` (s).
    """
    say = progress or (lambda text: None)
    start = time.perf_counter()
    rows: dict[str, list[dict]] = {kind: [] for kind in kinds}
    levels, k = list(series), 0
    while k < len(levels):
        level = round(levels[k], 6)
        say(f"front: disk-margin floor {level:g}")
        where = out / f"disk_{level:g}"
        report = robust_design(scenario, box, poses, replace(floors, disk=level), where, kinds,
                               free, seed, random_starts, points, progress, digital,
                               figures=level == floors.disk)
        for kind, c in report["controllers"].items():
            cert = c["certificate"]
            rows[kind].append({"floor": level, "certified": cert["certified"],
                               "worst_e_max": c["worst_e_max"],
                               "worst_e_rms": max(r["e_rms"] for r in c["simulation"]),
                               "min_disk": cert["min_disk"], "min_delay_s": cert["min_delay_s"],
                               "gains": c["gains"],
                               "scenario_file": str(Path(where.name) / c["scenario_file"])})
        certified_here = any(rows[kind][-1]["certified"] for kind in kinds)
        if k == len(levels) - 1 and certified_here and level + step < 2:
            levels.append(level + step)
        k += 1
        result = {"floors": levels[:k], "complete": False, "analysis": report["analysis"],
                  "other_floors": {key: value for key, value in floors.to_json().items()
                                   if key != "disk"},
                  "controllers": rows, "max_disk": {}}
        _save_front(result, out, start)  # after every floor: a stopped front keeps it
    for kind in kinds:
        best = max((r for r in rows[kind] if r["certified"]), key=lambda r: r["floor"],
                   default=None)
        if best is not None:
            say(f"front: {kind}, the max-min design")
            tuned = load_scenario(out / best["scenario_file"])
            result["max_disk"][kind] = {"start_floor": best["floor"], **max_min_design(
                tuned, box, poses, floors, kind, out, free, points, digital)}
    result["complete"] = True
    _save_front(result, out, start)
    return result


def _save_front(result: dict, out: Path, start: float) -> None:
    result["answer"] = front_answer(result)
    result["wall_s"] = time.perf_counter() - start
    front_figure(result, out)
    write_json(out / "front.json", result)


def max_min_design(start: Scenario, box: Box, poses: np.ndarray, floors: Floors, kind: str,
                   out: Path, free: tuple[str, ...] = (), points: int = MIN_POINTS,
                   digital: bool = True) -> dict:
    """The controller with the largest worst-case disk margin it can certify, the other
    floors kept: :func:`~..analysis.tune.max_disk` from ``start``, certified with a disk
    floor at, or else 5, 10 or 20% below, the smallest margin its grid finds (``floor``: the
    first that also holds between grid points; ``min_disk``: the grid's minimum). Writes
    ``max_disk_KIND.toml``.

    Parameters
    ----------
    start : Scenario
        The design to start from (the front's highest certified point).
    box : Box
        The uncertainty set.
    poses : ndarray
        Frozen poses along the trajectory (rows).
    floors : Floors
        The floors; all but the disk floor are kept.
    kind : str
        ``"fractional"`` or ``"integer"``.
    out : Path
        The folder ``max_disk_KIND.toml`` is written to.
    free : tuple of str
        The free gains and orders; empty: all.
    points : int
        The fewest grid points of the certificate.
    digital : bool
        Margins of the digital loop as it runs (else the continuous loop).

    Returns
    -------
    dict
        ``certified``, ``floor`` (None when none certifies), ``min_disk``, ``min_delay_s``
        (s), ``worst_e_max`` and ``worst_e_rms`` (rad, over the simulated set), ``gains``,
        ``optimiser`` (``status``, ``seconds``) and ``scenario_file``.
    """
    others = replace(floors, disk=None)
    problem = build_problem(start, kind, free or FREE_KEYS, box, poses,
                            others.raised(HEADROOM[0]), digital)
    sol = max_disk(problem, problem.design.encode(start))
    tuned = problem.scenario(sol.z)
    cert = certify(tuned, box, len(poses), points, others, digital)
    floor = None
    if cert.certified and cert.margins["disk"] is not None:  # then down from the grid's min
        for fraction in (1.0, 0.95, 0.9, 0.8):  # until the floor holds between grid points
            level = math.floor(100 * fraction * cert.margins["disk"]) / 100
            trial = certify(tuned, box, len(poses), points, replace(floors, disk=level),
                            digital)
            if trial.certified:
                floor, cert = level, trial
                break
    rows = simulate_set(tuned, box, box.samples(9))
    name = f"max_disk_{kind}.toml"
    write_text(out / name, _scenario_text(tuned, kind, box, cert.certified))
    return {"certified": floor is not None, "floor": floor, "min_disk": cert.margins["disk"],
            "min_delay_s": cert.margins["delay_s"], "worst_e_max": worst_e_max(rows),
            "worst_e_rms": max(r["e_rms"] for r in rows), "gains": gains(tuned),
            "optimiser": {"status": sol.status, "seconds": sol.seconds},
            "scenario_file": name}


def _integer_law(integer: Scenario | None) -> Scenario | None:
    """The tuned integer controller as a fractional one (λ1 = λ2 = 1), where the scenario's
    operator can express order 1 (the Grünwald–Letnikov methods; a rational filter cannot)."""
    if integer is None:
        return None
    try:
        return integer.updated({"controller.kind": "fractional", "controller.lambda1": 1.0,
                                "controller.lambda2": 1.0})
    except InputError:
        return None


def _solution_json(problem: Problem, s: Solution) -> dict:
    return {"start": s.start, "status": s.status, "worst_J": s.worst_J,
            "margins": s.check.worst, "mimo_stable": s.check.stable,
            "feasible": feasible(problem, s), "seconds": s.seconds,
            "gains": gains(problem.scenario(s.z))}


def _scenario_text(tuned: Scenario, kind: str, box: Box, certified: bool) -> str:
    table = {**tuned.table, "model": dict(tuned.table["model"])}
    model = Path(table["model"]["file"])
    if tuned.base is not None and not model.is_absolute() and (tuned.base / model).is_file():
        table["model"]["file"] = str((tuned.base / model).resolve())
    ranges = ", ".join(f"{r.label} in [{r.lo:g}, {r.hi:g}]" for r in box.ranges)
    header = (f"Tuned {kind} controller from `fracjoint tune` over {ranges}.\n"
              f"Certificate: {'stable' if certified else 'NOT certified'} "
              "(see report.md). A complete scenario: simulate, stability check and build "
              "accept it.")
    return toml_text(table, header)
