"""The outputs of ``fracjoint identify``: identified.toml, identify.json, uncertainty.toml,
report.md and its figures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from fracjoint.derive.model import ACTUATOR_KEYS, LINK_KEYS

from ..analysis.identify import Identification
from ..core.io import save_figure, toml_text, write_json, write_text

#: The box of uncertainty.toml is the k-sigma interval of log p (k = 3: 99.7% each).
K_SIGMA = 3.0
#: Keys the controller has an estimate of: their box is on controller.estimates (the
#: controller's value over the truth), the others' on model.scale (the plant's).
ESTIMATED = ("Jm", "Bm", "K", "km")


def model_table(model) -> dict:
    """A model file's table for ``model`` (planar or spatial).

    Parameters
    ----------
    model : Model
        The model (:class:`fracjoint.derive.model.Model`), e.g. the identified one.

    Returns
    -------
    dict
        ``name``, ``gravity``, ``links`` and ``actuators`` (planar), or ``name``, ``urdf``,
        ``base``, ``tip``, ``gravity`` and ``actuators`` (spatial): per-joint lists.
    """
    acts = {k: list(getattr(model, k)) for k in ACTUATOR_KEYS}
    if model.structure.kind == "planar":
        return {"name": model.name, "gravity": model.gravity,
                "links": {k: list(getattr(model, k)) for k in LINK_KEYS}, "actuators": acts}
    return {"name": model.name, "urdf": model.urdf, "base": model.chain.base_link,
            "tip": model.chain.tip_link, "gravity": list(model.gravity), "actuators": acts}


def uncertainty_table(result: Identification, model_file: str) -> tuple[dict, list[str]]:
    """A scenario for ``tune`` over the k-sigma box, and ``montecarlo`` lognormal flags.

    Parameters
    ----------
    result : Identification
        The identification: its free parameters and SDs of log p.
    model_file : str
        The model file the scenario names (``model.file``).

    Returns
    -------
    tuple of (dict, list of str)
        The scenario table (with ``robust.box``, one ``KEY=LO:HI`` per key with a finite SD
        among Jm, Bm, K, km, R, L and kb, where any) and the matching ``--lognormal
        KEY=1:SD`` flags.
    """
    box, flags = [], []
    for key in dict.fromkeys(p.key for p in result.params):
        sds = [s for p, s in zip(result.params, result.sd_log, strict=True) if p.key == key]
        sd = max(sds) if np.all(np.isfinite(sds)) else math.nan  # a joint unidentified: no box
        if not np.isfinite(sd) or key not in (*ESTIMATED, "R", "L", "kb"):
            continue
        scenario_key = f"controller.estimates.{key}" if key in ESTIMATED else f"model.scale.{key}"
        lo, hi = (float(np.exp(s * K_SIGMA * sd)) for s in (-1, 1))
        box.append(f"{scenario_key}={lo!r}:{hi!r}")
        flags.append(f"--lognormal {scenario_key}=1:{sd:.6g}")
    table = {"model": {"file": model_file},
             "controller": {"estimates": dict.fromkeys(ESTIMATED, 1.0)}}
    return table | ({"robust": {"box": box}} if box else {}), flags


FIGURES = ("fit.png", "residuals.png", "intervals.png")


def write_outputs(result: Identification, out: Path) -> None:
    """Write the files and figures to ``out``.

    Parameters
    ----------
    result : Identification
        The identification.
    out : Path
        The output folder: ``identified.toml``, ``identify.json``, ``uncertainty.toml``,
        ``report.md`` and :data:`FIGURES`.
    """
    write_text(out / "identified.toml", toml_text(
        model_table(result.model), f"identified by fracjoint identify from {result.model.source}"))
    write_json(out / "identify.json", result.to_json())
    table, flags = uncertainty_table(result, "identified.toml")
    write_text(out / "uncertainty.toml", toml_text(table, (
        f"fracjoint tune --scenario {out / 'uncertainty.toml'}: the box is each key's "
        f"{K_SIGMA:g}-sigma interval of log p (the widest over joints);\nJm, Bm, K, km as the "
        "controller's estimate over the truth, R, L, kb as a factor on the plant.\n"
        "Monte Carlo over the same: fracjoint montecarlo --scenario uncertainty.toml "
        + " ".join(flags))))
    _figures(result, out)
    write_text(out / "report.md", report_text(result))


def report_text(result: Identification) -> str:
    """report.md: the estimates with their intervals, the noise and fit per signal, the
    warnings, the figures.

    Parameters
    ----------
    result : Identification
        The identification.

    Returns
    -------
    str
        The Markdown, ending in a newline.
    """
    data = result.to_json()
    lines = ["# Identification", "", f"From {result.model.source}: {len(result.params)} free "
             f"parameters, {result.iterations} IPOPT iterations, {result.wall_s:.1f} s.", "",
             "| parameter | model file | estimate | std | 95% interval |",
             "|---|---:|---:|---:|---|"]
    for (name, v), start in zip(data["parameters"].items(), result.start, strict=True):
        lo, hi = v["ci95"]
        ci = f"[{lo:.5g}, {hi:.5g}]" if lo is not None else "not identifiable"
        std = "-" if v["std"] is None else f"{v['std']:.3g}"
        lines.append(f"| {name} | {start:.5g} | {v['estimate']:.5g} | {std} | {ci} |")
    lines += ["", "| signal | noise SD (estimated) | RMS residual | R² |", "|---|---:|---:|---:|"]
    lines += [f"| {c} | {data['noise'][c]:.3g} | {f['rms']:.3g} | {f['r2']:.6f} |"
              for c, f in data["fit"].items()]
    lines += ["", "Intervals: estimate × exp(±1.96 SD of log p), SDs from the Gauss–Newton "
              "Fisher information at the optimum (the initial states estimated alongside)."]
    if data["warnings"]:
        lines += ["", "**Warnings**", ""] + [f"- {w}" for w in data["warnings"]]
    lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in FIGURES]
    return "\n".join(lines) + "\n"


def _figures(result: Identification, out: Path) -> None:
    import matplotlib  # deferred, as pyplot below: matplotlib loads in a second

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend is chosen

    columns = list(result.traces[0])
    for name, residual in (("fit.png", False), ("residuals.png", True)):
        fig, axes = plt.subplots(len(columns), 1, figsize=(7.0, 1.6 * len(columns) + 0.6),
                                 sharex=True, squeeze=False)
        for ax, c in zip(axes[:, 0], columns, strict=True):
            for k, trace in enumerate(result.traces):
                t, y, fit = trace[c]
                if residual:
                    ax.plot(t, y - fit, lw=0.6, color=f"C{k}")
                else:
                    ax.plot(t, y, lw=0.6, color="0.6", label="measured" if k == 0 else None)
                    ax.plot(t, fit, lw=1.0, color=f"C{k}", label="fitted" if k == 0 else None)
            ax.set_ylabel(c, fontsize=8)
        axes[-1, 0].set_xlabel("t [s]")
        axes[0, 0].set_title("residuals (measured - fitted)" if residual
                             else "measured and fitted")
        if not residual:
            axes[0, 0].legend(fontsize=7, loc="upper right")
        save_figure(out / name, fig)
    fig, ax = plt.subplots(figsize=(7.0, 0.3 * len(result.params) + 1.2))
    ratio, ci = result.estimate / result.start, result.ci95() / result.start[:, None]
    ok = np.isfinite(ci).all(axis=1)
    y = np.arange(len(result.params))
    ax.errorbar(ratio[ok], y[ok], xerr=np.abs(ci[ok].T - ratio[ok]), fmt="o", ms=3,
                capsize=2, label="estimate, 95% interval")
    ax.plot(ratio[~ok], y[~ok], "x", color="C3", label="not identifiable")
    ax.axvline(1.0, color="0.6", lw=0.8)
    ax.set(yticks=y, xscale="log", xlabel="value / model file's value")
    ax.set_yticklabels([p.name for p in result.params], fontsize=7)
    ax.invert_yaxis()
    ax.legend(fontsize=7)
    save_figure(out / "intervals.png", fig)
