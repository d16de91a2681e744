"""The ``.npz`` files of the project (episodes, lifted clouds, predictions): written atomically without pickle,
read with every member's declared size, dtype and axes checked before anything is decompressed."""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import numpy as np

from ..utils import BadInput, _no_duplicates, atomic_path, check_memory, cut

DEFLATE_LEVEL = 1  # zlib level of the members: an episode writes in about half the time of numpy's default (6)
                   # for about 10 % more bytes (0.13 against 0.26 s, 2.5 against 2.2 MB at 160 x 160)


def save_npz(path: str | os.PathLike, meta: dict, arrays: dict) -> Path:
    """Write ``arrays`` plus the JSON-able ``meta`` (stored as ``meta_json``) to a
    compressed ``.npz``, atomically. The format of episodes and point clouds: what
    ``np.savez_compressed`` writes (one ``<name>.npy`` member per array, deflated), at
    :data:`DEFLATE_LEVEL`; ``np.load`` reads it."""
    import zipfile

    members = {"meta_json": np.array(json.dumps(meta)), **arrays}
    with atomic_path(path) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=DEFLATE_LEVEL) as zf:
            for name, a in members.items():
                with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(a), allow_pickle=False)
    return Path(path)


NPZ_MAX_MEMBERS = 64        # arrays in one .npz (an episode holds 18): more is not a file of the project
NPY_MAX_HEADER = 10_000     # bytes of one array's .npy header (numpy's own bound)
META_MAX_CHARS = 1_000_000  # characters of the metadata JSON (``meta_json``)
DEFLATE_MAX_RATIO = 1_040   # deflate expands a stream at most 1,032 times (a 258-byte match in 2 bits)


def _npz_errors() -> tuple:
    """What reading a damaged ``.npz`` raises: zip and deflate errors, a cut stream, a bad ``.npy`` header
    (numpy re-reads a header that does not parse with ``tokenize``: ``{`` alone raises its TokenError)."""
    import struct
    import tokenize
    import zipfile
    import zlib

    return (zipfile.BadZipFile, zlib.error, struct.error, OSError, EOFError, ValueError, RuntimeError,
            NotImplementedError, OverflowError, RecursionError, KeyError, tokenize.TokenError, SyntaxError)


def _npy_header(zf, info) -> tuple[tuple, np.dtype, int]:
    """(shape, dtype, data offset) that the ``.npy`` header of zip member ``info`` declares; only the
    header is decompressed."""
    fmt = np.lib.format
    with zf.open(info) as fp:
        version = fmt.read_magic(fp)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f".npy format version {version} is not one numpy writes for these arrays")
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, _, dtype = read(fp, max_header_size=NPY_MAX_HEADER)
        return tuple(shape), dtype, fp.tell()


def _zip_entries(zf) -> int | None:
    """How many members the end record of the open zip ``zf`` declares (None where it cannot be read).
    ``zipfile`` itself never compares it with the directory: one damaged comment length there hides the
    members after it (an episode would load without its actions)."""
    import struct
    import zipfile

    end_record = getattr(zipfile, "_EndRecData", None)   # zipfile's own reader of it (zip64 too)
    if end_record is None or zf.fp is None:
        return None
    try:
        record = end_record(zf.fp)
    except (OSError, ValueError, struct.error, zipfile.BadZipFile):
        return None
    return None if record is None else record[getattr(zipfile, "_ECD_ENTRIES_TOTAL", 4)]


def _npz_members(zf, error, where: str) -> dict:
    """``{name: (shape, dtype, zip info)}`` of every array in the open zip ``zf``, from the headers alone:
    each a ``.npy`` member, named once, without Python objects, whose declared shape fills exactly the
    uncompressed size the zip declares for it; as many as the zip's end record declares."""
    infos = zf.infolist()
    if len(infos) > NPZ_MAX_MEMBERS:
        raise error(f"{where} holds {len(infos)} arrays (at most {NPZ_MAX_MEMBERS})")
    declared = _zip_entries(zf)
    if declared is not None and declared != len(infos):
        raise error(f"{where}: its zip directory lists {len(infos)} arrays but its end record declares {declared}")
    members = {}
    for info in infos:
        name = info.filename[:-4] if info.filename.endswith(".npy") else None
        if name is None or name in members:
            raise error(f"{where}: member {info.filename[:100]!r} is not an array of its own (.npy, once)")
        shape, dtype, offset = _npy_header(zf, info)
        if dtype.hasobject:
            raise error(f"{where}: field {name!r} holds Python objects (pickled data is never read)")
        if offset + math.prod(shape) * dtype.itemsize != info.file_size:
            raise error(f"{where}: field {name!r} declares shape {shape} {dtype} but the zip declares "
                        f"{info.file_size:,} bytes for it")
        members[name] = (shape, dtype, info)
    return members


