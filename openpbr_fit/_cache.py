"""The compile cache on disk: where it lives, when it is trusted, and the format of its entries.

A cache entry is machine code that the fit will run, so an entry is used only where nobody but the user
can have written it:

* **The folder** (``$OPENPBR_FIT_CACHE_DIR``, else ``$XDG_CACHE_HOME/openpbr-fit/jax``, else
  ``~/.cache/openpbr-fit/jax``) is created private (0700).  It is used only when it and its
  ``executables`` subfolder are owned by the user and not writable by group or others, and every folder
  above them is owned by the user or root and not writable by group or others unless sticky (as ``/tmp``).
  Otherwise the cache is not used at all -- neither JAX's own compilation cache nor the fitter's store --
  and the fit compiles afresh, saying once why (:class:`CacheWarning`).
* **An entry** (one compiled function, written by :mod:`openpbr_fit._aot`) is read only from a regular
  file owned by the user and not writable by group or others (not through a link).  It records the key it
  was stored under and an HMAC-SHA256 of its contents keyed with a secret of this cache (``secret``,
  32 random bytes, 0600, made on first use): an entry under another key (copied over this one), a
  damaged one, or one written by someone who does not know the secret is refused and removed.
* **Its contents** are a pickle underneath: JAX serialises executables with Python's pickle
  (``jax.experimental.serialize_executable``), and the result's structure is pickled beside it.  Before
  either is unpickled, every global it would import is listed without running it, and only classes of the
  libraries that make up an entry (and JAX's own ``_unpickle_*`` helpers) are allowed.  That stops a
  planted pickle from calling, say, ``os.system``; but a serialised executable is machine code, so the
  ownership, key and HMAC checks above are what stand between the user and planted code.

The cache is turned off with ``--no-cache`` or ``OPENPBR_FIT_NO_CACHE=1`` and moved with
``OPENPBR_FIT_CACHE_DIR``.  Two processes that need the same entry take turns through a lock file: the
second waits for the first one's compile (at most :data:`LOCK_WAIT` seconds) and loads it.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import importlib
import io
import os
import pickle
import secrets
import stat
import struct
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Tuple

__all__ = ["CacheWarning", "Refused", "default_folder", "private_folder", "trusted", "secret", "encode",
           "decode", "read_entry", "build_lock", "LOCK_WAIT", "say_once",
           "cache_disabled_by_environment", "enable_compilation_cache"]

ENV_FOLDER = "OPENPBR_FIT_CACHE_DIR"
ENV_OFF = "OPENPBR_FIT_NO_CACHE"
MAGIC = b"openpbr-fit compiled function\n"
"""The first bytes of every entry (format 4: magic, HMAC, key, sizes, result structure, executable)."""
LOCK_WAIT = 300.0
"""Longest wait (seconds) for another process's compile of the same entry; then this one compiles too."""
_POLL = 0.05


class CacheWarning(UserWarning):
    """The compile cache is not used, or an entry of it was refused; the fit compiles afresh."""


class Refused(Exception):
    """An entry that is not used; the message says why."""


_SAID: set = set()


def say_once(message: str) -> None:
    """A :class:`CacheWarning`, once per process for each message."""
    if message not in _SAID:
        _SAID.add(message)
        warnings.warn(message, CacheWarning, stacklevel=3)


def cache_disabled_by_environment() -> bool:
    """Whether ``OPENPBR_FIT_NO_CACHE`` turns the cache off (any value but empty, 0, false, no)."""
    return os.environ.get(ENV_OFF, "").strip().lower() not in ("", "0", "false", "no")


