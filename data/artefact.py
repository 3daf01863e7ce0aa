"""Atomic artefact writes, overwrite protection and content hashes."""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from nmpc import NmpcError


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


__all__ = [
    "ArtefactError",
    "file_mode",
    "sha256_file",
    "sha256_dir",
    "check_output",
    "ensure_dir",
    "atomic_path",
    "atomic_dir",
]


class ArtefactError(NmpcError):
    """An output that cannot be written, or exists without ``--force``."""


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


def check_output(path: str | Path, force: bool) -> Path:
    """Refuse an existing output without ``force`` and an unwritable parent directory."""
    p = Path(path)
    if p.exists() and not force:
        raise ArtefactError(f"{p} exists; pass --force to overwrite it")
    ensure_dir(p.parent)
    return p


def ensure_dir(path: str | Path) -> Path:
    """Create the output directory ``path`` if needed and check that it is writable."""
    d = Path(path)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ArtefactError(f"cannot create output directory {d}: {err.strerror}") from None
    if not os.access(d, os.W_OK):
        raise ArtefactError(f"output directory {d} is not writable")
    return d


@contextlib.contextmanager
def atomic_path(path: str | Path, force: bool = False) -> Iterator[Path]:
    """Yield a temporary file name next to ``path``; rename onto ``path`` on success,
    delete it on any failure, so no partial file is ever left under the final name."""
    p = check_output(path, force)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    os.close(fd)
    tmp_p = Path(tmp)
    os.chmod(tmp_p, _umask_mode(0o666))  # mkstemp's 0600 would make artefacts private
    try:
        yield tmp_p
        os.replace(tmp_p, p)
    except BaseException:
        tmp_p.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | Path, force: bool = False) -> Iterator[Path]:
    """Like :func:`atomic_path` for a directory artefact (model, report)."""
    p = check_output(path, force)
    tmp = Path(tempfile.mkdtemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent))
    os.chmod(tmp, _umask_mode(0o777))
    try:
        yield tmp
        _open_up(tmp)
        if p.exists():
            old = p.with_name(f".{p.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(p, old)
            os.replace(tmp, p)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, p)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
