"""The words and figures of ``fracjoint tune``'s results: report.md, the answer to "does
fractional order help?", the front's table and figure, and the figures across the set."""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ..analysis.margins import coupled_loop, coupled_margins
from ..analysis.region import _classify
from ..analysis.stability import linear_loop
from ..analysis.uncertainty import Box
from ..core.io import save_figure
from ..core.scenario import Scenario


def worst_e_max(rows: list[dict]) -> float:
    """The largest e_max over runs, inf when any diverged.

    Parameters
    ----------
    rows : list of dict
        Runs with ``e_max`` and ``diverged`` (:func:`~fracjoint.sim.studies.robust.simulate_set`).

    Returns
    -------
    float
        e_max (rad), or inf.
    """
    return math.inf if any(r["diverged"] for r in rows) else max(r["e_max"] for r in rows)


def front_text(front_report: dict) -> str:
    """The front as a Markdown table, with the answer per floor.

    Parameters
    ----------
    front_report : dict
        A result of :func:`~fracjoint.sim.studies.robust.front`.

    Returns
    -------
    str
        The Markdown, ending in a newline.
    """
    an, other = front_report["analysis"], front_report["other_floors"]
    lines = ["| disk floor | controller | certified | worst e_max [rad] | worst e_rms [rad] | "
             "min disk | min delay margin [ms] | λ1, λ2 |",
             "|---:|---|---|---:|---:|---:|---:|---|"]
    def row(label: str, kind: str, r: dict) -> str:
        delay = "-" if r["min_delay_s"] is None else _fmt(1e3 * r["min_delay_s"])
        orders = f"{r['gains']['lambda1']:.3g}, {r['gains']['lambda2']:.3g}"
        return (f"| {label} | {kind} | {'yes' if r['certified'] else 'NO'} | "
                f"{_fmt(r['worst_e_max'])} | {_fmt(r['worst_e_rms'])} | "
                f"{_fmt(r['min_disk'])} | {delay} | {orders} |")

    for k, level in enumerate(front_report["floors"]):
        lines += [row(f"{level:g}", kind, rows[k])
                  for kind, rows in front_report["controllers"].items()]
    lines += [row(f"max–min (≥ {_fmt(r['floor'])}, from {r['start_floor']:g})", kind, r)
              for kind, r in front_report["max_disk"].items()]
    floors = _floors_text(other)
    loop = (f"the digital loop (dt = {an['dt']:g} s, {an['delay_steps']} sample(s) of delay)"
            if an["digital"] else "the continuous loop")
    lines += ["", f"Each point is tuned, then certified on the grid and between its points, for "
              f"{loop}, with {floors or 'no other floor'}. The max–min rows raise each "
              "controller's smallest disk margin over the set as far as it goes from the "
              "front's certified design at the floor given, the other floors kept, and "
              "certify the floor in brackets.",
              "", "**Does fractional order help, at the margins an engineer requires?**", ""]
    lines += [f"- {line}" for line in front_report["answer"]]
    if not front_report["complete"]:
        lines += ["", f"The front was stopped after the floor {front_report['floors'][-1]:g}: "
                  "higher floors were not tried."]
    return "\n".join(lines) + "\n"


def front_answer(front_report: dict) -> list[str]:
    """Per floor: does fractional order help where both are certified?

    Parameters
    ----------
    front_report : dict
        A front's ``floors``, ``controllers`` and ``max_disk``
        (:func:`~fracjoint.sim.studies.robust.front`).

    Returns
    -------
    list of str
        One sentence per floor, and one on the max–min designs when both are certified.
    """
    c = front_report["controllers"]
    if "fractional" not in c or "integer" not in c:
        return ["Only one controller was tuned, so there is no comparison."]
    lines = []
    for f, i in zip(c["fractional"], c["integer"], strict=True):
        if not (f["certified"] and i["certified"]):
            which = [k for k, r in (("fractional", f), ("integer", i)) if not r["certified"]]
            lines.append(f"disk ≥ {f['floor']:g}: not certified for {' and '.join(which)}.")
            continue
        gain = 1 - f["worst_e_max"] / i["worst_e_max"]
        lines.append(f"disk ≥ {f['floor']:g}: fractional {f['worst_e_max']:.4g} rad, integer "
                     f"{i['worst_e_max']:.4g} rad: "
                     + (f"fractional {100 * gain:.1f}% lower" if gain >= 0.01 else
                        "no measurable help (within 1%)" if gain > -0.01 else
                        f"fractional {100 * -gain:.1f}% higher"))
    top = front_report["max_disk"]
    if all(top.get(k, {}).get("certified") for k in ("fractional", "integer")):
        f, i = top["fractional"]["floor"], top["integer"]["floor"]
        lines.append(f"largest certified worst-case disk margin (max–min): fractional ≥ {f:g}, "
                     f"integer ≥ {i:g}: " + ("fractional reaches further" if f > i else
                                             "the same" if f == i else
                                             "integer reaches further"))
    return lines


