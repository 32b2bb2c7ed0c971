"""The outputs of one command, complete or absent.

A command names every file and folder it will write *before* its work starts (:meth:`Outputs.file`,
:meth:`Outputs.folder`).  Each target is checked then: its folder exists and takes new files (a staging
file or folder is created beside the target at once, which proves it), it is of the right kind (a file
is not a folder and the other way round), it is not one of the command's inputs, and it does not exist
unless replacing it is allowed.  The command writes into the staged paths; :meth:`Outputs.commit` moves
every one into place together at the end (a target it replaces is first moved aside, and put back if a
later move fails), and leaving the ``with`` block without a commit -- an error, an interrupt -- removes
everything staged.  The user's files are never touched before the commit.

``force`` replaces only what the command itself would write: a file, or a folder that a ``replaceable``
rule accepts (e.g. a folder holding a ``capture.json``, or an empty one) -- never the root, the home
folder, the working folder or a folder above it, an input, or a folder that holds an input.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import shutil
import tempfile
from pathlib import Path
from typing import Callable, List, Optional, Sequence

__all__ = ["OutputError", "Outputs", "umask", "new_file_mode", "write_text", "fill_text"]


class OutputError(ValueError):
    """An output that cannot be written where it was asked for; the message names the option and the path."""


def umask() -> int:
    """The process's umask, read without changing it where Linux tells it (``/proc/self/status``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: read by setting it, and put back at once
    os.umask(mask)
    return mask


