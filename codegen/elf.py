"""What ``fracjoint embed`` reads from its ELF files: section sizes, symbols, and the call
graph and worst-case stack of ARMv7-M Thumb code.

The call graph is decoded from the linked firmware itself (BL, and B/B<c> that leave a
function: tail calls), inside the code regions the ARM mapping symbols (``$t``/``$d``)
mark, so literal pools are never read as instructions. A function's frame comes from the
compiler's ``-fstack-usage`` (``.su``) when it was compiled from fracjoint's sources, else
(the compiler runtime: soft-float helpers, ``fmax``, ``expf``) from its own instructions:
every push, vpush and ``sub sp`` it contains, summed (an upper bound). Indirect calls,
dynamic frames and recursion make the bound unknown, and say so.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

SHF_WRITE, SHF_ALLOC = 0x1, 0x2
SHT_SYMTAB, SHT_NOBITS = 2, 8
STT_FUNC = 2


@dataclass(frozen=True)
class Section:
    name: str
    type: int
    flags: int
    addr: int
    offset: int
    size: int


@dataclass(frozen=True)
class Symbol:
    name: str
    value: int
    size: int
    type: int
    shndx: int


class Elf:
    """A little-endian ELF32 file (sections, program headers, symbols)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        data = self.data = self.path.read_bytes()
        if data[:4] != b"\x7fELF" or data[4] != 1 or data[5] != 1:
            raise ValueError(f"{path}: not a little-endian 32-bit ELF file")
        (_, machine, _, self.entry, phoff, shoff, _, _, phentsize, phnum, shentsize, shnum,
         shstrndx) = struct.unpack_from("<HHIIIIIHHHHHH", data, 16)
        self.machine = machine
        raw = [struct.unpack_from("<IIIIIIIIII", data, shoff + i * shentsize)
               for i in range(shnum)]
        names = raw[shstrndx][4]
        self.sections = [Section(self._string(names, s[0]), s[1], s[2], s[3], s[4], s[5])
                         for s in raw]
        self.segments = [struct.unpack_from("<IIIIIIII", data, phoff + i * phentsize)
                         for i in range(phnum)]
        self.symbols: list[Symbol] = []
        for s in raw:
            if s[1] != SHT_SYMTAB:
                continue
            strings = raw[s[6]][4]
            for off in range(s[4], s[4] + s[5], 16):
                name, value, size, info, _, shndx = struct.unpack_from("<IIIBBH", data, off)
                self.symbols.append(Symbol(self._string(strings, name), value, size, info & 0xF,
                                           shndx))

    def _string(self, table: int, offset: int) -> str:
        start = table + offset
        return self.data[start:self.data.index(b"\0", start)].decode()

    def symbol(self, name: str) -> Symbol:
        for s in self.symbols:
            if s.name == name:
                return s
        raise KeyError(f"{self.path}: no symbol {name!r}")

    def loads(self) -> list[tuple[int, bytes]]:
        """(load address, bytes) of every loadable segment with contents (the flash image)."""
        out = []
        for p_type, offset, _, paddr, filesz, _, _, _ in self.segments:
            if p_type == 1 and filesz:
                out.append((paddr, self.data[offset:offset + filesz]))
        return out

    def read(self, addr: int, size: int) -> bytes:
        """Bytes at a virtual address of a section with contents."""
        for s in self.sections:
            if s.flags & SHF_ALLOC and s.type != SHT_NOBITS and s.addr <= addr \
                    and addr + size <= s.addr + s.size:
                start = s.offset + addr - s.addr
                return self.data[start:start + size]
        raise ValueError(f"{self.path}: no contents at {addr:#x}")

    def footprint(self) -> dict:
        """Flash (every allocated section with contents, .data's initial values included)
        and RAM (every allocated writable section: .data and .bss) in bytes, by section."""
        alloc = [s for s in self.sections if s.flags & SHF_ALLOC and s.size]
        flash = [s for s in alloc if s.type != SHT_NOBITS]
        ram = [s for s in alloc if s.flags & SHF_WRITE]
        return {"flash_bytes": sum(s.size for s in flash), "ram_bytes": sum(s.size for s in ram),
                "sections": {s.name: s.size for s in alloc}}

    def functions(self) -> dict[str, tuple[int, int]]:
        """Function name -> (start address without the Thumb bit, size in bytes)."""
        return {s.name: (s.value & ~1, s.size) for s in self.symbols
                if s.type == STT_FUNC and s.size and s.name}

    def code_ranges(self) -> list[tuple[int, int]]:
        """[start, end) of the Thumb code regions ($t up to the next mapping symbol)."""
        marks = sorted((s.value, s.name[1]) for s in self.symbols
                       if re.fullmatch(r"\$[tda](\..*)?", s.name))
        ranges, ends = [], sorted({s.addr + s.size for s in self.sections if s.flags & SHF_ALLOC})
        for i, (addr, kind) in enumerate(marks):
            if kind != "t":
                continue
            end = marks[i + 1][0] if i + 1 < len(marks) else min(e for e in ends if e > addr)
            ranges.append((addr, end))
        return ranges