def front_figure(front_report: dict, out: Path) -> None:
    """front.png: worst e_max against the disk-margin floor, both controllers, the max-min
    designs as stars.

    Parameters
    ----------
    front_report : dict
        What :func:`fracjoint.sim.studies.robust.front` returns.
    out : Path
        The folder of front.png.
    """
    import matplotlib  # deferred, as pyplot below: matplotlib loads in a second

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend is chosen

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for kind, style in (("fractional", "C0o-"), ("integer", "C3s-")):
        rows = [r for r in front_report["controllers"].get(kind, []) if r["certified"]]
        if rows:
            ax.plot([r["floor"] for r in rows], [r["worst_e_max"] for r in rows], style,
                    label=f"tuned {kind}")
        top = front_report["max_disk"].get(kind)
        if top and top["certified"]:
            ax.plot([top["floor"]], [top["worst_e_max"]], style[:2] + "*", markersize=12,
                    label=f"{kind}, max–min design")
    ax.set(xlabel="floor on the coupled disk margin [-]", ylabel="worst e_max over the set "
           "[rad]", title="The margin front (certified points)")
    ax.legend(fontsize=8)
    save_figure(out / "front.png", fig)


def design_figures(report: dict, margin_grids: dict[str, np.ndarray], scenario: Scenario,
                   chosen: dict[str, Scenario], box: Box, out: Path) -> list[str]:
    """The figures of a robust design: the margin and e_max across the set, the gain map.

    Parameters
    ----------
    report : dict
        The report of :func:`fracjoint.sim.studies.robust.robust_design` so far.
    margin_grids : dict
        Per controller, the certificate's (set point, pose) margin grid.
    scenario : Scenario
        The scenario with its own gains.
    chosen : dict
        Per controller, the tuned scenario.
    box : Box
        The uncertainty set.
    out : Path
        The folder of the figures.

    Returns
    -------
    list of str
        The files written, by name.
    """
    import matplotlib  # deferred, as pyplot below: matplotlib loads in a second

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend is chosen

    r0 = box.ranges[0]
    names = []
    # worst-case coupled disk margin across the set (over poses), per controller
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for kind, disk in margin_grids.items():
        x = np.linspace(r0.lo, r0.hi, disk.shape[0]) if box.dim == 1 \
            else np.arange(disk.shape[0])
        ax.plot(x, np.nanmin(disk, axis=1), label=f"tuned {kind}")
    if report["floors"]["disk"]:
        ax.axhline(report["floors"]["disk"], color="k", ls=":", label="floor")
    ax.set(xlabel=r0.label if box.dim == 1 else "grid point", ylabel="min disk margin over "
           "poses [-]", title="Worst-case coupled disk margin across the set")
    ax.legend(fontsize=8)
    save_figure(out / "margin_across_set.png", fig)
    names.append("margin_across_set.png")
    # e_max across the set
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for label, rows, style in [("paper fractional", report["paper"]["fractional"]["simulation"],
                                "C0:"), ("paper integer", report["paper"]["integer"]["simulation"],
                                         "C3:")] + [
            (f"tuned {k}", v["simulation"], "C0-" if k == "fractional" else "C3-")
            for k, v in report["controllers"].items()]:
        line = [r for r in rows if _on_first_range(r["point"], box)]
        line.sort(key=lambda r: r["point"][r0.label])
        ax.semilogy([r["point"][r0.label] for r in line], [r["e_max"] for r in line], style,
                    marker="o", ms=3, label=label)
    ax.axhline(0.125, color="k", ls=":", lw=0.8)
    ax.set(xlabel=r0.label, ylabel="e_max [rad]", title="Worst tracking error across the set")
    ax.legend(fontsize=8)
    save_figure(out / "e_max_across_set.png", fig)
    names.append("e_max_across_set.png")
    for kind in ("fractional", "integer"):  # the map of the first tuned controller
        if kind in chosen:
            names.append(_gain_map(chosen[kind], kind, scenario, report, box, out))
            break
    return names


