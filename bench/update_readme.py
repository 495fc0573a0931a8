"""Refresh the generated sections of README.md from the commands that produce them.

    python bench/update_readme.py [--out DIR]

Each section sits between ``<!-- BEGIN generated:NAME -->`` and ``<!-- END generated:NAME -->``
and is replaced by what its command writes; nothing in the README is typed by hand.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALPHAS = ["-0.5", "-0.8", "0.5"]


def operator_table(out: Path) -> str:
    cmd = ["fracjoint", "operator", "--method", "all", "--alpha", *ALPHAS, "--out",
           str(out / "operators")]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    shown = " ".join([*cmd[:-1], "out/operators"])
    return f"`{shown}` (dt = 1e-3 s, T = 10 s, K = 1, band 1e-3..1e3 rad/s, N = 5, " \
           f"gl-short memory 1 s):\n\n" + (out / "operators" / "summary.md").read_text()


def reproduce_section(out: Path) -> str:
    target = out / "reproduce"
    subprocess.run(["fracjoint", "reproduce", "--out", str(target)], check=True,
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
    ex = manifest["embedded_controller"]["example_oustaloup_N5_bytes"]
    return (f"From `generated/manifest.json` (model `{model['name']}`, {model['links']} links, "
            f"CasADi {manifest['versions']['casadi']}):\n\n" + "\n".join(rows) + "\n\n"
            f"Its `embedded_controller` entry: with two Oustaloup (N = 5) operators the step "
            f"needs {ex['memory']} bytes of operator memory, {ex['coefficients']} bytes of "
            f"coefficients, {ex['derivative_filter_state']} bytes of filter state and "
            f"{ex['controller_parameters']} bytes of parameters, besides its arguments.\n")


def bench_table(out: Path) -> str:
    proc = subprocess.run(["fracjoint", "bench", "--json"], check=True, capture_output=True,
                          text=True)
    from fracjoint.sim.bench import table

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
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        shutil.copyfile(target / name / "region.png", figures / f"region_{name}.png")
        shown.append(f"`fracjoint stability region --x {x} --y {y} --out DIR`:\n\n"
                     f"![region {name}](docs/figures/stability/region_{name}.png)\n")
    check = subprocess.run(["fracjoint", "stability", "check"], check=True, capture_output=True,
                           text=True).stdout
    sens = subprocess.run(["fracjoint", "stability", "sensitivity"], check=True,
                          capture_output=True, text=True).stdout
    agree = subprocess.run(["fracjoint", "stability", "agreement"], capture_output=True,
                           text=True).stdout
    return ("`fracjoint stability check` on the paper scenario:\n\n```\n" + check + "```\n\n"
            + "\n".join(shown) + "\n`fracjoint stability sensitivity`:\n\n" + sens
            + "\n`fracjoint stability agreement` (the linear verdict beside the nonlinear "
            "simulation):\n\n" + agree)


SECTIONS = {"operator-table": operator_table, "reproduce": reproduce_section,
            "manifest": manifest_table, "bench": bench_table, "stability": stability_section}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(ROOT / "out" / "readme"), help="scratch folder")
    args = parser.parse_args()
    readme = ROOT / "README.md"
    text = readme.read_text()
    for name, make in SECTIONS.items():
        begin, end = f"<!-- BEGIN generated:{name} -->\n", f"<!-- END generated:{name} -->"
        pattern = re.compile(f"({re.escape(begin)}).*?({re.escape(end)})", re.S)
        if not pattern.search(text):
            print(f"README.md has no section {name}", file=sys.stderr)
            return 1
        body = make(Path(args.out))
        text = pattern.sub(lambda m, body=body: m.group(1) + body + m.group(2), text)
    readme.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
