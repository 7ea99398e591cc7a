"""Arrays without reference counting, for numba hot loops that slice.

Every numba array holds a pointer to the memory manager of its buffer (its meminfo), and every slice, view or array
passed on to a function increments that count on creation and decrements it on release: two atomic instructions
(``lock inc`` / ``lock dec``), dearer still when two threads touch the same count (slices of one shared input). In
loops that slice per node or per ray they are a visible share of a call (docs/benchmarks.md, nineteenth session).
An array whose meminfo is null costs none: numba's runtime skips the count (``NRT_incref`` tests for null), and so
does every slice and view taken from it.

``unmanaged(a)`` is that array: the same data, shape and strides, no meminfo. It is valid only while ``a`` itself
is alive, so the rule is: take it of a function's argument (alive for the whole call), or of a local array that is
used again after the last use of every view derived from it (``keep_alive``; numba frees a local after its last
use in the source). Results are bit for bit the same; only the counting is gone.
"""
from __future__ import annotations

from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic


@intrinsic
def unmanaged(typingctx, arr):
    """``arr`` (a numba array) without its memory manager: see the module docstring for when it is valid."""
    if not isinstance(arr, types.Array):
        return None

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        src = context.make_array(aryty)(context, builder, value=args[0])
        dst = context.make_array(aryty)(context, builder)
        dst.meminfo = cgutils.get_null_value(dst.meminfo.type)
        dst.parent = cgutils.get_null_value(dst.parent.type)
        dst.nitems = src.nitems
        dst.itemsize = src.itemsize
        dst.data = src.data
        dst.shape = src.shape
        dst.strides = src.strides
        return dst._getvalue()

    return arr(arr), codegen


@njit(cache=True)
def keep_alive(*arrays):
    """A use of ``arrays``: called after the last use of their ``unmanaged`` views, it keeps numba from freeing
    them earlier. Returns the number of arrays (nothing is read)."""
    return len(arrays)