def _on_first_range(point: dict, box: Box) -> bool:
    others = box.ranges[1:]
    return all(abs(point[r.label] - (r.lo + r.hi) / 2) < 1e-9 for r in others)


def _gain_map(tuned: Scenario, kind: str, paper: Scenario, report: dict, box: Box, out: Path,
              size: int = 36) -> str:
    """MIMO stability over the weakest joint's (Kp, Ki) at the certificate's worst point."""
    import matplotlib.pyplot as plt  # deferred: matplotlib loads in a second
    from matplotlib.colors import ListedColormap

    cert = report["controllers"][kind]["certificate"]
    point = tuple(cert["worst_point"]["box"][r.label] for r in box.ranges)
    pose = np.array(cert["worst_point"]["pose"])
    at = tuned.updated(box.assignments(point))
    joint = int(np.argmin([m["disk"] for m in coupled_margins(coupled_loop(at, pose))["loop"]]))
    kp0, ki0 = at.controller.Kp[joint], at.controller.Ki[joint]
    kps, kis = np.geomspace(kp0 / 10, kp0 * 10, size), np.geomspace(ki0 / 10, ki0 * 10, size)
    thetas = []
    for ki in kis:
        for kp in kps:
            Kp, Ki = at.controller.Kp.copy(), at.controller.Ki.copy()
            Kp[joint], Ki[joint] = kp, ki
            thetas.append(linear_loop(at.updated({"controller.Kp": Kp.tolist(),
                                                  "controller.Ki": Ki.tolist()}), pose).theta)
    structure = at.model.structure
    chunks = np.array_split(np.array(thetas), (os.cpu_count() or 1) * 4)
    with ProcessPoolExecutor() as pool:
        counts = [c for part in pool.map(_classify, [(structure, ch) for ch in chunks])
                  for c in part]
    Z = np.array(counts).reshape(size, size)
    fig, ax = plt.subplots(figsize=(6.0, 4.8))
    ax.pcolormesh(kps, kis, (Z == 0).astype(float), shading="nearest",
                  cmap=ListedColormap(["#f4c7c3", "#c8e6c9"]), vmin=0, vmax=1)
    ax.loglog([kp0], [ki0], "k*", ms=13, label=f"tuned {kind}")
    pk, pi = paper.controller.Kp[joint], paper.controller.Ki[joint]
    ax.loglog([pk], [pi], "ko", mfc="none", ms=9, label="paper's gains")
    ax.set(xlabel=f"Kp of joint {joint + 1}", ylabel=f"Ki of joint {joint + 1}",
           title="MIMO stability at the worst point (green: stable)")
    ax.legend(fontsize=8)
    save_figure(out / "gain_map.png", fig)
    return "gain_map.png"


def rigorous_text(summary: dict) -> str:
    """What the ball-arithmetic proof of a design established, and what it leaves out.

    Parameters
    ----------
    summary : dict
        A result of :func:`fracjoint.sim.studies.proof.prove_design`.

    Returns
    -------
    str
        One sentence.
    """
    proved = "".join(f", {name}" for name in summary["floors_proved"])
    loop = "digital" if summary.get("digital") else "continuous"
    verdict = (f"the {loop} frozen-pose loop is proved stable{proved}, over the set x the "
               "whole trajectory" if summary["stable"] else f"NOT proved: {summary['failure']}")
    return (f"{verdict} ({summary['parameter_cells']} parameter cells, {summary['cells']} "
            f"cells, {summary['seconds']:.0f} s, `{summary['certificate']}`); not covered: "
            + "; ".join(summary["floors_not_proved"] + summary["not_proved"]) + ".")