# ---- Thumb-2 decoding ---------------------------------------------------------------------

def is_wide(hw: int) -> bool:
    """Whether a halfword starts a 32-bit Thumb-2 instruction."""
    return (hw >> 11) in (0x1D, 0x1E, 0x1F)


def count_instructions(code: bytes) -> int:
    """Thumb instructions in a run of code that starts on an instruction."""
    n = i = 0
    while i + 1 < len(code):
        i += 4 if is_wide(code[i] | code[i + 1] << 8) else 2
        n += 1
    return n


def it_covered(code: bytes) -> int:
    """Instructions that IT instructions in a run of code make conditional (each IT covers
    up to four; those whose condition fails still issue on the Cortex-M4)."""
    n = i = 0
    while i + 1 < len(code):
        hw = code[i] | code[i + 1] << 8
        if hw & 0xFF00 == 0xBF00 and hw & 0xF:  # IT (a zero mask is a hint: NOP and kin)
            mask = hw & 0xF
            n += 4 - (mask & -mask).bit_length() + 1
        i += 4 if is_wide(hw) else 2
    return n


def _sext(value: int, bits: int) -> int:
    return value - (1 << bits) if value >> (bits - 1) & 1 else value


def _expand_imm(imm12: int) -> int:
    """ThumbExpandImm (modified immediate constants)."""
    if imm12 >> 10 == 0:
        b, mode = imm12 & 0xFF, imm12 >> 8 & 3
        return [b, b << 16 | b, b << 24 | b << 8, b * 0x01010101][mode]
    rot, value = imm12 >> 7, 0x80 | imm12 & 0x7F
    return (value >> rot | value << (32 - rot)) & 0xFFFFFFFF


@dataclass
class Decoded:
    """What a function's code does to the call graph and the stack."""

    calls: set[int] = field(default_factory=set)  # BL targets
    jumps: set[int] = field(default_factory=set)  # branch targets (tail calls if outside)
    indirect: list[str] = field(default_factory=list)  # indirect calls or jumps found
    frame: int = 0  # bytes pushed or subtracted from sp, summed
    dynamic: bool = False  # sp lowered by a register amount


def decode(code: bytes, base: int) -> Decoded:
    """Calls, branches and stack adjustments of Thumb code at address ``base``."""
    out, i = Decoded(), 0
    while i + 1 < len(code):
        pc = base + i
        hw = code[i] | code[i + 1] << 8
        if is_wide(hw):
            if i + 3 >= len(code):
                break
            hw2 = code[i + 2] | code[i + 3] << 8
            _decode_wide(hw, hw2, pc, out)
            i += 4
            continue
        if hw & 0xF000 == 0xD000 and (hw >> 8 & 0xF) < 0xE:  # B<c> T1
            out.jumps.add(pc + 4 + _sext((hw & 0xFF) << 1, 9))
        elif hw & 0xF800 == 0xE000:  # B T2
            out.jumps.add(pc + 4 + _sext((hw & 0x7FF) << 1, 12))
        elif hw & 0xFF87 == 0x4780:  # BLX Rm
            out.indirect.append(f"blx r{hw >> 3 & 0xF} at {pc:#x}")
        elif hw & 0xFF87 == 0x4700 and (hw >> 3 & 0xF) != 14:  # BX Rm other than lr
            out.indirect.append(f"bx r{hw >> 3 & 0xF} at {pc:#x}")
        elif hw & 0xFF87 == 0x4687:  # MOV pc, Rm
            out.indirect.append(f"mov pc at {pc:#x}")
        elif hw & 0xFE00 == 0xB400:  # PUSH T1
            out.frame += 4 * (bin(hw & 0xFF).count("1") + (hw >> 8 & 1))
        elif hw & 0xFF80 == 0xB080:  # SUB sp, sp, #imm7*4
            out.frame += 4 * (hw & 0x7F)
        i += 2
    return out


