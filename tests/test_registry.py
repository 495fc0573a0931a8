"""The operator registry: a method declared in this file alone is picked up by the scenario
validation, the resource check, simulate (both backends), the manifest, the C ABI and the
exports."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from fracjoint.codegen import fmu
from fracjoint.codegen.abi import OPERATOR_KINDS, c_declarations
from fracjoint.codegen.generate import generate
from fracjoint.derive.errors import InputError
from fracjoint.derive.methods import (
    METHODS,
    Method,
    c_memory_reals,
    operator_fields,
    register,
    register_c_kind,
    unregister,
    unregister_c_kind,
)
from fracjoint.derive.model import load_model, packaged_model_path
from fracjoint.derive.operators import CRecord, GLOperator, OperatorSpec
from fracjoint.sim.core import resources
from fracjoint.sim.core.scenario import load_scenario
from fracjoint.sim.core.simulate import simulate
from fracjoint.sim.studies.embed import controller_data
from fracjoint.sim.studies.fmu import loop_data

SHORT = ["simulation.T=0.5"]


@dataclass(frozen=True)
class Window(Method):
    """A toy method: Grünwald–Letnikov on a window of ``order`` + 1 samples (at most 50)."""

    def build(self, alpha, h, spec, samples):
        return GLOperator(alpha, h, spec.order + 1, full=False)

    def check(self, spec, dt, source):
        if spec.order > 50:
            raise InputError(source, "operator.order", "a window of at most 50 samples",
                             spec.order)

    def memory_bytes(self, spec, samples, dt, n):
        return 8 * (spec.order + 1) * (n + 1)

    def footprints(self):
        return ((self.name, OperatorSpec(self.name, order=3)),)


@pytest.fixture
def toy():
    method = register(Window("toy-window", keys=("order",)))
    yield method
    unregister(method.name)


def test_scenario_validation_takes_the_toy(toy):
    sc = load_scenario(overrides=['operator.method="toy-window"', "operator.order=4"])
    assert sc.operator.method == "toy-window"
    with pytest.raises(InputError, match=r"operator\.order: expected a window of at most 50"):
        load_scenario(overrides=['operator.method="toy-window"', "operator.order=60"])
    with pytest.raises(InputError, match="'toy-window'"):
        load_scenario(overrides=['operator.method="none"'])


def test_the_toy_leaves_with_unregister():
    register(Window("toy-window"))
    unregister("toy-window")
    assert "toy-window" not in METHODS
    with pytest.raises(InputError) as err:
        load_scenario(overrides=['operator.method="toy-window"'])
    assert "toy-window" not in err.value.expected


def test_resources_and_simulate_take_the_toy(toy):
    """Its memory figure is the run's, and both backends run it: as gl-short with the same
    window (memory = order steps), to round-off."""
    sc = load_scenario(overrides=[*SHORT, 'operator.method="toy-window"', "operator.order=5"])
    assert resources.operator_bytes(sc) == 2 * toy.memory_bytes(sc.operator, sc.steps + 1,
                                                                sc.dt, sc.model.n)
    ref = simulate(load_scenario(overrides=[*SHORT, 'operator.method="gl-short"',
                                            "operator.memory=0.005"]), "casadi", progress=False)
    for backend in ("casadi", "compiled"):
        res = simulate(sc, backend, progress=False)
        assert res.signals["e"].shape == ref.signals["e"].shape
        np.testing.assert_allclose(res.signals["e"], ref.signals["e"], rtol=0, atol=1e-12)


def test_manifest_and_c_abi_take_the_toy(toy, tmp_path):
    """The manifest's embedded footprint lists the toy; a C kind registered beside it is in
    the ABI's enum (the harness's C for a new kind would be its own function)."""
    code = register_c_kind("toy_ring", lambda rows, terms, channels: 2 * rows * channels)
    try:
        assert OPERATOR_KINDS["toy_ring"] == code == max(OPERATOR_KINDS.values())
        assert f"FJ_TOY_RING = {code}" in "\n".join(c_declarations(2))
        assert c_memory_reals(CRecord("toy_ring", 3, 0, np.zeros(1)), 2) == 12
        files = generate(load_model(packaged_model_path("two_link_paper")), tmp_path / "gen")
        assert f"FJ_TOY_RING = {code}".encode() in files["fj_config.h"]
    finally:
        unregister_c_kind("toy_ring")
    manifest = json.loads((tmp_path / "gen" / "manifest.json").read_text())
    entry = manifest["embedded_controller"]["per_operator_bytes"]["toy-window"]
    op = toy.build(-0.5, 1e-3, OperatorSpec("toy-window", order=3), 2)
    assert entry == {"states": 3, "memory": 2 * 3 * 8, "coefficients": 4 * 8}
    assert operator_fields(op).kind == "gl"
    assert "toy_ring" not in OPERATOR_KINDS


def test_exports_take_the_toy(toy):
    """The FMU's coefficient tables and the embedded step's constants hold its C record."""
    sc = load_scenario(overrides=[*SHORT, 'operator.method="toy-window"', "operator.order=5"])
    spec = fmu.variables("controller", loop_data(sc))
    assert spec.constants["FJ_FMU_GL"] == 0  # its weights are fixed at export
    assert spec.constants["FJ_FMU_KIND1"] == "FJ_GL" and spec.constants["FJ_FMU_NC1"] == 6
    ctl = controller_data(sc)
    assert ctl.method == "toy-window" and ctl.outer.kind == "gl" and ctl.outer.rows == 5
