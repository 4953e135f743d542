"""The compiled parser of dump rows (imported by :mod:`cgpost.read` at the
first frame it parses: this module imports numba, and ``import cgpost`` must
not).

Each number is converted to the float64 nearest to its decimal value, as
``float()`` does, by the algorithm of Clinger (1990) where it is exact in
double arithmetic (≤ 2⁵³ and |exponent| ≤ 22) and otherwise by Eisel and
Lemire's (Lemire 2021, "Number parsing at a gigabyte per second";
Mushtak & Lemire 2023, "Fast number parsing without fallback"), as in
``fast_float``, the parser pyarrow uses: the 64-bit decimal significand times
a 128-bit truncation of 5^q.  Whatever that does not cover — more than 19
significant digits, a result that is subnormal or overflows, ``nan``,
``inf``, anything not a plain decimal number — stops the row, and the reader
converts that row with Python (:func:`cgpost.read._python_row`), where an
error gets its message.  A row is whitespace-separated numbers ending in a
newline.
"""
import math

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.cpython.unsafe.numbers import leading_zeros
from numba.extending import intrinsic

jit = numba.njit(cache=True, nogil=True)
#: the helpers of the row loop, inlined into it: a call would pass the buffer and the table as
#: reference-counted arrays, two atomic operations each per number (measured: 16 ns of 20 a number)
inline = numba.njit(cache=True, nogil=True, inline="always")

#: the decimal exponents the table covers (outside: 0 or infinite, which the caller converts)
Q_MIN = -342
Q_MAX = 308

#: return codes of :func:`parse_rows` (in :mod:`cgpost._codes`, which the callers import without numba)
from ._codes import DONE, MORE, SLOW


def powers_of_five() -> np.ndarray:
    """(Q_MAX − Q_MIN + 1, 2) uint64: 5^q normalised to 128 bits (most significant
    bit set), truncated for q ≥ 0 and rounded up for q < 0 — fast_float's table,
    whose rounding the correctness proof of Mushtak & Lemire (2023) assumes."""
    rows = []
    for q in range(Q_MIN, Q_MAX + 1):
        if q >= 0:
            p = 5**q
            while p < (1 << 127):
                p <<= 1
            while p >= (1 << 128):
                p >>= 1
        else:
            p5 = 5**-q
            z = p5.bit_length()  # the least z with 2^z ≥ 5^-q, as fast_float's script (5^-q is no power of 2)
            if q >= -27:
                c = (1 << (z + 127)) // p5 + 1
            else:
                c = (1 << (2 * z + 128)) // p5 + 1
                while c >= (1 << 128):
                    c >>= 1
            p = c
        rows.append((p >> 64, p & ((1 << 64) - 1)))
    return np.array(rows, dtype=np.uint64)


#: the table, flat ([2i] high, [2i + 1] low half of q = Q_MIN + i), a global: numba freezes it
#: into the compiled code (as an argument it cost 10 ns a number, measured)
_TABLE = np.ascontiguousarray(powers_of_five().reshape(-1))
_ONE = np.uint64(1)
_ZERO = np.uint64(0)
_MASK9 = np.uint64(0x1FF)
_EXACT = np.array([10.0**k for k in range(23)])  # 10^0 … 10^22, exact doubles


@intrinsic
def _mul128(typingctx, a, b):
    """(high, low) 64-bit halves of the 128-bit product of two uint64 (one LLVM i128 multiply)."""
    sig = types.UniTuple(types.uint64, 2)(types.uint64, types.uint64)

    def codegen(context, builder, signature, args):
        i128 = ir.IntType(128)
        p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
        high = builder.trunc(builder.lshr(p, ir.Constant(i128, 64)), ir.IntType(64))
        low = builder.trunc(p, ir.IntType(64))
        return context.make_tuple(builder, signature.return_type, [high, low])

    return sig, codegen


@intrinsic
def _as_double(typingctx, bits):
    """The float64 whose IEEE 754 bits are ``bits`` (a 64-bit integer, signed or not; also the
    compiled loops' 2^n from its exponent field)."""
    if not isinstance(bits, types.Integer) or bits.bitwidth != 64:
        return None
    sig = types.float64(bits)

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


_LOW4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_HIGH4 = np.uint64(0xF0F0F0F0F0F0F0F0)
_SIX = np.uint64(0x0606060606060606)
_THREES = np.uint64(0x3333333333333333)
_ZEROS = np.uint64(0x3030303030303030)
_PAIR = np.uint64(0x000000FF000000FF)
_MUL1 = np.uint64(0x000F424000000064)
_MUL2 = np.uint64(0x0000271000000001)
_E8 = np.uint64(100000000)


@intrinsic
def _eight(typingctx, buf, p):
    """buf[p:p + 8] as a little-endian uint64: one unaligned load (the caller keeps p + 8 <= buf.size)."""
    sig = types.uint64(buf, types.intp)

    def codegen(context, builder, signature, args):
        array = context.make_array(signature.args[0])(context, builder, value=args[0])
        at = builder.gep(array.data, [args[1]])
        word = builder.bitcast(at, ir.IntType(64).as_pointer())
        return builder.load(word, align=1)

    return sig, codegen


