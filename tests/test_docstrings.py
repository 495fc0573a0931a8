"""The public API's docstrings have numpydoc ``Parameters`` and ``Returns`` sections that name
every argument (as python-control's docstring test checks its own)."""

from __future__ import annotations

import importlib
import inspect
import re

import pytest

# The documented API so far: the simulation core's exports, the operator registry, the FMU
# export, the stability region, Monte Carlo, the agreement, the bench, the proof's files,
# identification, experiments, the tuner, the coupled margins, the certificate, the
# stability check, the uncertainty sets, the sensitivities, the Monte Carlo study's files,
# the paper's reproduction and figures, the identification's files and the robust design.
# Add a module here once its public functions have the sections (None: its __all__, else
# every public function defined in it).
API = {
    "fracjoint.sim.core": None,  # its __all__
    "fracjoint.derive.methods": ("register", "unregister", "register_c_kind",
                                 "unregister_c_kind", "c_memory_reals", "method",
                                 "rational_approx", "make_operator", "operator_fields",
                                 "footprint_operators"),
    "fracjoint.sim.studies.fmu": ("loop_data", "variables", "export_fmu"),
    "fracjoint.codegen.fmu": ("variables", "export_fmu"),
    "fracjoint.sim.analysis.region": (),
    "fracjoint.sim.analysis.montecarlo": (),
    "fracjoint.sim.analysis.agreement": (),
    "fracjoint.sim.studies.region": (),
    "fracjoint.sim.studies.bench": (),
    "fracjoint.sim.studies.proof": (),
    "fracjoint.sim.analysis.identify": (),
    "fracjoint.sim.analysis.experiment": (),
    "fracjoint.sim.analysis.tune": (),
    "fracjoint.sim.analysis.margins": (),
    "fracjoint.sim.analysis.certify": (),
    "fracjoint.sim.analysis.stability": (),
    "fracjoint.sim.analysis.uncertainty": (),
    "fracjoint.sim.analysis.sensitivity": (),
    "fracjoint.sim.studies.montecarlo": (),
    "fracjoint.sim.studies.reproduce": (),
    "fracjoint.sim.studies.figures": (),
    "fracjoint.sim.studies.identify": (),
    "fracjoint.sim.studies.robust": (),
    "fracjoint.sim.studies.tune_report": (),
}


def _own_functions(module) -> list[str]:
    """The public functions defined in ``module`` (not imported into it)."""
    return [name for name, obj in vars(module).items() if not name.startswith("_")
            and inspect.isfunction(obj) and obj.__module__ == module.__name__]


def _functions():
    for name, names in API.items():
        module = importlib.import_module(name)
        for attr in module.__all__ if names is None else names or _own_functions(module):
            obj = getattr(module, attr)
            if inspect.isfunction(obj):
                yield f"{name}.{attr}", obj


def _section(doc: str, title: str) -> str | None:
    """The text of a numpydoc section (up to the next section or the end), or None."""
    match = re.search(rf"^{title}\n-{{{len(title)}}}\n(.*?)(?=^\w[\w ]*\n-+\n|\Z)", doc,
                      re.M | re.S)
    return match.group(1) if match else None


@pytest.mark.parametrize("name, fn", list(_functions()), ids=[n for n, _ in _functions()])
def test_public_functions_have_numpydoc_sections(name, fn):
    doc = inspect.getdoc(fn) or ""
    params = [p for p in inspect.signature(fn).parameters if p not in ("self", "cls")]
    if params:
        section = _section(doc, "Parameters")
        assert section is not None, f"{name}: no Parameters section"
        documented = re.findall(r"^(\w+)\s*:", section, re.M)
        assert documented == params, f"{name}: documents {documented}, takes {params}"
    returns = inspect.signature(fn).return_annotation
    if returns not in (None, "None", inspect.Signature.empty):
        assert _section(doc, "Returns") is not None, f"{name}: no Returns section"
