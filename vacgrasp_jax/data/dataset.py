"""Grasp-dataset storage: deterministic shards, an atomic manifest, resumable writing, streaming reads.

Host-side NumPy only. Synthesis (DESIGN.md 5) hands each finished *work unit* (one chunk of grasps
with its own seed) to `DatasetWriter.write_unit`; training streams batches with
`open_dataset(...).iter_batches(...)`.

Layout of a dataset folder::

  <out_dir>/
    config.json          the resolved experiment config (canonical JSON, written by the writer)
    manifest.json        what is finished: units, checksums, totals, skipped inputs
    shards/<split>-<unit:06d>.npz   one shard per work unit

Record schema (`SCHEMA`, one row per field; every shard holds every field, `n` records each):

  ===========  ========  ==========  ===================================================
  field        dtype     shape       meaning
  ===========  ========  ==========  ===================================================
  patch        float32   (3, 24, 24) GCS x, y, z of the binned point cloud [m] (DESIGN.md 4)
  q            float32   ()          grasp quality, eq. (11)
  feasible     bool      ()          some weights satisfy the wrench limits (22)–(28)
  pressure     float32   ()          normalised pressure p, eq. (17)
  object_id    int32     ()          index into the dataset's object list (manifest metadata)
  scale        float32   ()          rescaling applied to the object
  object_pose  float32   (4, 4)      object → WCS, homogeneous [m]
  camera_pose  float32   (4, 4)      camera → WCS, homogeneous [m]
  center       float32   (3,)        contact point c, WCS [m]
  approach     float32   (3,)        unit approach direction d, WCS (into the object)
  roll         float32   ()          roll about d [rad] (the patch's x axis)
  seed         uint64    ()          the seed of the work unit the grasp came from
  index        int32     ()          grasp index within its unit
  ===========  ========  ==========  ===================================================

The split (train/test) belongs to the unit: it is in the shard's file name and its manifest entry,
not repeated per record. All dtypes are stored little-endian.

Shard format: an uncompressed zip of one `<field>.npy` member per schema field, in schema order,
with fixed zip timestamps (1980-01-01) and attributes, so the same arrays give the same bytes
(`np.savez` would stamp the current time). `np.load(path)` reads it like any `.npz`. Uncompressed
because float32 depth patches with sensor noise barely compress and because compressor output
may change between zlib builds, which would break "same seed ⇒ same bytes".

Crash safety (a run may be killed with `kill -9` at any instant and restarted with the same
command):

- Every file is written to a temp file `.<name>.<random>.tmp` in its final folder, fsynced, then
  `os.replace`d and the folder fsynced; a file under its final name is therefore complete. Stray
  temp files are removed when a writer opens the folder.
- The manifest is the commit record. A unit is *finished* when it is listed in the manifest and
  its shard's size and sha256 match the entry. The manifest is rewritten (atomically) after a unit
  once `flush_seconds` have passed since the last rewrite, and always by `close`/`finish`.
- Between a shard's `os.replace` and the next manifest rewrite the shard is on disk but not
  committed. On resume such a shard is *not* trusted or adopted: its unit is reported as not done,
  the synthesis recomputes it and `write_unit` replaces the file (with the same bytes, as synthesis
  is deterministic). So a crash costs at most `flush_seconds` of work, never a duplicate.
- A committed shard whose file is missing or no longer matches its checksum (disk corruption,
  manual edits) is also reported as not done, with a `DatasetWarning`, and rewritten.
- The manifest holds no timestamps and is written with sorted keys and units, so a resumed run ends
  with exactly the bytes of an uninterrupted one. One writer at a time: the writer holds an
  exclusive `flock` on the folder (released by the kernel when the process dies).

Grasps with q ≤ `q_min` (0.3, paper IV-H) are *discarded* for training but counted: shards may
store them (the reader filters them out with `min_q`), and a caller that does not store them passes
their number as `n_dropped`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import hashlib
import io
import itertools
import json
import math
import os
import re
import time
import warnings
import zipfile
from collections.abc import Collection, Iterable, Iterator, Mapping, Sequence
from collections.abc import Set as AbstractSet
from pathlib import Path
from typing import Any

import numpy as np

from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.files import (
    FolderError,
    atomic_write_bytes,
    canonical_json,
    remove_temp_files,
    writable_folder,
)
from vacgrasp_jax.types import PATCH_SIZE, Q_MIN

try:  # POSIX only; without it (Windows) the single-writer lock is not enforced.
    import fcntl
except ImportError:  # pragma: no cover
    fcntl = None

__all__ = [
    "DEFAULT_FIELDS",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST_NAME",
    "CONFIG_NAME",
    "Q_MIN",
    "RECORD_BYTES",
    "SCHEMA",
    "Dataset",
    "DatasetError",
    "DatasetWarning",
    "DatasetWriter",
    "FieldSpec",
    "UnitInfo",
    "decode_shard",
    "empty_records",
    "encode_shard",
    "estimate_dataset_bytes",
    "open_dataset",
    "shard_overhead_bytes",
]

FORMAT = "vacgrasp-grasp-dataset"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
CONFIG_NAME = "config.json"
SHARD_DIR = "shards"
SHARD_SUFFIX = ".npz"
DEFAULT_SPLITS = ("train", "test")
DEFAULT_FIELDS = ("patch", "q")

# Fixed zip member metadata: the earliest date a zip can hold, regular file rw-r--r--, Unix.
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_ZIP_ATTR = 0o100644 << 16
_ZIP_UNIX = 3
_SPLIT_RE = re.compile(r"^[a-z][a-z0-9_]*$")


class DatasetError(VacgraspError, ValueError):
    """A dataset that cannot be written or read as asked; the message names the folder or shard."""


class DatasetWarning(UserWarning):
    """Something on disk is off but recoverable (a committed shard that will be rewritten, ...)."""


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One field of the record schema.

    Attributes:
      name: field name (the shard member is `<name>.npy`).
      dtype: little-endian NumPy dtype string ("<f4", "|b1", ...).
      shape: per-record shape; a shard's array is (n, *shape).
      doc: meaning and unit.
    """

    name: str
    dtype: str
    shape: tuple[int, ...]
    doc: str

    @property
    def itemsize(self) -> int:
        """Bytes per record of this field."""
        return np.dtype(self.dtype).itemsize * math.prod(self.shape)


