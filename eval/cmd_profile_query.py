"""``trbvh profile-query``: where one traversal query's time goes.

Two views of one query (a scene, a ray set, closest or any hit, optional ``OPTS``
overrides as in ``bench-levers``):

* **Kernels** (always): the launches of the query's fastest of ``--repeat`` runs from
  ``dr.kernel_history`` (type, lanes, ms, share), beside its wall time and Mitsuba's
  time for the same rays (the faster ``coherent`` flag). Wall time minus the kernels is
  what Python, launches and read-backs cost.
* **Instructions** (``--perf SECONDS``): a child process runs the query in a loop with
  an empty ``HOME`` (so its kernels compile and Dr.Jit prints their disassembly at
  ``dr.LogLevel.Trace``) while ``perf record -F 4000`` samples it; ``kernel_profile``
  maps the samples onto the hottest kernel's instructions. Printed: the samples that fell
  on that kernel, the most sampled instructions (each charged to the instruction before
  it), the share after gathers and scatters per base register, and the hottest basic blocks. Needs
  ``perf`` with ``kernel.perf_event_paranoid`` <= 2 (own processes).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

QUERIES = ("closest", "any")
PERF_HZ = 4000
READY_TIMEOUT = 600.0  # seconds for the child to build, compile and warm up


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("profile-query", help="kernel and instruction profile of one query")
    p.add_argument("scene", help="a built-in scene name, a scene .xml or a folder holding one")
    p.add_argument("--set", default="primary", help="ray set: primary, diffuse or random")
    p.add_argument("--query", choices=QUERIES, default="closest")
    p.add_argument("--rays", type=int, default=1_000_000, help="rays in the set")
    p.add_argument("--variant", default="", help="OPTS overrides, key=value[,key=value]")
    p.add_argument("--repeat", type=int, default=5, help="timed runs, fastest kept (>= 1)")
    p.add_argument("--perf", type=float, default=0.0, metavar="SECONDS",
                   help="also sample the kernel's instructions with perf for SECONDS")  # fmt: skip
    p.add_argument("--top", type=int, default=20, help="instructions and blocks listed")
    p.add_argument("--child", help=argparse.SUPPRESS)  # the --perf child: its ready file
    p.set_defaults(func=run)


def _setup(args: argparse.Namespace):
    """(scene name, Mitsuba scene, our accel, the rays as a Mitsuba ray): the scene built
    as ``bench-levers`` builds it (``lever_accel``), the ``OPTS`` overrides applied."""
    import drjit as dr
    from trbvh.drjit_kernels import traverse

    from .cmd_bench_levers import lever_accel, parse_variant
    from .cmd_bench_trace import load_scenes
    from .rays import _mi_ray, ray_sets

    traverse.OPTS.update(parse_variant(args.variant, traverse.OPTS))
    ((name, scene),) = load_scenes([args.scene])
    st, acc = lever_accel(scene)
    sets = ray_sets(scene, st.positions, st.indices, args.rays)
    if args.set not in sets:
        raise ValueError(f"unknown ray set {args.set!r}; one of {', '.join(sets)}")
    ray = _mi_ray(sets[args.set])
    dr.eval(ray)
    return name, scene, acc, ray


def _queries(scene, acc, ray, query: str):
    """(ours, Mitsuba's at each coherent flag) for ``query`` (``QUERIES``): bench-levers'
    queries (``query_fns``)."""
    from .cmd_bench_levers import query_fns

    ours, theirs = query_fns(scene, acc, ray)
    key = query[0]  # "c" | "a"
    return ours[key], [fn for (k, _), fn in theirs.items() if k == key]


def kernel_rows(fn, repeat: int) -> tuple[float, list[dict]]:
    """(wall seconds, kernel-history entries) of the fastest of ``repeat`` runs of
    ``fn`` evaluated, after two warm-up runs."""
    import drjit as dr

    from .cmd_bench_trace import time_kernels

    history = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for _ in range(2):
            dr.eval(fn())
        runs = [time_kernels(fn) for _ in range(max(1, repeat))]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, history)
    return min(runs, key=lambda r: r[0])


def kernel_table(wall: float, kernels: list[dict], theirs: float) -> str:
    """The kernel view as Markdown: one row per launch, then the totals."""
    from .cmd_bench_trace import kernel_seconds

    busy = 1e3 * kernel_seconds(kernels)  # ms
    lines = ["| # | kernel | lanes | ms | share of kernels |", "|---:|---|---:|---:|---:|"]
    for i, k in enumerate(kernels):
        ms = k.get("execution_time", 0.0)
        kind = str(k.get("type", "?")).removeprefix("KernelType.")
        h = str(k.get("hash", ""))[:8]
        lines.append(f"| {i} | {f'{kind} {h}'.strip()} | {k.get('size', 0):,} | {ms:.3f} "
                     f"| {ms / busy if busy else 0:.0%} |")  # fmt: skip
    lines.append(
        f"\nwall {1e3 * wall:.2f} ms, kernels {busy:.2f} ms in {len(kernels)} launches; "
        f"Mitsuba {1e3 * theirs:.2f} ms (ratio {theirs / wall:.2f})"
    )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.repeat < 1 or args.rays < 1 or args.top < 1 or args.perf < 0:
        raise ValueError("--repeat, --rays and --top must be >= 1, --perf >= 0")
    if args.child:
        return _child(args)
    if args.perf > 0 and shutil.which("perf") is None:
        raise FileNotFoundError("profile-query --perf needs the 'perf' tool on PATH")
    import drjit as dr

    from . import machine
    from .cmd_bench_trace import _loops, time_query

    name, scene, acc, ray = _setup(args)
    ours, theirs = _queries(scene, acc, ray, args.query)
    wall, kernels = kernel_rows(ours, args.repeat)
    mi_s = min(min(time_query(f) for _ in range(args.repeat)) for f in theirs)
    loops = dict(zip(QUERIES, _loops(acc.bvh, ray).split(" / "), strict=True))
    print(f"## {name}, {args.set} rays ({dr.width(ray.o):,}), {args.query} hit, "
          f"loop: {loops[args.query]}, {args.variant or 'defaults'}\n")  # fmt: skip
    print(kernel_table(wall, kernels, mi_s))
    if args.perf > 0:
        try:
            print("\n" + perf_profile(args))
        except RuntimeError as e:  # perf refused, or the child failed: say which
            print(f"trbvh profile-query: error: {e}", file=sys.stderr)
            return 1
    print(f"\nthreads: {dr.thread_count()}; {machine.describe()}")
    return 0


def _child(args: argparse.Namespace) -> int:
    """The ``--perf`` child: compile the query's kernels at Trace log level (the recording
    and its replays: three calls), say so in the ready file, then loop the query for
    ``--perf`` seconds and a margin while the parent samples."""
    import drjit as dr

    name, scene, acc, ray = _setup(args)
    ours, _ = _queries(scene, acc, ray, args.query)
    dr.sync_thread()
    dr.set_log_level(dr.LogLevel.Trace)
    for _ in range(3):
        dr.eval(ours())
        dr.sync_thread()
    dr.set_log_level(dr.LogLevel.Warn)
    sys.stderr.flush()
    Path(args.child).write_text(str(os.getpid()))
    end = time.perf_counter() + args.perf + 2.0
    while time.perf_counter() < end:
        dr.eval(ours())
        dr.sync_thread()
    return 0


def perf_profile(args: argparse.Namespace) -> str:
    """The instruction view: run the ``--perf`` child, sample it, map the samples."""
    with tempfile.TemporaryDirectory(prefix="trbvh-perf-") as tmp:
        tmp = Path(tmp)
        (tmp / "home").mkdir()
        ready, log, data = tmp / "ready", tmp / "trace.log", tmp / "perf.data"
        cmd = [sys.executable, "-m", "trbvh.eval.cli", "profile-query", args.scene,
               "--set", args.set, "--query", args.query, "--rays", str(args.rays),
               "--variant", args.variant, "--perf", str(args.perf),
               "--child", str(ready)]  # fmt: skip
        env = dict(os.environ, HOME=str(tmp / "home"))  # nothing cached: kernels compile
        with open(log, "w") as err:
            child = subprocess.Popen(cmd, env=env, stdout=err, stderr=subprocess.STDOUT)
            try:
                _wait_ready(child, ready, log)
                rec = subprocess.run(["perf", "record", "-F", str(PERF_HZ), "-p", str(child.pid),
                                      "-o", str(data), "--", "sleep", str(args.perf)],
                                     capture_output=True, text=True)  # fmt: skip
                child.wait(timeout=args.perf + 120)
            except subprocess.TimeoutExpired as e:
                raise RuntimeError(f"the profiled query did not end: {e}") from e
            finally:
                if child.poll() is None:
                    child.kill()
        if rec.returncode != 0 or not data.exists():
            raise RuntimeError(f"perf record failed: {rec.stderr.strip()[-400:]}")
        script = subprocess.run(["perf", "script", "-i", str(data), "-F", "ip,sym"],
                                capture_output=True, text=True).stdout  # fmt: skip
        return instruction_report(log.read_text(errors="replace"), script, args.top)


def _wait_ready(child: subprocess.Popen, ready: Path, log: Path) -> None:
    end = time.monotonic() + READY_TIMEOUT
    while not ready.exists():
        if child.poll() is not None:
            tail = log.read_text(errors="replace")[-600:]
            raise RuntimeError(f"the profiled query exited ({child.returncode}): {tail}")
        if time.monotonic() > end:
            raise RuntimeError(f"the profiled query was not ready in {READY_TIMEOUT:.0f} s")
        time.sleep(0.2)


def instruction_report(log: str, perf_script: str, top: int) -> str:
    """The instruction view as Markdown, from the child's Trace log and ``perf script``."""
    from . import kernel_profile as kp

    kernels, ips = kp.parse_disasm(log), kp.sample_ips(perf_script)
    where = kp.place_samples(kernels, ips)
    if where is None:
        raise RuntimeError(
            f"no JIT samples fell on a printed kernel ({len(kernels)} kernels, "
            f"{sum(ips.values())} samples)"
        )
    k = kernels[where.kernel]
    samples = kp.kernel_samples(k, where.base, ips)
    out = [f"perf: {sum(ips.values()):,} JIT samples, {where.hits:,} on the hottest kernel "
           f"({len(k.lines):,} instructions)\n",
           "| share | offset | after |", "|---:|---:|---|"]  # fmt: skip
    for share, off, before in kp.instruction_rows(k, samples, top):
        out.append(f"| {share:.1%} | {off:#x} | `{before}` |")
    out += ["", "| after | share | in the kernel |", "|---|---:|---:|"]
    for reg, share, n in kp.gather_shares(k, samples):
        out.append(f"| {reg} | {share:.1%} | {n} |")
    out += ["", "| basic block | share | instructions |", "|---:|---:|---:|"]
    for share, start, n in kp.block_rows(k, samples, top):
        out.append(f"| {start:#x} | {share:.1%} | {n} |")
    return "\n".join(out)