def _decode_wide(hw: int, hw2: int, pc: int, out: Decoded) -> None:
    if hw >> 11 == 0x1E and hw2 & 0x8000:  # branches and miscellaneous control
        s, j1, j2 = hw >> 10 & 1, hw2 >> 13 & 1, hw2 >> 11 & 1
        op = hw2 & 0xD000
        if op in (0xD000, 0x9000):  # BL, B.W T4
            i1, i2 = 1 ^ (j1 ^ s), 1 ^ (j2 ^ s)
            off = _sext(s << 24 | i1 << 23 | i2 << 22 | (hw & 0x3FF) << 12 | (hw2 & 0x7FF) << 1,
                        25)
            (out.calls if op == 0xD000 else out.jumps).add(pc + 4 + off)
        elif op == 0x8000 and (hw >> 6 & 0xF) < 0xE:  # B<c>.W T3
            off = _sext(s << 20 | j2 << 19 | j1 << 18 | (hw & 0x3F) << 12 | (hw2 & 0x7FF) << 1,
                        21)
            out.jumps.add(pc + 4 + off)
        return
    if hw == 0xE92D:  # PUSH.W (STMDB sp!)
        out.frame += 4 * bin(hw2 & 0x5FFF).count("1")
    elif hw == 0xF84D and hw2 & 0x0FFF == 0x0D04:  # STR Rt, [sp, #-4]!
        out.frame += 4
    elif hw & 0xFFBF == 0xED2D and hw2 & 0x0E00 == 0x0A00:  # VPUSH
        out.frame += 4 * (hw2 & 0xFF)
    elif hw & 0xFBEF == 0xF1AD and hw2 & 0x8F00 == 0x0D00:  # SUB.W sp, sp, #const
        out.frame += _expand_imm((hw >> 10 & 1) << 11 | (hw2 >> 12 & 7) << 8 | hw2 & 0xFF)
    elif hw & 0xFBFF == 0xF2AD and hw2 & 0x8F00 == 0x0D00:  # SUBW sp, sp, #imm12
        out.frame += (hw >> 10 & 1) << 11 | (hw2 >> 12 & 7) << 8 | hw2 & 0xFF
    elif hw & 0xFFEF == 0xEBAD and hw2 & 0x0F00 == 0x0D00:  # SUB sp, sp, Rm
        out.dynamic = True
    elif hw2 >> 12 == 0xF and (hw & 0xFFF0 in (0xF8D0, 0xF850)) and hw & 0xF != 13:
        out.indirect.append(f"ldr pc at {pc:#x}")  # LDR pc from a register base


# ---- call graph and stack -----------------------------------------------------------------

def read_stack_usage(folder: Path) -> dict[str, tuple[int, str]]:
    """Function -> (bytes, qualifier) from every ``.su`` file in ``folder``."""
    out: dict[str, tuple[int, str]] = {}
    for path in sorted(Path(folder).glob("*.su")):
        for line in path.read_text().splitlines():
            where, size, qualifier = line.rsplit("\t", 2)
            name = where.rsplit(":", 1)[-1]
            if name in out:
                raise ValueError(f"{path}: {name} also appears in another .su file")
            out[name] = (int(size), qualifier)
    return out


@dataclass
class CallGraph:
    """The functions of a firmware: callees, tail-call targets, frames and their sources."""

    calls: dict[str, list[str]]
    tails: dict[str, list[str]]
    frames: dict[str, int]
    frame_source: dict[str, str]  # "su" (compiler) or "code" (decoded instructions)
    unknown: dict[str, str]  # functions whose frame is unbounded, and why
    decoded: dict[str, int]  # every function's frame as decoded from its code (a check)

    def to_json(self) -> dict:
        return {"calls": self.calls, "tails": self.tails, "frames": self.frames,
                "frame_source": self.frame_source, "unknown": self.unknown,
                "decoded_frames": self.decoded}


