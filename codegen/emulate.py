"""Run a ``fracjoint embed`` test firmware in the unicorn emulator (Cortex-M4 model).

The firmware boots from its vector table (initial stack pointer, reset handler), so the
emulated part runs everything a real one would: the copy of .data, the zeroing of .bss,
the FPU enable, then the controller step over the tape. The tape (the sample count, the
recorded inputs, room for the outputs) is mapped where the firmware expects it.

Instructions are counted per translation block: a block hook adds the block's Thumb
instructions (2- and 4-byte encodings told apart by their first halfword), a step runs
from the block at ``fje_step``'s entry to the block at its return address. The stack's
high-water mark comes from a fill pattern written below the initial stack pointer.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib
import os
import struct
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fracjoint.derive.errors import EnvironmentFailure, require

from .build import STRICT, cache_dir, compiler
from .elf import Elf, decode, is_wide, it_covered
from .embed import EMBED_DIR

TAPE, TAPE_OUT = 0x60000000, 0x68000000  # fje_firmware.c
SCS = 0xE000E000  # system control space (CPACR is written there)
FLASH, RAM = 0x08000000, 0x20000000
PAGE = 0x1000
FILL = 0xA5


def _pages(size: int) -> int:
    return max(PAGE, -(-size // PAGE) * PAGE)


@dataclass
class Emulation:
    """What a run of the firmware gave."""

    outputs: np.ndarray  # samples x FJE_NOUT, in the firmware's precision
    instructions: np.ndarray  # per fje_step call
    boot_instructions: int  # from reset to the first step (copy, zero, FPU, fje_init)
    total_instructions: int
    stack_high_water: int  # bytes below the initial stack pointer ever written
    per_instruction_check: int | None = None  # instructions counted one by one (if asked)
    it_conditional: int | None = None  # of the counted ones, those an IT made conditional


class _Counter(ctypes.Structure):
    _fields_ = [("base", ctypes.c_uint64), ("halfwords", ctypes.c_uint64),
                ("prefix", ctypes.POINTER(ctypes.c_uint32)), ("entry", ctypes.c_uint64),
                ("ret", ctypes.c_uint64), ("total", ctypes.c_uint64),
                ("marks", ctypes.POINTER(ctypes.c_uint64)), ("nmarks", ctypes.c_uint64),
                ("capacity", ctypes.c_uint64), ("outside", ctypes.c_uint64)]


def _counter_library() -> ctypes.CDLL:
    """fje_counter.c built for the host (cached by content)."""
    source = EMBED_DIR / "fje_counter.c"
    cc = compiler()
    flags = [*STRICT, "-O2", "-fPIC", "-shared"]
    digest = hashlib.sha256(source.read_bytes() + " ".join([cc, *flags]).encode()).hexdigest()
    folder = cache_dir() / "embed"
    library = folder / f"libfje_counter-{digest[:16]}.so"
    if not library.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder) as tmp:
            built = Path(tmp) / library.name
            proc = subprocess.run([cc, *flags, str(source), "-o", str(built)],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise EnvironmentFailure(f"the C compiler {cc} failed on {source.name}",
                                         "check the host compiler (and CC)", proc.stderr[-2000:])
            os.replace(built, library)
    return ctypes.CDLL(str(library))


def _uclib():
    """The ctypes library of the unicorn binding (for a hook written in C)."""
    for name in ("unicorn.unicorn_py3.unicorn", "unicorn.unicorn"):
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        for attr in ("uclib", "_uc"):
            lib = getattr(module, attr, None)
            if lib is not None and hasattr(lib, "uc_hook_add"):
                return lib
    raise EnvironmentFailure("this unicorn binding does not expose uc_hook_add",
                             "install a unicorn 2 release: pip install 'fracjoint[embedded]'")


def instruction_starts(elf: Elf, base: int, end: int) -> np.ndarray:
    """Prefix counts of Thumb instruction starts over [base, end), one entry per halfword
    (and one more): instructions in [a, b) are prefix[(b-base)/2] - prefix[(a-base)/2]."""
    marks = np.zeros((end - base) // 2, dtype=np.uint32)
    for lo, hi in elf.code_ranges():
        lo, hi = max(lo, base), min(hi, end)
        if lo >= hi:
            continue
        code, i = elf.read(lo, hi - lo), 0
        while i + 1 < len(code):
            marks[(lo - base + i) // 2] = 1
            i += 4 if is_wide(code[i] | code[i + 1] << 8) else 2
    return np.concatenate([[0], np.cumsum(marks, dtype=np.uint32)]).astype(np.uint32)


def call_sites(elf: Elf, target: str) -> list[int]:
    """Return addresses of every BL to ``target`` in the code."""
    want = elf.symbol(target).value & ~1
    out = []
    for lo, hi in elf.code_ranges():
        code, i = elf.read(lo, hi - lo), 0
        while i + 3 < len(code):
            hw = code[i] | code[i + 1] << 8
            if is_wide(hw):
                dec = decode(code[i:i + 4], lo + i)
                if want in dec.calls:
                    out.append(lo + i + 4)
                i += 4
            else:
                i += 2
    return out


def run(elf_path: Path, inputs: np.ndarray, nout: int, cpu: str = "UC_CPU_ARM_CORTEX_M4",
        count_each: bool = False, hooks: tuple = ()) -> Emulation:
    """Boot the firmware, feed it ``inputs`` (samples x FJE_NIN, its precision's dtype) and
    collect its outputs; ``count_each`` also counts the instructions one by one with a
    per-instruction hook (slow), as a check of the block counts; ``hooks`` are more
    (unicorn hook type, callback) pairs to watch the run with."""
    uc_mod = require("unicorn", "embedded")
    arm = require("unicorn.arm_const", "embedded")
    elf = Elf(elf_path)
    inputs = np.ascontiguousarray(inputs)
    samples = inputs.shape[0]
    mu = uc_mod.Uc(uc_mod.UC_ARCH_ARM, uc_mod.UC_MODE_THUMB | uc_mod.UC_MODE_MCLASS)
    mu.ctl_set_cpu_model(getattr(arm, cpu))

    estack, bss_end = elf.symbol("_estack").value, elf.symbol("_ebss").value
    flash_end = max(a + len(d) for a, d in elf.loads() if a < RAM)
    mu.mem_map(FLASH, _pages(flash_end - FLASH))
    mu.mem_map(0, PAGE)  # the boot alias of flash: the vector table the core reads on faults
    mu.mem_map(RAM, _pages(estack - RAM))
    mu.mem_map(SCS, PAGE)
    for addr, data in elf.loads():
        mu.mem_write(addr, data)
    vectors = elf.read(FLASH, 64)
    mu.mem_write(0, vectors)
    mu.mem_write(RAM, bytes([FILL]) * (estack - RAM))  # .data, .bss: the firmware sets them
    tape = struct.pack("<IIII", samples, inputs.shape[1], nout, 0) + inputs.tobytes()
    out_bytes = samples * nout * inputs.itemsize
    mu.mem_map(TAPE, _pages(len(tape)))
    mu.mem_write(TAPE, tape)
    mu.mem_map(TAPE_OUT, _pages(out_bytes))

    returns = call_sites(elf, "fje_step")
    if len(returns) != 1:
        raise RuntimeError(f"the firmware calls fje_step from {len(returns)} places, not one")
    prefix = instruction_starts(elf, FLASH, flash_end + flash_end % 2)
    marks = np.zeros(2 * samples + 2, dtype=np.uint64)
    counter = _Counter(FLASH, prefix.size - 1,
                       prefix.ctypes.data_as(ctypes.POINTER(ctypes.c_uint32)),
                       elf.symbol("fje_step").value & ~1, returns[0], 0,
                       marks.ctypes.data_as(ctypes.POINTER(ctypes.c_uint64)), 0, marks.size, 0)
    counting = _counter_library()
    handle = ctypes.c_size_t()
    status = _uclib().uc_hook_add(mu._uch, ctypes.byref(handle), uc_mod.UC_HOOK_BLOCK,
                                  ctypes.cast(counting.fje_count_block, ctypes.c_void_p),
                                  ctypes.cast(ctypes.pointer(counter), ctypes.c_void_p), 1, 0)
    if status != 0:
        raise RuntimeError(f"unicorn refused the counting hook (error {status})")
    fault = elf.symbol("fje_fault").value & ~1
    faulted: list[int] = []

    def on_fault(uc, address, size, _):
        faulted.append(uc.reg_read(arm.UC_ARM_REG_LR))
        uc.emu_stop()

    mu.hook_add(uc_mod.UC_HOOK_CODE, on_fault, begin=fault, end=fault)
    each, conditional = [0], [0]
    if count_each:
        def on_code(uc, address, size, _):
            each[0] += 1

        def on_block(uc, address, size, _):
            conditional[0] += it_covered(bytes(uc.mem_read(address, size)))

        mu.hook_add(uc_mod.UC_HOOK_CODE, on_code)
        mu.hook_add(uc_mod.UC_HOOK_BLOCK, on_block)
    for kind, callback in hooks:
        mu.hook_add(kind, callback)
    sp, pc = struct.unpack("<II", vectors[:8])
    mu.reg_write(arm.UC_ARM_REG_SP, sp)
    try:
        mu.emu_start(pc | 1, elf.symbol("fje_halt").value & ~1)
    except uc_mod.UcError as exc:
        where = mu.reg_read(arm.UC_ARM_REG_PC)
        raise RuntimeError(f"the emulated firmware stopped at {where:#x}: {exc}") from None
    if faulted:
        raise RuntimeError(f"the emulated firmware took a fault (LR {faulted[0]:#x})")
    if counter.outside:
        raise RuntimeError(f"{counter.outside} blocks ran outside the firmware's code")
    if counter.nmarks != 2 * samples:
        raise RuntimeError(f"the firmware ran {counter.nmarks // 2} steps of {samples}")
    steps = (marks[1:2 * samples:2] - marks[:2 * samples:2]).astype(np.int64)
    outputs = np.frombuffer(bytes(mu.mem_read(TAPE_OUT, out_bytes)), dtype=inputs.dtype)
    stack_area = bytes(mu.mem_read(bss_end, estack - bss_end))
    never_written = len(stack_area) - len(stack_area.lstrip(bytes([FILL])))
    return Emulation(outputs.reshape(samples, nout).copy(), steps, int(marks[0]),
                     int(counter.total), int(estack - bss_end - never_written),
                     each[0] if count_each else None, conditional[0] if count_each else None)