def default_folder() -> Path:
    """``$OPENPBR_FIT_CACHE_DIR``, else ``$XDG_CACHE_HOME/openpbr-fit/jax``, else ``~/.cache/openpbr-fit/jax``."""
    if os.environ.get(ENV_FOLDER):
        return Path(os.environ[ENV_FOLDER]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "openpbr-fit" / "jax"


def private_folder(folder: Path) -> Path:
    """Creates ``folder`` (and the missing folders above it) with mode 0700 where it is missing."""
    missing = []
    p = Path(os.path.abspath(folder))
    while not p.exists():
        missing.append(p)
        p = p.parent
    for q in reversed(missing):
        try:
            os.mkdir(q, 0o700)
        except FileExistsError:
            pass
        os.chmod(q, 0o700)  # (the umask may have taken bits off, never added: this makes it exact)
    return Path(folder)


def _uid() -> Optional[int]:
    return os.getuid() if hasattr(os, "getuid") else None


def trusted(folder: Path) -> Optional[str]:
    """None where ``folder`` may hold trusted entries (see the module), else why not."""
    uid = _uid()
    if uid is None:  # no POSIX ownership to check (Windows): the user's profile folder is private
        return None
    real = Path(os.path.realpath(folder))
    try:
        st = os.stat(real)
    except OSError as e:
        return f"{real} cannot be read ({e.strerror or e})"
    if not stat.S_ISDIR(st.st_mode):
        return f"{real} is not a folder"
    if st.st_uid != uid:
        return f"{real} is owned by user id {st.st_uid}, not by you ({uid})"
    if st.st_mode & 0o022:
        return f"{real} is writable by group or others (mode {stat.S_IMODE(st.st_mode):04o}; chmod 700 it)"
    for parent in real.parents:
        try:
            pst = os.stat(parent)
        except OSError as e:
            return f"{parent} (above it) cannot be read ({e.strerror or e})"
        if pst.st_uid not in (uid, 0):
            return f"{parent} (above it) is owned by user id {pst.st_uid}, neither you nor root"
        if pst.st_mode & 0o022 and not pst.st_mode & stat.S_ISVTX:
            return f"{parent} (above it) is writable by group or others and not sticky"
    return None


def _file_problem(st: os.stat_result) -> Optional[str]:
    uid = _uid()
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file"
    if uid is not None and st.st_uid != uid:
        return f"owned by user id {st.st_uid}, not by you"
    if uid is not None and st.st_mode & 0o022:
        return f"writable by group or others (mode {stat.S_IMODE(st.st_mode):04o})"
    return None


def _read_private(path: Path, limit: int = 1 << 31) -> bytes:
    """The bytes of a file that passes :func:`_file_problem`, opened without following a link."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        raise Refused(f"cannot be opened ({e.strerror or e}; a link is not followed)") from None
    try:
        problem = _file_problem(os.fstat(fd))
        if problem:
            raise Refused(problem)
        with os.fdopen(fd, "rb", closefd=False) as f:
            return f.read(limit)
    finally:
        os.close(fd)


def secret(folder: Path) -> bytes:
    """This cache's 32-byte HMAC secret (``folder/secret``, 0600), made on first use; :class:`Refused` where
    the file is not private to the user."""
    path = Path(folder) / "secret"
    for _ in range(3):
        try:
            data = _read_private(path)
        except Refused:
            if os.path.lexists(path):
                raise
        else:
            mode = os.stat(path, follow_symlinks=False).st_mode
            if _uid() is not None and mode & 0o077:
                raise Refused(f"{path} is readable by group or others (mode {stat.S_IMODE(mode):04o})")
            if len(data) == 32:
                return data
            raise Refused(f"{path} holds {len(data)} bytes, not 32")
        # made atomically with its contents: written aside, then linked into place (fails if another came first)
        tmp = path.with_name(f".secret.{secrets.token_hex(6)}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, secrets.token_bytes(32))
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass
        finally:
            os.unlink(tmp)
    raise Refused(f"{path} could not be made")


# ------------------------------------------------------------------------------------------ entries

_HEADER = struct.Struct("<IQ")  # result count, length of the pickled result structure


def encode(key_secret: bytes, key: str, n_out: int, skeleton: Any, payload: bytes) -> bytes:
    """An entry's bytes (see the module): magic, HMAC, key, sizes, result structure, executable."""
    skel = pickle.dumps(skeleton, protocol=pickle.HIGHEST_PROTOCOL)
    body = key.encode("ascii") + b"\n" + _HEADER.pack(n_out, len(skel)) + skel + payload
    return MAGIC + hmac.new(key_secret, body, hashlib.sha256).digest() + body


def decode(key_secret: bytes, key: str, data: bytes) -> Tuple[int, Any, bytes]:
    """(result count, result structure, serialised executable) of an entry stored under ``key``;
    :class:`Refused` where the magic, the HMAC, the key or the globals its pickles import are not right."""
    if not data.startswith(MAGIC):
        raise Refused("not an entry of this format")
    mac, body = data[len(MAGIC):len(MAGIC) + 32], data[len(MAGIC) + 32:]
    if not hmac.compare_digest(mac, hmac.new(key_secret, body, hashlib.sha256).digest()):
        raise Refused("its HMAC does not match (damaged, or not written by this cache)")
    stored, _, rest = body.partition(b"\n")
    if stored != key.encode("ascii"):
        raise Refused("it was stored under another key")
    if len(rest) < _HEADER.size:
        raise Refused("truncated")
    n_out, n_skel = _HEADER.unpack_from(rest)
    skel, payload = rest[_HEADER.size:_HEADER.size + n_skel], rest[_HEADER.size + n_skel:]
    _allowed_globals(skel, _SKELETON_PACKAGES)
    _allowed_globals(payload, _PAYLOAD_PACKAGES)
    return n_out, _Restricted(io.BytesIO(skel)).load(), payload


def read_entry(path: Path, key_secret: bytes, key: str) -> Tuple[int, Any, bytes]:
    """:func:`decode` of the file at ``path``, read only where it passes the file checks of the module."""
    return decode(key_secret, key, _read_private(path))


_SKELETON_PACKAGES = ("openpbr_fit", "equinox", "optimistix", "lineax", "jax", "jaxlib", "numpy")
_PAYLOAD_PACKAGES = ("jax", "jaxlib", "numpy")
_BUILTINS = frozenset({"tuple", "list", "dict", "set", "frozenset", "slice", "complex", "bytes", "bytearray",
                       "str", "int", "float", "bool", "range"})


def _allowed(module: str, name: str, packages) -> bool:
    """Whether a pickle may import ``module.name``: a class of one of ``packages`` (or a plain builtin type),
    or one of JAX's ``_unpickle_*`` helpers."""
    if module == "builtins":
        return name in _BUILTINS
    if "." in name or module.split(".")[0] not in packages:
        return False
    try:
        obj = getattr(importlib.import_module(module), name)
    except Exception:  # noqa: BLE001 - not importable: not allowed
        return False
    return isinstance(obj, type) or (module.split(".")[0] == "jax" and name.startswith("_unpickle_")
                                     and callable(obj))


class _Stub:
    """Stands for every global during a dry run (:func:`_allowed_globals`): it accepts anything, runs nothing."""

    def __init__(self, *args, **kwargs):
        pass

    def __call__(self, *args, **kwargs):
        return _Stub()

    def __setstate__(self, state):
        pass

    def append(self, item):
        pass

    def extend(self, items):
        pass

    def __setitem__(self, key, value):
        pass


class _Lister(pickle.Unpickler):
    def __init__(self, file):
        super().__init__(file)
        self.found: list = []

    def find_class(self, module, name):
        self.found.append((module, name))
        return _Stub

    def persistent_load(self, pid):
        return None


def _allowed_globals(data: bytes, packages) -> None:
    """:class:`Refused` unless every global the pickle ``data`` would import is :func:`_allowed` (listed by a
    dry run that imports nothing and calls none of them)."""
    lister = _Lister(io.BytesIO(data))
    try:
        lister.load()
    except Exception as e:  # noqa: BLE001 - a pickle that does not even load with stubs
        raise Refused(f"not a readable pickle ({type(e).__name__})") from None
    for module, name in lister.found:
        if not _allowed(module, name, packages):
            raise Refused(f"it would import {module}.{name}, which an entry never holds")


class _Restricted(pickle.Unpickler):
    def find_class(self, module, name):
        if not _allowed(module, name, _SKELETON_PACKAGES):
            raise pickle.UnpicklingError(f"{module}.{name} is not allowed")
        return super().find_class(module, name)


# ------------------------------------------------------------------------------------------ the lock

@contextlib.contextmanager
def build_lock(path: Path, check: Callable[[], None] = lambda: None,
               wait: float = LOCK_WAIT) -> Iterator[bool]:
    """Holds ``path``'s lock file (``<entry>.lock``) while this process builds the entry; yields whether it got
    the lock (False after ``wait`` seconds, or where locks do not work: the build goes on without it).
    ``check()`` is called between polls (it may raise, e.g. a cancellation).  The lock file is removed once the
    entry is stored and before the lock is released: a waiter then finds the entry."""
    try:
        import fcntl
    except ImportError:  # no POSIX locks: every process builds for itself
        yield False
        return
    lock = path.with_name(path.name + ".lock")
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0),
                     0o600)
    except OSError:
        yield False
        return
    got = False
    try:
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                got = True
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    break
                check()
                time.sleep(_POLL)
            except OSError:
                break
        yield got
    finally:
        if got:
            with contextlib.suppress(OSError):
                if os.stat(lock, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:  # (not a newer one's)
                    os.unlink(lock)
        os.close(fd)  # (closing releases the lock)


# ------------------------------------------------------------------------------------------ turning it on

def enable_compilation_cache(folder=None) -> Optional[Path]:
    """Turn on JAX's persistent compilation cache in a private user cache folder (``folder``, else
    :func:`default_folder`), and keep the fitter's own compiled functions in its ``executables`` subfolder
    (see :mod:`openpbr_fit._aot`: a repeated fit then also skips tracing and lowering).

    Returns the folder, or None where the cache is not used: the folder cannot be made private, or it fails
    the trust rules of :mod:`openpbr_fit._cache` (said once, as a :class:`CacheWarning`)."""
    import jax

    from . import _aot

    folder = Path(folder) if folder is not None else default_folder()
    try:
        private_folder(folder)
        problem = trusted(folder)
    except OSError as e:
        problem = f"it cannot be made ({e.strerror or e}; move it with {ENV_FOLDER})"
    if problem:
        say_once(f"the compile cache {folder} is not used: {problem}; the fit compiles afresh")
        return None
    if _aot.enable(folder / "executables") is None:  # (checks its own folder likewise)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return folder