# The one declared table the writer, the reader and validation share (see the module docstring).
SCHEMA: tuple[FieldSpec, ...] = (
    FieldSpec("patch", "<f4", (3, PATCH_SIZE, PATCH_SIZE), "GCS x, y, z patch [m]"),
    FieldSpec("q", "<f4", (), "grasp quality, eq. (11)"),
    FieldSpec("feasible", "|b1", (), "wrench limits (22)-(28) satisfiable"),
    FieldSpec("pressure", "<f4", (), "normalised pressure p, eq. (17)"),
    FieldSpec("object_id", "<i4", (), "index into the object list"),
    FieldSpec("scale", "<f4", (), "object rescaling factor"),
    FieldSpec("object_pose", "<f4", (4, 4), "object -> WCS [m]"),
    FieldSpec("camera_pose", "<f4", (4, 4), "camera -> WCS [m]"),
    FieldSpec("center", "<f4", (3,), "contact point c, WCS [m]"),
    FieldSpec("approach", "<f4", (3,), "approach direction d, WCS"),
    FieldSpec("roll", "<f4", (), "roll about d [rad]"),
    FieldSpec("seed", "<u8", (), "seed of the work unit"),
    FieldSpec("index", "<i4", (), "grasp index within the unit"),
)
_FIELDS = {spec.name: spec for spec in SCHEMA}
_MEMBERS = [f"{spec.name}.npy" for spec in SCHEMA]

# Bytes of one record in a shard, headers aside (7,097).
RECORD_BYTES = sum(spec.itemsize for spec in SCHEMA)


@dataclasses.dataclass(frozen=True)
class UnitInfo:
    """A finished work unit as listed in the manifest.

    Attributes:
      unit: the unit id (>= 0).
      split: the split the unit belongs to ("train", "test", ...).
      file: shard path relative to the dataset folder.
      records: records stored in the shard.
      kept: stored records with q > q_min (the ones training sees by default).
      dropped: grasps of the unit with q <= q_min that the caller did not store.
      bytes: shard file size.
      sha256: hex digest of the shard file.
    """

    unit: int
    split: str
    file: str
    records: int
    kept: int
    dropped: int
    bytes: int
    sha256: str

    @property
    def discarded(self) -> int:
        """Grasps of the unit with q <= q_min, stored or not."""
        return self.records - self.kept + self.dropped


# ---------------------------------------------------------------------------------------------------
# Shard encoding.


def empty_records(n: int) -> dict[str, np.ndarray]:
    """Zero-filled arrays for `n` records, one per schema field, with the schema's dtypes and shapes."""
    if int(n) != n or n < 0:
        raise ValueError(f"empty_records: n must be a non-negative integer, got {n!r}")
    return {spec.name: np.zeros((int(n), *spec.shape), spec.dtype) for spec in SCHEMA}


def _suggest(name: str, choices: Iterable[str]) -> str:
    match = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {match[0]!r}?)" if match else ""


def _validate_records(records: Mapping[str, Any], source: str) -> dict[str, np.ndarray]:
    """Check fields, shapes and value ranges; cast to the schema dtypes (same-kind casts only)."""
    unknown = sorted(set(records) - set(_FIELDS))
    if unknown:
        raise DatasetError(
            f"{source}: unknown field {unknown[0]!r}{_suggest(unknown[0], _FIELDS)}; "
            f"fields are {', '.join(_FIELDS)}"
        )
    missing = [name for name in _FIELDS if name not in records]
    if missing:
        raise DatasetError(f"{source}: missing field(s) {', '.join(missing)}")
    n = None
    arrays = {}
    for spec in SCHEMA:
        value = np.asarray(records[spec.name])
        if n is None:
            n = value.shape[0] if value.ndim else -1
        if value.shape != (n, *spec.shape):
            expected = ", ".join(["n", *map(str, spec.shape)])
            raise DatasetError(
                f"{source}: field {spec.name!r} has shape {value.shape}, expected ({expected}) "
                f"with n = {n} records"
            )
        dtype = np.dtype(spec.dtype)
        if not np.can_cast(value.dtype, dtype, casting="same_kind"):
            raise DatasetError(
                f"{source}: field {spec.name!r} has dtype {value.dtype}, expected {dtype.name}"
            )
        cast = value.astype(dtype, copy=False)
        if dtype.kind in "iu" and not np.array_equal(cast, value):
            raise DatasetError(f"{source}: field {spec.name!r} overflows {dtype.name}")
        arrays[spec.name] = np.ascontiguousarray(cast)
    if not np.all(np.isfinite(arrays["q"])):
        raise DatasetError(f"{source}: field 'q' holds non-finite values")
    return arrays


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array, version=(1, 0), allow_pickle=False)
    return buffer.getvalue()


