"""Atomic flags, fences and a yielding poll for the advisor's hand-over, compiled with numba.

Why this exists (the measured reason): the advisor's worker and the simulation hand each update
over two or three times per advisor period, on the simulation's critical path. Handed over by
``threading.Event`` or a pipe alone, each wake-up of a sleeping side costs a futex wake and a
vCPU that went idle: 50-200 us each on the 2-core development machine, where a poll of a flag in
shared memory sees it within nanoseconds. ``python tools/bench_runner.py --only stub`` measures
the difference on any machine: its row "thread, no polls" hands over by Events only.
Python has no atomic loads and stores on shared memory, so the flags are read and written here
with LLVM's atomic instructions (acquire loads, release stores, a sequentially consistent
fence), correct on weakly ordered CPUs too.

Nothing else in cosim writes LLVM IR; only cosim.workers uses this module.
"""

from __future__ import annotations

import time

import numpy as np
from llvmlite import ir
from numba import njit
from numba import types as nb_types
from numba.core import cgutils
from numba.extending import intrinsic

__all__ = ["flag_get", "flag_set", "poll", "polls_per_s", "set_then_get"]


@intrinsic
def _load_acquire(typingctx, arr, idx):
    # arr[idx] as an atomic load (acquire): LLVM may not hoist it out of a polling loop, as
    # it could a plain load that nothing in the loop stores to
    sig = arr.dtype(arr, nb_types.intp)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        return builder.load_atomic(ptr, "acquire", 8)

    return sig, codegen


@intrinsic
def _store_release(typingctx, arr, idx, value):
    # arr[idx] = value as an atomic store (release): every store before it (a request, a
    # pickled reply) is visible to a process that sees the value with an acquire load, on
    # weakly ordered CPUs (ARM) too
    sig = nb_types.void(arr, nb_types.intp, arr.dtype)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        builder.store_atomic(args[2], ptr, "release", 8)

    return sig, codegen


@njit(cache=True, nogil=True)
def flag_get(flags, i):
    """flags[i] with acquire semantics (what was published before it is visible)."""
    return _load_acquire(flags, i)


@njit(cache=True, nogil=True)
def flag_set(flags, i, value):
    """flags[i] = value with release semantics (publishes every earlier store)."""
    _store_release(flags, i, value)


@intrinsic
def _full_fence(typingctx):
    # a sequentially consistent fence: no load after it is performed before a store before it
    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return nb_types.void(), codegen


@njit(cache=True, nogil=True)
def set_then_get(flags, set_i, value, get_i):
    """flags[set_i] = value (release), a full fence, then flags[get_i] (acquire): one side of a
    sleep/wake hand-over, where each side stores its own flag and then reads the other's.
    Without the fence a load may be performed before an earlier store to another location
    (on x86 too), both sides can miss each other's store, and the sleeper naps until its
    timeout instead of being woken: a lost wake-up."""
    _store_release(flags, set_i, value)
    _full_fence()
    return _load_acquire(flags, get_i)


@intrinsic
def _sched_yield(typingctx):
    # the C library's sched_yield(): a poll gives its core away when another thread (the
    # advisor's, on a machine with one free core) is waiting for it
    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(32), []),
                                            "sched_yield")
        return builder.call(fn, [])

    return nb_types.int32(), codegen


@njit(cache=True, nogil=True)
def poll(flags, i, value, n_polls, set_i, set_value):
    """Store ``set_value`` in ``flags[set_i]`` (when ``set_i >= 0``), then poll until
    ``flags[i] >= value``, at most ``n_polls`` times, yielding the core between polls; True
    when seen. The GIL is released throughout, so the other thread can take it."""
    if set_i >= 0:
        flags[set_i] = set_value
    for _ in range(n_polls):
        if _load_acquire(flags, i) >= value:
            return True
        _sched_yield()
    return False


_POLLS_PER_SECOND = None


def polls_per_s() -> float:
    """Polls of :func:`poll` per second on this machine (measured once per process)."""
    global _POLLS_PER_SECOND
    if _POLLS_PER_SECOND is None:
        flags = np.zeros(1, dtype=np.int64)
        poll(flags, 0, 1, 10, -1, 0)
        flag_set(flags, 0, flag_get(flags, 0))   # loaded (or compiled) here, not mid-run
        n = 10_000
        t0 = time.perf_counter()
        poll(flags, 0, 1, n, -1, 0)
        _POLLS_PER_SECOND = n / max(time.perf_counter() - t0, 1e-6)
    return _POLLS_PER_SECOND