def call_graph(elf: Elf, stack_usage: dict[str, tuple[int, str]]) -> CallGraph:
    """The call graph of ``elf`` with each function's frame (``.su`` first, else decoded)."""
    functions = elf.functions()
    starts: dict[int, str] = {}
    for name, (addr, _) in sorted(functions.items()):  # aliases: the plainest name wins
        if addr not in starts or _plainer(name, starts[addr]):
            starts[addr] = name
    functions = {name: span for name, span in functions.items() if starts[span[0]] == name}
    spans = sorted((addr, addr + size, name) for name, (addr, size) in functions.items())
    code = elf.code_ranges()

    def owner(addr: int) -> str | None:
        if addr in starts:
            return starts[addr]
        for lo, hi, name in spans:
            if lo <= addr < hi:
                return name
        return None

    calls, tails, frames, source, unknown, decoded = {}, {}, {}, {}, {}, {}
    for name, (addr, size) in sorted(functions.items()):
        dec = Decoded()
        for lo, hi in code:
            a, b = max(lo, addr), min(hi, addr + size)
            if a < b:
                part = decode(elf.read(a, b - a), a)
                dec.calls |= part.calls
                dec.jumps |= part.jumps
                dec.indirect += part.indirect
                dec.frame += part.frame
                dec.dynamic |= part.dynamic
        calls[name] = sorted({owner(t) or f"{t:#x}" for t in dec.calls})
        tails[name] = sorted({owner(t) or f"{t:#x}" for t in dec.jumps
                              if not addr <= t < addr + size})
        decoded[name] = dec.frame
        if dec.indirect:
            unknown[name] = "indirect branch: " + ", ".join(dec.indirect)
        if name in stack_usage:
            frames[name], qualifier = stack_usage[name]
            source[name] = "su"
            if qualifier != "static":
                unknown[name] = f"frame is {qualifier} (-fstack-usage)"
        else:
            frames[name], source[name] = dec.frame, "code"
            if dec.dynamic:
                unknown[name] = "frame lowered by a register amount"
    return CallGraph(calls, tails, frames, source, unknown, decoded)


def _plainer(a: str, b: str) -> bool:
    """Whether alias ``a`` names a function better than ``b``: no dots, no leading
    underscores, an unsuffixed libm name (fmax over fmaxl), then the shorter."""
    def rank(name: str) -> tuple:
        return ("." in name, name.startswith("_"), name.endswith("l") and name[:-1] in _LIBM,
                len(name), name)
    return rank(a) < rank(b)


_LIBM = {"fmax", "fmin", "fabs", "sqrt", "floor", "ceil", "trunc", "round", "fma", "fmod",
         "sin", "cos", "tan", "exp", "exp2", "log", "log2", "log10"}


@dataclass(frozen=True)
class StackBound:
    bytes: int | None  # None when the bound is not known (see ``reason``)
    path: list[str]  # the deepest call chain
    reason: str = ""


def worst_stack(graph: CallGraph, root: str) -> StackBound:
    """Deepest stack from ``root``'s entry: frame plus the deepest callee; a tail call
    replaces the caller's frame. Unknown frames, unknown callees and recursion give None."""
    memo: dict[str, tuple[int, list[str]]] = {}
    active: list[str] = []

    class Unbounded(Exception):
        pass

    def visit(name: str) -> tuple[int, list[str]]:
        if name in memo:
            return memo[name]
        if name in active:
            raise Unbounded(f"recursion: {' -> '.join([*active[active.index(name):], name])}")
        if name not in graph.frames:
            raise Unbounded(f"a call to {name}, which is not a known function")
        if name in graph.unknown:
            raise Unbounded(f"{name}: {graph.unknown[name]}")
        active.append(name)
        best, path = graph.frames[name], [name]
        for callee in graph.calls[name]:
            depth, sub = visit(callee)
            if graph.frames[name] + depth > best:
                best, path = graph.frames[name] + depth, [name, *sub]
        for callee in graph.tails[name]:
            depth, sub = visit(callee)
            if depth > best:
                best, path = depth, [name, *sub]
        active.pop()
        memo[name] = (best, path)
        return best, path

    try:
        depth, path = visit(root)
    except Unbounded as exc:
        return StackBound(None, [], str(exc))
    return StackBound(depth, path)