def encode_shard(records: Mapping[str, Any], source: str = "records") -> bytes:
    """The shard file bytes for one unit's records: deterministic (same arrays ⇒ same bytes).

    Args:
      records: field name -> (n, *shape) array, every `SCHEMA` field, castable to its dtype.
      source: named in error messages.
    Raises:
      DatasetError: unknown or missing fields, inconsistent record counts, wrong shapes or dtypes,
        integer overflow, non-finite q.
    """
    arrays = _validate_records(records, source)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for spec, member in zip(SCHEMA, _MEMBERS):
            info = zipfile.ZipInfo(member, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_STORED
            info.create_system = _ZIP_UNIX
            info.external_attr = _ZIP_ATTR
            archive.writestr(info, _npy_bytes(arrays[spec.name]))
    return buffer.getvalue()


def decode_shard(
    data: bytes, source: str = "shard", fields: Collection[str] | None = None
) -> dict[str, np.ndarray]:
    """Parse shard bytes into field -> array, checking the schema (no checksum: see `Dataset`).

    Args:
      data: the shard file's bytes.
      source: named in error messages.
      fields: fields to decode (all when None).
    Raises:
      DatasetError: not a shard of this schema (bad zip, missing/extra members, wrong dtype or
        shape, inconsistent record counts).
    """
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        names = archive.namelist()
        if names != _MEMBERS:
            raise DatasetError(
                f"{source}: members {names} do not match the schema ({', '.join(_MEMBERS)})"
            )
        arrays: dict[str, np.ndarray] = {}
        n = None
        for spec, member in zip(SCHEMA, _MEMBERS):
            if fields is not None and spec.name not in fields:
                continue
            array = np.lib.format.read_array(io.BytesIO(archive.read(member)), allow_pickle=False)
            if n is None:
                n = array.shape[0] if array.ndim else -1
            if array.dtype != np.dtype(spec.dtype) or array.shape != (n, *spec.shape):
                raise DatasetError(
                    f"{source}: member {member} is {array.dtype.str} {array.shape}, expected "
                    f"{spec.dtype} (n, {', '.join(map(str, spec.shape))})"
                )
            arrays[spec.name] = array
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError, EOFError) as error:
        if isinstance(error, DatasetError):
            raise
        raise DatasetError(f"{source}: not a readable shard ({error})") from None
    return arrays


def _kept_mask(q: np.ndarray, min_q: float | None) -> np.ndarray:
    # One comparison everywhere (writer counts, reader filters): keep q > min_q, as float32.
    if min_q is None:
        return np.ones(q.shape, bool)
    return q > np.float32(min_q)


def shard_overhead_bytes() -> int:
    """Bytes of a shard beyond `RECORD_BYTES` per record: npy headers and zip records (~3 kB)."""
    return len(encode_shard(empty_records(0)))


def estimate_dataset_bytes(n_records: int, records_per_unit: int) -> int:
    """Disk size of `n_records` records in units of `records_per_unit` [bytes] (manifest aside).

    Exact up to npy header padding (±64 bytes per field when the record count's digit count
    crosses a 64-byte boundary). At 7,097 bytes per record, a million grasps take 7.11 GB in
    units of 256 records (7.10 GB of records, 11.5 MB of shard headers).
    """
    n_units = math.ceil(n_records / records_per_unit) if n_records else 0
    return n_records * RECORD_BYTES + n_units * shard_overhead_bytes()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _first_difference(old: Any, new: Any, key: str = "") -> str:
    """'key: old in the dataset, new now' for the first differing (dotted) key of two JSON values."""
    if isinstance(old, dict) and isinstance(new, dict):
        for name in sorted(set(old) | set(new)):
            sub = f"{key}.{name}" if key else name
            if name not in old:
                return f"{sub}: absent in the dataset, {json.dumps(new[name])} now"
            if name not in new:
                return f"{sub}: {json.dumps(old[name])} in the dataset, absent now"
            if old[name] != new[name]:
                return _first_difference(old[name], new[name], sub)
        return key or "(root)"
    return f"{key or '(root)'}: {json.dumps(old)} in the dataset, {json.dumps(new)} now"


def _schema_json() -> list[dict[str, Any]]:
    return [{"name": s.name, "dtype": s.dtype, "shape": list(s.shape)} for s in SCHEMA]


def _shard_file(unit: int, split: str) -> str:
    return f"{SHARD_DIR}/{split}-{unit:06d}{SHARD_SUFFIX}"


