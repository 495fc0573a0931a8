"""The outputs of ``fracjoint identify``: identified.toml, identify.json, uncertainty.toml."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fracjoint.derive.model import ACTUATOR_KEYS, LINK_KEYS

from ..analysis.identify import Identification
from ..core.io import toml_text, write_json, write_text

#: The box of uncertainty.toml is the k-sigma interval of log p (k = 3: 99.7% each).
K_SIGMA = 3.0
#: Keys the controller has an estimate of: their box is on controller.estimates (the
#: controller's value over the truth), the others' on model.scale (the plant's).
ESTIMATED = ("Jm", "Bm", "K", "km")


def model_table(model) -> dict:
    """A model file's table for ``model`` (planar or spatial)."""
    acts = {k: list(getattr(model, k)) for k in ACTUATOR_KEYS}
    if model.structure.kind == "planar":
        return {"name": model.name, "gravity": model.gravity,
                "links": {k: list(getattr(model, k)) for k in LINK_KEYS}, "actuators": acts}
    return {"name": model.name, "urdf": model.urdf, "base": model.chain.base_link,
            "tip": model.chain.tip_link, "gravity": list(model.gravity), "actuators": acts}


def uncertainty_table(result: Identification, model_file: str) -> tuple[dict, list[str]]:
    """A scenario for ``tune`` over the k-sigma box, and ``montecarlo`` lognormal flags."""
    box, flags = [], []
    for key in dict.fromkeys(p.key for p in result.params):
        sd = max(s for p, s in zip(result.params, result.sd_log, strict=True) if p.key == key)
        if not np.isfinite(sd) or key not in (*ESTIMATED, "R", "L", "kb"):
            continue
        scenario_key = f"controller.estimates.{key}" if key in ESTIMATED else f"model.scale.{key}"
        lo, hi = (float(np.exp(s * K_SIGMA * sd)) for s in (-1, 1))
        box.append(f"{scenario_key}={lo!r}:{hi!r}")
        flags.append(f"--lognormal {scenario_key}=1:{sd:.6g}")
    table = {"model": {"file": model_file},
             "controller": {"estimates": dict.fromkeys(ESTIMATED, 1.0)}}
    return table | ({"robust": {"box": box}} if box else {}), flags


def write_outputs(result: Identification, out: Path) -> None:
    """Write the three files to ``out``."""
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
