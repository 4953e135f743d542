"""Software prefetch for the compiled loops (numba): ask for a row of an array ahead of its use.

The loops that take their items in an order other than memory order — the depth profile's points
in the order of their windows, the contacts' end points in a shuffled particle list — spend ~100
ns a row waiting for memory at 10⁶ particles: each item's work is too long for the processor to
reach the next item's loads on its own.  Asking for the row a few items ahead
(``llvm.prefetch``, a hint: no fault, no effect on any value) overlaps those waits.
"""
from __future__ import annotations

import numba
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

#: bytes per cache line (x86-64, ARMv8 cores: 64)
LINE = 64


@intrinsic
def _prefetch_bytes(typingctx, arr, row, offset):
    """Prefetch the cache line ``offset`` bytes into row ``row`` of ``arr`` (C-contiguous rows)."""
    sig = types.void(arr, types.intp, types.intp)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        strides = cgutils.unpack_tuple(builder, ary.strides, aryty.ndim)
        at = builder.add(builder.mul(args[1], strides[0]), args[2])
        byte = ir.IntType(8).as_pointer()
        ptr = builder.gep(builder.bitcast(ary.data, byte), [at])
        i32 = ir.IntType(32)
        fnty = ir.FunctionType(ir.VoidType(), [byte, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0i8")
        builder.call(fn, [ptr, i32(0), i32(3), i32(1)])  # read, keep in all cache levels, data
        return context.get_dummy_value()

    return sig, codegen


@numba.njit(cache=True, nogil=True, inline="always")
def prefetch_row(arr, row):
    """Prefetch row ``row`` of ``arr`` (1D: the element; 2D: every cache line of the row).
    ``row`` must be a valid index (the address is formed, not checked)."""
    size = arr.strides[0]
    for offset in range(0, size, LINE):
        _prefetch_bytes(arr, row, offset)
    if size > 8:  # an unaligned row's last line
        _prefetch_bytes(arr, row, size - 1)
