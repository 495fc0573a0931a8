"""fracjoint embed: the controller step on a Cortex-M4F (zig's clang, the unicorn emulator).

References are independent of the code under test: the same sources built by the host's
compiler, the compiled backend's own closed loop, the .su files the compiler wrote, a
per-instruction count, and the stack the emulated firmware actually used.
"""

import json
import subprocess

import numpy as np
import pytest

from fracjoint.sim.cli import main

EXTRA = "needs the [embedded] extra: pip install 'fracjoint[embedded]'"
FAST = ["simulation.T=1.2", "operator.memory=0.25"]  # 1201 samples; a 250-sample GL window


@pytest.fixture(scope="module")
def toolchain():
    pytest.importorskip("ziglang", reason=EXTRA)
    pytest.importorskip("unicorn", reason=EXTRA)
    from fracjoint.codegen.build import compiler
    from fracjoint.derive.errors import EnvironmentFailure

    try:
        compiler()
    except EnvironmentFailure as exc:
        pytest.skip(f"no host C compiler for the reference build: {exc}")


def _scenario(method, extra=()):
    from fracjoint.sim.core.scenario import load_scenario

    return load_scenario(None, [f"operator.method={method}", *FAST, *extra])


@pytest.fixture(scope="module")
def runs(toolchain, tmp_path_factory):
    """embed() for oustaloup and gl-short in float and double (short run, 1000 samples)."""
    from fracjoint.sim.studies.embed import embed

    out = {}
    for method in ("oustaloup", "gl-short"):
        for precision in ("float", "double"):
            folder = tmp_path_factory.mktemp(f"embed-{method}-{precision}")
            out[method, precision] = (embed(_scenario(method), "cortex-m4f", precision, folder,
                                            1000), folder)
    return out


# ---- input checks (no toolchain needed) ----------------------------------------------------

