"""JSON number tokens -> float64 inside compiled loops, rounded exactly as orjson and Python do.

service.json_read converts every number of a /score body here. The result must be the double
nearest to the decimal (ties to even), as orjson's and Python's parsers give it, because the
service promises bit-identical answers whichever way a body is read. Three cases:

- an integer token (no fraction, no exponent) of at most 18 digits is converted as an integer,
  so `-0` is 0.0, as Python's int makes it;
- a decimal whose significant digits fit in 53 bits, with a decimal exponent within +-22, is one
  IEEE product or quotient by an exact power of ten (Clinger's fast path: one rounding);
- any other decimal of at most 18 significant digits takes the Eisel-Lemire method (D. Lemire,
  "Number parsing at a gigabyte per second", 2021; N. Mushtak and D. Lemire, "Fast number
  parsing without fallback", 2023): the digits times a 128-bit approximation of the power of
  five give the 53 significant bits and the rounding in one or two 64 x 64-bit products.

What falls outside these (more digits, results below the normal range or overflowing) goes to
the C library's `strtod`, which is correctly rounded too (glibc). The bench's map coordinates
are 16-17-digit reprs, which took strtod about 160 ns each. `tests/test_service_json_read.py`
compares every path against Python's `float` on random and edge-case tokens.
"""

from __future__ import annotations

import math

import numpy as np
from numba import types

from risk_labels.jit import compiled, inlined

_strtod = types.ExternalFunction("strtod", types.float64(types.intp, types.intp))  # (char *, NULL)

MINUS, PLUS, DOT, ZERO, NINE = (ord(c) for c in "-+.09")
LOWER_E, UPPER_E = ord("e"), ord("E")
MAX_DIGITS = 18  # significant digits kept in an int64; a longer token goes to strtod
MAX_EXACT = 2**53
POWERS_OF_TEN = np.array([10.0**k for k in range(23)])  # all exact in float64
SMALLEST_Q, LARGEST_Q = -342, 308  # decimal exponents with a 128-bit power of five below


def _powers_of_five() -> np.ndarray:
    """(hi, lo) 64-bit halves of 5**q scaled into [2**127, 2**128), q = SMALLEST_Q..LARGEST_Q:
    truncated for q >= 0, and for q < 0 the reciprocal rounded up (floor + 1) before truncation,
    as the method's error analysis assumes."""
    rows = []
    for q in range(SMALLEST_Q, LARGEST_Q + 1):
        if q >= 0:
            v = 5**q
            while v < 1 << 127:
                v <<= 1
            while v >= 1 << 128:
                v >>= 1
        else:
            p = 5**-q
            z = p.bit_length()  # 2**(z-1) <= p < 2**z
            if q >= -27:
                v = (1 << (z + 127)) // p + 1
            else:
                v = (1 << (2 * z + 128)) // p + 1
                while v >= 1 << 128:
                    v >>= 1
        rows.append((v >> 64, v & (2**64 - 1)))
    return np.array(rows, dtype=np.uint64)


POWERS_OF_FIVE = _powers_of_five()
_LOW32 = np.uint64(0xFFFFFFFF)
_U32, _U63, _U1 = np.uint64(32), np.uint64(63), np.uint64(1)
_MASK_9 = np.uint64(0x1FF)  # bits below the 55 kept from the product's high half


@compiled
def _full_product(a, b):
    """(high, low) 64-bit halves of the 128-bit product of two uint64."""
    a_lo, a_hi = a & _LOW32, a >> _U32
    b_lo, b_hi = b & _LOW32, b >> _U32
    p0, p1, p2, p3 = a_lo * b_lo, a_lo * b_hi, a_hi * b_lo, a_hi * b_hi
    middle = (p0 >> _U32) + (p1 & _LOW32) + (p2 & _LOW32)
    return p3 + (p1 >> _U32) + (p2 >> _U32) + (middle >> _U32), (p0 & _LOW32) | (middle << _U32)


