"""Atomic artefact writes, overwrite protection, safe names, output locks and content hashes.

Rules every stage follows through this module:

* a name that becomes a file name (workflow, scenario, controller) passes
  :func:`safe_name` (letters, digits, ``.``, ``_``, ``-``; no separator; not
  empty, not ``.``/``..``; at most :data:`MAX_NAME_LEN` characters);
* an output is written under a hidden temporary name
  ``.NAME.<pid>.<random>.tmp`` next to it and renamed onto it; temporaries left
  by a process that no longer runs are removed before the next write of ``NAME``;
* an existing output is replaced only with ``force``, and only by an output of
  the same type (file by file, directory by directory);
* an output is never one of the inputs it is made from;
* files are created with the umask's mode (``0666 & ~umask``).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from nmpc import NmpcError

__all__ = [
    "ArtefactError",
    "MAX_NAME_LEN",
    "file_mode",
    "safe_name",
    "sha256_file",
    "sha256_dir",
    "check_output",
    "check_under",
    "ensure_dir",
    "atomic_path",
    "atomic_dir",
    "output_lock",
    "describe_os_error",
]

MAX_NAME_LEN = 64
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
_TMP_RE = re.compile(r"\.(?P<name>.+)\.(?P<pid>\d+)\.[^.]+\.tmp")


class ArtefactError(NmpcError):
    """An output that cannot be written, or exists without ``--force``."""


def _umask_mode(base: int) -> int:
    mask = os.umask(0)
    os.umask(mask)
    return base & ~mask


def file_mode() -> int:
    """The mode a new file gets from the umask (``0o666 & ~umask``)."""
    return _umask_mode(0o666)


def _open_up(tree: Path) -> None:
    """Give the files under ``tree`` the umask's mode: some writers (safetensors,
    ``mkstemp``) create their files 0600, which other users could not read."""
    mode = file_mode()
    for f in tree.rglob("*"):
        if f.is_file() and not f.is_symlink() and (f.stat().st_mode & 0o777) != mode:
            os.chmod(f, mode)


def safe_name(name: object, what: str = "name") -> str:
    """``name`` if it is safe as (part of) a file name, else an :class:`ArtefactError`
    naming ``what``: letters, digits, ``.``, ``_`` and ``-`` only, starting with a letter
    or digit, 1 to :data:`MAX_NAME_LEN` characters."""
    if not isinstance(name, str):
        raise ArtefactError(f"{what} must be a string, got {type(name).__name__}")
    if not name:
        raise ArtefactError(f"{what} must not be empty")
    if len(name) > MAX_NAME_LEN:
        raise ArtefactError(f"{what} is {len(name)} characters long (at most {MAX_NAME_LEN})")
    if not _NAME_RE.fullmatch(name):
        raise ArtefactError(
            f"{what} {name!r} may contain only letters, digits, '.', '_' and '-' "
            "and must start with a letter or digit"
        )
    return name


def describe_os_error(err: OSError) -> str:
    """One line for an :class:`OSError` (disk full, file too large, permission, ...)."""
    what = err.strerror or str(err) or type(err).__name__
    return f"{err.filename}: {what}" if err.filename else what


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_dir(path: str | Path) -> str:
    """Hash of every file under ``path`` (relative names and contents, sorted)."""
    root = Path(path)
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(root)).encode())
        h.update(sha256_file(f).encode())
    return h.hexdigest()


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and a.samefile(b))
    except (OSError, ValueError):
        return False


def check_output(
    path: str | Path,
    force: bool,
    *,
    kind: str | None = None,
    inputs: Iterable[str | Path] = (),
) -> Path:
    """Refuse an existing output without ``force``, an output of the other ``kind``
    (``"file"`` or ``"dir"``) even with it, an output that is (or contains) one of
    ``inputs``, and an unwritable parent directory."""
    p = Path(path)
    try:
        exists = p.exists() or p.is_symlink()
    except (OSError, ValueError) as err:
        raise ArtefactError(f"invalid output path {str(p)!r}: {err}") from None
    if not p.name or p.name in (".", ".."):
        raise ArtefactError(f"invalid output path {str(p)!r}")
    for src in inputs:
        s = Path(src)
        if _same(p, s) or (p.is_dir() and s.resolve().is_relative_to(p.resolve())):
            raise ArtefactError(f"output {p} is the input {s}; choose another output path")
    if exists:
        if kind == "file" and p.is_dir():
            raise ArtefactError(f"{p} is a directory; the output must be a file")
        if kind == "dir" and not p.is_dir():
            raise ArtefactError(f"{p} exists and is not a directory; the output is a directory")
        if not force:
            raise ArtefactError(f"{p} exists; pass --force to overwrite it")
    ensure_dir(p.parent)
    return p


def check_under(root: str | Path, path: str | Path) -> Path:
    """``path`` if it lies inside the directory ``root`` (after resolving ``..`` and links)."""
    r, p = Path(root).resolve(), Path(path).resolve()
    if not p.is_relative_to(r):
        raise ArtefactError(f"refusing to write {path}: it is outside the output directory {root}")
    return Path(path)


def ensure_dir(path: str | Path) -> Path:
    """Create the output directory ``path`` if needed and check that it is writable."""
    d = Path(path)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as err:
        why = err.strerror if isinstance(err, OSError) else str(err)
        raise ArtefactError(f"cannot create output directory {d}: {why}") from None
    if not d.is_dir():
        raise ArtefactError(f"output directory {d} is not a directory")
    if not os.access(d, os.W_OK):
        raise ArtefactError(f"output directory {d} is not writable")
    return d


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OSError, OverflowError):
        return False
    return True


def _clean_stale(p: Path) -> None:
    """Remove ``.NAME.<pid>.*.tmp`` left by processes that no longer run, and ``.NAME.old``."""
    try:
        entries = list(p.parent.iterdir())
    except OSError:
        return
    for e in entries:
        m = _TMP_RE.fullmatch(e.name)
        stale = (m is not None and m["name"] == p.name and not _alive(int(m["pid"]))) or (
            e.name == f".{p.name}.old"
        )
        if stale:
            _remove(e)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(OSError):
            p.unlink()


def _prefix(p: Path) -> str:
    return f".{p.name}.{os.getpid()}."


@contextlib.contextmanager
def atomic_path(
    path: str | Path, force: bool = False, inputs: Iterable[str | Path] = ()
) -> Iterator[Path]:
    """Yield a temporary file name next to ``path``; rename onto ``path`` on success,
    delete it on any failure, so no partial file is ever left under the final name."""
    p = check_output(path, force, kind="file", inputs=inputs)
    _clean_stale(p)
    try:
        fd, tmp = tempfile.mkstemp(prefix=_prefix(p), suffix=".tmp", dir=p.parent)
        os.close(fd)
    except OSError as err:
        raise ArtefactError(f"cannot write in {p.parent}: {err.strerror}") from None
    tmp_p = Path(tmp)
    os.chmod(tmp_p, _umask_mode(0o666))  # mkstemp's 0600 would make artefacts private
    try:
        yield tmp_p
        os.replace(tmp_p, p)
    except BaseException:
        tmp_p.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(
    path: str | Path, force: bool = False, inputs: Iterable[str | Path] = ()
) -> Iterator[Path]:
    """Like :func:`atomic_path` for a directory artefact (model, report)."""
    p = check_output(path, force, kind="dir", inputs=inputs)
    _clean_stale(p)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=_prefix(p), suffix=".tmp", dir=p.parent))
    except OSError as err:
        raise ArtefactError(f"cannot write in {p.parent}: {err.strerror}") from None
    os.chmod(tmp, _umask_mode(0o777))
    try:
        yield tmp
        _open_up(tmp)
        if p.exists():
            old = p.with_name(f".{p.name}.old")
            _remove(old)
            os.replace(p, old)
            os.replace(tmp, p)
            _remove(old)
        else:
            os.replace(tmp, p)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def output_lock(directory: str | Path) -> Iterator[Path]:
    """Hold an exclusive lock on the output directory ``directory`` (``.nmpc.lock`` in it).

    A second holder is refused at once with an :class:`ArtefactError` (it does not
    wait): two runs writing the same artefacts would race on their names. The lock
    is an OS file lock, so a killed process releases it.
    """
    from filelock import FileLock, Timeout

    d = ensure_dir(directory)
    lock_file = d / ".nmpc.lock"
    lock = FileLock(str(lock_file), timeout=0, mode=_umask_mode(0o666))
    try:
        lock.acquire()
    except Timeout:
        raise ArtefactError(
            f"another nmpc run is writing to {d} (lock {lock_file}); wait for it or use another --out"
        ) from None
    except OSError as err:
        raise ArtefactError(f"cannot lock {lock_file}: {err.strerror}") from None
    try:
        yield d
    finally:
        lock.release()
