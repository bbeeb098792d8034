"""How the numba kernels are compiled: pieces, inlined pieces, cached entry points, cached Python twins.

* :func:`kernel_piece`: a small function of the equations (a friction level, a
  controller's jump set...).  Compiled on its own and linked into every compiled
  caller, where LLVM inlines it (the call and its tuple copies vanish).  Not
  cached on its own: a piece loaded from numba's cache arrives as object code,
  which no caller can inline.
* :func:`inlined_piece`: a piece too large for LLVM to inline by itself that the
  plant runs at every integration substep (a contact solve, the Moreau step).
  numba inlines it into the caller's own IR, so the plant's state and data tuples
  are not copied into a call at every substep.  This costs compile time at every
  call site (numba types the inlined body again there), so it is kept to those
  few pieces: inlining every piece this way made the cold compile of the
  kernels 6.6 times slower (``bench/compile.py``).
* :func:`entry_point`: a compiled function called from Python (the lane loop,
  the plant step of the per-sample stepper), cached on disk so that a new
  process loads it instead of compiling.
* :func:`python_twin`: the same source as a kernel piece, compiled and cached
  separately for the per-sample classes (controllers, encoder) that call it
  from Python, so the equation is still written once.

numba checks only the entry point's own file to decide whether its cache is
still valid; :func:`drop_stale_caches` also watches the files its pieces come from.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

from numba import njit


def kernel_piece(function):
    """Compile ``function`` as a piece that compiled callers link and LLVM inlines (releases the GIL)."""
    return njit(nogil=True)(function)


def inlined_piece(function):
    """Compile ``function`` to be inlined into compiled callers' IR by numba (releases the GIL)."""
    return njit(nogil=True, inline="always")(function)


def entry_point(function):
    """Compile ``function`` as a cached entry point called from Python (releases the GIL)."""
    return njit(cache=True, nogil=True)(function)


def python_twin(piece):
    """A cached compiled copy of the kernel piece ``piece`` for calls from Python."""
    return njit(cache=True, nogil=True)(piece.py_func)


def drop_stale_caches(module_file: str, sources: list[str]) -> None:
    """Delete the numba cache of ``module_file`` if any of ``sources`` changed since it was written.

    The fingerprint of the sources is kept next to the cache, in ``__pycache__``.
    """
    module = Path(module_file)
    cache_dir = module.parent / "__pycache__"
    digest = hashlib.sha256()
    for source in sorted(sources):
        digest.update(Path(source).read_bytes())
    stamp = cache_dir / f"{module.stem}.numba-sources"
    fingerprint = digest.hexdigest()
    try:
        if stamp.read_text() == fingerprint:
            return
    except OSError:
        pass
    try:
        cache_dir.mkdir(exist_ok=True)
        for cached in cache_dir.glob(f"{module.stem}.*.nb[ic]"):
            cached.unlink()
        stamp.write_text(fingerprint)
    except OSError:
        pass  # a read-only install: numba then caches elsewhere or compiles
