"""The one way the project compiles a kernel with numba: :func:`njit` (issue 23).

``from hdd_core.jit import njit`` and decorate as with numba's own (``@njit(cache=True)``).
On top of numba it

* runs the plain Python when ``NUMBA_DISABLE_JIT`` is set, without importing numba at all
  (its import alone takes seconds in the emulated VM guest of the SocketCAN tests);
* finds a place for the compile cache (``cache=True``) wherever the project runs: numba
  caches next to the source (``__pycache__``) or in the user's cache directory
  (``~/.cache/numba``), and fails at import (``cannot cache function '_gamma': no locator
  available``) when a user can write neither, e.g. another user of a read-only checkout
  with no home.  Then the cache goes to ``$TMPDIR/hdd-hil-numba-<uid>`` (made mode 700,
  used only if this user owns it and nobody else can write it: numba's cache index is a
  pickle), and ``NUMBA_CACHE_DIR`` is set for the processes this one starts; with no such
  directory either, one line says which directory must be writable.

Every numba kernel of the project goes through here (``tests/test_layers.py`` checks that
no other module imports numba).
"""
from __future__ import annotations

import os
import stat
import tempfile

from .errors import UserError

DISABLED = os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0")


def _identity(*args, **_kw):
    if len(args) == 1 and callable(args[0]):
        return args[0]
    return lambda f: f


def fallback_cache_dir() -> str:
    """Where the compile cache goes when numba finds no place of its own (module doc)."""
    return os.path.join(tempfile.gettempdir(), f"hdd-hil-numba-{os.getuid()}")


def _use_fallback(source: str) -> None:
    from numba.core import config

    d = fallback_cache_dir()
    try:
        os.makedirs(d, mode=0o700, exist_ok=True)
        st = os.lstat(d)
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            raise PermissionError(f"{d} is not a directory of this user's alone")
        tempfile.TemporaryFile(dir=d).close()
    except OSError as exc:
        raise UserError(
            f"numba cannot cache the compiled kernels of {source}: neither {os.path.dirname(source)}/__pycache__ "
            f"nor the user's cache directory (~/.cache/numba) nor {d} is writable by this user ({exc}); set "
            "NUMBA_CACHE_DIR to a directory you can write") from None
    config.CACHE_DIR = d                        # numba reads it when it decorates a function
    os.environ["NUMBA_CACHE_DIR"] = d           # and the processes this one starts


def njit(*args, **kw):
    """numba's ``njit``, with the compile cache found a place (module doc)."""
    if DISABLED:
        return _identity(*args, **kw)
    if len(args) == 1 and callable(args[0]) and not kw:
        return _compile(args[0], {})
    if args:
        raise TypeError("hdd_core.jit.njit takes the function, or keyword options only")
    return lambda fn: _compile(fn, kw)


def _compile(fn, kw: dict):
    from numba import njit as numba_njit

    try:
        return numba_njit(**kw)(fn)
    except RuntimeError as exc:
        if not kw.get("cache") or "cannot cache function" not in str(exc):
            raise
    _use_fallback(fn.__code__.co_filename)
    return numba_njit(**kw)(fn)


#: whether numba compiles (``NUMBA_DISABLE_JIT`` unset); without it the kernels run as plain Python
JIT = not DISABLED

if DISABLED:
    prange = range
else:
    from numba import prange  # noqa: E402  (numba's parallel range: the fused loop over runs)


def parallel_chunksize(n: int):
    """numba's ``parallel_chunksize(n)`` context (the blocks handed to the threads ``n`` at a
    time); a context that does nothing without the compiler or in a numba without it."""
    import contextlib

    if DISABLED:
        return contextlib.nullcontext()
    try:
        from numba import parallel_chunksize as pc
    except ImportError:
        return contextlib.nullcontext()
    return pc(n)


def set_num_threads(n: int) -> None:
    """The compiled parallel loops' threads: ``n``, within numba's maximum (nothing without the compiler)."""
    if DISABLED:
        return
    import numba

    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


def mulhi_intrinsic():
    """The high 64 bits of the 128-bit product of two uint64 as an LLVM intrinsic (one ``mul``
    on x86-64), for compiled code; the plain-Python product without the compiler."""
    if DISABLED:
        import numpy as np

        def _mulhi(a, b):
            return np.uint64((int(a) * int(b)) >> 64)
        return _mulhi
    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _mulhi(typingctx, a, b):
        def codegen(context, builder, sig, args):
            i128 = ir.IntType(128)
            p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
            return builder.trunc(builder.lshr(p, ir.Constant(i128, 64)), ir.IntType(64))
        from numba import types as t
        return t.uint64(t.uint64, t.uint64), codegen
    return _mulhi


def ziggurat_tables():
    """numpy's ziggurat tables for the standard normal, as numba ships them:
    ``(ki_double, wi_double, fi_double, r, 1/r)``."""
    from numba.np.random._constants import fi_double, ki_double, wi_double, ziggurat_nor_inv_r, ziggurat_nor_r

    return ki_double, wi_double, fi_double, ziggurat_nor_r, ziggurat_nor_inv_r
