"""sphtau.refcount: arrays without reference counting are the same data, and really carry no memory manager."""
import numpy as np
import pytest
from numba import njit, types
from numba.core import cgutils
from numba.core.errors import TypingError
from numba.extending import intrinsic

from sphtau.refcount import keep_alive, unmanaged


@intrinsic
def _meminfo_address(typingctx, arr):
    """The address of an array's meminfo (0: none), read from numba's array struct."""
    def codegen(context, builder, sig, args):
        ary = context.make_array(sig.args[0])(context, builder, value=args[0])
        return builder.ptrtoint(ary.meminfo, cgutils.intp_t)
    return types.intp(arr), codegen


@njit
def _addresses(a):
    u = unmanaged(a)
    s = u[1:4]
    v = u.view(np.int64)
    return _meminfo_address(a), _meminfo_address(u), _meminfo_address(s), _meminfo_address(v)


@njit
def _write_through(a):
    u = unmanaged(a)
    u[2:5] = -1.0
    total = u.sum()
    keep_alive(a)
    return total


def test_unmanaged_views_carry_no_memory_manager():
    """The view, its slices and its dtype views have a null meminfo (so numba counts nothing); the array itself
    has one."""
    managed, view, piece, retyped = _addresses(np.arange(10.0))
    assert managed != 0
    assert view == piece == retyped == 0


def test_writes_through_the_view_are_the_arrays_own():
    b = np.arange(12.0)
    assert _write_through(b) == np.arange(12.0).sum() - (2 + 3 + 4) - 3
    assert np.all(b[2:5] == -1.0) and b[1] == 1.0 and b[5] == 5.0


@njit
def _layout(x):
    u = unmanaged(x)
    return u.shape, u.strides, u[-1], x[-1]


@pytest.mark.parametrize("a", [np.arange(12.0), np.arange(12.0).reshape(3, 4), np.arange(12, dtype=np.int64),
                               np.arange(24.0).reshape(4, 6)[:, ::2]])
def test_unmanaged_view_has_the_arrays_layout(a):
    """Same shape, strides and buffer, also for a strided (non-contiguous) array."""
    shape, strides, last_u, last = _layout(a)
    assert shape == a.shape and strides == a.strides and np.all(last_u == last)


def test_unmanaged_refuses_what_is_not_an_array():
    @njit
    def bad(x):
        return unmanaged(x)

    with pytest.raises(TypingError):
        bad(1.0)