def new_file_mode(path: Path, *, directory: bool = False) -> int:
    """The permissions an output at ``path`` gets: those of the file it replaces, else what ``open`` would
    give under the umask (a temporary from ``tempfile`` is private, 0600 / 0700, which a rename keeps)."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        return (0o777 if directory else 0o666) & ~umask()


@dataclasses.dataclass
class _Target:
    path: Path  # absolute, as asked for (a link itself is replaced, not what it points to)
    option: str
    directory: bool
    staged: Path
    backup: Optional[Path] = None
    placed: bool = False


def _real(path: Path) -> str:
    return os.path.realpath(path)


def _inside(inner: str, outer: str) -> bool:
    """Whether the real path ``inner`` is ``outer`` or lies below it."""
    return inner == outer or inner.startswith(outer.rstrip(os.sep) + os.sep)


class Outputs:
    """See the module.  ``force``: existing targets may be replaced (within the rules above); ``inputs``:
    files and folders the command reads, never written; ``force_hint``: how the caller asks for ``force``
    (named in the message for a target that exists)."""

    def __init__(self, *, force: bool = False, inputs: Sequence = (), force_hint: str = "--force"):
        self.force = force
        self.force_hint = force_hint
        self.inputs = [_real(Path(p)) for p in inputs if p is not None]
        self._targets: List[_Target] = []

    # -- registration -----------------------------------------------------------------------

    def file(self, path, option: str) -> Path:
        """Registers an output file; returns the staged path to write it to."""
        return self._register(Path(path), option, directory=False, replaceable=None, what="")

    def folder(self, path, option: str, replaceable: Callable[[Path], bool], what: str) -> Path:
        """Registers an output folder; returns the staged (empty) folder to fill.  An existing folder is
        replaced (with ``force``) only where ``replaceable(folder)`` is true; ``what`` says which folders
        those are, for the message."""
        return self._register(Path(path), option, directory=True, replaceable=replaceable, what=what)

    def _register(self, path: Path, option: str, *, directory: bool, replaceable, what: str) -> Path:
        name = f"{option} {path}" if option else str(path)
        if not path.name or path.name in (".", ".."):
            raise OutputError(f"{name}: expected the name of a {'folder' if directory else 'file'} to write, "
                              "not '.' or '..'")
        path = Path(os.path.abspath(path))
        parent = path.parent
        if not parent.is_dir():
            raise OutputError(f"{name}: {parent} is not a folder" if parent.exists() else
                              f"{name}: the folder {parent} does not exist; create it first")
        real = _real(path)
        for t in self._targets:
            if _real(t.path) == real:
                raise OutputError(f"{name}: the same path as {t.option} {t.path}")
        for inp in self.inputs:
            if real == inp or (directory and _inside(inp, real)):
                raise OutputError(f"{name}: {'holds' if real != inp else 'is'} an input of this command "
                                  f"({inp}); choose another output")
        if os.path.lexists(path):
            self._check_replace(path, name, directory, replaceable, what)
        staged = self._stage(path, name, directory)
        self._targets.append(_Target(path, option, directory, staged))
        return staged

    def _check_replace(self, path: Path, name: str, directory: bool, replaceable, what: str) -> None:
        is_dir = path.is_dir() and not path.is_symlink()
        if directory and not is_dir:
            raise OutputError(f"{name}: is a file; expected a folder")
        if not directory and is_dir:
            raise OutputError(f"{name}: is a folder; expected a file name")
        if not self.force:
            raise FileExistsError(f"{name}: exists; pass {self.force_hint} to replace it")
        if not directory:
            if not path.is_symlink() and not os.access(path, os.W_OK):
                raise OutputError(f"{name}: is read-only; not replaced")
            return
        real = _real(path)
        home = _real(Path.home())
        special = {_real(Path(os.sep)), home}
        if real in special or _inside(_real(Path.cwd()), real):
            raise OutputError(f"{name}: is {'the home folder' if real == home else 'the working folder or above it'}"
                              "; never replaced")
        if not replaceable(path):
            raise OutputError(f"{name}: holds other files; {self.force_hint} replaces only {what}")

    @staticmethod
    def _stage(path: Path, name: str, directory: bool) -> Path:
        prefix = f".{path.name}."
        try:
            if directory:
                staged = Path(tempfile.mkdtemp(prefix=prefix, suffix=".tmp", dir=path.parent))
            else:
                fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=".tmp", dir=path.parent)
                os.close(fd)
                staged = Path(tmp)
            os.chmod(staged, new_file_mode(path, directory=directory))
        except OSError as e:
            raise OutputError(f"{name}: cannot write in {path.parent} ({e.strerror or e})") from None
        return staged

    # -- the end ----------------------------------------------------------------------------

    def commit(self) -> None:
        """Moves every staged output into place (see the module); on a failure, what was moved is put back
        and the error names the target."""
        try:
            for t in self._targets:
                if os.path.lexists(t.path):
                    t.backup = t.path.with_name(f".{t.path.name}.old.{secrets.token_hex(4)}")
                    os.replace(t.path, t.backup)
                os.replace(t.staged, t.path)
                t.placed = True
        except OSError as e:
            self._roll_back()
            failed = next(t for t in self._targets if not t.placed)
            raise OutputError(f"{failed.option} {failed.path}: cannot be written ({e.strerror or e}); "
                              "no output was changed") from None
        for t in self._targets:
            if t.backup is not None:
                _remove(t.backup)
        self._targets = []

    def _roll_back(self) -> None:
        for t in reversed(self._targets):
            if t.placed:
                _remove(t.path)
                t.placed = False
            if t.backup is not None and os.path.lexists(t.backup):
                os.replace(t.backup, t.path)
            t.backup = None

    def discard(self) -> None:
        """Removes everything staged; nothing of the user's changes."""
        for t in self._targets:
            _remove(t.staged)
        self._targets = []

    def __enter__(self) -> "Outputs":
        return self

    def __exit__(self, *exc) -> None:
        self.discard()


def _remove(path: Path) -> None:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink()
    except OSError:
        pass


def fill_text(staged: Path, text: str) -> None:
    """Writes ``text`` (UTF-8) into a staged file and flushes it to the disk."""
    with open(staged, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def write_text(path, text: str, *, overwrite: bool = False, force_hint: str = "overwrite=True (CLI: --force)") -> None:
    """One file written atomically (:class:`Outputs` with one target): it gets the permissions of the file it
    replaces, or the umask's; an existing file is replaced only with ``overwrite``."""
    with Outputs(force=overwrite, force_hint=force_hint) as out:
        fill_text(out.file(path, ""), text)
        out.commit()
