"""Vector arithmetic spelt out for the compiled loops (numba), where LLVM's loop vectorizer, the only
one numba runs (its SLP vectorizer is off), does worse than one vector a block.

:func:`add_scaled4` is the plane loop's scatter of an item's columns into a grid point's row: the
vectorizer makes of ``for q in range(k)`` a 4-lane loop, a scalar loop for the k mod 4 columns left,
an overlap check of the two rows and negative-index fix-ups, ~65 instructions a point at k = 15, and
the scatter is a quarter of the loop's time.  Its lanes are the same IEEE products and sums as the
scalar code's, elementwise: a multiply, then an add (no fused multiply-add), bit for bit.
"""
from __future__ import annotations

from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic

from .compiled import _LANES as LANES


def _rows_of_doubles(a) -> bool:
    return isinstance(a, types.Array) and a.ndim == 2 and a.layout == "C" and a.dtype == types.float64


@intrinsic
def add_scaled4(typingctx, res, row, cols, i, w, q):
    """res[row, q:q + LANES] += w · cols[i, q:q + LANES], as one vector (LANES = 4), for C-contiguous float64
    arrays. The lanes are taken from the data, not the rows: they may run past a row's end into the
    next (they must lie in the arrays' data; the address is formed, not checked)."""
    if not (_rows_of_doubles(res) and _rows_of_doubles(cols)):
        return None
    sig = types.void(res, types.intp, cols, types.intp, types.float64, types.intp)

    def codegen(context, builder, signature, args):
        r_arr = context.make_array(signature.args[0])(context, builder, args[0])
        c_arr = context.make_array(signature.args[2])(context, builder, args[2])
        r_stride = cgutils.unpack_tuple(builder, r_arr.strides, 2)[0]
        c_stride = cgutils.unpack_tuple(builder, c_arr.strides, 2)[0]
        row, i, w, q = args[1], args[3], args[4], args[5]
        byte = ir.IntType(8).as_pointer()
        vty = ir.VectorType(ir.DoubleType(), LANES)
        at_q = builder.mul(q, ir.Constant(q.type, 8))
        r_ptr = builder.gep(builder.bitcast(r_arr.data, byte), [builder.add(builder.mul(row, r_stride), at_q)])
        c_ptr = builder.gep(builder.bitcast(c_arr.data, byte), [builder.add(builder.mul(i, c_stride), at_q)])
        r_ptr = builder.bitcast(r_ptr, vty.as_pointer())
        c_ptr = builder.bitcast(c_ptr, vty.as_pointer())
        i32 = ir.IntType(32)
        wv = builder.insert_element(ir.Constant(vty, ir.Undefined), w, i32(0))
        wv = builder.shuffle_vector(wv, wv, ir.Constant(ir.VectorType(i32, LANES), [0] * LANES))
        total = builder.fadd(builder.load(r_ptr, align=8), builder.fmul(wv, builder.load(c_ptr, align=8)))
        builder.store(total, r_ptr, align=8)
        return context.get_dummy_value()

    return sig, codegen
