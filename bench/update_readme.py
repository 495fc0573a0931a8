"""Refresh the generated sections of the README and the manual from the commands that
produce them.

    python bench/update_readme.py [--out DIR] [--only NAME ...]
    python bench/update_readme.py --check

Each section sits between ``<!-- BEGIN generated:NAME -->`` and ``<!-- END generated:NAME -->``
in README.md or a page of docs/, and is replaced by what its command writes (figure links
relative to the page); nothing in a section is typed by hand. ``--check`` recomputes the
deterministic sections (those that hold no timings) and exits 1 when a page differs, naming
them; CI runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from fracjoint.derive.methods import (
    FIXED_MEMORY,
    FULL_MEMORY,
    RATIONAL_METHODS,
    REFERENCE_RATIONAL,
    SHORT_MEMORY,
)

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    """Run a ``fracjoint ...`` command line with this interpreter's fracjoint."""
    return subprocess.run([sys.executable, "-m", "fracjoint.sim.cli", *cmd[1:]], **kwargs)
ALPHAS = ["-0.5", "-0.8", "0.5"]


def operator_table(out: Path) -> str:
    cmd = ["fracjoint", "operator", "--method", "all", "--alpha", *ALPHAS, "--out",
           str(out / "operators")]
    _run(cmd, check=True, stdout=subprocess.DEVNULL)
    shown = " ".join([*cmd[:-1], "out/operators"])
    return f"`{shown}` (dt = 1e-3 s, T = 10 s, K = 1, band 1e-3..1e3 rad/s, N = 5, " \
           f"gl-short memory 1 s):\n\n" + (out / "operators" / "summary.md").read_text()


def reproduce_section(out: Path) -> str:
    target = out / "reproduce"
    _run(["fracjoint", "reproduce", "--out", str(target)], check=True,
                   stdout=subprocess.DEVNULL)
    figures = ROOT / "docs" / "figures" / "reproduce"
    figures.mkdir(parents=True, exist_ok=True)
    for png in sorted(target.glob("*.png")):
        shutil.copyfile(png, figures / png.name)
    report = (target / "report.md").read_text()
    body = report.split("\n", 2)[2].split("## Figures")[0].replace("## ", "#### ")
    images = "\n".join(f"![{p.stem}](docs/figures/reproduce/{p.name})"
                        for p in sorted(figures.glob("*.png")))
    return f"`fracjoint reproduce --out out/reproduce`:\n\n{body.strip()}\n\n{images}\n"


def manifest_table(out: Path) -> str:
    manifest = json.loads((ROOT / "generated" / "manifest.json").read_text())
    rows = ["| function | inputs (sizes) | outputs (sizes) | operations | work (arg, res, iw, w) |",
            "|---|---|---|---:|---|"]
    for f in manifest["functions"]:
        io = [", ".join(f"{a['name']} ({a['size']})" for a in f[k]) for k in ("inputs", "outputs")]
        w = f["work"]
        rows.append(f"| `{f['name']}` | {io[0]} | {io[1]} | {f['operations']} | "
                    f"{w['sz_arg']}, {w['sz_res']}, {w['sz_iw']}, {w['sz_w']} |")
    model = manifest["model"]
    emb = manifest["embedded_controller"]
    ops = ["| operator | states | memory per operator [bytes] | coefficients [bytes] |",
           "|---|---:|---:|---:|"]
    for name, op in emb["per_operator_bytes"].items():
        ops.append(f"| {name} | {op['states']} | {op['memory']} | {op['coefficients']} |")
    gl = emb["gl_window_bytes"]
    return (f"From `generated/manifest.json` (model `{model['name']}`, {model['links']} links, "
            f"CasADi {manifest['versions']['casadi']}):\n\n" + "\n".join(rows) + "\n\n"
            f"Its `embedded_controller` entry: what the controller step needs besides its "
            f"arguments, per operator (rational methods at the default order N = "
            f"{emb['order']}; two operators per controller), plus "
            f"{emb['derivative_filter_state_bytes']} bytes of derivative-filter state and "
            f"{emb['controller_parameters_bytes']} bytes of parameters:\n\n" + "\n".join(ops)
            + f"\n\nA Grünwald–Letnikov window of L samples takes {gl['memory']} bytes of memory "
            f"and {gl['coefficients']} bytes of coefficients.\n")


def bench_table(out: Path) -> str:
    proc = _run(["fracjoint", "bench", "--json"], check=True, capture_output=True,
                          text=True)
    from fracjoint.sim.studies.bench import table

    return ("`fracjoint bench` on this project's machine (2 cores; one core per run):\n\n"
            + table(json.loads(proc.stdout)))


