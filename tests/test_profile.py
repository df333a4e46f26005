"""``eval.kernel_profile`` (perf samples on Dr.Jit's disassembly) and ``profile-query``."""

import collections
import shutil
from pathlib import Path

import pytest
from trbvh.eval import cli
from trbvh.eval import kernel_profile as kp

BASE = 0x7F12_3456_7890  # a load address, 16-byte aligned


def _disasm(kernels: list[list[str]]) -> str:
    """A Trace log holding ``kernels``' instructions, 4 or 7 bytes each, between the
    lines Dr.Jit prints around them."""
    out = ["jit_eval(): launching 1 kernel."]
    for k in kernels:
        out.append("jit_llvm_disasm(): ========== 0 ==========")
        off = 0
        for i, ins in enumerate(k):
            out.append(f"jit_llvm_disasm(): 0x{off:08x}   {ins}")
            off += 4 if i % 2 else 7
    return "\n".join(out + ["jit_var_free(): r12"])


def _kernel_body() -> list[str]:
    body = [f"vaddps\tzmm{i % 8}, zmm1, zmm2" for i in range(120)]
    body[10] = "vpgatherdq\tzmm3 {k4}, qword ptr [r15 + 8*ymm1]"
    body[40] = "vpgatherdq\tzmm1 {k1}, qword ptr [r14 + 8*ymm0]"
    body[60] = "vpscatterdd\tdword ptr [r12 + 4*zmm6] {k4}, zmm5"
    body[80] = "jne\t0x16"  # back to instruction 4 (offset 0x16)
    body[-1] = "ret"
    return body


def test_samples_land_on_the_kernel_that_ran():
    small = ["mov\trax, rbx"] * 5
    log = _disasm([small, _kernel_body()])
    kernels = kp.parse_disasm(log)
    assert [len(k.lines) for k in kernels] == [5, 120]
    k = kernels[1]
    # 30 samples after the r15 gather, 10 after the r14 one, 5 after the scatter, 15
    # elsewhere; and samples off every instruction boundary (another kernel's, a wrong base)
    want = {11: 30, 41: 10, 61: 5, 90: 15}
    ips = collections.Counter({BASE + k.lines[i][0]: c for i, c in want.items()})
    ips[BASE + k.lines[20][0] + 1] += 3
    script = "\n".join(f"{a:x} [unknown]" for a, c in ips.items() for _ in range(c))
    script += "\n7f0000001000 TaskQueue::pop"
    got = kp.sample_ips(script)
    assert got == ips
    where = kp.place_samples(kernels, got)
    assert (where.kernel, where.base, where.hits) == (1, BASE, 60)
    samples = kp.kernel_samples(k, where.base, got)
    assert dict(samples) == want
    rows = kp.instruction_rows(k, samples, 2)
    assert [r[1] for r in rows] == [k.lines[11][0], k.lines[90][0]]
    assert "r15" in rows[0][2] and rows[0][0] == pytest.approx(0.5)  # charged to the gather
    shares = {r: (s, n) for r, s, n in kp.gather_shares(k, samples)}
    assert shares["gather r15"] == (pytest.approx(0.5), 1)
    assert shares["gather r14"] == (pytest.approx(10 / 60), 1)
    assert shares["scatter r12"] == (pytest.approx(5 / 60), 1)
    assert shares["other"][0] == pytest.approx(0.25)


def test_blocks_split_at_jumps_and_their_targets():
    (k,) = kp.parse_disasm(_disasm([_kernel_body()]))
    starts = kp.block_starts(k)
    assert starts[:2] == [0, 0x16] and k.lines[81][0] in starts
    samples = {5: 4, 6: 4, 100: 2}
    rows = kp.block_rows(k, samples, 5)
    assert rows[0][:2] == (pytest.approx(0.8), 0x16) and rows[0][2] == 81 - 4
    assert rows[1][1] == k.lines[81][0]


def test_no_kernel_takes_no_samples():
    assert kp.place_samples([], collections.Counter()) is None
    small = kp.parse_disasm(_disasm([["mov\trax, rbx"] * 5]))  # copies, fills: skipped
    assert kp.place_samples(small, collections.Counter({BASE: 5})) is None


def test_profile_query_kernel_view(capsys):
    args = ["profile-query", "cornell-box", "--set", "random", "--query", "any",
            "--rays", "3000", "--repeat", "2"]  # fmt: skip
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "| # | kernel | lanes | ms | share of kernels |" in out
    assert "cornell-box, random rays (3,000), any hit, loop: " in out
    rows = [line for line in out.splitlines() if line[:2] == "| " and line[2].isdigit()]
    launches = int(out.split(" launches;")[0].rsplit(" in ", 1)[1])
    assert launches == len(rows) >= 1 and any("| JIT " in r for r in rows)
    assert "; Mitsuba " in out and "(ratio " in out


def test_profile_query_bad_input(capsys, monkeypatch):
    assert cli.main(["profile-query", "cornell-box", "--set", "sideways", "--rays", "100"]) == 2
    assert "unknown ray set 'sideways'" in capsys.readouterr().err
    assert cli.main(["profile-query", "cornell-box", "--variant", "warp=9"]) == 2
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert cli.main(["profile-query", "cornell-box", "--perf", "1", "--rays", "100"]) == 2
    assert "needs the 'perf' tool" in capsys.readouterr().err


def _perf_works() -> bool:
    p = Path("/proc/sys/kernel/perf_event_paranoid")
    return shutil.which("perf") is not None and p.exists() and int(p.read_text()) <= 2


@pytest.mark.skipif(not _perf_works(), reason="needs perf and perf_event_paranoid <= 2")
def test_profile_query_perf_view(capsys):
    args = ["profile-query", "cornell-box", "--set", "random", "--rays", "20000",
            "--repeat", "1", "--perf", "1.5", "--top", "5"]  # fmt: skip
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    head = next(line for line in out.splitlines() if line.startswith("perf: "))
    on_kernel = int(head.split(", ")[1].split(" on ")[0].replace(",", ""))
    assert on_kernel > 0
    assert "| after | share | in the kernel |" in out and "| basic block |" in out
    assert "gather" in out  # the traversal kernel gathers node and triangle words
