"""`fracjoint embed`: the scenario's controller step on a microcontroller, measured.

For one scenario, target and precision: cross-compile the step freestanding and link the
test firmware (flash, RAM, stack from the build); record the controller's inputs from a host
closed-loop run of the scenario (the compiled backend, double); run the firmware on them in
the emulator (outputs, instructions per step) and the same sources built for the host on the
same inputs (the reference: the outputs must be equal bit for bit); then close the loop on
the host with the step in the chosen precision and the plant in double, beside the double
loop of ``simulate`` (is the precision enough?).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import casadi as ca
import numpy as np

from fracjoint.codegen import embed as emb
from fracjoint.codegen import emulate
from fracjoint.codegen.generate import default_generated_dir
from fracjoint.derive import layout
from fracjoint.derive.dynamics import derive_plant, rk4_step
from fracjoint.derive.errors import InputError
from fracjoint.derive.methods import METHODS, operator_fields

from ..core.closed_loop import ClosedLoop, build_closed_loop
from ..core.io import write_atomic, write_json
from ..core.scenario import Scenario
from ..core.simulate import DIVERGENCE_LIMIT, simulate

DEFAULT_SAMPLES = 2000
MIN_SAMPLES = 1000
RATE_NOTE = ("estimate: the clock over the instructions of a step, one instruction per cycle "
             "(no flash wait states, no multi-cycle loads, divisions or branches; a real part "
             "runs slower)")


def method_name(scenario: Scenario) -> str:
    """The operators' name for the report: the method, or the integer law's integrator."""
    return "integrator" if scenario.controller.kind == "integer" else scenario.operator.method


def controller_data(scenario: Scenario, loop: ClosedLoop | None = None) -> emb.ControllerData:
    if scenario.controller.kind != "integer" and not METHODS[scenario.operator.method].embedded:
        raise InputError(scenario.source, "operator.method", "a method the embedded step "
                         "supports (one of " + ", ".join(m for m, d in METHODS.items()
                                                          if d.embedded) + ")",
                         scenario.operator.method)
    loop = loop or build_closed_loop(scenario)
    outer, inner = (operator_fields(op) for op in loop.operators)
    return emb.ControllerData(scenario.model, method_name(scenario), loop.controller.accel,
                              np.asarray(loop.k, float), scenario.dt, outer, inner)


def _backend(scenario: Scenario) -> str:
    """The compiled backend for the packaged sources' number of links (it builds them itself),
    else the CasADi backend (another chain's build may not exist)."""
    manifest = json.loads((default_generated_dir() / "manifest.json").read_text())
    packaged = (manifest["model"].get("kind", "planar"), manifest["model"]["links"])
    s = scenario.model.structure
    return "compiled" if packaged == (s.kind, s.n) else "casadi"


def recorded_inputs(scenario: Scenario, loop: ClosedLoop) -> tuple[np.ndarray, dict]:
    """Every sample's controller input (y, θ'', q_d) of the host closed loop (compiled
    backend, double), and that run's metrics."""
    result = simulate(scenario.updated({"simulation.record_every": 1}), _backend(scenario),
                      progress=False)
    x = np.column_stack([result.signals[b] for b in layout.STATE_BLOCKS])
    accel = derive_plant(scenario.model.structure).motor_accel.map(x.shape[0])
    thdd = np.asarray(accel(x.T, loop.p)).T
    return np.column_stack([x, thdd, result.signals["q_d"]]), result.metrics


def closed_loop(host: emb.HostStep, scenario: Scenario, loop: ClosedLoop) -> dict:
    """The scenario's loop with the host-built step in its precision and the plant in double
    (RK4 in double; the step's inputs rounded to its precision, its voltage widened back).
    The metrics are those of ``simulate`` (docs/design.md), from the double plant."""
    n, steps, h = loop.n, scenario.steps, scenario.dt
    plant = derive_plant(loop.structure)
    rk4 = rk4_step(plant.ode)
    p = ca.DM(loop.p)
    q_d = loop.reference.q
    x = np.asarray(loop.x0, float).copy()
    host.init(x)
    e2_sum = e_max = u_max = 0.0
    diverged, samples = False, 0
    zero = ca.DM.zeros(n)
    start = time.perf_counter()
    for k in range(steps + 1):
        thdd = np.asarray(plant.motor_accel(x, p)).ravel()
        out = host.step(np.concatenate([x, thdd, q_d[k]]))
        u = out[:n].astype(float)
        e = q_d[k] - x[:n]
        e2 = float(e @ e)
        e2_sum, e_max, samples = e2_sum + e2, max(e_max, np.sqrt(e2)), samples + 1
        u_max = max(u_max, float(np.abs(u).max()))
        if k == steps:
            break
        x = np.asarray(rk4(x, u, p, zero, h)).ravel()
        if not np.all(np.isfinite(x)) or np.abs(x).max() > DIVERGENCE_LIMIT:
            diverged = True
            break
    return {"precision": host.precision, "e_max": float(e_max),
            "e_rms": float(np.sqrt(e2_sum / samples)), "u_max": u_max, "diverged": diverged,
            "samples": samples, "wall_s": time.perf_counter() - start}


def check_samples(samples: int, scenario: Scenario) -> int:
    total = scenario.steps + 1
    if not MIN_SAMPLES <= samples <= total:
        raise InputError(None, "samples", f"an integer from {MIN_SAMPLES} to the run's "
                         f"{total} samples", samples)
    return samples


def embed(scenario: Scenario, target: str, precision: str, out: Path,
          samples: int = DEFAULT_SAMPLES) -> dict:
    """Build, emulate, compare and close the loop; writes embed.json and tape.npz to ``out``."""
    tgt, precision = emb.check_target(target), emb.check_precision(precision)
    samples = check_samples(samples, scenario)
    out = Path(out)
    started = time.perf_counter()
    versions = emb.toolchain_versions()  # fails first (exit 3) without the extra
    loop = build_closed_loop(scenario)
    ctl = controller_data(scenario, loop)
    firmware = emb.build_firmware(ctl, tgt, precision, out)
    host = emb.HostStep(ctl, precision, out)
    recorded, double_metrics = recorded_inputs(scenario, loop)
    inputs = recorded[:samples].astype(host.dtype)
    run = emulate.run(firmware.elf, inputs, host.nout, tgt.unicorn_cpu)
    reference = host.run_tape(inputs)
    diff = float(np.max(np.abs(run.outputs.astype(float) - reference.astype(float))))
    identical = bool(np.array_equal(run.outputs.view(np.uint8), reference.view(np.uint8)))
    loop_metrics = closed_loop(host, scenario, loop)
    ipc = run.instructions
    stack = firmware.stack["fje_reset"]
    method = METHODS.get(ctl.method)  # None: the integer law's integrator
    report = {
        "target": tgt.name,
        "target_description": tgt.description,
        "precision": precision,
        "method": ctl.method,
        "accel": ctl.accel,
        "order": scenario.operator.order if "order" in getattr(method, "keys", ()) else None,
        "joints": scenario.model.n,
        "scenario": scenario.source,
        "toolchain": {**versions, "target_flags": ["-target", tgt.triple, f"-mcpu={tgt.cpu}",
                                                   *emb.FP_FLAGS, *emb.TARGET_FLAGS],
                      "warnings": emb.WARNINGS},
        "warnings": firmware.warnings,
        "flash_bytes": firmware.footprint["flash_bytes"],
        "ram_bytes": firmware.footprint["ram_bytes"],
        "stack_bytes": stack["bytes"],
        "fits": emb.fits(tgt, firmware.footprint["flash_bytes"], firmware.footprint["ram_bytes"],
                         stack["bytes"]),
        "sections": firmware.footprint["sections"],
        "stack": {**{root: firmware.stack[root] for root in firmware.stack},
                  "measured_high_water_bytes": run.stack_high_water,
                  "method": "worst call path from the reset vector: -fstack-usage frames of "
                            "fracjoint's functions, compiler-runtime frames from their code"},
        "math_functions": firmware.runtime["math"],
        "runtime_helpers": firmware.runtime["helpers"],
        "samples": samples,
        "instructions_per_step": {"mean": float(ipc.mean()), "max": int(ipc.max()),
                                  "min": int(ipc.min())},
        "boot_instructions": run.boot_instructions,
        "clock_hz": tgt.clock_hz,
        "control_rate_hz": {"at_mean": tgt.clock_hz / float(ipc.mean()),
                            "at_max": tgt.clock_hz / float(ipc.max()), "note": RATE_NOTE},
        "max_abs_diff_vs_host": diff,
        "bit_identical_vs_host": identical,
        "closed_loop": {precision: loop_metrics,
                        "double_simulate": {k: double_metrics[k] for k in ("e_max", "e_rms")},
                        "e_max_rel_diff": abs(loop_metrics["e_max"] - double_metrics["e_max"])
                        / double_metrics["e_max"],
                        "e_rms_rel_diff": abs(loop_metrics["e_rms"] - double_metrics["e_rms"])
                        / double_metrics["e_rms"]},
        "files": {"elf": str(firmware.elf.relative_to(out)), "sources": "src",
                  "call_graph": "obj/callgraph.json", "tape": "tape.npz"},
        "wall_s": time.perf_counter() - started,
    }
    write_atomic(out / "tape.npz", lambda tmp: np.savez(tmp, inputs=inputs, emulated=run.outputs,
                                                        host=reference, instructions=ipc))
    write_json(out / "embed.json", report)
    return report


def summary(report: dict) -> str:
    """A few lines for the terminal."""
    ipc, loop = report["instructions_per_step"], report["closed_loop"]
    rate = report["control_rate_hz"]
    p = report["precision"]
    stack = report["stack"]
    bound = f"{report['stack_bytes']} B" if report["stack_bytes"] is not None else \
        f"unbounded ({stack['fje_reset']['reason']})"
    fit, over = report["fits"], []
    if not fit["flash"]:
        over.append(f"flash {report['flash_bytes']} B > {fit['flash_capacity_bytes']} B")
    if not fit["ram"]:
        over.append(f"RAM {report['ram_bytes']} B and the stack > {fit['ram_capacity_bytes']} B")
    warning = [f"WARNING: does not fit the reference part {fit['part']}: {'; '.join(over)}; "
               "a fixed-memory operator (gl-soe, gl-short or a rational method) would"] \
        if over else []
    return "\n".join([
        f"{report['method']} on {report['target']} ({p}): flash {report['flash_bytes']} B, "
        f"RAM {report['ram_bytes']} B, stack {bound} "
        f"(measured {stack['measured_high_water_bytes']} B)",
        f"instructions per step: mean {ipc['mean']:.0f}, max {ipc['max']} over "
        f"{report['samples']} recorded samples; control rate at "
        f"{report['clock_hz'] / 1e6:g} MHz about {rate['at_max'] / 1e3:.1f} kHz "
        f"(worst step; {rate['note'].split(':')[0]})",
        f"emulated vs host build: max |diff| {report['max_abs_diff_vs_host']:g} "
        f"({'bit-identical' if report['bit_identical_vs_host'] else 'NOT bit-identical'})",
        f"closed loop, {p} step and double plant: e_max {loop[p]['e_max']:.6g} rad, e_rms "
        f"{loop[p]['e_rms']:.6g} rad; double (simulate): e_max "
        f"{loop['double_simulate']['e_max']:.6g}, e_rms {loop['double_simulate']['e_rms']:.6g}",
        f"math functions: {', '.join(report['math_functions']) or 'none'}; runtime helpers: "
        f"{', '.join(report['runtime_helpers']) or 'none'}",
        *warning,
    ])


def dumps(report: dict) -> str:
    return json.dumps(report)