def stability_section(out: Path) -> str:
    target = out / "stability"
    figures = ROOT / "docs" / "figures" / "stability"
    figures.mkdir(parents=True, exist_ok=True)
    maps = [("kp_ki", "controller.Kp=0.02:0.6:100", "controller.Ki=0.05:2.0:100"),
            ("estimate_lambda2",
             "controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K=0.1:2.0:80",
             "controller.lambda2=0.3:1.0:60")]
    shown = []
    for name, x, y in maps:
        cmd = ["fracjoint", "stability", "region", "--x", x, "--y", y, "--out",
               str(target / name)]
        _run(cmd, check=True, stdout=subprocess.DEVNULL)
        shutil.copyfile(target / name / "region.png", figures / f"region_{name}.png")
        shown.append(f"`fracjoint stability region --x {x} --y {y} --out DIR`:\n\n"
                     f"![region {name}](docs/figures/stability/region_{name}.png)\n")
    check = stability_check_text()
    sens = _run(["fracjoint", "stability", "sensitivity"], check=True,
                          capture_output=True, text=True).stdout
    agree = _run(["fracjoint", "stability", "agreement"], capture_output=True,
                           text=True).stdout
    return (check + "\n".join(shown) + "\n`fracjoint stability sensitivity`:\n\n" + sens
            + "\n`fracjoint stability agreement` (the linear verdict beside the nonlinear "
            "simulation):\n\n" + agree)


FRONT = ["--points", "500", "--poses", "8"]  # per tune of the front (defaults: 1000, 16)
DETAIL = ["--points", "2000"]  # the default floors' study: a denser certificate than default


def robust_section(out: Path) -> str:
    """The margin front (``fracjoint tune --front`` with :data:`FRONT`, an hour or so) and,
    in detail, ``fracjoint tune`` at the scenario's floors (:data:`DETAIL`). With
    FRACJOINT_README_REUSE=1 existing ``OUT/tune/front.json`` and ``OUT/tune_default/tune.json``
    are used as they are."""
    target, default = out / "tune", out / "tune_default"
    reuse = os.environ.get("FRACJOINT_README_REUSE")
    if not (reuse and (target / "front.json").is_file()):
        _run(["fracjoint", "tune", "--front", *FRONT, "--out", str(target)],
             stdout=subprocess.DEVNULL)
    if not (reuse and (default / "tune.json").is_file()):
        _run(["fracjoint", "tune", *DETAIL, "--out", str(default)], stdout=subprocess.DEVNULL)
    from fracjoint.sim.studies.tune_report import front_text, report_text

    front = json.loads((target / "front.json").read_text())
    report = json.loads((default / "tune.json").read_text())
    figures = ROOT / "docs" / "figures" / "tune"
    figures.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(target / "front.png", figures / "front.png")
    for name in report["figures"]:
        shutil.copyfile(default / name, figures / name)
    body = report_text(report).split("## Figures")[0].replace("# Robust design\n\n", "")
    body = body.replace("## What is checked", "#### What is checked")
    images = "\n".join(f"![{Path(f).stem}](docs/figures/tune/{f})" for f in report["figures"])
    points = next(iter(report["controllers"].values()))["certificate"]["points"]
    return (f"`fracjoint tune --front {' '.join(FRONT)} --out out/tune` on the paper "
            f"scenario (default set and settings otherwise; {front['wall_s'] / 60:.0f} min on "
            "this project's 2-core machine, shared with other jobs):\n\n"
            + front_text(front) + "\n![front](docs/figures/tune/front.png)\n\n"
            "#### At the default floors, in detail\n\n"
            f"`fracjoint tune {' '.join(DETAIL)} --out out/tune` (every other setting the "
            f"scenario's: certificate grids of {points} points and the segments between them; "
            f"{report['wall_s'] / 60:.1f} min on this project's 2-core machine, shared with "
            "other jobs):\n\n"
            + body.strip() + "\n\n" + images + "\n")


CHAIN_POSES = 64  # the true robot's margins at poses evenly spaced along the circle


def _true_robot(path: Path):
    """Write the bench's true robot (:func:`fracjoint.sim.studies.bench.true_robot`) as a
    model file; return the model."""
    from fracjoint.sim.core.io import toml_text, write_text
    from fracjoint.sim.studies.bench import true_robot
    from fracjoint.sim.studies.identify import model_table

    robot = true_robot()
    write_text(path, toml_text(model_table(robot), "the chain's true robot: two_link_paper "
                               "with the actuator values off by tens of percent"))
    return robot


