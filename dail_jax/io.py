"""Writing outputs without losing a user's data: one overwrite rule and one atomic commit.

The rule (``check_output``), used by every CLI that writes: a tool writes over an existing path
only when that path is a previous output of the same tool, recognised by the tool's marker (an
evaluation's ``results.json``, the HDF5 ``format`` attribute, an export's ``metadata.json``, ...),
or when the user passes ``--force``. An empty directory or an empty file holds nothing to lose
and is written over too. Anything else is refused with one line (``OutputError``; the CLIs exit 2)
*before* any work, and the path is left as it was. The same call checks that the output can be
written at all (its nearest existing parent is a writable directory), so a typo in a path fails
in a second, not after a compile.

The commit (``AtomicDir``, ``atomic_file``, ``commit``): everything is written into a hidden
sibling (``.NAME.tmp-XXXXXX``) and renamed into place at the end, so ``out`` holds either its
previous complete content or the complete new one; a killed run leaves only that hidden sibling.
Temporary files and directories get the permissions ``open()`` / ``mkdir()`` would give them
(0666 / 0777 minus the umask, typically 0644 / 0755), not ``mkstemp``'s 0600 or ``mkdtemp``'s
0700, so a colleague can read the results.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from typing import Callable

FORCE_HINT = "choose another path or pass --force to replace it"


class OutputError(ValueError):
    """An output path that must not be written (not this tool's, not writable); one-line message."""


def umask() -> int:
    """The process umask (read from /proc where possible: setting it to read it races with threads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)
    os.umask(old)
    return old


def ordinary_mode(is_dir: bool) -> int:
    return (0o777 if is_dir else 0o666) & ~umask()


def _empty(path: str) -> bool:
    if os.path.islink(path):
        return False
    if os.path.isdir(path):
        return not os.listdir(path)
    return os.path.isfile(path) and os.path.getsize(path) == 0


def check_output(
    path: str,
    *,
    own: Callable[[str], bool],
    kind: str = "dir",
    force: bool = False,
    flag: str = "--out",
    tool: str = "this tool",
    hint: str = FORCE_HINT,
) -> str:
    """Refuse (``OutputError``) to write ``path`` unless it is new, empty, ``own(path)`` or ``force``.

    ``kind`` is what will be written: "dir" or "file" (a directory is never replaced by a file,
    even with ``force``). ``own(path)`` says whether an existing path is this tool's previous
    output; ``hint`` ends the refusal (for a tool without --force: what to do instead). Returns
    the absolute path. Nothing is created or changed.
    """
    if kind not in ("dir", "file"):
        raise ValueError(f"kind must be 'dir' or 'file', got {kind!r}")
    if not path:
        raise OutputError(f"{flag} is empty; give a path")
    a = os.path.abspath(path)
    if os.path.lexists(a):
        if kind == "file" and os.path.isdir(a):
            raise OutputError(f"{flag} {path} is a directory; give a file path")
        if not (force or _empty(a)):
            try:
                mine = bool(own(a))
            except (OSError, ValueError):
                mine = False
            if not mine:
                what = "directory" if os.path.isdir(a) else "file"
                raise OutputError(
                    f"{flag} {path} is an existing {what} that {tool} did not write; {hint}"
                )
    parent = os.path.dirname(a)
    while not os.path.lexists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise OutputError(f"{flag} {path}: {parent} is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{flag} {path}: directory {parent} is not writable")
    return a


# ----------------------------------------------------------------------------- markers


def has_files(*names: str) -> Callable[[str], bool]:
    """A marker: ``path`` is a directory holding all these files (relative paths)."""
    return lambda path: (
        os.path.isdir(path) and all(os.path.isfile(os.path.join(path, n)) for n in names)
    )


# ----------------------------------------------------------------------------- commit


def _parent(out: str) -> str:
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    return parent


def temp_dir(out: str) -> str:
    """A new hidden directory next to ``out`` (same file system, so the commit is a rename)."""
    tmp = tempfile.mkdtemp(
        prefix=f".{os.path.basename(os.path.abspath(out))}.tmp-", dir=_parent(out)
    )
    os.chmod(tmp, ordinary_mode(True))
    return tmp


def temp_file(out: str) -> str:
    """A new empty hidden file next to ``out``, keeping its extension (writers that look at it)."""
    base = os.path.basename(os.path.abspath(out))
    fd, tmp = tempfile.mkstemp(
        prefix=f".{base}.tmp-", suffix=os.path.splitext(base)[1], dir=_parent(out)
    )
    os.close(fd)
    os.chmod(tmp, ordinary_mode(False))
    return tmp


def discard(tmp: str) -> None:
    """Remove a temp file or directory (errors ignored: it is ours and hidden)."""
    if os.path.isdir(tmp) and not os.path.islink(tmp):
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            os.remove(tmp)


def commit(tmp: str, out: str) -> None:
    """Put the finished ``tmp`` (file or directory) at ``out``, replacing what is there.

    The old content is renamed aside first and deleted only once the new one is in place; if the
    final rename fails it is moved back. Callers decide beforehand (``check_output``) whether
    ``out`` may be replaced.
    """
    out = os.path.abspath(out)
    if not os.path.lexists(out) or not (os.path.isdir(out) or os.path.isdir(tmp)):
        os.replace(tmp, out)  # new, or a file over a file: one atomic rename
        return
    holder = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.old-", dir=os.path.dirname(out))
    prev = os.path.join(holder, "prev")
    os.replace(out, prev)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(prev, out)
        shutil.rmtree(holder, ignore_errors=True)
        raise
    shutil.rmtree(holder, ignore_errors=True)


class AtomicDir:
    """Write a directory's files under ``.path(name)``, then ``commit()`` swaps it in whole.

    Also a context manager: commits when the block ends normally, discards on an exception.
    """

    def __init__(self, out: str):
        self.out = os.path.abspath(out)
        self.tmp = temp_dir(self.out)

    def path(self, name: str) -> str:
        p = os.path.join(self.tmp, name)
        os.makedirs(os.path.dirname(p), exist_ok=True)
        return p

    def files(self) -> list[str]:
        """Relative paths of the files written so far, sorted."""
        return sorted(
            os.path.relpath(os.path.join(r, f), self.tmp)
            for r, _, fs in os.walk(self.tmp)
            for f in fs
        )

    def commit(self) -> None:
        commit(self.tmp, self.out)

    def abort(self) -> None:
        discard(self.tmp)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.abort()
        return False


@contextlib.contextmanager
def atomic_file(out: str):
    """``with atomic_file(out) as tmp: write tmp`` -> ``tmp`` renamed to ``out`` (removed on error)."""
    tmp = temp_file(out)
    try:
        yield tmp
        commit(tmp, out)
    except BaseException:
        discard(tmp)
        raise


def write_text(out: str, text: str) -> None:
    """``out`` gets ``text`` atomically."""
    with atomic_file(out) as tmp:
        with open(tmp, "w") as f:
            f.write(text)


__all__ = [
    "OutputError",
    "check_output",
    "has_files",
    "AtomicDir",
    "atomic_file",
    "write_text",
    "commit",
    "temp_dir",
    "temp_file",
    "discard",
    "ordinary_mode",
    "umask",
    "FORCE_HINT",
]
