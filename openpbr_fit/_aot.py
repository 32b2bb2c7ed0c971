"""Compiled functions kept on disk, so that a repeated fit skips tracing, lowering and compiling.

JAX's persistent compilation cache saves only the XLA compile: every new process still traces the
Python function and lowers it to StableHLO, which for the fitter's solve (a Levenberg–Marquardt loop
around the BSDF's Jacobian) takes about a second per structure.  :func:`cached_jit` wraps a function
like ``equinox.filter_jit`` and, while :func:`enable` has named a folder, also stores each
executable it compiles there (``jax.experimental.serialize_executable``), keyed by

* the function's module and name,
* a fingerprint of this package's files (its code and lookup tables) and of the versions of jax,
  jaxlib, equinox, lineax, optimistix and numpy,
* the platform, the device kind and the CPU's feature flags,
* the call's static arguments and pytree structure (their ``repr``) and every array argument's shape,
  dtype and weak type, and whether 64-bit mode is on,
* the XLA compile options in use (:data:`COMPILER_OPTIONS`).

A later process with the same key loads the executable (milliseconds) instead of rebuilding it, where the
entry passes the trust checks of :mod:`openpbr_fit._cache` (the folder and file private to the user, the
key it records, its HMAC, the globals its pickles import); one that fails them is removed.  A key
that cannot be formed faithfully (a static argument whose ``repr`` shows a memory address), an entry
that does not load, or a result that cannot be pickled falls back to ``filter_jit``; entries are
written atomically, so a crash leaves no half-written file behind.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import platform
import re
import secrets
import tempfile
import threading
import time
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Tuple

import equinox as eqx
import jax
import numpy as np

from . import _cache, _threads

_FOLDER: Optional[Path] = None
_SECRET: Optional[bytes] = None
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")
_LOAD_LOCK = threading.Lock()
_SPANS: list = []
"""(start, end, 'build'|'load') of every build and load, perf_counter seconds (see :func:`spans`)."""
_PHASES: list = []
"""(start, end, 'trace'|'lower'|'compile') of every build's three stages (see :func:`phases`)."""
_BUILDS: list = []
"""(start, end, function name, seconds of its stages) of every build (see :func:`builds`)."""
FORMAT = 4
"""Bumped when the layout of an entry changes (4: see :mod:`openpbr_fit._cache`)."""
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA options of every function compiled here.  XLA's CPU backend compiles each fused loop by default
through an MLIR pipeline of its own ("fusion emitters"), which sets up a pattern set and context per
fusion: the fit's solves have 300-400 fusions each.  Its older elemental emitter compiles them in about
2/3 of the time (the coated capture fitted as dielectric+anisotropic+coat: compile_time 8.5 -> 5.2 s, and
experiments/bench_bsdf.py's Jacobians compile 30-40 % faster), and the code it emits ran about as fast:
bench_bsdf's throughputs, in two interleaved pairs, stayed within this machine's run-to-run spread (plastic
Jacobian 7.5 / 8.6 -> 8.7 / 10.2 M samples/s, coated 2.34 / 2.19 -> 1.92 / 2.46, full opaque evaluated
5.4 / 4.4 -> 5.7 / 5.2).  The option concerns the CPU backend only; a jaxlib that does not know it
is detected on the first compile, and the options are then left out (:func:`compiler_options`)."""
_OPTIONS_KNOWN = [True]
"""[False] once this process's jaxlib has refused one of the options (see :func:`compiler_options`)."""
MAX_BYTES = 1 << 30
"""The store keeps at most this many bytes of entries: after a write, the least recently used ones
(by modification time, refreshed on every load) are removed down to 3/4 of it (entries of an older
version of the package are never used again and go first)."""


def enable(folder) -> Optional[Path]:
    """Store and look up compiled functions in ``folder`` (created private, 0700, when missing).  Returns it,
    or None (and says once why, see :mod:`openpbr_fit._cache`) where the folder is not to be trusted: then
    the store is off."""
    global _FOLDER, _SECRET
    path = Path(folder)
    try:
        _cache.private_folder(path)
        problem = _cache.trusted(path)
    except OSError as e:
        problem = f"it cannot be made ({e.strerror or e})"
    if problem:
        _not_used(path, problem)
        disable()
        return None
    _FOLDER, _SECRET = path, None
    return path


def _not_used(path: Path, problem: str) -> None:
    _cache.say_once(f"the store of compiled functions {path} is not used: {problem}; the fit compiles afresh")


def _store_in_use() -> Tuple[Optional[Path], Optional[bytes]]:
    """(the store's folder, its HMAC secret), or (None, None) while no store is in use; the secret is read
    (or made) on first use, and a secret that is not private turns the store off."""
    global _SECRET
    store = _FOLDER
    if store is None:
        return None, None
    if _SECRET is None:
        try:
            _SECRET = _cache.secret(store)
        except (OSError, _cache.Refused) as e:
            _not_used(store, str(e))
            disable()
            return None, None
    return store, _SECRET


def disable() -> None:
    """Stop using the on-disk store (compiled functions stay cached in memory)."""
    global _FOLDER, _SECRET
    _FOLDER = _SECRET = None


def folder() -> Optional[Path]:
    """The folder in use, or None."""
    return _FOLDER


def spans(since: float = float("-inf")):
    """(start, end, kind) of the builds (trace, lower, compile) and loads since ``since``
    (``time.perf_counter()`` seconds), kind 'build' or 'load'."""
    return [x for x in list(_SPANS) if x[0] >= since]


def phases(since: float = float("-inf")):
    """(start, end, stage) of the builds' stages since ``since``, stage 'trace' (Python to a jaxpr), 'lower' (to
    StableHLO) or 'compile' (XLA)."""
    return [x for x in list(_PHASES) if x[0] >= since]


def builds(since: float = float("-inf")):
    """(start, end, name, seconds) of the builds since ``since``: name that of the function built (e.g.
    ``lm_run``, one per structure and shape), seconds those of its own trace, lower and compile stages."""
    return [x for x in list(_BUILDS) if x[0] >= since]


@functools.lru_cache(maxsize=1)
def fingerprint() -> str:
    """A digest of this package's files and of the libraries and machine its executables depend on."""
    h = hashlib.sha256(f"format {FORMAT}".encode())
    root = Path(__file__).resolve().parent
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix in (".py", ".npz", ".npy", ".json") and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    for dist in ("jax", "jaxlib", "equinox", "lineax", "optimistix", "numpy"):
        try:
            h.update(f"{dist} {metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist} missing".encode())
    h.update(platform.machine().encode())
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
        h.update(flags.encode())
    except OSError:
        h.update(platform.processor().encode())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _prepare_backend() -> None:
    """Lower (not run) a Cholesky factorisation once per process before loading any executable.

    On CPU, jaxlib fills in its LAPACK kernels' function pointers when the first linear-algebra
    operation is lowered; an executable loaded from disk into a process that has lowered none calls
    through null pointers and crashes (measured: a deserialised Cholesky or SVD segfaults, an
    elementwise function does not).  The solvers' steps use both."""
    import jax.numpy as jnp
    import numpy as np

    jax.jit(jnp.linalg.cholesky).lower(np.eye(2, dtype=np.float32))


def device_array(x, dtype=None):
    """``x`` as a jax array, converted on the host (numpy) and placed with ``jax.device_put``.

    An eager ``jnp.asarray`` / ``jnp.zeros`` compiles a small XLA computation (``stage``,
    ``convert_element_type``, ``broadcast_in_dim``) for every new shape in every process, and those are
    too quick for JAX's persistent cache to keep: a warm fit compiled about fifteen of them."""
    return jax.device_put(np.asarray(x, dtype=dtype))


def _requested_options() -> tuple:
    """:data:`COMPILER_OPTIONS` as a key: the options asked for, not whether this jaxlib took them (that
    depends only on the jaxlib, which :func:`fingerprint` pins, and a warm process never finds out)."""
    return tuple(sorted(COMPILER_OPTIONS.items()))


def compiler_options() -> Optional[Dict[str, Any]]:
    """:data:`COMPILER_OPTIONS`, or None once this jaxlib has been found not to know one of them."""
    return dict(COMPILER_OPTIONS) if _OPTIONS_KNOWN[0] and COMPILER_OPTIONS else None


def _with_options(with_options: Callable[[], Any], without: Callable[[], Any]) -> Any:
    """``with_options()`` (a compile or a first call that compiles with :func:`compiler_options`), or
    ``without()`` once this jaxlib has refused one of the options: XLA's "No such compile option" error
    drops them for the rest of the process."""
    if compiler_options() is not None:
        try:
            return with_options()
        except Exception as error:  # noqa: BLE001 - XLA raises a runtime error for an unknown option
            if "No such compile option" not in str(error):
                raise
            _OPTIONS_KNOWN[0] = False
    return without()


def jit(fn: Callable) -> Callable:
    """``jax.jit(fn)`` compiled with :func:`compiler_options` (for functions not worth storing, e.g. a
    render's BSDF with the material's values baked in); a jaxlib that does not know an option gets the
    plain ``jax.jit``."""
    fast, plain = jax.jit(fn, compiler_options=compiler_options()), jax.jit(fn)
    return lambda *args, **kwargs: _with_options(lambda: fast(*args, **kwargs), lambda: plain(*args, **kwargs))


def _not_into_persistent_cache():
    """A context in which this thread's compiles are not written to JAX's persistent compilation cache.

    A build's executable goes to the store; JAX's cache could never return it (every build's module has a
    name of its own, see :meth:`CachedJit._build`), so writing the entry (3.5 MB for a cold fit of the
    coated capture) was pure cost.  It sets JAX's minimum compile time for a cache entry to infinity: JAX
    reads that setting, thread-locally, at every write.  (Not ``enable_compilation_cache(False)``: JAX
    decides once per process whether its cache is in use, so that would switch it off for the whole process
    or not at all, depending on which compile came first.)  Where a jax version lacks the setting, nothing
    changes."""
    try:
        from jax._src import config as jax_config

        return jax_config.persistent_cache_min_compile_time_secs(float("inf"))
    except Exception:  # noqa: BLE001
        return contextlib.nullcontext()


def _aval_text(x) -> str:
    return f"{x.dtype}{tuple(x.shape)}{'w' if getattr(x, 'weak_type', False) else ''}"


class _Entry:
    __slots__ = ("compiled", "out_static")

    def __init__(self, compiled, out_static):
        self.compiled = compiled
        self.out_static = out_static


class CachedJit:
    """``equinox.filter_jit(fn)``, with the compiled executables also kept on disk (see the module)."""

    def __init__(self, fn: Callable, light: bool = False):
        self._fn = fn
        # light: a function of a few operations (packing parameters, a step's small linear algebra); its builds
        # take no turns (see _Turns), which would only make them wait for a model's
        self._light = light
        self._jit = eqx.filter_jit(fn, compiler_options=compiler_options())
        self._plain_jit = eqx.filter_jit(fn)
        self._name = f"{fn.__module__}.{fn.__qualname__}"
        self._memory: Dict[str, _Entry] = {}
        self._keys: Dict[tuple, Optional[str]] = {}
        self._lock = threading.Lock()
        self._pending: Dict[str, threading.Event] = {}
        functools.update_wrapper(self, fn)

    def forget(self) -> None:
        """Drops the executables this function keeps in memory (the store on disk is untouched): its next call
        loads or builds afresh, as in a new process."""
        with self._lock:
            self._memory.clear()
            self._keys.clear()
        self._jit = eqx.filter_jit(self._fn, compiler_options=compiler_options())
        self._plain_jit = eqx.filter_jit(self._fn)

    def _jitted(self, *args, **kwargs):
        """The call through ``equinox.filter_jit`` (no store, or no faithful key)."""
        return _with_options(lambda: self._jit(*args, **kwargs), lambda: self._plain_jit(*args, **kwargs))

    def _key(self, treedef, static, leaves) -> Optional[str]:
        """The entry's key (see the module docstring), remembered per call signature: forming the text
        (every leaf's dtype name, the static values' repr) and hashing it took about half a millisecond a
        call, a tenth of a warm fit's time in its hundreds of calls."""
        static_leaves, static_def = jax.tree_util.tree_flatten(static)
        try:  # the signature: the types are part of it, so that 1, 1.0 and True stay apart
            signature = (treedef, static_def, tuple((type(v), v) for v in static_leaves),
                         tuple((x.shape, x.dtype, getattr(x, "weak_type", False)) for x in leaves),
                         bool(jax.config.jax_enable_x64), _requested_options())
            hash(signature)
        except TypeError:  # an unhashable static value: the key is formed every time
            return self._key_text(treedef, static_def, static_leaves, leaves)
        key = self._keys.get(signature, False)
        if key is False:
            key = self._keys[signature] = self._key_text(treedef, static_def, static_leaves, leaves)
        return key

    def _key_text(self, treedef, static_def, static_leaves, leaves) -> Optional[str]:
        text = "\n".join([
            self._name, fingerprint(), str(treedef), str(static_def), repr(static_leaves),
            ",".join(_aval_text(x) for x in leaves), f"x64={jax.config.jax_enable_x64}",
            jax.default_backend(), jax.devices()[0].device_kind, repr(_requested_options()),
        ])
        if _ADDRESS.search(text):
            return None  # an object without a faithful repr: not keyed across processes
        return hashlib.sha256(text.encode()).hexdigest()

    def _build(self, treedef, static, leaves) -> _Entry:
        box = []

        def flat(*xs):
            args, kwargs = eqx.combine(jax.tree_util.tree_unflatten(treedef, xs), static)
            dynamic, out_static = eqx.partition(self._fn(*args, **kwargs), eqx.is_array)
            out_leaves, out_def = jax.tree_util.tree_flatten(dynamic)
            # the result's structure is kept as a Python object (its leaves replaced by None), not as a
            # pickled PyTreeDef, and the executable itself returns a flat tuple
            box.append(eqx.combine(jax.tree_util.tree_unflatten(out_def, [_Slot(i) for i in range(len(out_leaves))]),
                                   out_static))
            return tuple(out_leaves)

        # A name of its own for every build: an executable that JAX's persistent compilation cache
        # returns (same module, same name) serialises without its machine code, and loading that in
        # another process fails with "Function ... not found" (measured with jaxlib 0.10.2).  Two of
        # our functions can lower to the same module (e.g. a prediction for two partitions).
        flat.__name__ = f"openpbr_fit_{self._fn.__name__}_{secrets.token_hex(6)}"
        _threads.before_build()
        t0 = time.perf_counter()
        stages: list = []  # this build's own stages (another thread's may fall inside its span)
        try:
            with _threads.building():
                with _threads.turn(self._light):
                    _threads.check_cancelled()
                    t_trace = time.perf_counter()
                    traced = jax.jit(flat).trace(*leaves)
                    t_lower = time.perf_counter()
                    _threads.check_cancelled()
                    lowered = traced.lower()
                    stages += [(t_trace, t_lower, "trace"), (t_lower, time.perf_counter(), "lower")]
                    _PHASES.extend(stages)
                _threads.check_cancelled()
                t_compile = time.perf_counter()
                with _not_into_persistent_cache():
                    compiled = _with_options(lambda: lowered.compile(compiler_options=compiler_options()),
                                             lowered.compile)
                stages.append((t_compile, time.perf_counter(), "compile"))
                _PHASES.append(stages[-1])
        finally:
            t1 = time.perf_counter()
            _SPANS.append((t0, t1, "build"))
            _BUILDS.append((t0, t1, self._fn.__name__, sum(b - a for a, b, _ in stages)))
        return _Entry(compiled, box[0])

    def _load(self, path: Path, n_in: int, key: str, key_secret: bytes) -> Optional[_Entry]:
        """The entry at ``path`` (checked as :mod:`openpbr_fit._cache` says), or None: then an entry that was
        refused or failed to load is removed, and a refusal is said once."""
        from jax.experimental import serialize_executable

        if not os.path.lexists(path):
            return None
        t0 = time.perf_counter()
        try:
            n_out, skeleton, payload = _cache.read_entry(path, key_secret, key)
            in_tree = jax.tree_util.tree_structure((tuple(range(n_in)), {}))
            out_tree = jax.tree_util.tree_structure(tuple(range(n_out)))
            with _LOAD_LOCK:  # deserialising executables from several threads at once is not safe
                _prepare_backend()
                compiled = serialize_executable.deserialize_and_load(payload, in_tree, out_tree)
        except _cache.Refused as e:
            _cache.say_once(f"a compiled function in {path.parent} was refused and removed: {e}")
            _discard(path)
            return None
        except Exception:  # noqa: BLE001 - an entry of an older jaxlib, say: rebuilt and replaced
            _discard(path)
            return None
        _SPANS.append((t0, time.perf_counter(), "load"))
        try:
            os.utime(path)  # recently used: evicted last
        except OSError:
            pass
        return _Entry(compiled, skeleton)

    @staticmethod
    def _store(path: Path, entry: _Entry, n_out: int, key: str, key_secret: bytes) -> None:
        from jax.experimental import serialize_executable

        try:
            with _LOAD_LOCK:
                payload, _, _ = serialize_executable.serialize(entry.compiled)
            data = _cache.encode(key_secret, key, n_out, entry.out_static, payload)
        except Exception:  # noqa: BLE001
            return  # not serialisable: kept in memory only
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")  # (0600)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except OSError:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            return
        _evict(path.parent, MAX_BYTES)

    def __call__(self, *args, **kwargs):
        _threads.check_cancelled()
        store, key_secret = _store_in_use()
        if store is None:
            return self._jitted(*args, **kwargs)
        treedef, static, leaves, key = self._signature(args, kwargs)
        if key is None:
            return self._jitted(*args, **kwargs)
        entry, mine = self._claim(key)
        if entry is None:  # this thread loads or builds it; another one that asks meanwhile waits for it
            try:
                path = store / f"{key}.exe"
                entry, outs = self._loaded_and_run(path, key, key_secret, leaves)
                if entry is None:
                    # another process building the same entry now: wait for it and load what it stores
                    with _cache.build_lock(path, self._waiting):
                        entry, outs = self._loaded_and_run(path, key, key_secret, leaves)
                        if entry is None:
                            entry = self._built(path, treedef, static, leaves, key, key_secret)
                entry = self._keep(key, entry)
            finally:
                self._release(key, mine)
            if outs is None:
                outs = entry.compiled(*leaves)
        else:
            if not self._light:
                _threads.arrive()
            outs = entry.compiled(*leaves)
        return jax.tree_util.tree_map(lambda x: outs[x.index] if isinstance(x, _Slot) else x, entry.out_static,
                                      is_leaf=lambda x: isinstance(x, _Slot))

    def _loaded_and_run(self, path: Path, key: str, key_secret: bytes, leaves):
        """(entry, its outputs) of the stored entry's first run, or (None, None) where there is none or it
        fails: an entry that fails when first run is removed, not retried."""
        entry = self._load(path, len(leaves), key, key_secret)
        if entry is None:
            return None, None
        if not self._light:
            _threads.arrive()  # loaded: this thread is not about to build
        try:
            return entry, jax.block_until_ready(entry.compiled(*leaves))
        except Exception:  # noqa: BLE001
            _discard(path)
            return None, None

    def _waiting(self) -> None:
        """Between polls of another process's build lock: this thread holds no other back, and stops when
        cancelled."""
        if not self._light:
            _threads.arrive()
        _threads.check_cancelled()

    def _signature(self, args, kwargs):
        """(treedef, static part, array leaves, key or None) of a call's arguments."""
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        return treedef, static, leaves, self._key(treedef, static, leaves)

    def _built(self, path: Path, treedef, static, leaves, key: str, key_secret: bytes) -> _Entry:
        """A new build, stored at ``path``."""
        entry = self._build(treedef, static, leaves)
        self._store(path, entry, _count_slots(entry.out_static), key, key_secret)
        return entry

    def _keep(self, key: str, entry: _Entry) -> _Entry:
        """The entry kept in memory for ``key`` (the first one kept, should two threads have made one)."""
        with self._lock:
            return self._memory.setdefault(key, entry)

    def _claim(self, key: str):
        """(the entry, None) when it is in memory; else (None, an event) once this thread is the one to load
        or build it, after waiting for a load or build of it in another thread (see :meth:`_release`)."""
        while True:
            with self._lock:
                entry = self._memory.get(key)
                if entry is not None:
                    return entry, None
                pending = self._pending.get(key)
                if pending is None:
                    mine = self._pending[key] = threading.Event()
                    return None, mine
            _threads.arrive()  # (never hold the others while waiting for one of them)
            pending.wait()  # then in memory, or (that thread was stopped) this one's to do

    def _release(self, key: str, mine: threading.Event) -> None:
        with self._lock:
            self._pending.pop(key, None)
        mine.set()

    def prepare(self, *args, **kwargs) -> None:
        """Builds and stores the executable that a call with these arguments would run, without running it,
        unless it is in memory or on disk already (a call loads it in milliseconds), being loaded or built
        now, or no store is enabled.  A call with the same key from another thread meanwhile waits for this
        build instead of building it too.  Raises :class:`openpbr_fit._threads.Cancelled` as a call would."""
        store, key_secret = _store_in_use()
        if store is None:
            return
        treedef, static, leaves, key = self._signature(args, kwargs)
        path = None if key is None else store / f"{key}.exe"
        with self._lock:
            if path is None or key in self._memory or key in self._pending or path.exists():
                return
            mine = self._pending[key] = threading.Event()
        try:
            with _cache.build_lock(path, wait=0.0) as got:  # another process building it: that one stores it
                if got and not path.exists():
                    self._keep(key, self._built(path, treedef, static, leaves, key, key_secret))
        finally:
            self._release(key, mine)


class _Slot:
    """Stands for the executable's i-th output in a stored result's structure."""

    __slots__ = ("index",)

    def __init__(self, index: int):
        self.index = index

    def __reduce__(self):
        return (_Slot, (self.index,))


def _discard(path: Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


def _evict(folder: Path, limit: int) -> None:
    """Remove the least recently used entries while the folder holds more than ``limit`` bytes."""
    try:
        entries = [(e.stat().st_mtime, e.stat().st_size, e.path) for e in os.scandir(folder)
                   if e.is_file() and e.name.endswith(".exe")]
    except OSError:
        return
    total = sum(size for _, size, _ in entries)
    if total <= limit:
        return
    for _, size, name in sorted(entries):
        try:
            os.unlink(name)
        except OSError:
            continue
        total -= size
        if total <= 0.75 * limit:
            break


def _count_slots(tree) -> int:
    return sum(isinstance(x, _Slot) for x in jax.tree_util.tree_leaves(tree, is_leaf=lambda x: isinstance(x, _Slot)))


def cached_jit(fn: Optional[Callable] = None, *, light: bool = False):
    """Decorator: see :class:`CachedJit` (``@cached_jit`` or ``@cached_jit(light=True)``)."""
    if fn is None:
        return lambda f: CachedJit(f, light=light)
    return CachedJit(fn, light=light)


__all__ = ["cached_jit", "CachedJit", "compiler_options", "COMPILER_OPTIONS", "jit", "device_array", "enable", "disable",
           "folder", "fingerprint", "spans", "phases", "builds"]