def _on_true_robot(design: Path, robot: Path) -> dict:
    """A design on the true robot: its compiled run and its digital loop's coupled margins
    at :data:`CHAIN_POSES` poses along the circle."""
    from fracjoint.sim.analysis.margins import coupled_loop, coupled_margins, worst
    from fracjoint.sim.analysis.uncertainty import trajectory_poses
    from fracjoint.sim.core.scenario import load_scenario
    from fracjoint.sim.core.simulate import simulate

    sc = load_scenario(design, ["simulation.delay_steps=1"]).on_plant(robot)
    run = simulate(sc, "compiled", progress=False).metrics
    unstable, disks, delays = 0, [], []
    for pose in trajectory_poses(sc, CHAIN_POSES):
        loop = coupled_loop(sc, pose, digital=True)
        if loop.unstable_zeros():
            unstable += 1
            continue
        m = worst(coupled_margins(loop))
        disks.append(m["disk"])
        delays.append(m["delay_s"] if m["delay_s"] is not None else float("inf"))
    return {"e_max": run["e_max"], "e_rms": run["e_rms"], "u_max": run["u_max"],
            "diverged": run["diverged"], "unstable_poses": unstable,
            "disk": min(disks) if disks else None, "delay_s": min(delays) if delays else None}


def identify_chain_section(out: Path) -> str:
    """identify -> tune -> the true robot: a log of a robot unlike its model file, the fit,
    a design tuned over the identified set beside one from the typed-in values and the
    paper's gains, all three on the true robot. FRACJOINT_README_REUSE=1 keeps finished tunes."""
    target = out / "chain"
    target.mkdir(parents=True, exist_ok=True)
    robot, log = target / "true.toml", target / "log.csv"
    truth = _true_robot(robot)
    typed = target / "typed.toml"
    typed.write_text('[model]\nfile = "two_link_paper.toml"\n\n[controller.estimates]\n'
                     "Jm = 1.0\nBm = 1.0\nK = 1.0\nkm = 1.0\n")
    steps = [["fracjoint", "experiment", "--model", str(robot), "--T", "10", "--seed", "1",
              "--out", str(log)],
             ["fracjoint", "identify", "--data", str(log), "--out", str(target / "identify")]]
    tunes = {"typed": ["fracjoint", "tune", "--scenario", str(typed), "--controller",
                       "fractional", "--out", str(target / "tune_typed")],
             "identified": ["fracjoint", "tune", "--scenario",
                            str(target / "identify" / "uncertainty.toml"), "--controller",
                            "fractional", "--out", str(target / "tune_identified")]}
    for cmd in steps:
        _run(cmd, check=True, stdout=subprocess.DEVNULL)
    reuse = os.environ.get("FRACJOINT_README_REUSE")
    running = [subprocess.Popen([sys.executable, "-m", "fracjoint.sim.cli", *cmd[1:]],
                                stdout=subprocess.DEVNULL)  # side by side: one core each
               for name, cmd in tunes.items()
               if not (reuse and (target / f"tune_{name}" / "tune.json").is_file())]
    for proc in running:
        proc.wait()
    fit = json.loads((target / "identify" / "identify.json").read_text())
    errors, inside = [], 0
    for name, v in fit["parameters"].items():
        key, j = name.removeprefix("actuators.").rstrip("]").split("[")
        true = getattr(truth, key)[int(j)]
        errors.append(abs(v["estimate"] / true - 1))
        inside += v["ci95"][0] is not None and v["ci95"][0] <= true <= v["ci95"][1]
    rows, minutes = [], []
    designs = [("typed-in values", "F = 0.2:1.8 around the model file's values (the paper's "
                "±80%)", target / "tune_typed"),
               ("identified", "the identified 3-sigma box (7 keys)", target / "tune_identified")]
    for label, box, folder in designs:
        whole = json.loads((folder / "tune.json").read_text())
        report = whole["controllers"]["fractional"]
        minutes.append(whole["wall_s"] / 60)
        rows.append((f"tuned, {label}", box, "yes" if report["certificate"]["certified"]
                     else "NO", _on_true_robot(folder / report["scenario_file"], robot)))
    rows.append(("the paper's gains (estimates 0.2 x the model file)", "-", "-",
                 _on_true_robot(ROOT / "sim" / "scenarios" / "paper.toml", robot)))
    table = ["| design | tuned over | certified over it | on the true robot: stable at "
             f"{CHAIN_POSES} poses | min disk margin | min delay margin [ms] | e_max [rad] | "
             "e_rms [rad] | peak voltage [V] |", "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for name, box, cert, r in rows:
        delay = "-" if r["delay_s"] is None else f"{1e3 * r['delay_s']:.3g}"
        disk = "-" if r["disk"] is None else f"{r['disk']:.3g}"
        stable = "yes" if not r["unstable_poses"] else f"NO ({r['unstable_poses']} unstable)"
        table.append(f"| {name} | {box} | {cert} | {stable} | {disk} | {delay} | "
                     f"{r['e_max']:.4g} | {r['e_rms']:.4g} | {r['u_max']:.3g} |")
    from fracjoint.sim.studies.bench import TRUE_FACTORS

    factors = ", ".join(f"{k} ×{a:g}/×{b:g}" for k, (a, b) in TRUE_FACTORS.items())
    return ("A true robot whose actuator values differ from the model file's (`true.toml`; "
            f"joint 1/joint 2: {factors}), a noisy 10 s chirp log of it, the fit, and two tuned "
            "fractional designs: one from the typed-in values (`typed.toml`: the model file, "
            "the controller's estimates 1, the packaged set and floors) and one over the "
            "identified set (`uncertainty.toml`, written by `identify`):\n\n```sh\n"
            + "\n".join(_shown(c).replace(str(out), "out") for c in [*steps, *tunes.values()])
            + "\n```\n\n"
            f"The fit ({len(errors)} actuator values, {fit['iterations']} IPOPT iterations): "
            f"largest error {100 * max(errors):.2g}% of the true value, the truth inside "
            f"{inside} of the {len(errors)} 95% intervals. The tunes took {minutes[0]:.0f} "
            f"and {minutes[1]:.0f} min side by side on this project's 2-core machine (shared "
            "with other jobs). Each design on the true robot "
            "(its gains and actuator values as tuned; the digital loop, one sample of "
            "delay; F = `controller.estimates.Jm+controller.estimates.Bm+"
            "controller.estimates.K`):\n\n" + "\n".join(table) + "\n")


IDENT_EXCITATIONS = ("chirp", "prbs", "multisine")
IDENT_MEASURED = ("q,theta,i", "q,theta", "q")


def identifiability_section(out: Path) -> str:
    """Which experiment identifies what: each excitation x measured set, a 2 s log of the
    chain's true robot, the 14 actuator values free."""
    from fracjoint.sim.analysis.identify import FREE_ACTUATOR

    target = out / "identifiability"
    target.mkdir(parents=True, exist_ok=True)
    robot = target / "true.toml"
    _true_robot(robot)
    rows = ["| excitation | measured | identifiable | combinations the data do not see | "
            "largest relative SD |", "|---|---|---|---|---:|"]
    for excitation in IDENT_EXCITATIONS:
        for measured in IDENT_MEASURED:
            log = target / f"{excitation}_{measured.replace(',', '_')}.csv"
            _run(["fracjoint", "experiment", "--model", str(robot), "--excitation", excitation,
                  "--measure", measured, "--T", "2", "--seed", "1", "--out", str(log)],
                 check=True, stdout=subprocess.DEVNULL)
            proc = _run(["fracjoint", "identify", "--data", str(log), "--json"], check=True,
                        capture_output=True, text=True)
            fit = json.loads(proc.stdout)
            sds = [v["std"] / v["estimate"] for v in fit["parameters"].values()
                   if v["std"] is not None]
            null = fit["nullspace"]
            keys = sorted({k.split("[")[0].removeprefix("actuators.") for d in null for k in d},
                          key=FREE_ACTUATOR.index)
            unseen = f"{len(null)}, in {', '.join(keys)}" if null else "-"
            rows.append(f"| {excitation} | {measured.replace(',', ', ')} | "
                        f"{'yes' if fit['identifiable'] else 'no'} | {unseen} | "
                        f"{max(sds):.2g} |")
    return ("`fracjoint experiment --excitation E --measure M --T 2` on the chain's true "
            "robot, then `fracjoint identify` with the 14 actuator values free (default noise):"
            "\n\n" + "\n".join(rows) + "\n\nAn unseen combination is a direction of "
            "log p the data do not see (the warning names it, weights and joints; its values "
            "are held at the model file's). The largest relative SD, over the values that "
            "are identified, compares how informative the excitations are.\n")


MC_STUDY = ["--samples", "2000", "--uniform",
            "controller.estimates.Jm+controller.estimates.Bm+controller.estimates.K=0.2:1.8",
            "--lognormal", "model.scale.m=1:0.25",
            "--set", f'operator.method="{REFERENCE_RATIONAL}"', "--seed", "1"]


def montecarlo_section(out: Path) -> str:
    """2000 samples of the estimate factor and the payload, for the paper's gains and for
    the tuned fractional controller (from the robust section's run, or a run made here)."""
    tuned = _tuned(out)
    figures = ROOT / "docs" / "figures" / "montecarlo"
    figures.mkdir(parents=True, exist_ok=True)
    from fracjoint.sim.studies.montecarlo import summary_table

    parts = []
    cases = [("paper", "the paper's gains", [])]
    if tuned.is_file():
        cases.append(("tuned", "the tuned fractional controller (`tuned_fractional.toml` of "
                      "`fracjoint tune`)", ["--scenario", str(tuned)]))
    for name, label, scenario in cases:
        target = out / "montecarlo" / name
        shutil.rmtree(target, ignore_errors=True)
        _run(["fracjoint", "montecarlo", *scenario, *MC_STUDY, "--out", str(target)],
             check=True, stdout=subprocess.DEVNULL)
        summary = json.loads((target / "summary.json").read_text())
        for f in summary["figures"]:
            shutil.copyfile(target / f, figures / f"{name}_{f}")
        images = "\n".join(f"![{name} {Path(f).stem}](docs/figures/montecarlo/{name}_{f})"
                           for f in summary["figures"])
        parts.append(f"**{label.capitalize()}** ({summary['wall_s']:.0f} s on this project's "
                     f"2-core machine):\n\n{summary_table(summary)}\n{images}\n")
    shown = _shown(MC_STUDY)
    return (f"`fracjoint montecarlo {shown} --out DIR` ([--scenario tuned_fractional.toml]), "
            "the estimate factor of Jm, Bm and K uniform on [0.2, 1.8] and the link masses "
            "lognormal (median 1, σ = 0.25):\n\n" + "\n".join(parts))


UQ_KEYS = ["--uniform", "controller.estimates.Jm=0.6:1.4", "--uniform",
           "controller.estimates.Bm=0.6:1.4", "--uniform", "controller.estimates.K=0.6:1.4",
           "--uniform", "controller.estimates.km=0.9:1.1", "--lognormal", "model.scale.Jm=1:0.1",
           "--lognormal", "model.scale.K=1:0.1", "--lognormal", "model.scale.R=1:0.1",
           "--lognormal", "model.scale.L=1:0.1", "--lognormal", "model.scale.kb=1:0.1",
           "--lognormal", "model.scale.m=1:0.25",
           "--set", f'operator.method="{REFERENCE_RATIONAL}"', "--seed", "1"]
UQ_SOBOL = 1024  # runs of the polynomial chaos (Saltelli would need 1024 x (10 + 2))
UQ_SOBOL_METHOD = "pce"
UQ_EVENT, UQ_LEVEL, UQ_CHECK = "disk_margin<0.3", 1000, 10000  # rare event, per level, plain
UQ_TAIL, UQ_TAIL_LEVEL = "e_max>0.22", 2000  # a failure at about 1e-5: runs and CoV
UQ_EPSILON, UQ_DELTA = 0.01, 0.01


def _shown(args: list[str]) -> str:
    return " ".join(a if " " not in a and '"' not in a and "<" not in a and ">" not in a
                    else f"'{a}'" for a in args)


def _tuned(out: Path) -> Path:
    """The tuned fractional design: the robust section's at the default floors, else one
    tuned here."""
    path = out / "tune_default" / "tuned_fractional.toml"
    if not path.is_file():
        _run(["fracjoint", "tune", "--controller", "fractional", "--out", str(path.parent)],
             check=True, stdout=subprocess.DEVNULL)
    return path


def uq_section(out: Path) -> str:
    """Sobol indices of the tuned fractional design over ten keys, a rare-event estimate of
    a margin below the design's floor with its brute-force check by plain samples, a rarer
    failure, and an epsilon/delta statement (half an hour or so)."""
    import numpy as np

    target = out / "uq"
    shutil.rmtree(target, ignore_errors=True)
    base = ["fracjoint", "montecarlo", "--scenario", str(_tuned(out)), *UQ_KEYS]

    def json_of(args: list[str], folder: str) -> dict:
        proc = _run([*base, *args, "--out", str(target / folder), "--json"],
                    capture_output=True, text=True)
        if proc.returncode not in (0, 1):
            raise RuntimeError(proc.stderr)
        return json.loads(proc.stdout)

    sobol = json_of(["--sobol", str(UQ_SOBOL), "--sobol-method", UQ_SOBOL_METHOD], "sobol")
    rare = json_of(["--rare", UQ_EVENT, "--samples", str(UQ_LEVEL)], "rare")
    check = json_of(["--event", UQ_EVENT, "--samples", str(UQ_CHECK), "--delta", "0.05"],
                    "check")
    tail = json_of(["--rare", UQ_TAIL, "--samples", str(UQ_TAIL_LEVEL)], "tail")
    proof = json_of(["--epsilon", str(UQ_EPSILON), "--delta", str(UQ_DELTA)], "proof")
    figures = ROOT / "docs" / "figures" / "uq"
    figures.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(target / "sobol" / "sobol.png", figures / "sobol.png")
    from fracjoint.sim.studies.uq import sobol_text

    widths = [v[k + "_ci95"][1] - v[k + "_ci95"][0] for idx in sobol["outputs"].values()
              for v in idx.values() for k in ("S1", "ST")]
    lo, hi = check["p_event"]["ci95"]
    est, cov = rare["estimate"], rare["cov"]
    point = ", ".join(f"`{k.split('.', 1)[1]}` = {v:.3g}" for k, v in
                      rare["design_point"].items()) if rare["design_point"] else "none"
    shown = _shown([*base[:2], "--scenario", "tuned_fractional.toml", *UQ_KEYS])
    return (f"`{shown} --sobol {UQ_SOBOL} --sobol-method {UQ_SOBOL_METHOD} --out DIR` on the "
            "tuned fractional design (the "
            f"robust section's, `tuned_fractional.toml`): {sobol['samples']} runs in "
            f"{sobol['wall_s'] / 60:.1f} min on this project's 2-core machine; the widest "
            f"95% interval is {max(widths):.3f} wide, the median one {np.median(widths):.3f}."
            "\n\n" + sobol_text(sobol) + "\n![Sobol indices](docs/figures/uq/sobol.png)\n\n"
            f"**A margin below the design's floor**: `--rare '{UQ_EVENT}' --samples "
            f"{UQ_LEVEL}` estimates P = {est:.3g} (coefficient of variation {cov:.2f}, "
            f"so about [{max(0.0, est * (1 - 2 * cov)):.3g}, {est * (1 + 2 * cov):.3g}] at two of "
            f"them) from {rare['runs']} runs in {rare['wall_s']:.0f} s ({rare['method']}); "
            f"the brute-force check, `--event '{UQ_EVENT}' --samples {UQ_CHECK} --delta "
            f"0.05`, finds {check['failures']} in {check['samples']} plain samples: "
            f"P = {check['p_event']['estimate']:.3g}, 95% interval [{lo:.3g}, {hi:.3g}] "
            f"({check['wall_s']:.0f} s). The most probable failure found: {point} "
            "(`design_point.toml`).\n\n"
            f"**A rarer failure**: `--rare '{UQ_TAIL}' --samples {UQ_TAIL_LEVEL}` estimates "
            f"P = {tail['estimate']:.3g} (coefficient of variation {tail['cov']:.2f}) from "
            f"{tail['runs']} runs in {tail['wall_s'] / 60:.1f} min.\n\n"
            f"**The randomised-robustness statement**: `--epsilon {UQ_EPSILON} --delta "
            f"{UQ_DELTA}` ran {proof['samples']} samples: {proof['statement']} "
            f"({'passed' if proof['passed'] else 'exit 1'}).\n")


EMBED_OPERATORS = (*RATIONAL_METHODS, FIXED_MEMORY, SHORT_MEMORY, FULL_MEMORY, "integer")


def _relative(value: float, precision: str) -> str:
    if precision == "double" and value == 0:
        return "0 (the same loop)"
    return f"{value:.1e}"


def embed_section(out: Path) -> str:
    """`fracjoint embed` for every operator method (and the integer law) in float and double
    on the paper scenario: the table of footprint, cost and tracking."""
    rows = ["| operator | precision | flash [B] | RAM [B] | stack [B] | instructions per step, "
            "mean / max | control rate at 168 MHz, worst step (estimate) | e_max [rad] | "
            "e_max vs double (relative) |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    reports = []
    for name in EMBED_OPERATORS:
        key = "controller.kind=integer" if name == "integer" else f"operator.method={name}"
        for precision in ("float", "double"):
            target = out / "embed" / f"{name}-{precision}"
            proc = _run(["fracjoint", "embed", "--target", "cortex-m4f", "--precision",
                         precision, "--set", key, "--out", str(target), "--json"], check=True,
                        capture_output=True, text=True)
            r = json.loads(proc.stdout)
            reports.append(r)
            ipc, loop = r["instructions_per_step"], r["closed_loop"]
            stack = (str(r["stack_bytes"]) if r["stack_bytes"] is not None else
                     f"{r['stack']['measured_high_water_bytes']} measured (recursive)")
            rate = r["control_rate_hz"]["at_max"]
            label = "integer (exact integrals)" if name == "integer" else f"`{name}`"
            rows.append(f"| {label} | {precision} | {r['flash_bytes']} | {r['ram_bytes']} | "
                        f"{stack} | {ipc['mean']:.0f} / {ipc['max']} | "
                        f"{rate / 1e3:.3g} kHz | {loop[precision]['e_max']:.6g} | "
                        f"{_relative(loop['e_max_rel_diff'], precision)} |")
    first = reports[0]
    tools = first["toolchain"]
    floats = [r for r in reports if r["precision"] == "float"]
    worst = max(r["closed_loop"]["e_max_rel_diff"] for r in floats)
    identical = all(r["max_abs_diff_vs_host"] == 0 for r in reports)
    single = sorted({f for r in floats for f in r["math_functions"]})
    double = sorted({f for r in reports if r["precision"] == "double"
                     for f in r["math_functions"]})
    return (f"`fracjoint embed --target cortex-m4f --precision P --set operator.method=M --out "
            f"DIR` on the paper scenario ({first['joints']} joints, N = {first['order']} for "
            f"the rational methods, dt = 1 ms, T = 10 s; {first['samples']} recorded samples "
            f"fed to the firmware), zig {tools['zig']} ({tools['clang']}), unicorn "
            f"{tools['unicorn']}:\n\n" + "\n".join(rows) + "\n\n"
            f"Emulated outputs {'equal' if identical else 'do NOT all equal'} the host "
            f"build's bit for bit in every row (`max_abs_diff_vs_host` = 0). The controller "
            f"path calls {', '.join(f'`{f}`' for f in single)} in float and "
            f"{', '.join(f'`{f}`' for f in double)} (with the soft-float helpers) in double. "
            f"With the step in float and the plant in double, every method's e_max is within "
            f"{worst:.1e} (relative) of the double loop's.\n")


def stability_check_text(out: Path | None = None) -> str:
    check = _run(["fracjoint", "stability", "check"], check=True, capture_output=True,
                           text=True).stdout
    return "`fracjoint stability check` on the paper scenario:\n\n```\n" + check + "```\n\n"


PANDA = ROOT / "examples" / "panda"
PANDA_POSE = "0,-0.785,0,-2.356,0,1.571,0.785"  # the "ready" posture, the example's rest


def panda_ready() -> str | None:
    """None when ``examples/panda`` has its URDF (copied from example-robot-data when it is
    missing, as the model file's one-liner does), else why not."""
    from fracjoint.derive.tomlfile import read_toml
    from fracjoint.derive.urdf import example_robot_urdf

    target = PANDA / read_toml(PANDA / "panda.toml")["urdf"]
    if not target.is_file():
        found = example_robot_urdf("panda_description/urdf/panda.urdf")
        if found is None:
            return "example-robot-data is not installed (pip install example-robot-data)"
        shutil.copyfile(found, target)
    return None


def panda_model_section(out: Path) -> str:
    """The example's model file and scenario as they are, and the URDF one-liner."""
    model = (PANDA / "panda.toml").read_text()
    copy = next(line.lstrip("# ") for line in model.splitlines() if "python -c" in line)
    return (f"`examples/panda/panda.toml`:\n\n```toml\n{model}```\n\n"
            f"`examples/panda/circle.toml`:\n\n```toml\n{(PANDA / 'circle.toml').read_text()}"
            f"```\n\nThe URDF is example-robot-data's (`pip install example-robot-data`, or "
            f"the `[test]` extra); copy it next to the model file (git ignores it):\n\n"
            f"```sh\n{copy}\n```\n")


def panda_derive_section(out: Path) -> str:
    cmd = ["fracjoint", "derive", "--model", "examples/panda/panda.toml", f"--at={PANDA_POSE}"]
    text = _run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return f"`{' '.join(cmd)}`:\n\n```\n{text}```\n"


def panda_check_section(out: Path) -> str:
    import numpy as np

    from fracjoint.sim.core.scenario import load_scenario

    cmd = ["fracjoint", "stability", "check", "--scenario", "examples/panda/circle.toml"]
    text = _run(cmd, check=True, capture_output=True, text=True, cwd=ROOT).stdout
    pose = load_scenario(PANDA / "circle.toml").reference([0.0]).q[0]
    return (f"`{' '.join(cmd)}`, about the circle's start pose q_d(0) = "
            f"{np.array2string(pose, precision=4, separator=', ')} rad:\n\n```\n{text}```\n")


def panda_bench_section(out: Path) -> str:
    """The Panda block of ``fracjoint bench`` alone (about half a minute)."""
    from fracjoint.sim.studies.bench import urdf_figures, urdf_table

    return ("The Panda block of `fracjoint bench` on this project's machine (2 cores):\n\n"
            + "\n".join(urdf_table(urdf_figures())) + "\n")


def fmi_variables_section(out: Path) -> str:
    """Every FMU kind's variables for the paper scenario, from the list the export uses."""
    from fracjoint.codegen.fmu import KINDS, variables_table
    from fracjoint.sim.core.scenario import load_scenario
    from fracjoint.sim.studies.fmu import variables

    sc = load_scenario()
    blocks = []
    for kind in KINDS:
        spec = variables(kind, sc)
        blocks.append(f"<details><summary><code>{kind}</code>: {len(spec.variables)} variables"
                      f"</summary>\n\n{variables_table(spec)}\n\n</details>")
    return "\n\n".join(blocks) + "\n"


SECTIONS = {"operator-table": operator_table, "reproduce": reproduce_section,
            "manifest": manifest_table, "bench": bench_table, "stability": stability_section,
            "stability-check": stability_check_text, "robust": robust_section,
            "montecarlo": montecarlo_section, "uq": uq_section, "embed": embed_section,
            "panda-model": panda_model_section, "panda-derive": panda_derive_section,
            "panda-check": panda_check_section, "panda-bench": panda_bench_section,
            "fmi-variables": fmi_variables_section, "identify-chain": identify_chain_section,
            "identifiability": identifiability_section}
DETERMINISTIC = ("manifest", "stability-check", "panda-model", "panda-derive",
                 "panda-check", "fmi-variables")  # no timings: --check compares them
NEEDS_PANDA_URDF = ("panda-derive", "panda-check")  # skipped, saying why, without it
# montecarlo and uq are not: their tables are reproducible for a seed, but they show timings
# and take minutes, so --check leaves them out like the other studies. Nor is embed: its figures are
# exact for one zig (clang) version, but it needs the [embedded] extra and takes minutes.


def _pattern(name: str) -> re.Pattern:
    begin, end = f"<!-- BEGIN generated:{name} -->\n", f"<!-- END generated:{name} -->"
    return re.compile(f"({re.escape(begin)})(.*?)({re.escape(end)})", re.S)


def pages() -> list[Path]:
    """The files that hold generated sections: the README and the manual's pages."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def placed(body: str, page: Path) -> str:
    """A section's body for ``page``: its figure links relative to the page's folder."""
    figures = os.path.relpath(ROOT / "docs" / "figures", page.parent)
    return body.replace("](docs/figures/", f"]({figures}/")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "out" / "readme"), help="scratch folder")
    parser.add_argument("--only", nargs="+", choices=list(SECTIONS), help="sections to refresh")
    parser.add_argument("--check", action="store_true",
                        help="compare the deterministic sections; exit 1 when stale")
    args = parser.parse_args()
    texts = {page: page.read_text() for page in pages()}
    names = DETERMINISTIC if args.check else (args.only or list(SECTIONS))
    stale = []
    bodies: dict[Path, list] = {}  # page -> (section pattern, new body)
    for name in names:
        pattern = _pattern(name)
        page = next((pg for pg, text in texts.items() if pattern.search(text)), None)
        if page is None:
            print(f"no page holds the section {name}", file=sys.stderr)
            return 1
        missing = panda_ready() if name in NEEDS_PANDA_URDF else None
        if missing:
            print(f"{page.name}: section {name} skipped: {missing}", file=sys.stderr)
            continue
        body = placed(SECTIONS[name](Path(args.out)), page)
        if args.check:
            if pattern.search(texts[page]).group(2) != body:
                stale.append(f"{name} ({page.relative_to(ROOT)})")
            continue
        bodies.setdefault(page, []).append((pattern, body))
    if args.check:
        if stale:
            print("stale generated sections: " + ", ".join(stale) + "; run "
                  "python bench/update_readme.py --only NAME ...", file=sys.stderr)
            return 1
        print("generated sections up to date")
        return 0
    for page, sections in bodies.items():  # into the page as it is now (edited meanwhile?)
        text = current = page.read_text()
        for pattern, body in sections:
            text = pattern.sub(lambda m, body=body: m.group(1) + body + m.group(3), text)
        if text != current:
            page.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
