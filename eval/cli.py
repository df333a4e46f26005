"""The ``trbvh`` command line: one sub-command per module ``trbvh.eval.cmd_<name>``.

Each command module defines ``register(subparsers)`` (adds its parser and sets
``func``) so commands stay independent and are imported only when used.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from trbvh.drjit_kernels import _libllvm  # noqa: F401  (must precede any drjit import)

COMMANDS = [
    "build",
    "bench_build",
    "trace",
    "render",
    "compare",
    "demo",
    "eval",
    "stress",
    "bench_trace",
    "bench_split",
    "bench_levers",
    "bench_render",
    "profile_query",
]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="trbvh", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"trbvh.eval.cmd_{name}")
        except ModuleNotFoundError as e:
            if e.name != f"trbvh.eval.cmd_{name}":
                raise
            continue
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        # Bad input: one readable line, non-zero exit, nothing written.
        print(f"trbvh {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
