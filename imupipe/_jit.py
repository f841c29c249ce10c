"""The numba plumbing, in one place: which backend runs, and compiling kernels.

Every compiled kernel in imupipe (the thesis and robust propagation, the angles, the
CSV and MCAP kernels) is compiled through :func:`jit_kernel`, and every "numba or
pure Python?" decision goes through :func:`auto_backend`. This module sits below every
other layer (it imports nothing of imupipe), so the formats and the engine need not
import the thesis module to reach it.

The one line that decides when a run starts numba is :data:`AUTO_NUMBA_MIN_SAMPLES`:
starting numba costs about 0.3 s of one core (import 0.2 s, then the cached machine
code) and pays off only on long streams; both backends give identical numbers.
"""

from __future__ import annotations

import contextlib
import gc
import importlib.util
import os
import threading

__all__ = [
    "AUTO_NUMBA_MIN_SAMPLES",
    "auto_backend",
    "jit_kernel",
    "jitable",
    "numba_available",
    "numba_started",
    "resolve_backend",
]


def numba_available() -> bool:
    """True if numba can be imported (without importing it)."""
    try:
        return importlib.util.find_spec("numba") is not None
    except (ImportError, ValueError):  # e.g. sys.modules["numba"] = None
        return False


def resolve_backend(backend: str = "auto") -> str:
    """``"auto"`` → ``"numba"`` if numba is installed and the environment variable
    ``IMUPIPE_NO_NUMBA`` is unset/empty/``0``, else ``"python"``. ``"numba"`` and
    ``"python"`` are taken as given (``"numba"`` raises ImportError if it is missing)."""
    if backend == "python":
        return "python"
    if backend == "numba":
        if not numba_available():
            raise ImportError("backend='numba' was requested but numba is not installed")
        return "numba"
    if backend != "auto":
        raise ValueError(f"backend must be 'auto', 'numba' or 'python', got {backend!r}")
    if os.environ.get("IMUPIPE_NO_NUMBA", "").strip() not in ("", "0"):
        return "python"
    return "numba" if numba_available() else "python"


#: Under ``backend="auto"``, streams shorter than this many samples run on the Python
#: kernels unless numba is already running in the process. Starting numba (importing it
#: and loading the cached machine code: about 0.3 s and 120 MB of memory) costs more than
#: it saves on a short run; the numbers are identical either way.
AUTO_NUMBA_MIN_SAMPLES = 50_000

_JITTED: dict = {}
_JIT_LOCK = threading.Lock()  # two parser threads may ask for the same kernel at once
_PENDING: list = []
_REGISTERED: set = set()


def jitable(func):
    """Mark ``func`` as a scalar helper that compiled kernels may call: it stays a plain
    Python function (the ``python`` backend calls it as is), and is registered with
    numba's ``register_jitable`` just before the first compilation, so importing a
    module of helpers does not import numba."""
    _PENDING.append(func)
    return func


def _register_jitables() -> None:
    from numba.extending import register_jitable

    for func in _PENDING:
        if func not in _REGISTERED:
            # inlined at numba-IR level: a call per step (tuples returned through memory)
            # would cost more than most steps themselves
            register_jitable(inline="always")(func)
            _REGISTERED.add(func)


def _jit(func):
    """Compile ``func`` with numba on first use (``cache=True``; no fastmath, so IEEE
    rounding is exactly that of the Python version)."""
    compiled = _JITTED.get(func)
    if compiled is not None:
        return compiled
    with _JIT_LOCK:
        compiled = _JITTED.get(func)
        if compiled is None:
            with _gc_paused():
                import numba

                _load_cached_code_without_full_refresh()
                _register_jitables()
            opts = {"nogil": True, "error_model": "numpy"}
            try:
                compiled = numba.njit(cache=True, **opts)(func)
            except RuntimeError:
                # No writable cache directory: numba tries __pycache__ beside the source and
                # then the user's cache folder (both read-only, e.g. a system-wide install
                # run by a user without a home). Cache in the temporary folder instead, or
                # at worst compile in every process.
                try:
                    numba.config.CACHE_DIR = _tmp_cache_dir()
                    compiled = numba.njit(cache=True, **opts)(func)
                except (OSError, RuntimeError):
                    compiled = numba.njit(**opts)(func)
            _JITTED[func] = compiled
    return compiled


