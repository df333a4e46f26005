"""Where a query's kernel spends its time: ``perf`` samples mapped onto the machine code
that Dr.Jit's LLVM backend prints.

Dr.Jit's kernels are JIT code without symbols: ``perf`` reports their samples as
``[unknown]`` addresses. At ``dr.LogLevel.Trace`` the backend prints the disassembly of
every kernel it *compiles* (``jit_llvm_disasm``), with offsets from 0. A kernel's load
address is then the one that puts the sampled addresses on its instruction boundaries,
which in practice is unique (``place_samples``). A sample names the instruction after the
one that stalled (the CPU's skid), so the profile reports each sample against the
instruction before it (``instruction_rows``), and adds up the samples that follow a
gather or scatter per base register, which tells node fetches from triangle fetches
and stack pushes (``gather_shares``).

Pure functions on text and addresses; ``cmd_profile_query`` runs the query and ``perf``.
"""

from __future__ import annotations

import bisect
import collections
import re
from dataclasses import dataclass

_MARK = re.compile(r"jit_llvm_disasm\(\): =+ \d+ =+")
_LINE = re.compile(r"jit_llvm_disasm\(\): 0x([0-9a-f]+)\s+(.*)")
_MEMOP = re.compile(r"(gather|scatter)\w*\s.*?ptr \[(\w+)")
ALIGN = 16  # LLVM's code alignment: candidate load addresses step by it


@dataclass
class Kernel:
    """One compiled kernel's disassembly: (offset, instruction text) in address order."""

    lines: list[tuple[int, str]]

    @property
    def size(self) -> int:
        """Bytes up to the end of the last instruction (its length is not printed: 16
        covers the longest x86 instruction)."""
        return self.lines[-1][0] + 16 if self.lines else 0


@dataclass
class Placement:
    """Where a kernel sat in memory: its index among the parsed kernels, its load
    address and the samples that fell on its instruction boundaries."""

    kernel: int
    base: int
    hits: int


def parse_disasm(log: str) -> list[Kernel]:
    """The kernels whose disassembly a Trace-level log holds, in the order compiled."""
    out: list[Kernel] = []
    for line in log.splitlines():
        if _MARK.search(line):
            out.append(Kernel([]))
        elif out and (m := _LINE.search(line)):
            out[-1].lines.append((int(m.group(1), 16), m.group(2).strip()))
    return [k for k in out if k.lines]


def sample_ips(perf_script: str) -> collections.Counter:
    """Sample counts per address of the ``[unknown]`` (JIT) samples in the output of
    ``perf script -F ip,sym``."""
    out: collections.Counter = collections.Counter()
    for line in perf_script.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[1] == "[unknown]":
            out[int(parts[0], 16)] += 1
    return out


def place_samples(kernels: list[Kernel], ips: collections.Counter,
                  min_lines: int = 64) -> Placement | None:  # fmt: skip
    """The kernel and load address that put the most samples of ``ips`` on instruction
    boundaries, searched around the page with the most samples (where the hot kernel
    is); kernels shorter than ``min_lines`` instructions are skipped (copies, fills).
    None when no kernel takes a sample."""
    if not ips:
        return None
    pages = collections.Counter()
    for a, c in ips.items():
        pages[a >> 12] += c
    hot = max(pages, key=pages.__getitem__) << 12
    best: Placement | None = None
    for i, k in enumerate(kernels):
        if len(k.lines) < min_lines:
            continue
        offs = {o for o, _ in k.lines}
        lo = hot - k.size
        lo -= lo % ALIGN
        for base in range(lo, hot + 4096, ALIGN):
            hits = sum(c for a, c in ips.items() if a - base in offs)
            if hits and (best is None or hits > best.hits):
                best = Placement(i, base, hits)
    return best


def kernel_samples(kernel: Kernel, base: int, ips: collections.Counter) -> dict[int, int]:
    """Samples per instruction index of ``kernel`` loaded at ``base``."""
    index = {o: i for i, (o, _) in enumerate(kernel.lines)}
    out: dict[int, int] = collections.Counter()
    for a, c in ips.items():
        if (i := index.get(a - base)) is not None:
            out[i] += c
    return out


def instruction_rows(kernel: Kernel, samples: dict[int, int], top: int) -> list[tuple]:
    """The ``top`` most sampled places: (share, offset of the sampled instruction, the
    instruction before it, which the sample is charged to)."""
    total = sum(samples.values()) or 1
    rows = []
    for i, c in sorted(samples.items(), key=lambda kv: -kv[1])[:top]:
        before = kernel.lines[i - 1][1] if i > 0 else ""
        rows.append((c / total, kernel.lines[i][0], before))
    return rows


def gather_shares(kernel: Kernel, samples: dict[int, int]) -> list[tuple[str, float, int]]:
    """("gather REG" or "scatter REG", share of the kernel's samples right after such an
    instruction with base register REG, how many the kernel has), most sampled first,
    then ("other", the rest, 0). A traversal kernel keeps each array's address in one
    register, so the rows split the time waiting on node words from the time waiting on
    triangle words and on the stack's pushes."""
    total = sum(samples.values()) or 1
    count: collections.Counter = collections.Counter()
    share: collections.Counter = collections.Counter()
    for _, ins in kernel.lines:
        if m := _MEMOP.search(ins):
            count[f"{m.group(1)} {m.group(2)}"] += 1
    for i, c in samples.items():
        if i > 0 and (m := _MEMOP.search(kernel.lines[i - 1][1])):
            share[f"{m.group(1)} {m.group(2)}"] += c
    rows = [(r, share[r] / total, count[r]) for r in sorted(count, key=lambda r: -share[r])]
    return rows + [("other", 1.0 - sum(share.values()) / total, 0)]


def block_starts(kernel: Kernel) -> list[int]:
    """Offsets where basic blocks start: the first instruction, every jump target and
    every instruction after a jump or return."""
    starts = {kernel.lines[0][0]} if kernel.lines else set()
    for i, (_, ins) in enumerate(kernel.lines):
        op, _, arg = ins.partition("\t")
        if op.startswith("j") or op.startswith("ret"):
            if i + 1 < len(kernel.lines):
                starts.add(kernel.lines[i + 1][0])
            if op.startswith("j") and re.fullmatch(r"(0x)?[0-9a-f]+", arg.strip()):
                starts.add(int(arg.strip(), 16))
    return sorted(starts)


def block_rows(kernel: Kernel, samples: dict[int, int], top: int) -> list[tuple]:
    """The ``top`` most sampled basic blocks: (share, start offset, instructions)."""
    starts = block_starts(kernel)
    total = sum(samples.values()) or 1
    per: collections.Counter = collections.Counter()
    for i, c in samples.items():
        per[starts[bisect.bisect_right(starts, kernel.lines[i][0]) - 1]] += c
    offs = [o for o, _ in kernel.lines]
    rows = []
    for s, c in per.most_common(top):
        j = bisect.bisect_right(starts, s)
        end = starts[j] if j < len(starts) else kernel.size
        n = bisect.bisect_left(offs, end) - bisect.bisect_left(offs, s)
        rows.append((c / total, s, n))
    return rows