@pytest.mark.parametrize("args, key", [
    (["--target", "cortex-m0"], "--target"),
    (["--target", "cortex-m4f", "--precision", "half"], "--precision"),
    (["--target", "cortex-m4f", "--samples", "10"], "--samples"),
    (["--target", "cortex-m4f", "--set", "operator.order=0"], "operator.order"),
])
def test_bad_requests_exit_2_naming_the_key(tmp_path, capsys, args, key):
    assert main(["embed", *args, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_without_the_extra_embed_exits_3_with_the_install_command(tmp_path, capsys,
                                                                  monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "ziglang", None)  # import fails
    assert main(["embed", "--target", "cortex-m4f", "--out", str(tmp_path)]) == 3
    assert "pip install 'fracjoint[embedded]'" in capsys.readouterr().err


# ---- the freestanding build ----------------------------------------------------------------

@pytest.mark.needs_cc
@pytest.mark.parametrize("precision", ["float", "double"])
@pytest.mark.parametrize("method", ["oustaloup", "gl-short"])
def test_freestanding_build_is_warning_free_and_calls_only_runtime_math(toolchain, tmp_path,
                                                                        method, precision):
    from fracjoint.codegen import embed as emb
    from fracjoint.codegen.elf import Elf
    from fracjoint.sim.studies.embed import controller_data

    fw = emb.build_firmware(controller_data(_scenario(method)), emb.TARGETS["cortex-m4f"],
                            precision, tmp_path)
    assert fw.warnings == []
    want = {"fmaxf", "fminf"} if precision == "float" else {"fmax", "fmin"}
    assert set(fw.runtime["math"]) == want  # the saturation; no pow, atan2 or tanh
    if precision == "float":  # no hidden double arithmetic: no soft-float helper at all
        assert fw.runtime["helpers"] == []
    else:
        assert {"__aeabi_dmul", "__aeabi_dadd"} <= set(fw.runtime["helpers"])
    undefined = [s.name for s in Elf(fw.elf).symbols if s.shndx == 0 and s.name]
    assert undefined == []
    assert fw.footprint["flash_bytes"] > 0 and fw.footprint["ram_bytes"] > 0


@pytest.mark.needs_cc
def test_the_freestanding_math_header_refuses_pow_atan2_tanh(toolchain, tmp_path):
    from fracjoint.codegen import embed as emb

    zig = str(emb.zig())
    flags = ["-target", "thumb-freestanding-eabihf", f"-mcpu={emb.TARGETS['cortex-m4f'].cpu}",
             *emb.FP_FLAGS, *emb.WARNINGS, "-I", str(emb.INCLUDE_DIR), "-c"]
    for call in ("pow(x, 2.0)", "atan2(x, 1.0)", "tanh(x)", "fmax(x, 1.0)"):
        src = tmp_path / "probe.c"
        src.write_text("#include <math.h>\ndouble probe(double x);\n"
                       f"double probe(double x) {{ return {call}; }}\n")
        run = subprocess.run([zig, "cc", *flags, str(src), "-o", str(tmp_path / "p.o")],
                             capture_output=True, text=True)
        assert (run.returncode == 0) == call.startswith("fmax"), (call, run.stderr)


# ---- emulation against the host build ------------------------------------------------------

@pytest.mark.slow
@pytest.mark.needs_cc
@pytest.mark.parametrize("precision", ["float", "double"])
@pytest.mark.parametrize("method", ["oustaloup", "gl-short"])
def test_emulated_outputs_equal_the_host_build_bit_for_bit(runs, method, precision):
    from fracjoint.sim.core.simulate import simulate

    report, folder = runs[method, precision]
    tape = np.load(folder / "tape.npz")
    assert tape["inputs"].shape[0] == report["samples"] == 1000
    assert tape["emulated"].dtype == (np.float32 if precision == "float" else np.float64)
    assert report["max_abs_diff_vs_host"] == 0 and report["bit_identical_vs_host"]
    assert np.array_equal(tape["emulated"].view(np.uint8), tape["host"].view(np.uint8))
    # the host step on the recorded inputs is the controller the compiled backend ran
    sim = simulate(_scenario(method), "compiled", progress=False)
    u = sim.signals["u"][:1000]
    tol = 1e-12 if precision == "double" else 1e-4
    assert np.abs(tape["host"][:, :2] - u).max() <= tol * max(1.0, np.abs(u).max())
    ipc = report["instructions_per_step"]
    assert 0 < ipc["min"] <= ipc["mean"] <= ipc["max"]
    assert report["control_rate_hz"]["at_max"] == pytest.approx(168e6 / ipc["max"])


@pytest.mark.slow
@pytest.mark.needs_cc
def test_block_counts_agree_with_a_per_instruction_count(runs):
    from fracjoint.codegen import emulate

    report, folder = runs["oustaloup", "float"]
    inputs = np.load(folder / "tape.npz")["inputs"][:20]
    run = emulate.run(folder / report["files"]["elf"], inputs, 10, count_each=True)
    # IT blocks: an instruction whose condition fails issues (a cycle on the M4) but the
    # per-instruction hook does not see it
    assert run.per_instruction_check <= run.total_instructions
    assert run.total_instructions - run.per_instruction_check <= run.it_conditional
    assert run.instructions.size == 20 and np.all(run.instructions == run.instructions[0])


def _depth(graph: dict, f: str) -> int:
    """Deepest stack from f: its frame plus the deepest callee, or a tail callee alone."""
    calls = [graph["frames"][f] + _depth(graph, g) for g in graph["calls"][f]]
    return max([graph["frames"][f], *calls, *(_depth(graph, g) for g in graph["tails"][f])])


@pytest.mark.slow
@pytest.mark.needs_cc
def test_stack_figure_is_recomputed_from_the_su_files_and_the_call_graph(runs):
    for (method, precision), (report, folder) in runs.items():
        frames = {}
        for su in (folder / "obj").glob("*.su"):
            for line in su.read_text().splitlines():
                where, size, kind = line.split("\t")
                frames[where.split(":")[-1]] = (int(size), kind)
        graph = json.loads((folder / "obj" / "callgraph.json").read_text())
        for name, source in graph["frame_source"].items():
            if source == "su":
                assert graph["frames"][name] == frames[name][0] and frames[name][1] == "static"
                # the instruction decoder agrees with the compiler where both know the frame
                assert graph["decoded_frames"][name] == frames[name][0], name
        assert {f for f, s in graph["frame_source"].items() if s == "code"} >= \
            set(report["runtime_helpers"]) | set(report["math_functions"])

        assert _depth(graph, "fje_reset") == report["stack_bytes"], (method, precision)
        assert _depth(graph, "fje_step") == report["stack"]["fje_step"]["bytes"]
        path = report["stack"]["fje_reset"]["path"]
        assert path[0] == "fje_reset" and "fje_step" in path
        # what the emulated firmware really used is covered by the bound
        assert 0 < report["stack"]["measured_high_water_bytes"] <= report["stack_bytes"]


@pytest.mark.slow
@pytest.mark.needs_cc
def test_every_call_the_firmware_makes_is_in_the_call_graph(runs):
    """The decoded graph against the calls the emulated firmware makes (a Python hook)."""
    from unicorn import UC_HOOK_BLOCK

    from fracjoint.codegen import emulate
    from fracjoint.codegen.elf import Elf

    report, folder = runs["oustaloup", "double"]
    elf = Elf(folder / report["files"]["elf"])
    graph = json.loads((folder / "obj" / "callgraph.json").read_text())
    starts = {a: n for n, (a, _) in elf.functions().items() if n in graph["frames"]}
    spans = sorted((a, a + s, n) for n, (a, s) in elf.functions().items() if n in starts.values())
    seen, where = set(), [None]

    def on_block(uc, address, size, _):
        if address in starts and where[0] is not None and where[0] != starts[address]:
            seen.add((where[0], starts[address]))
        where[0] = next((n for lo, hi, n in spans if lo <= address < hi), None)

    inputs = np.load(folder / "tape.npz")["inputs"][:5]
    emulate.run(folder / report["files"]["elf"], inputs, 10, hooks=((UC_HOOK_BLOCK, on_block),))
    assert seen and all(b in graph["calls"][a] + graph["tails"][a] for a, b in seen), seen
    assert ("fje_step", "fj_controller_exact") in seen


# ---- the paper scenario's targets ----------------------------------------------------------

@pytest.mark.slow
@pytest.mark.needs_cc
def test_paper_scenario_oustaloup_float_meets_the_targets(toolchain, tmp_path, capsys):
    """2 joints, oustaloup N = 5, float: <= 1500 instructions per step, <= 8 KiB flash,
    <= 2 KiB RAM + stack, and the float loop's e_max within 1 % of the double one's."""
    assert main(["embed", "--target", "cortex-m4f", "--precision", "float", "--set",
                 "operator.method=oustaloup", "--samples", "1000", "--out", str(tmp_path),
                 "--json"]) == 0
    text = capsys.readouterr().out
    assert len(text.strip().splitlines()) == 1
    r = json.loads(text)
    assert {"target", "precision", "method", "toolchain", "flash_bytes", "ram_bytes",
            "stack_bytes", "instructions_per_step", "control_rate_hz", "clock_hz",
            "max_abs_diff_vs_host", "math_functions"} <= set(r)
    assert (r["target"], r["precision"], r["method"], r["order"], r["joints"]) == \
        ("cortex-m4f", "float", "oustaloup", 5, 2)
    assert {"zig", "clang", "unicorn", "host_cc"} <= set(r["toolchain"])
    assert r["instructions_per_step"]["max"] <= 1500
    assert r["flash_bytes"] <= 8 * 1024
    assert r["ram_bytes"] + r["stack_bytes"] <= 2 * 1024
    assert r["max_abs_diff_vs_host"] == 0
    loop = r["closed_loop"]
    assert not loop["float"]["diverged"] and loop["float"]["samples"] == 10001
    assert abs(loop["float"]["e_max"] - loop["double_simulate"]["e_max"]) <= \
        0.01 * loop["double_simulate"]["e_max"]
    assert "estimate" in r["control_rate_hz"]["note"]
    assert json.loads((tmp_path / "embed.json").read_text())["flash_bytes"] == r["flash_bytes"]


# ---- single precision in the closed loop ---------------------------------------------------

@pytest.mark.slow
@pytest.mark.needs_cc
@pytest.mark.parametrize("method", ["gl", "gl-short", "gl-soe", "oustaloup",
                                    "oustaloup-refined", "matsuda", "integer"])
def test_the_float_step_tracks_like_the_double_one(toolchain, tmp_path, method):
    """Paper scenario, plant in double: the double step's loop is simulate's loop, and the
    float step's e_max and e_rms are within 1e-4 of it (relative)."""
    from fracjoint.codegen.embed import HostStep
    from fracjoint.sim.core.closed_loop import build_closed_loop
    from fracjoint.sim.core.scenario import load_scenario
    from fracjoint.sim.core.simulate import simulate
    from fracjoint.sim.studies.embed import closed_loop, controller_data

    key = "controller.kind=integer" if method == "integer" else f"operator.method={method}"
    sc = load_scenario(None, [key])
    loop = build_closed_loop(sc)
    ctl = controller_data(sc, loop)
    ref = simulate(sc, "compiled", progress=False).metrics
    double = closed_loop(HostStep(ctl, "double", tmp_path / "d"), sc, loop)
    single = closed_loop(HostStep(ctl, "float", tmp_path / "f"), sc, loop)
    for m in ("e_max", "e_rms"):
        assert double[m] == pytest.approx(ref[m], rel=1e-12)
        assert single[m] == pytest.approx(ref[m], rel=1e-4)


@pytest.mark.slow
@pytest.mark.needs_cc
def test_summary_warns_when_the_part_cannot_hold_the_footprint(runs):
    from fracjoint.codegen.embed import TARGETS, fits
    from fracjoint.sim.studies.embed import summary

    report, _ = runs["oustaloup", "float"]
    assert report["fits"]["flash"] and report["fits"]["ram"]
    assert "WARNING" not in summary(report)
    ram = 1504888  # full-memory gl in float (the README's embed table)
    big = {**report, "ram_bytes": ram,
           "fits": fits(TARGETS["cortex-m4f"], report["flash_bytes"], ram, report["stack_bytes"])}
    warning = summary(big).splitlines()[-1]
    assert warning.startswith("WARNING") and "STM32F407" in warning and str(ram) in warning