def report_text(report: dict) -> str:
    """report.md: what was checked, the side-by-side table and the answer.

    Parameters
    ----------
    report : dict
        A result of :func:`~fracjoint.sim.studies.robust.robust_design`.

    Returns
    -------
    str
        The Markdown, ending in a newline.
    """
    rows = [("paper fractional", report["paper"]["fractional"], None),
            ("paper integer", report["paper"]["integer"], None)]
    rows += [(f"tuned {k}", v, v["certificate"]) for k, v in report["controllers"].items()]
    fl = report["floors"]
    an = report["analysis"]
    loop = (f"the digital loop (dt = {an['dt']:g} s, zero-order hold, {an['delay_steps']} "
            "sample(s) of computation delay, the scenario's operator)" if an["digital"]
            else "the continuous loop (exact s^-λ)")
    lines = ["# Robust design", "",
             "| controller | worst e_max [rad] | worst e_rms [rad] | diverged | certified | "
             "min disk margin [-] | min delay margin [ms] | min phase margin [deg] |",
             "|---|---:|---:|---|---|---:|---:|---:|"]
    for name, entry, cert in rows:
        sim = entry["simulation"]
        m = None if cert is None else cert["margins"]
        lines.append(
            f"| {name} | {_fmt(worst_e_max(sim))} | {_fmt(max(r['e_rms'] for r in sim))} | "
            f"{'yes' if any(r['diverged'] for r in sim) else 'no'} | "
            + ("-" if cert is None else ("yes" if cert["certified"] else "NO")) + " | "
            + ("-" if m is None else _fmt(m["disk"])) + " | "
            + ("-" if m is None or m["delay_s"] is None else _fmt(1e3 * m["delay_s"])) + " | "
            + ("-" if m is None else _fmt(m["phase_deg"])) + " |")
    lines += ["", answer(report), ""]
    for kind, v in report["controllers"].items():
        why = not_certified(v["certificate"])
        if why:
            lines += [f"**{kind} is NOT certified:** {why}", ""]
        if "rigorous" in v:
            lines += [f"**{kind}, rigorous certificate:** {rigorous_text(v['rigorous'])}", ""]
    lines += ["## What is checked", "",
              f"- Set: {_ranges(report['box'])}, {len(report['poses'])} frozen poses along the "
              "whole trajectory.",
              f"- Margins: of the coupled loop broken at the motor voltages, {loop}; each "
              "joint with the others closed and all joints at once. Floors: "
              + _floors_text(fl) + ".",
              "- Certificate: at every point of a grid over set × poses the MIMO argument "
              "principle and the margins against the floors, of the loop as analysed; between "
              "neighbouring grid points a zero-exclusion test on the floors' slack of that "
              "loop (positive: every floor holds and the zero count cannot change; halved "
              "where it cannot decide). It certifies the frozen-pose linearisation at sampled "
              "frequencies; it is not a proof for the time-varying nonlinear loop.",
              "- Evidence for the nonlinear loop: compiled simulations with the scenario's "
              "operator and delay at the corners of the set and at 9 values along each range.",
              "- Optimiser: IPOPT on a p-mean (p = 48) of the error norm from the rollout with a "
              "finite-state operator (Oustaloup for the fractional controller); the floors' "
              "slack of every nearly active loop linearised each trust-region round, every "
              "accepted step checked exactly."]
    for kind, v in report["controllers"].items():
        g = v["grid_search"]
        lines.append(f"- {kind}: optimiser {v['optimiser']['seconds']:.0f} s, "
                     f"{v['optimiser']['evaluations']['objective']} rollouts and "
                     f"{v['optimiser']['evaluations']['jacobian']} Jacobians; chosen start: "
                     f"{v['optimiser']['chosen']}"
                     + "".join(f" (the certificate rejected the candidate from the start "
                               f"'{r['start']}' (optimiser: {r['status']}), worst e_max "
                               f"{r['worst_e_max']:.4g} rad)"
                               for r in v["optimiser"]["rejected_by_certificate"])
                     + f"; certificate {v['certificate_seconds']:.0f} s. A brute-force "
                     + (f"grid of {g['points']} points ({g['per_axis']} per parameter"
                        if g["per_axis"] else f"Latin hypercube of {g['points']} points "
                        f"(fewer than two per parameter fit")
                     + ", same budget) reaches worst e_max "
                     f"{_fmt(g['worst_e_max'])} rad"
                     + ("" if g["feasible"] else " (no grid point met the margin floors)") + ".")
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in report.get("figures", [])]
    return "\n".join(lines) + "\n"