@inline
def _all_digits(v):
    # all eight bytes of v are ASCII digits (fast_float's is_made_of_eight_digits_fast)
    return ((v & _HIGH4) | (((v + _SIX) & _HIGH4) >> np.uint64(4))) == _THREES


@inline
def _eight_digits(v):
    # the value of eight ASCII digits, most significant first in memory (fast_float's SWAR)
    v = v - _ZEROS
    v = (v * np.uint64(10)) + (v >> np.uint64(8))
    return (((v & _PAIR) * _MUL1) + (((v >> np.uint64(16)) & _PAIR) * _MUL2)) >> np.uint64(32)


@inline
def decimal_to_double(w, q):
    """w·10^q to the nearest float64 (ties to even), w < 10^19 a uint64, w > 0;
    (value, ok): not ok where the result would be subnormal, infinite or the
    exponent outside the table (the caller converts those otherwise)."""
    if -22 <= q <= 22 and w <= np.uint64(9007199254740992):
        d = float(w)
        if q < 0:
            return d / _EXACT[-q], True
        return d * _EXACT[q], True
    if q < Q_MIN or q > Q_MAX:
        return 0.0, False
    lz = int(leading_zeros(w))
    w = w << np.uint64(lz)
    i = q - Q_MIN
    high, low = _mul128(w, _TABLE[2 * i])
    if (high & _MASK9) == _MASK9:
        h2, _ = _mul128(w, _TABLE[2 * i + 1])
        low2 = low + h2
        if low2 < low:  # the carry
            high = high + _ONE
        low = low2
    upper = high >> np.uint64(63)
    shift = upper + np.uint64(9)
    mantissa = high >> shift
    # power2 = floor(q·log2(10)) + 63 + upperbit − lz + 1023 (fast_float's power(), minus the minimum exponent)
    power2 = (((152170 + 65536) * q) >> 16) + 63 + int(upper) - lz + 1023
    if power2 <= 0:
        return 0.0, False  # subnormal: rare; Python converts it
    if low <= _ONE and -4 <= q <= 23 and (mantissa & np.uint64(3)) == _ONE:
        if (mantissa << shift) == high:  # exactly halfway between two doubles: to even
            mantissa = mantissa & ~_ONE
    mantissa = mantissa + (mantissa & _ONE)
    mantissa = mantissa >> _ONE
    if mantissa >= (np.uint64(2) << np.uint64(52)):
        mantissa = np.uint64(1) << np.uint64(52)
        power2 += 1
    if power2 >= 0x7FF:
        return 0.0, False  # overflow: Python gives inf, which the reader reports as non-finite
    mantissa = mantissa & ~(np.uint64(1) << np.uint64(52))
    return _as_double(mantissa | (np.uint64(power2) << np.uint64(52))), True


@inline
def _number(buf, p, end):
    """Parse the number starting at buf[p] (not whitespace); (value, next position, status):
    status 0 ok, 1 the buffer ended inside it, 2 not for the fast path."""
    neg = False
    c = buf[p]
    if c == 45 or c == 43:  # '-' '+'
        neg = c == 45
        p += 1
        if p >= end:
            return 0.0, p, 1
    w = np.uint64(0)
    digits = 0  # significant digits in w (leading zeros are skipped: they are not)
    q = 0
    seen = False
    while p < end and buf[p] == 48:
        p += 1
        seen = True
    # the digits before and after the point: the same two loops written out twice (one inline
    # helper for both measured 35 % slower: 420 against 650 MB/s)
    while p + 8 <= end and digits <= 11:  # eight digits at a time while w stays below 10^19
        v = _eight(buf, p)
        if not _all_digits(v):
            break
        w = w * _E8 + _eight_digits(v)
        digits += 8
        p += 8
        seen = True
    while p < end:
        c = buf[p]
        if c < 48 or c > 57:
            break
        if digits == 19:
            return 0.0, p, 2
        w = w * np.uint64(10) + np.uint64(c - 48)
        digits += 1
        seen = True
        p += 1
    if p < end and buf[p] == 46:  # '.'
        p += 1
        if digits == 0:
            while p < end and buf[p] == 48:
                p += 1
                q -= 1
                seen = True
        while p + 8 <= end and digits <= 11:
            v = _eight(buf, p)
            if not _all_digits(v):
                break
            w = w * _E8 + _eight_digits(v)
            digits += 8
            q -= 8
            p += 8
            seen = True
        while p < end:
            c = buf[p]
            if c < 48 or c > 57:
                break
            if digits == 19:
                return 0.0, p, 2
            w = w * np.uint64(10) + np.uint64(c - 48)
            digits += 1
            seen = True
            q -= 1
            p += 1
    if p >= end:
        return 0.0, p, 1
    if not seen:
        return 0.0, p, 2
    c = buf[p]
    if c == 101 or c == 69:  # 'e' 'E'
        p += 1
        if p >= end:
            return 0.0, p, 1
        eneg = False
        c = buf[p]
        if c == 45 or c == 43:
            eneg = c == 45
            p += 1
        e = 0
        edigits = 0
        while p < end:
            c = buf[p]
            if c < 48 or c > 57:
                break
            if edigits == 6:
                return 0.0, p, 2
            e = e * 10 + (c - 48)
            edigits += 1
            p += 1
        if p >= end:
            return 0.0, p, 1
        if edigits == 0:
            return 0.0, p, 2
        q += -e if eneg else e
    c = buf[p]
    if not (c == 32 or c == 9 or c == 10 or c == 13):  # a number ends at whitespace
        return 0.0, p, 2
    if w == np.uint64(0):
        return (-0.0 if neg else 0.0), p, 0
    v, ok = decimal_to_double(w, q)
    if not ok:
        return 0.0, p, 2
    return (-v if neg else v), p, 0


