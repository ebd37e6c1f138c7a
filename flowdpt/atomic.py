"""Durable, atomic file writes: a unique temp file in the target's folder, fsync, rename, fsync of the folder.
A reader sees the old file or the new one, never half of one, even after a kill or a power loss; no write goes
through a symbolic link (a downloaded ``metrics.jsonl -> ~/.bashrc`` must not overwrite the user's file). Temp
names end in ``.partial`` (folders ``.tmp``), which collection and ``data check`` treat as unfinished."""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import shutil
import tempfile
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import IO, Iterator

from .errors import FlowDPTError

_UMASK = os.umask(0)
os.umask(_UMASK)


def refuse_symlink(path: str | Path) -> None:
    """A FlowDPTError naming ``path`` if it is a symbolic link (a write would land wherever it points)."""
    if os.path.islink(path):
        raise FlowDPTError(f"{path}: is a symbolic link (to {os.readlink(path)}); refusing to write through it, "
                           f"remove the link or choose another output folder")


def real_dirs(root: str | Path, path: str | Path) -> Path:
    """Create ``path``'s folders below ``root`` (which the user chose, and may be a link), refusing any of
    them that is a symbolic link: a downloaded ``jobs -> /elsewhere`` would put every write there."""
    cur, path = Path(root), Path(path)
    for part in path.relative_to(cur).parts:
        cur = cur / part
        refuse_symlink(cur)
        cur.mkdir(parents=True, exist_ok=True)
    return path


def fsync_file(path: str | Path, flags: int = os.O_NOFOLLOW) -> None:
    fd = os.open(path, os.O_RDONLY | flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(directory: str | Path) -> None:
    """Make a rename or a new entry in ``directory`` durable (a no-op where folders cannot be opened)."""
    with suppress(OSError):
        fsync_file(directory, getattr(os, "O_DIRECTORY", 0))


def fsync_tree(folder: str | Path) -> None:
    """fsync every regular file below ``folder``, then the folder: before it is renamed into place."""
    for p in Path(folder).rglob("*"):
        if p.is_file() and not p.is_symlink():
            fsync_file(p)
    fsync_dir(folder)


@contextmanager
def atomic_path(path: str | Path, suffix: str = ".partial") -> Iterator[Path]:
    """Yield a fresh temp path beside ``path`` for writers that need a file name (h5py, torch.save, numpy),
    fsynced and renamed onto ``path`` when the block succeeds; on an error removed, ``path`` untouched."""
    path = Path(path)
    refuse_symlink(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)  # O_EXCL: no link
    os.close(fd)
    tmp = Path(name)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # what a plain open() would have created, not mkstemp's 0600
        yield tmp
        if tmp.is_symlink() or not tmp.is_file():
            raise FlowDPTError(f"{tmp}: the temp file was replaced while {path.name} was being written")
        fsync_file(tmp)
        refuse_symlink(path)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_npz_atomic(path: str | Path, arrays: dict) -> None:
    import numpy as np
    with atomic_path(path, suffix=".partial.npz") as tmp:  # numpy adds .npz to a name without it
        np.savez(tmp, **arrays)


def remove_temps(folder: str | Path, names: set[str]) -> None:
    """Remove what killed writers left of ``atomic_path``'s temp files (``.<name>.<random>.partial``) for the
    files ``names`` in ``folder``. Only for a writer holding the folder's lock (no live process shares them)."""
    for p in Path(folder).glob(".*.partial"):
        if p.name[1:-len(".partial")].rsplit(".", 1)[0] in names:
            p.unlink(missing_ok=True)


def atomic_write(path: str | Path, data: bytes | str) -> None:
    """Write ``data`` (str as UTF-8) to ``path`` atomically and durably."""
    raw = data.encode() if isinstance(data, str) else data
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(raw)


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """``atomic_path`` for a folder, which replaces a folder of that name (its files and itself fsynced first)."""
    path = Path(path)
    refuse_symlink(path)
    tmp = Path(tempfile.mkdtemp(prefix=f"{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        os.chmod(tmp, 0o777 & ~_UMASK)
        yield tmp
        fsync_tree(tmp)
        refuse_symlink(path)
        if path.is_dir():  # an older copy under the same name (a checkpoint of one step saved again)
            shutil.rmtree(path)
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def open_nofollow(path: str | Path, flags: int, mode: int, what: str) -> int:
    """``os.open`` with O_NOFOLLOW: a symbolic link at ``path``, or any failure, is a FlowDPTError naming it."""
    refuse_symlink(path)
    try:
        return os.open(path, flags | os.O_NOFOLLOW, mode)
    except OSError as e:
        refuse_symlink(path)  # replaced by a link since the check
        raise FlowDPTError(f"{path}: cannot open {what} ({e.strerror})") from None


def open_append(path: str | Path) -> IO[str]:
    """``open(path, "a")`` that refuses a symbolic link (O_NOFOLLOW) instead of appending to its target."""
    return os.fdopen(open_nofollow(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666, "for appending"), "a")


def cache_dir() -> Path:
    """flowdpt's per-user folder: ``$FLOWDPT_CACHE``, else ``~/.cache/flowdpt``."""
    return Path(os.environ.get("FLOWDPT_CACHE") or Path.home() / ".cache" / "flowdpt")


def file_signature(path: str | Path) -> str:
    """HMAC-SHA-256 of a file's bytes under a secret key kept in this user's cache folder (made on first use,
    readable by the user only). A folder from elsewhere can carry a checksum file naming its own files'
    SHA-256, but not a signature: only this user's flowdpt can make one."""
    key_path = cache_dir() / "signing.key"
    if not key_path.exists():
        key_path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        except FileExistsError:
            pass  # another process made it first
        else:
            with os.fdopen(fd, "wb") as f:
                f.write(secrets.token_bytes(32))
                f.flush()
                os.fsync(f.fileno())
    refuse_symlink(key_path)
    key = key_path.read_bytes()
    if len(key) != 32:
        raise FlowDPTError(f"{key_path}: a signing key is 32 bytes, found {len(key)}; remove it (files signed "
                           f"with it will have to be written again)")
    return "hmac-sha256:" + _hexdigest(hmac.new(key, digestmod=hashlib.sha256), path)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes: collect records it per history, readers compare it (a flipped bit in
    an array is valid HDF5 holding a wrong number; only a checksum tells)."""
    return _hexdigest(hashlib.sha256(), path)


def _hexdigest(h, path: str | Path) -> str:
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
