"""The jaxugv source files this process runs: their digest, and which were edited since it started.

The cache of exported programs (:mod:`jaxugv.runtime.exported`) keys a program by the package's
sources, so the digest must describe the code this process runs. That code is read as each
module is imported, over a second or more of start-up. ``jaxugv/__init__.py`` imports this module
before any other jaxugv module, so :data:`SNAPSHOT` (every file's size and modification time) is
taken first and :data:`DIGEST` (their paths and contents) right after, before any jaxugv module
is read.

A file whose size or modification time differs later was edited while this process ran: before
its module was imported (the process runs the edit, which the digest does not hold) or after (it
runs the old code, which the next process will not). Either way the digest no longer names the
program. :func:`edited_since_start` lists such files, and the cache neither reads nor writes
while there are any. (Two different programs were once found under one key; the older one was
written by a run whose sources were, most likely, being edited while it started.)
"""

from __future__ import annotations

import hashlib
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1]  # the jaxugv package directory


def _stats() -> dict[str, tuple[int, int]]:
    """``{relative path: (size, mtime_ns)}`` of every ``.py`` file of the package."""
    stats = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        try:
            st = path.stat()
        except FileNotFoundError:  # removed while listing: it is not there
            continue
        stats[path.relative_to(PACKAGE).as_posix()] = (st.st_size, st.st_mtime_ns)
    return stats


SNAPSHOT = _stats()  # before the contents: an edit after this line shows in the stat


def _digest() -> str:
    digest = hashlib.sha256()
    for name in SNAPSHOT:
        digest.update(name.encode() + b"\0")
        digest.update((PACKAGE / name).read_bytes() + b"\0")
    return digest.hexdigest()


#: sha256 of the relative path and contents of every ``.py`` file, read at the first import
DIGEST = _digest()


def edited_since_start() -> list[str]:
    """The package files added, removed, or changed in size or modification time since
    :data:`SNAPSHOT` (relative paths, sorted; empty when the sources are as they were)."""
    now = _stats()
    names = now.keys() | SNAPSHOT.keys()
    return sorted(name for name in names if now.get(name) != SNAPSHOT.get(name))