@jit
def parse_rows(buf, pos, rows, ncol, out, row0):
    """Parse up to ``rows`` rows of ``ncol`` numbers from buf[pos:] into
    out[row0:], each a line of whitespace-separated numbers.

    Returns (code, position, rows parsed): DONE; MORE (the buffer ends inside
    the row at ``position``); SLOW (the row at ``position`` needs Python)."""
    end = buf.size
    done = 0
    while done < rows:
        start = pos
        row = row0 + done
        k = 0
        while True:
            while pos < end and (buf[pos] == 32 or buf[pos] == 9 or buf[pos] == 13):
                pos += 1
            if pos >= end:
                return MORE, start, done
            if buf[pos] == 10:
                pos += 1
                break
            if k == ncol:
                return SLOW, start, done
            v, pos, status = _number(buf, pos, end)
            if status == 1:
                return MORE, start, done
            if status == 2:
                return SLOW, start, done
            out[row, k] = v
            k += 1
        if k != ncol:
            return SLOW, start, done
        done += 1
    return DONE, pos, done


@intrinsic
def _popcount(typingctx, v):
    """The number of bits set in a uint64 (LLVM's ctpop)."""
    sig = types.uint64(types.uint64)

    def codegen(context, builder, signature, args):
        return builder.ctpop(args[0])

    return sig, codegen


_NEWLINES = np.uint64(0x0A0A0A0A0A0A0A0A)
_LOW7 = np.uint64(0x7F7F7F7F7F7F7F7F)
_HIGH1 = np.uint64(0x8080808080808080)


@inline
def _newlines(word):
    """How many of the eight bytes of ``word`` are newlines (exactly: no carry crosses a byte)."""
    x = word ^ _NEWLINES  # a newline byte becomes 0
    return int(_popcount(~(((x & _LOW7) + _LOW7) | x) & _HIGH1))


@jit
def skip_lines(buf, pos, lines):
    """Move past up to ``lines`` newlines from buf[pos]: (position after the last, lines passed).

    32 bytes at a time, then eight, while the newlines in them do not reach ``lines``: the
    scan of a run's frames (every frame's rows, none parsed) is this loop (5.5 GB/s here on
    bench_read's contact file, 2.2 with eight bytes a step: four independent words a step)."""
    end = buf.size
    n = 0
    while pos + 32 <= end:
        k = (_newlines(_eight(buf, pos)) + _newlines(_eight(buf, pos + 8))
             + _newlines(_eight(buf, pos + 16)) + _newlines(_eight(buf, pos + 24)))
        if n + k >= lines:
            break
        n += k
        pos += 32
    while pos + 8 <= end:
        k = _newlines(_eight(buf, pos))
        if n + k >= lines:
            break
        n += k
        pos += 8
    while n < lines and pos < end:
        if buf[pos] == 10:
            n += 1
        pos += 1
    return pos, n


#: what :func:`check_values` asks of a column, and NOT_FINITE: what it reports beyond those
from ._codes import ANY, INTEGER, NON_NEGATIVE, NOT_FINITE, POSITIVE  # noqa: F401 (the callers read them here too)


@jit
def check_values(data, kinds):
    """The first value of a frame no simulation prints: (row, column, what) or (-1, -1, ANY).

    First any non-finite value, in row order; then column by column (``kinds[k]``): an
    INTEGER column's value that is not an integer or beyond 2⁵³, a POSITIVE column's value
    that is not > 0, a NON_NEGATIVE column's value < 0.  One pass without the GIL, instead of
    the dozen numpy calls a frame (and the GIL held meanwhile) it took before."""
    n, m = data.shape
    for i in range(n):
        for k in range(m):
            v = data[i, k]
            if not (v - v == 0.0):  # nan or ±inf
                return i, k, NOT_FINITE
    for k in range(m):
        kind = kinds[k]
        if kind == ANY:
            continue
        for i in range(n):
            v = data[i, k]
            if kind == INTEGER:
                bad = math.floor(v) != v or abs(v) > 9007199254740992.0
            elif kind == POSITIVE:
                bad = not (v > 0.0)
            else:
                bad = v < 0.0
            if bad:
                return i, k, kind
    return -1, -1, ANY
