"""A disk cache for the locator's derived tables (the model's Hermite patches, the isoline table).

They are pure functions of the film's fraction table and cost ~0.5-1 s of CPU
to build at every start-up (a 128 x 128 Gauss-Newton inversion, periodic
splines that import scipy.interpolate); read back they cost a few ms.

* Where: ``$BIOAI2D_CACHE_DIR``, else a systemd unit's ``$CACHE_DIRECTORY``
  (``CacheDirectory=bioai2d``), else ``$XDG_CACHE_HOME/bioai2d``, else
  ``~/.cache/bioai2d``; ``BIOAI2D_CACHE=off`` (or ``0``, ``no``) disables it.
* Key: a SHA-256 over the inputs (the caller's bytes: the fraction table, the
  resolution, ...), the source of the modules that build the table (an edit
  to the algorithm is a new key: no stale table survives a code change) and
  the numpy/scipy versions (their round-off is part of the result). A hit is
  therefore the same bits a build would give on this installation.
* Writes are atomic (:func:`bioai2d.atomic.replaced_atomically`): a reader
  sees a whole file or none. Any failure to read (missing, truncated by hand,
  wrong arrays) rebuilds; any failure to write (read-only home, full disk)
  is ignored: the cache is an optimisation, never a requirement.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from ..atomic import replaced_atomically

log = logging.getLogger(__name__)

#: bump to orphan every cached file (a change of file layout)
FORMAT = 1

_SOURCES: dict[str, bytes] = {}


def cache_dir() -> Path | None:
    """The cache folder, or None when caching is switched off (or no folder can be named)."""
    if os.environ.get("BIOAI2D_CACHE", "").strip().lower() in ("0", "off", "no", "false"):
        return None
    explicit = os.environ.get("BIOAI2D_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    # a systemd unit's CacheDirectory= (the service's home is not writable)
    unit = os.environ.get("CACHE_DIRECTORY", "").split(":")[0]
    if unit and os.path.isabs(unit):
        return Path(unit)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(os.path.expanduser(xdg)):  # (the spec: a relative value is ignored)
        return Path(xdg).expanduser() / "bioai2d"
    try:
        return Path.home() / ".cache" / "bioai2d"
    except (RuntimeError, KeyError, OSError):  # no home (a dynamic service user)
        return None


def _source_digest(modules: Iterable[str]) -> bytes:
    """SHA-256 of the named modules' source files (read once per process)."""
    import importlib.util

    h = hashlib.sha256()
    for name in modules:
        got = _SOURCES.get(name)
        if got is None:
            spec = importlib.util.find_spec(name)
            try:
                got = Path(spec.origin).read_bytes() if spec is not None and spec.origin else name.encode()
            except OSError:
                got = name.encode()
            got = _SOURCES[name] = hashlib.sha256(got).digest()
        h.update(got)
    return h.digest()


def _versions() -> bytes:
    try:
        import scipy

        sv = scipy.__version__
    except ImportError:  # pragma: no cover - scipy is a dependency
        sv = "-"
    return f"{FORMAT}|numpy {np.__version__}|scipy {sv}".encode()


def digest(kind: str, parts: Iterable[bytes | str], modules: Iterable[str] = ()) -> str:
    """The cache key of ``kind`` built from ``parts`` by the code in ``modules``."""
    h = hashlib.sha256()
    h.update(kind.encode() + b"\0" + _versions() + b"\0" + _source_digest(modules))
    for p in parts:
        b = p.encode() if isinstance(p, str) else bytes(p)
        h.update(len(b).to_bytes(8, "little") + b)
    return h.hexdigest()


def cached_arrays(kind: str, key: str, build: Callable[[], dict[str, np.ndarray]],
                  check: Callable[[dict[str, np.ndarray]], bool] | None = None,
                  keep: int = 8) -> dict[str, np.ndarray]:
    """``build()``'s arrays, from ``<cache>/<kind>-<key>.npz`` if there (and ``check``
    accepts them), else built and stored for next time. At most ``keep`` files of
    a kind are kept (the least recently used go): keys change with the code, and
    tests build many films, so the folder must not grow without bound."""
    folder = cache_dir()
    path = None if folder is None else folder / f"{kind}-{key[:40]}.npz"
    if path is not None and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                got = {k: z[k] for k in z.files}
            if check is None or check(got):
                try:
                    os.utime(path)  # (recently used: kept by the eviction below)
                except OSError:
                    pass
                return got
            log.debug("cache %s: unexpected arrays, rebuilding", path)
        except Exception as exc:  # a damaged file: rebuild (and replace it below)
            log.debug("cache %s: unreadable (%s), rebuilding", path, exc)
    arrays = build()
    if path is not None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with replaced_atomically(path) as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, **arrays)
        except OSError as exc:  # unwritable: fine, it was only a cache
            log.debug("cache %s: not written (%s)", path, exc)
        else:
            _evict(path.parent, kind, keep)
    return arrays


def _evict(folder: Path, kind: str, keep: int) -> None:
    try:
        files = sorted(folder.glob(f"{kind}-*.npz"), key=lambda f: f.stat().st_mtime, reverse=True)
        for old in files[max(keep, 1):]:
            old.unlink()
    except OSError:  # (another process removed one first, or a read-only folder)
        pass