def _unit_from_json(entry: Mapping[str, Any]) -> UnitInfo:
    return UnitInfo(**{f.name: entry[f.name] for f in dataclasses.fields(UnitInfo)})


def _totals(units: Iterable[UnitInfo]) -> dict[str, int]:
    units = list(units)
    records = sum(u.records for u in units)
    kept = sum(u.kept for u in units)
    dropped = sum(u.dropped for u in units)
    return {
        "units": len(units),
        "grasps": records + dropped,
        "records": records,
        "kept": kept,
        "discarded": records + dropped - kept,
        "dropped": dropped,
        "bytes": sum(u.bytes for u in units),
    }


def _read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{folder}: not a dataset (no {MANIFEST_NAME})") from None
    except (OSError, ValueError) as error:
        raise DatasetError(f"{path}: unreadable manifest ({error})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: not a {FORMAT} manifest")
    if manifest.get("version") != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: format version {manifest.get('version')}, this code reads {FORMAT_VERSION}"
        )
    if manifest.get("schema") != _schema_json():
        raise DatasetError(
            f"{path}: record schema differs from this code's SCHEMA (made by another version)"
        )
    return manifest


def _read_verified(folder: Path, unit: UnitInfo, check_sha: bool = True) -> bytes:
    """A shard's bytes after checking existence, size and (optionally) sha256 against `unit`."""
    path = folder / unit.file
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: shard of unit {unit.unit} is missing") from None
    except OSError as error:
        raise DatasetError(f"{path}: unreadable ({error.strerror or error})") from None
    if len(data) != unit.bytes:
        what = "truncated" if len(data) < unit.bytes else "wrong size"
        raise DatasetError(f"{path}: {what} ({len(data)} bytes, the manifest says {unit.bytes})")
    if check_sha and _sha256(data) != unit.sha256:
        raise DatasetError(f"{path}: checksum mismatch (the shard is corrupted)")
    return data


# ---------------------------------------------------------------------------------------------------
# Writing.