@compiled
def eisel_lemire(w, q):
    """The double nearest w * 10**q (w > 0, at most 19 digits), or -1.0 where the method does not
    apply here (q out of the table, a subnormal or infinite result): the caller uses strtod."""
    if q < SMALLEST_Q or q > LARGEST_Q:
        return -1.0
    w = np.uint64(w)
    lz = 0
    while w < (_U1 << _U63):
        w <<= _U1
        lz += 1
    row = q - SMALLEST_Q
    hi, lo = _full_product(w, POWERS_OF_FIVE[row, 0])
    if hi & _MASK_9 == _MASK_9:  # the lower bits may carry: refine with the next 64 bits
        hi2, _ = _full_product(w, POWERS_OF_FIVE[row, 1])
        lo2 = lo + hi2
        if lo2 < lo:
            hi += _U1
        lo = lo2
    upper = int(hi >> _U63)
    shift = np.uint64(upper + 9)
    mantissa = hi >> shift
    power2 = (((152170 + 65536) * q) >> 16) + 63 + upper - lz + 1023
    if power2 <= 0:
        return -1.0  # subnormal: strtod
    if lo <= _U1 and -4 <= q <= 23 and mantissa & np.uint64(3) == _U1 and (mantissa << shift) == hi:
        mantissa &= ~_U1  # exactly halfway: round to even
    mantissa += mantissa & _U1
    mantissa >>= _U1
    if mantissa >= (np.uint64(2) << np.uint64(52)):
        mantissa = _U1 << np.uint64(52)
        power2 += 1
    if power2 >= 0x7FF:
        return -1.0  # overflow: strtod
    return math.ldexp(float(mantissa), power2 - 1075)


@inlined
def number(b, i, base):
    """(value, next) of the JSON number at b[i] (a uint8 array whose data starts at address
    `base`); next -1 when b[i] does not start a JSON number or the integer is too long."""
    n = b.size
    start = i
    negative = i < n and b[i] == MINUS
    if negative:
        i += 1
    if not (i < n and ZERO <= b[i] <= NINE):
        return 0.0, -1
    mantissa = 0  # the significant digits read, while they fit
    digits = 0
    exponent = 0  # decimal exponent of the mantissa's last digit
    exact = True
    if b[i] == ZERO:
        i += 1
    else:
        while i < n and ZERO <= b[i] <= NINE:
            if digits < MAX_DIGITS:
                mantissa = mantissa * 10 + (b[i] - ZERO)
                digits += 1
            else:
                exponent += 1
                exact = False
            i += 1
    integer = True
    if i < n and b[i] == DOT:
        integer = False
        i += 1
        if not (i < n and ZERO <= b[i] <= NINE):
            return 0.0, -1
        while i < n and ZERO <= b[i] <= NINE:
            d = b[i] - ZERO
            if mantissa == 0 and d == 0:
                exponent -= 1
            elif digits < MAX_DIGITS:
                mantissa = mantissa * 10 + d
                digits += 1
                exponent -= 1
            else:
                exact = False
            i += 1
    if i < n and (b[i] == LOWER_E or b[i] == UPPER_E):
        integer = False
        i += 1
        minus = i < n and b[i] == MINUS
        if i < n and (b[i] == MINUS or b[i] == PLUS):
            i += 1
        if not (i < n and ZERO <= b[i] <= NINE):
            return 0.0, -1
        e = 0
        while i < n and ZERO <= b[i] <= NINE:
            if e < 100000:
                e = e * 10 + (b[i] - ZERO)
            i += 1
        exponent += -e if minus else e
    if integer:
        if not exact:
            return 0.0, -1  # an integer too long for int64: the parser's
        value = float(mantissa)
        return (-value if negative and mantissa != 0 else value), i  # int -0 is 0, as in Python
    if exact:
        if mantissa == 0:
            return (-0.0 if negative else 0.0), i
        if mantissa <= MAX_EXACT and -22 <= exponent <= 22:
            value = float(mantissa)
            value = value * POWERS_OF_TEN[exponent] if exponent >= 0 else value / POWERS_OF_TEN[-exponent]
            return (-value if negative else value), i
        value = eisel_lemire(mantissa, exponent)
        if value >= 0.0:
            return (-value if negative else value), i
    return _strtod(base + start, 0), i

