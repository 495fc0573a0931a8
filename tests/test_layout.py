"""The vector layouts, and the C ABI compiled from them against its ctypes binding."""

import ctypes

import numpy as np
import pytest

from fracjoint.codegen import abi
from fracjoint.codegen.build import build
from fracjoint.codegen.generate import default_generated_dir
from fracjoint.derive import layout
from fracjoint.derive.controller import controller_core
from fracjoint.derive.dynamics import derive_plant
from fracjoint.sim.core.compiled import load_library

LAYOUTS = [layout.plant_params, layout.controller_params, layout.loop_params, layout.state,
           layout.output_row, layout.reference_state]


@pytest.mark.parametrize("make", LAYOUTS)
@pytest.mark.parametrize("n", [1, 2, 3])
def test_blocks_tile_the_vector(make, n):
    lay = make(n)
    v = np.arange(lay.size, dtype=float)
    parts = lay.split(v)
    seen = np.concatenate([np.atleast_1d(parts[b.name]) for b in lay.blocks])
    assert np.array_equal(seen, v)  # consecutive, no gaps, no overlaps
    assert np.array_equal(lay.pack(parts), v)
    assert len(lay.names()) == lay.size == len(set(lay.names()))


def test_layouts_match_the_functions_that_use_them(paper_model):
    n = paper_model.n
    plant = derive_plant(n)
    assert plant.ode.size1_in(0) == layout.state(n).size
    assert plant.ode.size1_in(2) == layout.plant_params(n).size == paper_model.params().size
    assert controller_core(n).size1_in(8) == layout.controller_params(n).size
    # the model's vector holds each field at its block
    p = layout.plant_params(n).split(paper_model.params())
    assert p["gravity"] == paper_model.gravity
    assert tuple(p["Jm"]) == paper_model.Jm and tuple(p["kb"]) == paper_model.kb
    names = layout.loop_params(n).names()
    assert names[0] == "p.gravity" and names[-1] == f"q[{n - 1}]" and "k.accel_tau" in names


@pytest.mark.needs_cc
def test_compiled_abi_equals_the_ctypes_binding(build_cache):
    lib = load_library(build(default_generated_dir(), build_cache / "abi").library)
    for fields, struct, export in ((abi.problem_fields(2), abi.ctypes_problem(2),
                                    lib.fj_abi_problem),
                                   (abi.OPERATOR_FIELDS, abi.ctypes_operator(),
                                    lib.fj_abi_operator)):
        offsets = (ctypes.c_long * len(fields))()
        size = export(offsets)
        assert size == ctypes.sizeof(struct)
        assert list(offsets) == [getattr(struct, f.name).offset for f in fields]