class DatasetWriter:
    """Writes a dataset folder unit by unit; resumable after a crash (see the module docstring).

    Use as a context manager, or call `close` (keeps the dataset open for a later resume) or
    `finish` (marks it complete) at the end::

        with DatasetWriter(out, config_to_dict(cfg), metadata={"objects": names}) as writer:
            for unit in plan:
                if unit.id not in writer.done_units():
                    writer.write_unit(unit.id, unit.split, synthesize(unit))
            writer.finish(expected_units=[u.id for u in plan])

    Args:
      out_dir: the dataset folder; created if needed. It must be new, empty, or a dataset made with
        the same config, metadata, q_min and splits (then the run resumes).
      config: the resolved experiment config (JSON-serialisable mapping, or a config dataclass of
        `vacgrasp_jax.data.config`); saved as config.json. Leave out what does not change the data
        (worker counts, output paths), or a resume with other values is refused.
      metadata: extra JSON data that defines the dataset (e.g. {"objects": [names by object_id]}),
        stored in the manifest and checked on resume like the config.
      q_min: records with q <= q_min are counted as discarded.
      splits: the allowed split names.
      verify_existing: on resume, check the sha256 of every committed shard (else sizes only).
      flush_seconds: least time between manifest rewrites while writing units (0: after each).

    Raises:
      DatasetError: the folder cannot be created or written, is a file, holds something that is
        not a dataset, holds a dataset made with a different config (the message names the first
        differing key), or another writer has it open.
    """

    def __init__(
        self,
        out_dir: str | Path,
        config: Mapping[str, Any] | Any,
        *,
        metadata: Mapping[str, Any] | None = None,
        q_min: float = Q_MIN,
        splits: Sequence[str] = DEFAULT_SPLITS,
        verify_existing: bool = True,
        flush_seconds: float = 1.0,
    ):
        self.path = Path(out_dir)
        self.q_min = float(q_min)
        self.splits = tuple(splits)
        self.flush_seconds = float(flush_seconds)
        self._lock_fd: int | None = None
        self._closed = False
        for split in self.splits:
            if not _SPLIT_RE.match(split):
                raise DatasetError(f"{self.path}: bad split name {split!r} (use [a-z][a-z0-9_]*)")
        if not (math.isfinite(self.q_min) and 0.0 <= self.q_min < 1.0):
            raise DatasetError(f"{self.path}: q_min must be in [0, 1), got {q_min}")

        if dataclasses.is_dataclass(config) and not isinstance(config, type):
            from vacgrasp_jax.data.config import config_to_dict

            config = config_to_dict(config)
        try:
            self._config_bytes = (
                json.dumps(config, sort_keys=True, indent=2, ensure_ascii=True, allow_nan=False)
                + "\n"
            ).encode()
            self._config = json.loads(self._config_bytes)
            self._metadata = json.loads(canonical_json(dict(metadata or {})))
        except (TypeError, ValueError) as error:
            raise DatasetError(
                f"{self.path}: config/metadata not JSON-serialisable ({error})"
            ) from None

        self._open_folder()
        try:
            self._units: dict[int, UnitInfo] = {}
            self._skipped: dict[str, str] = {}
            self._complete = False
            self._load_existing(verify_existing)
            (self.path / SHARD_DIR).mkdir(exist_ok=True)
            remove_temp_files(self.path / SHARD_DIR)
            if self._read_bytes(CONFIG_NAME) != self._config_bytes:
                atomic_write_bytes(self.path / CONFIG_NAME, self._config_bytes)
            self._written_manifest = self._read_bytes(MANIFEST_NAME)
            self._last_flush = -math.inf
            self.flush()
        except BaseException:
            self._unlock()
            raise

    # --- opening -------------------------------------------------------------------------------

    def _open_folder(self) -> None:
        try:
            path = writable_folder(self.path)
        except FolderError as error:
            raise DatasetError(str(error)) from None
        if fcntl is not None:
            fd = os.open(path, os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise DatasetError(
                    f"{path}: another process is writing this dataset (folder lock held)"
                ) from None
            self._lock_fd = fd
        remove_temp_files(path)

    def _read_bytes(self, name: str) -> bytes | None:
        try:
            return (self.path / name).read_bytes()
        except FileNotFoundError:
            return None

    def _check_config(self) -> None:
        stored = self._read_bytes(CONFIG_NAME)
        if stored is None or stored == self._config_bytes:
            return
        try:
            old = json.loads(stored)
        except ValueError:
            raise DatasetError(f"{self.path / CONFIG_NAME}: unreadable (not JSON)") from None
        if old != self._config:
            raise DatasetError(
                f"{self.path}: holds a dataset made with a different config "
                f"({_first_difference(old, self._config)}); use a new folder"
            )

    def _load_existing(self, verify: bool) -> None:
        path = self.path
        has_manifest = (path / MANIFEST_NAME).exists()
        has_config = (path / CONFIG_NAME).exists()
        if not has_manifest and not has_config:
            others = [p.name for p in path.iterdir() if not (p.name == SHARD_DIR and p.is_dir())]
            shards = path / SHARD_DIR
            if others or (shards.is_dir() and any(shards.iterdir())):
                raise DatasetError(
                    f"{path}: not empty and holds no dataset (no {MANIFEST_NAME}); "
                    "use a new or empty folder"
                )
            return
        self._check_config()
        if not has_manifest:  # killed between config.json and the first manifest
            return
        manifest = _read_manifest(path)
        if not has_config and manifest.get("config_sha256") != _sha256(self._config_bytes):
            raise DatasetError(
                f"{path}: holds a dataset made with a different config ({CONFIG_NAME} is missing "
                "and the manifest's config checksum differs); use a new folder"
            )
        for key, value in (
            ("q_min", self.q_min),
            ("splits", list(self.splits)),
            ("metadata", self._metadata),
        ):
            if manifest.get(key) != value:
                detail = _first_difference(manifest.get(key), value, key)
                raise DatasetError(
                    f"{path}: holds a dataset made with different {key} ({detail}); use a new folder"
                )
        self._skipped = dict(manifest.get("skipped", {}))
        self._complete = bool(manifest.get("complete", False))
        for entry in manifest.get("units", []):
            unit = _unit_from_json(entry)
            try:
                _read_verified(path, unit, check_sha=verify)
            except DatasetError as error:
                warnings.warn(
                    f"{error}; unit {unit.unit} will be rewritten", DatasetWarning, stacklevel=3
                )
                self._complete = False
                continue
            self._units[unit.unit] = unit

    # --- writing -------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise DatasetError(f"{self.path}: the writer is closed")

    def done_units(self) -> frozenset[int]:
        """Ids of the finished units: committed in the manifest with a matching shard."""
        return frozenset(self._units)

    def write_unit(
        self,
        unit_id: int,
        split: str,
        records: Mapping[str, Any],
        *,
        n_dropped: int = 0,
    ) -> UnitInfo:
        """Store one unit's records as its shard (atomically) and commit it to the manifest.

        Writing a unit that is already finished with the same bytes is a no-op; with other bytes it
        is an error (finished shards are never overwritten).

        Args:
          unit_id: the unit id (int >= 0); sets the shard name `<split>-<unit_id:06d>.npz`.
          split: one of the writer's `splits`.
          records: field -> (n, *shape) array for every `SCHEMA` field (see `encode_shard`).
          n_dropped: grasps of the unit with q <= q_min that are not in `records` (counted only).
        Returns:
          the unit's `UnitInfo`.
        Raises:
          DatasetError: bad id, split or records, or a finished unit with different contents.
        """
        self._check_open()
        if isinstance(unit_id, bool) or int(unit_id) != unit_id or unit_id < 0:
            raise DatasetError(f"{self.path}: unit id must be an integer >= 0, got {unit_id!r}")
        unit_id = int(unit_id)
        if split not in self.splits:
            raise DatasetError(
                f"{self.path}: unit {unit_id}: unknown split {split!r}{_suggest(split, self.splits)}; "
                f"splits are {', '.join(self.splits)}"
            )
        if isinstance(n_dropped, bool) or int(n_dropped) != n_dropped or n_dropped < 0:
            raise DatasetError(
                f"{self.path}: unit {unit_id}: n_dropped must be >= 0, got {n_dropped!r}"
            )
        file = _shard_file(unit_id, split)
        data = encode_shard(records, source=f"{self.path / file}")
        q = np.asarray(records["q"], dtype=np.float32)
        info = UnitInfo(
            unit=unit_id,
            split=split,
            file=file,
            records=int(q.shape[0]),
            kept=int(_kept_mask(q, self.q_min).sum()),
            dropped=int(n_dropped),
            bytes=len(data),
            sha256=_sha256(data),
        )
        existing = self._units.get(unit_id)
        if existing is not None:
            if existing == info:
                return existing
            raise DatasetError(
                f"{self.path / file}: unit {unit_id} is already finished with different contents "
                "(is the synthesis deterministic?); finished shards are never overwritten"
            )
        atomic_write_bytes(self.path / file, data)
        self._units[unit_id] = info
        self._complete = False
        if time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush()
        return info

    def skip(self, source: str, error: str | BaseException) -> None:
        """Record an input that was skipped (e.g. a broken mesh file) with its one-line error."""
        self._check_open()
        self._skipped[str(source)] = " ".join(str(error).split())
        self._complete = False

    def manifest(self) -> dict[str, Any]:
        """The manifest as it stands (JSON data; deterministic for the same finished units)."""
        units = [self._units[u] for u in sorted(self._units)]
        by_split = {split: _totals(u for u in units if u.split == split) for split in self.splits}
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "complete": self._complete,
            "config_sha256": _sha256(self._config_bytes),
            "metadata": self._metadata,
            "q_min": self.q_min,
            "schema": _schema_json(),
            "record_bytes": RECORD_BYTES,
            "skipped": dict(sorted(self._skipped.items())),
            "splits": list(self.splits),
            "split_totals": by_split,
            "totals": _totals(units),
            "units": [dataclasses.asdict(u) for u in units],
        }

    def flush(self) -> None:
        """Rewrite the manifest (atomically) if it changed."""
        data = canonical_json(self.manifest())
        if data != self._written_manifest:
            atomic_write_bytes(self.path / MANIFEST_NAME, data)
            self._written_manifest = data
        self._last_flush = time.monotonic()

    def _orphans(self) -> list[str]:
        listed = {u.file for u in self._units.values()}
        folder = self.path / SHARD_DIR
        return sorted(
            f"{SHARD_DIR}/{p.name}"
            for p in folder.iterdir()
            if p.name.endswith(SHARD_SUFFIX) and f"{SHARD_DIR}/{p.name}" not in listed
        )

    def finish(self, expected_units: Collection[int] | None = None) -> dict[str, int]:
        """Mark the dataset complete, write the final manifest and close the writer.

        Args:
          expected_units: the unit ids the run planned; when given, every one must be finished and
            no other may be present. A set or range is only asked for its length and membership
            (plus, when units are missing, iterated up to the first few missing), so a lazy set
            such as `synthesis.UnitPlan.ids` is never listed; other collections are copied.
        Returns:
          the manifest totals.
        Raises:
          DatasetError: planned units are missing or unplanned ones present (the writer stays open).
        """
        self._check_open()
        if expected_units is not None:
            lazy = isinstance(expected_units, (AbstractSet, range))
            expected = expected_units if lazy else {int(u) for u in expected_units}
            extra = sorted(u for u in self._units if u not in expected)
            n_missing = len(expected) - (len(self._units) - len(extra))
            missing: list[int] = []
            if n_missing:
                unfinished = (int(u) for u in expected if int(u) not in self._units)
                missing = list(itertools.islice(unfinished, 8)) if lazy else sorted(unfinished)
            for what, count, ids in (
                ("missing", n_missing, missing),
                ("unplanned", len(extra), extra),
            ):
                if count:
                    shown = ", ".join(map(str, ids[:8])) + (", ..." if count > 8 else "")
                    raise DatasetError(
                        f"{self.path}: cannot finish, {count} {what} unit(s): {shown}"
                    )
        orphans = self._orphans()
        if orphans:
            warnings.warn(
                f"{self.path}: {len(orphans)} shard file(s) not in the manifest are ignored "
                f"({', '.join(orphans[:4])})",
                DatasetWarning,
                stacklevel=2,
            )
        self._complete = True
        self.flush()
        totals = self.manifest()["totals"]
        self.close()
        return totals

    def close(self) -> None:
        """Write the manifest and release the folder; the dataset can be resumed later."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            self._unlock()

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = None

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------
# Reading.


class Dataset:
    """A finished dataset (or one split of it), read shard by shard. Made by `open_dataset`.

    Attributes:
      path: the dataset folder.
      split: the selected split, None for all.
      splits: the dataset's split names.
      units: the selected units' `UnitInfo`, sorted by unit id.
      q_min: the writer's q_min (records with q <= q_min count as discarded).
      config: the resolved config the dataset was made with (config.json).
      metadata: the writer's metadata (e.g. the object list).
      skipped: input -> one-line error of the inputs the synthesis skipped.
      complete: the writer finished the dataset.
    """

    def __init__(self, path: Path, manifest: Mapping[str, Any], config: Any, split: str | None):
        self.path = path
        self.split = split
        self.splits = tuple(manifest["splits"])
        self.q_min = float(manifest["q_min"])
        self.config = config
        self.metadata = manifest.get("metadata", {})
        self.skipped = dict(manifest.get("skipped", {}))
        self.complete = bool(manifest.get("complete", False))
        self.units = tuple(
            u
            for u in (_unit_from_json(e) for e in manifest["units"])
            if split is None or u.split == split
        )
        self._kept_cache: dict[tuple[int, float], int] = {}

    def __len__(self) -> int:
        """Records stored in the selection (all q)."""
        return sum(u.records for u in self.units)

    def __repr__(self) -> str:
        counts = self.counts()
        return (
            f"Dataset({str(self.path)!r}, split={self.split!r}: {counts['units']} units, "
            f"{counts['records']} records, {counts['kept']} kept)"
        )

    def counts(self) -> dict[str, int]:
        """Totals of the selection: units, grasps, records, kept, discarded, dropped, bytes."""
        return _totals(self.units)

    @property
    def bytes_per_record(self) -> float:
        """Measured shard bytes per stored record (headers included); nan when empty."""
        counts = self.counts()
        return counts["bytes"] / counts["records"] if counts["records"] else math.nan

    def load_unit(
        self, unit_id: int, fields: Collection[str] | None = None
    ) -> dict[str, np.ndarray]:
        """One unit's records (checksum verified).

        Raises:
          DatasetError: unit not in the selection, or its shard missing, truncated or corrupted.
        """
        for unit in self.units:
            if unit.unit == unit_id:
                return self._load(unit, fields)
        raise DatasetError(f"{self.path}: no unit {unit_id} in split {self.split!r}")

    def _load(self, unit: UnitInfo, fields: Collection[str] | None) -> dict[str, np.ndarray]:
        data = _read_verified(self.path, unit)
        arrays = decode_shard(data, source=str(self.path / unit.file), fields=fields)
        n = next(iter(arrays.values())).shape[0] if arrays else unit.records
        if n != unit.records:
            raise DatasetError(
                f"{self.path / unit.file}: {n} records, the manifest says {unit.records}"
            )
        return arrays

    def verify(self) -> None:
        """Recompute every selected shard's checksum and decode it against the schema.

        Raises:
          DatasetError: naming each bad shard (missing, truncated, corrupted, wrong schema).
        """
        problems = []
        for unit in self.units:
            try:
                self._load(unit, fields=None)
            except DatasetError as error:
                problems.append(str(error))
        if problems:
            raise DatasetError(
                f"{self.path}: {len(problems)} of {len(self.units)} shards failed verification: "
                + "; ".join(problems)
            )

    def _check_fields(self, fields: Sequence[str] | None) -> tuple[str, ...]:
        if fields is None:
            return tuple(_FIELDS)
        fields = (fields,) if isinstance(fields, str) else tuple(fields)
        if not fields:
            raise DatasetError(f"{self.path}: fields must name at least one field")
        for name in fields:
            if name not in _FIELDS:
                raise DatasetError(
                    f"{self.path}: unknown field {name!r}{_suggest(name, _FIELDS)}; "
                    f"fields are {', '.join(_FIELDS)}"
                )
        return fields

    def n_kept(self, min_q: float | None = Q_MIN) -> int:
        """Records with q > min_q in the selection (all records for None)."""
        return sum(self._unit_kept(u, min_q) for u in self.units)

    def _unit_kept(self, unit: UnitInfo, min_q: float | None) -> int:
        if min_q is None:
            return unit.records
        if float(min_q) == self.q_min:
            return unit.kept
        key = (unit.unit, float(min_q))
        if key not in self._kept_cache:
            q = self._load(unit, fields=("q",))["q"]
            self._kept_cache[key] = int(_kept_mask(q, min_q).sum())
        return self._kept_cache[key]

    def n_batches(
        self, batch_size: int, *, min_q: float | None = Q_MIN, drop_last: bool = False
    ) -> int:
        """Batches per epoch that `iter_batches` yields with these arguments."""
        n = self.n_kept(min_q)
        return n // batch_size if drop_last else math.ceil(n / batch_size)

    def _unit_order(self, shuffle_seed: int | None, epoch: int) -> list[UnitInfo]:
        if shuffle_seed is None:
            return list(self.units)
        rng = np.random.default_rng([shuffle_seed, epoch, 0])
        return [self.units[i] for i in rng.permutation(len(self.units))]

    def iter_batches(
        self,
        batch_size: int,
        *,
        shuffle_seed: int | None = None,
        epoch: int = 0,
        min_q: float | None = Q_MIN,
        fields: Sequence[str] | None = DEFAULT_FIELDS,
        start_batch: int = 0,
        drop_last: bool = False,
        window_shards: int = 4,
    ) -> Iterator[dict[str, np.ndarray]]:
        """Stream batches of records with q > min_q, each exactly once per epoch.

        Order: without `shuffle_seed`, units by id and records as stored. With it, the units are
        permuted by (seed, epoch) and grouped into windows of `window_shards` consecutive units;
        the records of a window are permuted by (seed, epoch, window index). The order depends on
        (shuffle_seed, epoch, min_q, window_shards) only, not on `batch_size` or `start_batch`, so
        `start_batch=k` continues an interrupted epoch with exactly the batches k, k+1, ... it
        would have seen. Skipped windows are not read (unless a custom `min_q` needs their counts).
        At most `window_shards` shards plus one partial batch are in memory.

        Args:
          batch_size: records per batch (the last one may be smaller unless `drop_last`).
          shuffle_seed: seed of the shuffle (int >= 0), None for the stored order.
          epoch: epoch number; each epoch has its own order.
          min_q: keep records with q > min_q; None keeps all (including q <= q_min).
          fields: fields to return (None: all schema fields).
          start_batch: first batch to yield (0-based).
          drop_last: drop a final batch smaller than `batch_size`.
          window_shards: units shuffled together (more mixes better and costs memory).
        Yields:
          field -> (b, *shape) arrays.
        Raises:
          DatasetError: unknown field, bad arguments, or a missing/truncated/corrupted shard
            (raised when the iteration reaches it).
        """
        fields = self._check_fields(fields)
        for name, value, low in (
            ("batch_size", batch_size, 1),
            ("window_shards", window_shards, 1),
            ("start_batch", start_batch, 0),
            ("epoch", epoch, 0),
        ):
            if isinstance(value, bool) or int(value) != value or value < low:
                raise DatasetError(
                    f"iter_batches: {name} must be an integer >= {low}, got {value!r}"
                )
        if shuffle_seed is not None and (int(shuffle_seed) != shuffle_seed or shuffle_seed < 0):
            raise DatasetError(
                f"iter_batches: shuffle_seed must be an integer >= 0, got {shuffle_seed!r}"
            )
        return self._batches(
            int(batch_size),
            shuffle_seed,
            int(epoch),
            min_q,
            fields,
            int(start_batch),
            drop_last,
            int(window_shards),
        )

    def _batches(
        self,
        batch_size: int,
        shuffle_seed: int | None,
        epoch: int,
        min_q: float | None,
        fields: tuple[str, ...],
        start_batch: int,
        drop_last: bool,
        window_shards: int,
    ) -> Iterator[dict[str, np.ndarray]]:
        order = self._unit_order(shuffle_seed, epoch)
        windows = [order[i : i + window_shards] for i in range(0, len(order), window_shards)]
        skip = start_batch * batch_size
        load_fields = tuple(dict.fromkeys((*fields, "q")))
        pending: dict[str, np.ndarray] | None = None
        for index, window in enumerate(windows):
            count = sum(self._unit_kept(u, min_q) for u in window)
            if skip >= count:
                skip -= count
                continue
            parts = []
            for unit in window:
                arrays = self._load(unit, load_fields)
                keep = _kept_mask(arrays["q"], min_q)
                parts.append({name: arrays[name][keep] for name in fields})
            block = {name: np.concatenate([p[name] for p in parts]) for name in fields}
            if len(block[fields[0]]) != count:
                raise DatasetError(
                    f"{self.path}: units {[u.unit for u in window]} hold "
                    f"{len(block[fields[0]])} records with q > {min_q}, the manifest says {count}"
                )
            if shuffle_seed is not None:
                rng = np.random.default_rng([shuffle_seed, epoch, 1, index])
                permutation = rng.permutation(count)
                block = {name: value[permutation] for name, value in block.items()}
            if skip:
                block = {name: value[skip:] for name, value in block.items()}
                skip = 0
            if pending is not None:
                block = {name: np.concatenate([pending[name], block[name]]) for name in fields}
            n = len(block[fields[0]])
            start = 0
            while n - start >= batch_size:
                yield {name: value[start : start + batch_size] for name, value in block.items()}
                start += batch_size
            pending = {name: value[start:] for name, value in block.items()} if start < n else None
        if pending is not None and not drop_last:
            yield pending


def open_dataset(
    path: str | Path, split: str | None = None, *, allow_incomplete: bool = False
) -> Dataset:
    """Open a dataset folder for reading (manifest and config only; shards are read on demand).

    Args:
      path: the dataset folder.
      split: a split name ("train", "test", ...) or None for all units.
      allow_incomplete: read a dataset whose writer has not finished (what is committed so far).
    Raises:
      DatasetError: not a dataset, another format version or schema, unknown split, config.json
        missing or not matching the manifest, or an unfinished dataset without `allow_incomplete`.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: dataset folder not found")
    manifest = _read_manifest(folder)
    try:
        config_bytes = (folder / CONFIG_NAME).read_bytes()
    except OSError as error:
        raise DatasetError(
            f"{folder / CONFIG_NAME}: unreadable ({error.strerror or error})"
        ) from None
    if _sha256(config_bytes) != manifest.get("config_sha256"):
        raise DatasetError(f"{folder / CONFIG_NAME}: does not match the manifest's config checksum")
    splits = manifest.get("splits", [])
    if split is not None and split not in splits:
        raise DatasetError(
            f"{folder}: no split {split!r}{_suggest(split, splits)}; splits are {', '.join(splits)}"
        )
    if not manifest.get("complete", False) and not allow_incomplete:
        raise DatasetError(
            f"{folder}: the dataset is not finished ({len(manifest.get('units', []))} units so far); "
            "resume the synthesis, or pass allow_incomplete=True"
        )
    return Dataset(folder, manifest, json.loads(config_bytes), split)