def _floors_text(floors: dict) -> str:
    """The floors that ask something (a gain floor of 1 or a phase floor of 0 does not)."""
    units = {"disk": "", "delay_s": " s", "gain": "", "phase_deg": "°"}
    shown = [f"{key.removesuffix('_s').removesuffix('_deg')} ≥ {value:g}{units[key]}"
             for key, value in floors.items()
             if value is not None and value > (1 if key == "gain" else 0)]
    return ", ".join(shown) or "none"


def not_certified(cert: dict) -> str:
    """Why a certificate fails, in one sentence ('' when it holds).

    Parameters
    ----------
    cert : dict
        A certificate's JSON (:meth:`~fracjoint.sim.analysis.certify.Certificate.to_json`).

    Returns
    -------
    str
        The sentence, or ``""`` when the certificate holds.
    """
    if cert["certified"]:
        return ""
    parts = []
    if not cert["stable"]:
        kinds = sorted({f["kind"] for f in cert["failures"]})
        parts.append(f"unstable at {len(cert['failures'])} {' and '.join(kinds)}(s) of the grid")
    for miss in cert["shortfalls"]:
        if miss["value"] is None:  # the floors' zero exclusion between grid points
            parts.append(f"the floors could not be shown to hold on {miss['count']} "
                         "segment(s) between grid points")
            continue
        parts.append(f"{miss['margin']} {miss['value']:.4g} misses the floor {miss['floor']:g} "
                     f"(by {abs(miss['value'] - miss['floor']):.3g}) at "
                     + ", ".join(f"{k} = {v:.3g}" for k, v in miss["box"].items())
                     + f", pose {np.round(miss['pose'], 3).tolist()}")
    return "; ".join(parts) + "."


def answer(report: dict) -> str:
    """The plain answer: does fractional order help once both are tuned for the same set?

    Parameters
    ----------
    report : dict
        A result of :func:`~fracjoint.sim.studies.robust.robust_design`.

    Returns
    -------
    str
        A Markdown paragraph.
    """
    c = report["controllers"]
    if "fractional" not in c or "integer" not in c:
        return "Only one controller was tuned, so there is no comparison."
    f, i = c["fractional"]["worst_e_max"], c["integer"]["worst_e_max"]
    gf = c["fractional"]["gains"]
    orders = f"λ1 = {gf['lambda1']:.3g}, λ2 = {gf['lambda2']:.3g}"
    if not (math.isfinite(f) and math.isfinite(i)):
        verdict = ("Not comparable: the tuned "
                   + " and the ".join(k for k, v in (("fractional", f), ("integer", i))
                                      if not math.isfinite(v)) + " diverged somewhere in the set")
    elif (gain := 1 - f / i) >= 0.10:
        verdict = f"Yes: {100 * gain:.0f}% lower"
    elif gain >= 0.01:
        verdict = f"Only slightly: {100 * gain:.1f}% lower"
    elif gain > -0.01:
        verdict = "No, not measurably (within 1%)"
    else:
        verdict = f"No: {100 * -gain:.1f}% higher"
    return (f"**Does fractional order help once both controllers are tuned for the same set?** "
            f"{verdict}. The tuned fractional controller ({orders}) has a worst-case e_max of "
            f"{f:.4g} rad against {i:.4g} rad for the tuned integer one. With the scenario's "
            f"gains: fractional {report['paper']['fractional']['worst_e_max']:.3g} rad, "
            f"integer {report['paper']['integer']['worst_e_max']:.3g} rad.")


def _ranges(box: list[dict]) -> str:
    return ", ".join(f"{'+'.join(r['keys'])} in [{r['lo']:g}, {r['hi']:g}]" for r in box)


def _fmt(v) -> str:
    return "-" if v is None else ("inf" if v == math.inf else f"{v:.4g}")
