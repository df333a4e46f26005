"""Pick the Dr.Jit array module (``drjit.llvm`` or ``drjit.cuda``) that inputs live on.

Kernels never hard-code a backend: they ask for the module of their inputs, so the
same code runs on the CPU (LLVM) and on a GPU (CUDA).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from types import ModuleType
from typing import Any

import drjit as dr


def module_of(x: Any) -> ModuleType:
    """The array module (``drjit.llvm`` / ``drjit.cuda``) of a Dr.Jit array."""
    backend = dr.backend_v(x)
    if backend == dr.JitBackend.CUDA:
        import drjit.cuda as m
    elif backend == dr.JitBackend.LLVM:
        import drjit.llvm as m
    else:
        raise TypeError(f"expected a drjit.llvm or drjit.cuda array, got {type(x).__name__}")
    return m


def fmin(a: Any, b: Any) -> Any:
    """Float min as a compare and a select. ``dr.minimum`` lowers to LLVM's NaN-propagating
    ``llvm.minimum``, which x86 has no instruction for: in a chain of adds and mins on
    AVX-512 it took 2.4x the time of this form (measured, docs/platform-findings.md). The
    builder's operands are never NaN; an exact tie (+-0 included) returns ``b``."""
    return dr.select(a < b, a, b)


def fmax(a: Any, b: Any) -> Any:
    """Float max as a compare and a select (see ``fmin``)."""
    return dr.select(a > b, a, b)


def module_named(name: str) -> ModuleType:
    """``'llvm'`` or ``'cuda'`` -> the array module."""
    if name == "llvm":
        import drjit.llvm as m
    elif name == "cuda":
        import drjit.cuda as m
    else:
        raise ValueError(f"unknown Dr.Jit backend {name!r} (expected 'llvm' or 'cuda')")
    return m


def frozen(fn: Callable) -> Frozen:
    """``dr.freeze(fn)`` behind an entry point that references no global name.

    A frozen function captures and traverses every global its own code names, at every
    call, to notice when one changes: the lane DP's ~10 (helper functions, ``dr``) cost
    ~35 us of its ~50 us per call (a one-off micro-benchmark: 51 us with 5 function
    globals and ``dr``, 14 us with one), ~150 calls per small scene's build. ``fn`` must
    therefore not depend on module state that changes: every kernel constant that can
    change is an input. Replayed recordings are warned about past 1,000 (one per input
    configuration is expected)."""

    def entry(key: str, *args: Any, _fn: Callable = fn) -> Any:
        return _fn(*args)

    return Frozen(dr.freeze(entry, warn_after=1000))


class Frozen:
    """A frozen function called with ``key_text`` of its arguments first (see there);
    ``n_recordings`` as ``dr.freeze``'s."""

    def __init__(self, recorded: Any) -> None:
        self._recorded = recorded

    def __call__(self, *args: Any) -> Any:
        return self._recorded(key_text(args), *args)

    @property
    def n_recordings(self) -> int:
        return self._recorded.n_recordings


def key_text(x: Any) -> str:
    """The plain Python values in ``x`` (tuples, lists, dicts of numbers, strings, None)
    as one string, arrays by their type only, which a frozen call takes as its first
    argument.

    Why: Dr.Jit 1.5's ``dr.freeze`` does not always tell apart two calls whose Python
    values differ only where each repeats a value seen earlier in the arguments: keys
    ``(0, 1, 1)`` then ``(0, 1, 0)`` replay the first call's recording for the second
    (``tests/test_build.py::test_frozen_calls_tell_repeated_values_apart``), and a
    traversal switch set in-process (``quantised`` "1" then "0", among ``OPTS``'s other
    "0"s and "1"s) replayed the previous setting's loop. A string first in the
    arguments is never such a repeat, so it keys every recording on all the values.

    Each value's kind is looked up by its type (``_kind``, cached): ``isinstance`` on a
    Dr.Jit array against Python's types cost ~2 us, and a traversal call's ~35 arrays
    and ~60 plain values took 0.12-0.14 ms (three calls per any-hit query: 0.3 ms of
    museum-composite's 4-5 ms camera query; a one-off timing)."""
    kind = _kind(type(x))
    if kind == "plain":
        return repr(x)
    if kind == "seq":
        return "(" + ",".join(map(key_text, x)) + ")"
    if kind == "map":
        return "{" + ",".join(f"{k!r}:{key_text(v)}" for k, v in x.items()) + "}"
    return type(x).__name__  # arrays and other objects: Dr.Jit keys their layout


@functools.cache
def _kind(t: type) -> str:
    """How ``key_text`` writes a value of type ``t``: "seq" (tuples, lists), "map"
    (dicts), "plain" (None, numbers, strings: by ``repr``) or "other" (by type name)."""
    if issubclass(t, (tuple, list)):
        return "seq"
    if issubclass(t, dict):
        return "map"
    return "plain" if t is type(None) or issubclass(t, (bool, int, float, str)) else "other"


def scratch(t: type, n: int) -> Any:
    """An uninitialised array of at least ``n`` elements of type ``t`` (``n`` rounded up
    to a power of two) for a frozen function to scatter into and return, without a copy.

    ``dr.empty`` is an "undefined" literal until first written, so the frozen function
    allocates it itself; but it keys its recordings on the literal's size: an exact
    size per tree level re-recorded the lane DP at every level (~70 times in one
    conference build, whose first build took 1.3 s instead of 0.2). Callers therefore
    size it for the widest call so far (the lane DP: the widest tree level of the build),
    rounded up, so a new scene adds at most a recording or two. An allocated buffer
    (``buffer``) replays at any size but is copied inside the frozen function at every
    call (a Memcpy per level: 36 ms and +50 B/tri of peak memory on kitchen; kernel
    history, ``n_recordings``)."""
    return dr.empty(t, 1 << max(0, n - 1).bit_length())


def buffer(t: type, n: int) -> Any:
    """An allocated, uninitialised array of ``n`` elements of type ``t`` (``dr.empty``
    made opaque: no memset). A frozen function replays at any size of it (see
    ``scratch``) but copies it before scattering into it: for small per-call buffers."""
    out = dr.empty(t, n)
    dr.make_opaque(out)
    return out


def scatter_group(writes: list, mask: Any, label: str = "trbvh_scatters") -> None:
    """The scatters ``writes`` where ``mask``, as one kernel (the caller evaluates the
    targets). Each write is ``(target, value, index)``, optionally followed by ``op`` (a
    ``dr.ReduceOp``, reduced per packet first with ``ReduceMode.Local``; ``None`` for a
    plain scatter) and by a mask of its own (ANDed with ``mask``).

    An evaluated ``dr.scatter`` into an array that already has a pending scatter first
    flushes that one (measured: six scatters into one array = six kernels), so a level of
    the builder writing a dozen values into ``child`` paid a dozen launches. Recorded in a
    symbolic ``if`` they become one kernel. ``mask`` must be a per-lane Bool array: with a
    literal one, Dr.Jit runs the branch in evaluated mode and the flushes come back.
    """

    def write(mask):
        for target, value, index, *extra in writes:
            op = extra[0] if extra else None
            own = extra[1] if len(extra) > 1 else True
            if op is not None:
                dr.scatter_reduce(op, target, value, index, own, mode=dr.ReduceMode.Local)
            else:
                dr.scatter(target, value, index, own)
        return ()

    dr.if_stmt((mask,), mask, write, lambda mask: (), label=label)