def _check_stream(name: str, info, where: str, error) -> None:
    """The member ``info`` is stored or deflated (as numpy writes them) and its compressed bytes can hold
    the uncompressed size the zip declares: else ``error``. (numpy reserves the declared size before it
    reads: a 50 KB stream declared as 3 GB, within the memory budget, would reserve 3 GB.)"""
    import zipfile

    limit = {zipfile.ZIP_STORED: info.compress_size,
             zipfile.ZIP_DEFLATED: DEFLATE_MAX_RATIO * info.compress_size + 1_024}.get(info.compress_type, -1)
    if info.file_size > limit:
        raise error(f"{where}: field {name!r}: the zip declares {info.file_size:,} bytes from {info.compress_size:,} "
                    f"compressed (method {info.compress_type}), more than these can hold")


def _check_member(name: str, shape: tuple, dtype, rule, where: str, error) -> None:
    """``rule`` = (dtype kinds, number of axes) of an array field, checked against its header."""
    kinds, ndim = rule
    if dtype.kind not in kinds or len(shape) != ndim:
        raise error(f"{where}: field {name!r} is {dtype} with shape {shape}, expected {ndim} axes of "
                    f"dtype kind {'/'.join(kinds)}")


def load_npz(path: str | os.PathLike, error: type[Exception], what: str, arrays: dict | None = None,
             only=None) -> tuple[dict, dict]:
    """Read a file written by :func:`save_npz`: ``(arrays, meta)``. A missing, truncated or corrupt file
    raises ``error`` with a message naming ``what`` it should be.

    Nothing is decompressed before every member's ``.npy`` header has been read and checked: its declared
    shape must fill the size the zip declares, ``arrays`` (``{name: (dtype kinds, number of axes)}``) gives
    the dtype and axes of the fields a file of this kind may hold, the members read must fit the memory
    budget (:func:`check_memory`) and their compressed bytes the size declared (:func:`_check_stream`).
    ``only``: read just these fields (those the file holds) and the metadata."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise error(f"{what} file not found: {path}")
    where = f"{what} file {path}"
    try:
        with zipfile.ZipFile(path) as zf:
            members = _npz_members(zf, error, where)
            wanted = [k for k in members if only is None or k in only or k == "meta_json"]
            for name in wanted:
                rule = ("U", 0) if name == "meta_json" else (arrays or {}).get(name)
                if rule is not None:
                    _check_member(name, *members[name][:2], rule, where, error)
            if "meta_json" in members and math.prod(members["meta_json"][0]) * members["meta_json"][1].itemsize \
                    > 4 * META_MAX_CHARS:
                raise error(f"{where} has metadata of more than {META_MAX_CHARS:,} characters")
            try:
                check_memory(where, sum(members[k][2].file_size for k in wanted))
            except BadInput as exc:
                raise error(str(exc)) from None
            data = {}
            for name in wanted:
                _check_stream(name, members[name][2], where, error)
                with zf.open(members[name][2]) as fp:
                    data[name] = np.lib.format.read_array(fp, allow_pickle=False, max_header_size=NPY_MAX_HEADER)
    except error:
        raise
    except _npz_errors() as exc:
        raise error(f"{where} is corrupt or truncated ({str(exc)[:300]})") from exc
    if "meta_json" not in data:
        raise error(f"{where} has no metadata (not a {what} file?)")
    try:
        meta = json.loads(str(data.pop("meta_json")), object_pairs_hook=_no_duplicates)
    except (ValueError, RecursionError) as exc:
        raise error(f"{where} has corrupt metadata ({str(exc)[:300]})") from exc
    if not isinstance(meta, dict):
        raise error(f"{where} has corrupt metadata (not a JSON object)")
    return data, meta


def array_shapes(path: str | os.PathLike, error: type[Exception], what: str) -> dict:
    """``{name: shape}`` of every array of a file written by :func:`save_npz`, from the headers alone
    (nothing decompressed)."""
    import zipfile

    where = f"{what} file {path}"
    try:
        with zipfile.ZipFile(path) as zf:
            return {k: tuple(v[0]) for k, v in _npz_members(zf, error, where).items()}
    except error:
        raise
    except (FileNotFoundError, *_npz_errors()) as exc:
        raise error(f"{where} is missing, corrupt or truncated ({str(exc)[:300]})") from exc


def build_checked(cls, data: dict, meta: dict, error: type[Exception], what: str, path):
    """``cls(**data, **meta).validate()`` for a file read by :func:`load_npz`: unexpected or
    duplicated fields, wrong types and failed validation all raise ``error`` naming the file."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted((set(data) | set(meta)) - known) + sorted(set(data) & set(meta))
    if unknown:
        raise error(f"{what} file {path} has unexpected or duplicated fields {cut(unknown)}")
    try:
        return cls(**data, **meta).validate()
    except error as exc:
        raise error(f"{what} file {path}: {exc}") from exc
    except (TypeError, ValueError, AttributeError, IndexError) as exc:  # missing fields, wrong types inside the file
        raise error(f"{what} file {path} holds a missing field or one of the wrong type ({exc})") from exc
