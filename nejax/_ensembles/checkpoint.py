"""Checkpoints of a Monte-Carlo run that cannot lie.

A checkpoint is a folder holding `meta.json` and one `chunk_000000.npz` per finished
chunk. The run's *fingerprint* hashes everything the results depend on: the jaxprs of
the closed loop's vector field and of the costs (with their captured constants), every
array leaf of the game, agents, graphs and initial state, the solve options, the
$w(0)$ samples and the versions of nejax, jax, diffrax and equinox. Every chunk file
carries the fingerprint, its index and a SHA-256 checksum of its arrays.

A chunk is used only if all of these match and its arrays have the layout the run
expects; otherwise `CheckpointError` names the file and says to delete it. A folder
whose chunks have no valid `meta.json` is never trusted. Files are written to a
temporary name and renamed, so a killed run leaves a whole chunk or none; temporary
files left by a killed run (older than a minute) are removed when the folder is
opened.
"""

import hashlib
import importlib.metadata
import io
import json
import os
from pathlib import Path
import re
import tempfile
from typing import Any, Optional

import numpy as np


META = "meta.json"
FORMAT = 2
_RESERVED = ("__fingerprint__", "__index__", "__checksum__")


class CheckpointError(ValueError):
    """A checkpoint folder or chunk that does not belong to this run, or is damaged."""


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def versions() -> dict[str, str]:
    """The package versions a fingerprint covers."""
    return {p: _version(p) for p in ("nejax", "jax", "jaxlib", "diffrax", "equinox")}


class Fingerprint:
    """An incremental SHA-256 over arrays, jaxprs and JSON-able options."""

    def __init__(self):
        self._hash = hashlib.sha256()

    def add_bytes(self, tag: str, data: bytes) -> None:
        self._hash.update(f"{tag}:{len(data)}:".encode())
        self._hash.update(data)

    def add_array(self, tag: str, array: Any) -> None:
        a = np.ascontiguousarray(np.asarray(array))
        self.add_bytes(f"{tag}{a.shape}{a.dtype.str}", a.tobytes())

    def add_jaxpr(self, tag: str, closed_jaxpr) -> None:
        """The jaxpr's text (its operations) and the values of its constants (what a
        closure captured)."""
        self.add_bytes(tag, _strip_addresses(str(closed_jaxpr.jaxpr)).encode())
        for k, const in enumerate(closed_jaxpr.consts):
            self.add_array(f"{tag}.const{k}", const)

    def add_options(self, tag: str, options: dict) -> None:
        text = json.dumps(options, sort_keys=True, default=repr)
        self.add_bytes(tag, _strip_addresses(text).encode())

    def hexdigest(self) -> str:
        return self._hash.hexdigest()


def _strip_addresses(text: str) -> str:
    return re.sub(r" at 0x[0-9a-fA-F]+", "", text)