@contextlib.contextmanager
def _gc_paused():
    """No garbage collection while numba is imported (and then as it was).

    Why: ``import numba`` makes about 100,000 objects, which trigger collections that
    each walk the growing heap: they were a fifth of the import (0.226 s → 0.182 s, best
    of 10 fresh processes here; the median 0.325 → 0.264 s). In a whole ``imupipe run``
    the collections fall from 0.09 to 0.06 s (``gc.callbacks``). The import makes no
    garbage worth collecting."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


_CACHE_LOAD_PATCHED = False


def _load_cached_code_without_full_refresh() -> None:
    """Load a kernel's cached machine code without first building numba's whole typing
    and lowering context.

    Why: numba's ``Cache.load_overload`` calls ``target_context.refresh()`` before it
    reads the cache. That refresh imports and registers every implementation numba has
    (``numba.cpython.*``, ``numba.np.*``, typed containers, cffi with pycparser...), which
    a cached kernel does not need: its code is already compiled. It cost 0.16 s of the
    0.25 s first call of a kernel here (``python bench/run.py`` start-up rows; measured
    with a cached ``format_rows_kernel``: first call 0.249 s → 0.087 s). The runtime (NRT)
    that compiled code links against is still initialised. A cache miss compiles through
    ``compile_extra``, which refreshes both contexts itself, so compiling is unchanged.

    Applied once, only where numba's cache has the expected shape (numba ≥ 0.60); on any
    other shape numba's own behaviour is kept."""
    global _CACHE_LOAD_PATCHED
    if _CACHE_LOAD_PATCHED:
        return
    _CACHE_LOAD_PATCHED = True
    try:
        from numba.core.caching import Cache
        from numba.core.runtime import rtsys
    except ImportError:  # pragma: no cover - another numba layout
        return
    if not all(hasattr(Cache, a) for a in ("_load_overload", "_guard_against_spurious_io_errors")):
        return  # pragma: no cover

    def load_overload(self, sig, target_context):
        rtsys.initialize(target_context)
        with self._guard_against_spurious_io_errors():
            return self._load_overload(sig, target_context)
        return None  # the guard swallowed an I/O error: numba compiles instead

    Cache.load_overload = load_overload


def jit_kernel(func):
    """The numba-compiled ``func`` (public name of :func:`_jit`, for the other modules)."""
    return _jit(func)


def numba_started() -> bool:
    """True once a numba kernel was requested in this process (its start-up is paid)."""
    return bool(_JITTED)


def auto_backend(backend: str = "auto", *, expected: int | None = None, seen: int = 0) -> str:
    """The backend for a stream: ``backend`` resolved as :func:`resolve_backend` does, but
    ``"auto"`` keeps to ``"python"`` while the stream is short, i.e. while neither the
    ``expected`` length (a node passes ``self.ctx.expected_samples``, which the executor
    fills from the sources' ``total_hint()``) nor the samples ``seen`` so far (this batch
    included) reach :data:`AUTO_NUMBA_MIN_SAMPLES`, unless numba already runs in this
    process. Both backends give identical numbers, so a stream may switch between
    batches."""
    which = resolve_backend(backend)
    if backend != "auto" or which == "python" or numba_started():
        return which
    if max(expected or 0, seen) >= AUTO_NUMBA_MIN_SAMPLES:
        return "numba"
    return "python"


def _tmp_cache_dir() -> str:
    import tempfile

    uid = os.getuid() if hasattr(os, "getuid") else "user"
    path = os.path.join(tempfile.gettempdir(), f"imupipe-numba-{uid}")
    os.makedirs(path, mode=0o700, exist_ok=True)
    return path