def _strip_repr(value: Any) -> str:
    return _strip_addresses(repr(value))


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the names, dtypes, shapes and bytes of `arrays`."""
    h = Fingerprint()
    for name in sorted(arrays):
        h.add_array(name, arrays[name])
    return h.hexdigest()


class Checkpoint:
    """The checkpoint folder of one run.

    **Arguments:**

    - `path`: the folder (created if missing).
    - `fingerprint`: the run's fingerprint.
    - `layout`: `{name: (shape, kind)}` of the arrays every chunk holds (`kind` a
      numpy dtype kind, `"f"` or `"i"`).
    - `description`: JSON-able facts about the run, written to `meta.json` for people.
    """

    def __init__(
        self,
        path: os.PathLike,
        fingerprint: str,
        layout: dict[str, tuple[tuple[int, ...], str]],
        description: Optional[dict] = None,
    ):
        self.path = Path(path)
        self.fingerprint = fingerprint
        self.layout = layout
        prepare_folder(self.path, "checkpoint")
        remove_stale_temporaries(self.path)
        meta = self.path / META
        chunks = sorted(self.path.glob("chunk_*.npz"))
        if meta.exists():
            try:
                recorded = json.loads(meta.read_text())
                old = recorded["fingerprint"]
            except (ValueError, KeyError, TypeError, OSError):
                raise CheckpointError(
                    f"`checkpoint`: {str(meta)!r} is not a valid nejax checkpoint "
                    "record, so its chunks cannot be trusted; delete the folder "
                    f"{str(self.path)!r} (or pass another one) to recompute."
                ) from None
            if old != fingerprint:
                raise CheckpointError(
                    f"`checkpoint` folder {str(self.path)!r} holds chunks of a different "
                    "run (its game, agents, graphs, w(0), options or package versions "
                    "differ from this one); pass a new folder, or delete this one to "
                    "recompute."
                )
        elif chunks:
            raise CheckpointError(
                f"`checkpoint` folder {str(self.path)!r} holds chunk files but no "
                f"{META}, so nothing says which run they belong to; they are never "
                "used. Delete them (or the folder) to recompute."
            )
        else:
            record = {
                "format": FORMAT,
                "fingerprint": fingerprint,
                "versions": versions(),
                "run": description or {},
            }
            atomic_write(meta, json.dumps(record, indent=1, default=_strip_repr).encode())

    def file(self, index: int) -> Path:
        return self.path / f"chunk_{index:06d}.npz"

    def load(self, index: int) -> Optional[dict[str, np.ndarray]]:
        """Chunk `index`'s arrays, or `None` when it has not been computed.

        **Raises:** `CheckpointError` naming the file when it is unreadable, belongs to
        another run or chunk, or does not hold the arrays this run expects.
        """
        f = self.file(index)
        if not f.exists():
            return None

        def bad(reason: str) -> CheckpointError:
            return CheckpointError(
                f"checkpoint chunk {str(f)!r} {reason}; it is never used. Delete it to "
                "recompute."
            )

        try:
            with np.load(f, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except Exception as error:  # noqa: BLE001 - any unreadable file is reported alike
            raise bad(f"is unreadable ({type(error).__name__}: truncated or not a nejax chunk)") from None
        if any(k not in arrays for k in _RESERVED):
            raise bad("is not a nejax chunk (no fingerprint, index or checksum)")
        stored = {k: arrays.pop(k) for k in _RESERVED}
        if str(stored["__fingerprint__"]) != self.fingerprint:
            raise bad("belongs to a different run (its fingerprint differs)")
        if stored["__index__"].shape != () or int(stored["__index__"]) != index:
            raise bad(f"is chunk {stored['__index__']}, not chunk {index}")
        if str(stored["__checksum__"]) != checksum(arrays):
            raise bad("has been modified (its checksum does not match its arrays)")
        if set(arrays) != set(self.layout):
            missing = sorted(set(self.layout) - set(arrays))
            extra = sorted(set(arrays) - set(self.layout))
            raise bad(f"does not hold this run's arrays (missing {missing}, extra {extra})")
        for name, (shape, kind) in self.layout.items():
            a = arrays[name]
            if a.shape != tuple(shape) or a.dtype.kind != kind:
                raise bad(
                    f"holds `{name}` of shape {a.shape} and dtype {a.dtype}, but this run "
                    f"expects shape {tuple(shape)} and kind {kind!r}"
                )
        return arrays

    def save(self, index: int, arrays: dict[str, np.ndarray]) -> None:
        """Write chunk `index` atomically, with the fingerprint, index and checksum."""
        arrays = {k: np.asarray(v) for k, v in arrays.items()}
        extra = {
            "__fingerprint__": np.asarray(self.fingerprint),
            "__index__": np.asarray(index, np.int64),
            "__checksum__": np.asarray(checksum(arrays)),
        }
        buf = io.BytesIO()
        np.savez(buf, **arrays, **extra)
        atomic_write(self.file(index), buf.getvalue())


def remove_stale_temporaries(path: Path, *, age_s: float = 60.0) -> list[Path]:
    """Remove the temporary files of writes that never finished (a killed run), older
    than `age_s` seconds so that a write in flight in another process is left alone."""
    import time

    now, removed = time.time(), []
    for tmp in [*path.glob("chunk_*.npz.*.tmp"), *path.glob(f"{META}.*.tmp")]:
        try:
            if now - tmp.stat().st_mtime > age_s:
                tmp.unlink()
                removed.append(tmp)
        except FileNotFoundError:
            pass
    return removed


def prepare_folder(path: os.PathLike, name: str) -> Path:
    """Create folder `path` if needed and check that files can be written in it, so
    that a run fails before it starts, not after.

    **Raises:** `ValueError` naming the argument `name` when `path` is a file, lies
    under a file, or is not writable.
    """
    path = Path(path)
    for parent in [path, *path.parents]:
        if parent.exists() and not parent.is_dir():
            raise ValueError(
                f"`{name}` {str(path)!r} cannot be a folder: {str(parent)!r} is a file. "
                "Pass a folder path."
            )
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".nejax-write-test-", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as error:
        raise ValueError(
            f"`{name}` {str(path)!r} is not a writable folder ({error.strerror or error}); "
            "pass a folder you can write to."
        ) from None
    return path


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
