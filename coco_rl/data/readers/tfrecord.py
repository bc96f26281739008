"""TFRecord files and ``tf.train.Example`` protos, read and written without TensorFlow.

A TFRecord file is a sequence of records, each framed as::

    uint64 length            (little-endian)
    uint32 masked_crc32c(length bytes)
    byte   data[length]
    uint32 masked_crc32c(data)

with ``masked_crc32c(x) = ((c >> 15 | c << 17) + 0xa282ead8) mod 2**32`` for
``c = crc32c(x)`` (CRC-32C, Castagnoli polynomial). Both CRCs are checked on reading.

A record of an image dataset is usually a serialized ``tf.train.Example``::

    message Example   { Features features = 1; }
    message Features  { map<string, Feature> feature = 1; }
    message Feature   { oneof kind { BytesList bytes_list = 1; FloatList float_list = 2;
                                     Int64List int64_list = 3; } }
    message BytesList { repeated bytes value = 1; }
    message FloatList { repeated float value = 1 [packed = true]; }
    message Int64List { repeated int64 value = 1 [packed = true]; }

:func:`parse_example` decodes it into ``{key: list[bytes] | float32 array | int64 array}``
(packed and unpacked repeated fields both). A ``tf.train.SequenceExample`` keeps its context
``Features`` in field 1 too, so :func:`parse_example` reads its context (the BAIR
``softmotion30_44k`` records are read that way by TFDS).

**Libraries.** CRC-32C comes from the ``crc32c`` package (a C extension using the CPU's
CRC instruction, no dependencies, an 80 kB wheel): on a 0.75 MB BAIR-sized record it takes
0.2 ms against 58 ms for the numpy table implementation it replaced (12-byte header: 2.4 vs
23 us). The framing and the ``Example`` parsing stay ours, measured against the ``tfrecord``
package (1.14.6): its reader reads both CRCs and never compares them (a file with one
flipped image byte was read, 20 records out of 20, without an error; ours raises
``FormatError`` naming the file and record), its errors name neither the file nor the
record, and its ``Example`` parsing is protobuf's generated ``example_pb2``, which brings
``protobuf`` (2.7 MB) for three feature kinds. protobuf parses a 742 kB record in 1.0 ms,
ours in 6.2 ms; for BAIR's 43k training records that is about 4 minutes once, at
conversion time.

Examples:
    >>> hex(crc32c(b"123456789"))
    '0xe3069283'
    >>> rec = encode_example({"a": b"xyz", "b": [1.5, 2.0], "c": [-3]})
    >>> ex = parse_example(rec)
    >>> ex["a"], ex["b"].tolist(), ex["c"].tolist()
    ([b'xyz'], [1.5, 2.0], [-3])
"""

from __future__ import annotations

import functools
import gzip
import os
import struct
from typing import BinaryIO, Iterable, Iterator, Mapping

import numpy as np

from ._common import FormatError, where

__all__ = ["crc32c", "masked_crc32c", "iter_records", "parse_example", "read_examples",
           "encode_example", "frame_record", "write_tfrecord"]

# ----------------------------------------------------------------------------- CRC-32C


@functools.lru_cache(maxsize=None)
def _crc32c_package():
    # imported on first use, so the other readers (RoboNet, VP2, npz) work without it
    try:
        import crc32c as package
    except ImportError as err:
        raise ImportError("TFRecord CRCs need the crc32c package, a dependency of coco_rl: pip install crc32c") from err
    return package


def crc32c(data: bytes | bytearray | memoryview) -> int:
    """CRC-32C (Castagnoli) of ``data``, as used by TFRecord, iSCSI and ext4."""
    return _crc32c_package().crc32c(data)


def masked_crc32c(data: bytes | bytearray | memoryview) -> int:
    """TFRecord's masked CRC: rotate right by 15 and add ``0xa282ead8``."""
    c = crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


# ----------------------------------------------------------------------------- framing

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")


def _open(path: str | os.PathLike) -> BinaryIO:
    f = open(path, "rb")
    magic = f.read(2)
    f.seek(0)
    if magic == b"\x1f\x8b":  # TFRecordOptions(compression_type="GZIP")
        return gzip.GzipFile(fileobj=f, mode="rb")
    return f


def _read_exact(f: BinaryIO, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        chunk = f.read(n - got)
        if not chunk:
            break
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def iter_records(path: str | os.PathLike, *, verify: bool = True) -> Iterator[bytes]:
    """The records of a TFRecord file (GZIP-compressed files are detected and read too).

    Args:
        path: the ``.tfrecord(s)`` file.
        verify: check both CRCs of every record.

    Raises:
        FormatError: a truncated record or a CRC mismatch (naming the file and record index).
    """
    with _open(path) as f:
        index = 0
        while True:
            try:
                header = _read_exact(f, _HEADER.size)
            except (OSError, EOFError) as e:
                raise FormatError(f"{where(path, index)}: cannot read ({e})") from e
            if not header:
                return
            if len(header) < _HEADER.size:
                raise FormatError(f"{where(path, index)}: truncated file: {len(header)} bytes of a "
                                  f"{_HEADER.size}-byte record header")
            length, length_crc = _HEADER.unpack(header)
            if verify and masked_crc32c(header[:8]) != length_crc:
                raise FormatError(f"{where(path, index)}: length CRC mismatch (stored {length_crc:#010x}, "
                                  f"computed {masked_crc32c(header[:8]):#010x}); the file is corrupt or not a TFRecord")
            try:
                body = _read_exact(f, length + _FOOTER.size) if length < 1 << 34 else b""
            except (OSError, EOFError) as e:
                raise FormatError(f"{where(path, index)}: cannot read ({e})") from e
            if len(body) < length + _FOOTER.size:
                raise FormatError(f"{where(path, index)}: truncated file: the record announces {length} bytes "
                                  f"(+4 CRC bytes), only {len(body)} remain")
            data = body[:length]
            if verify:
                (data_crc,) = _FOOTER.unpack(body[length:])
                if masked_crc32c(data) != data_crc:
                    raise FormatError(f"{where(path, index)}: data CRC mismatch (stored {data_crc:#010x}, "
                                      f"computed {masked_crc32c(data):#010x}); the record is corrupt")
            yield data
            index += 1


def frame_record(data: bytes) -> bytes:
    """One record in TFRecord framing (length, masked CRC of length, data, masked CRC of data)."""
    length = struct.pack("<Q", len(data))
    return length + struct.pack("<I", masked_crc32c(length)) + bytes(data) + struct.pack("<I", masked_crc32c(data))


def write_tfrecord(path: str | os.PathLike, records: Iterable[bytes | Mapping]) -> int:
    """Write records (bytes, or feature mappings encoded with :func:`encode_example`) to ``path``
    in exact TFRecord framing (uncompressed). Returns the number of records."""
    n = 0
    with open(path, "wb") as f:
        for rec in records:
            f.write(frame_record(encode_example(rec) if isinstance(rec, Mapping) else rec))
            n += 1
    return n


# ----------------------------------------------------------------------------- protobuf

def _varint(buf, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= end:
            raise ValueError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            raise ValueError("varint longer than 10 bytes")


def _fields(buf, pos: int, end: int) -> Iterator[tuple[int, int, object]]:
    """``(field number, wire type, value)`` of a message in ``buf[pos:end]``; length-delimited
    values come as ``(start, stop)`` offsets."""
    while pos < end:
        key, pos = _varint(buf, pos, end)
        field, wire = key >> 3, key & 7
        if field == 0:
            raise ValueError("field number 0")
        if wire == 0:
            value, pos = _varint(buf, pos, end)
        elif wire == 1:
            if pos + 8 > end:
                raise ValueError("truncated 64-bit field")
            value, pos = bytes(buf[pos:pos + 8]), pos + 8
        elif wire == 2:
            n, pos = _varint(buf, pos, end)
            if pos + n > end:
                raise ValueError(f"length-delimited field {field} runs past the end of its message")
            value, pos = (pos, pos + n), pos + n
        elif wire == 5:
            if pos + 4 > end:
                raise ValueError("truncated 32-bit field")
            value, pos = bytes(buf[pos:pos + 4]), pos + 4
        else:
            raise ValueError(f"unsupported wire type {wire} (field {field})")
        yield field, wire, value


def _to_int64(v: int) -> int:
    v &= (1 << 64) - 1
    return v - (1 << 64) if v >= 1 << 63 else v


def _parse_feature(buf, start: int, end: int):
    kind = None
    for field, wire, value in _fields(buf, start, end):
        if field not in (1, 2, 3) or wire != 2:
            continue  # unknown fields are skipped, as protobuf does
        s, e = value
        if field == 1:
            out = []
            for f2, w2, v2 in _fields(buf, s, e):
                if f2 == 1:
                    if w2 != 2:
                        raise ValueError(f"BytesList value with wire type {w2}")
                    out.append(bytes(buf[v2[0]:v2[1]]))
            kind = out
        elif field == 2:
            vals: list[np.ndarray] = []
            for f2, w2, v2 in _fields(buf, s, e):
                if f2 != 1:
                    continue
                if w2 == 2:  # packed
                    if (v2[1] - v2[0]) % 4:
                        raise ValueError("packed FloatList length is not a multiple of 4")
                    vals.append(np.frombuffer(buf, dtype="<f4", count=(v2[1] - v2[0]) // 4, offset=v2[0]))
                elif w2 == 5:
                    vals.append(np.frombuffer(v2, dtype="<f4"))
                else:
                    raise ValueError(f"FloatList value with wire type {w2}")
            kind = np.concatenate(vals).astype(np.float32) if vals else np.zeros(0, np.float32)
        else:
            ints: list[int] = []
            for f2, w2, v2 in _fields(buf, s, e):
                if f2 != 1:
                    continue
                if w2 == 2:  # packed
                    p, q = v2
                    while p < q:
                        v, p = _varint(buf, p, q)
                        ints.append(_to_int64(v))
                elif w2 == 0:
                    ints.append(_to_int64(v2))
                else:
                    raise ValueError(f"Int64List value with wire type {w2}")
            kind = np.array(ints, dtype=np.int64)
    return kind


def parse_example(data: bytes | memoryview) -> dict[str, list[bytes] | np.ndarray | None]:
    """Decode a serialized ``tf.train.Example`` (or a ``SequenceExample``'s context).

    Returns:
        ``{key: value}`` with ``list[bytes]`` for a ``bytes_list``, a float32 array for a
        ``float_list``, an int64 array for an ``int64_list`` and ``None`` for a feature with no
        kind set.

    Raises:
        ValueError: the bytes are not a well-formed ``Example``.
    """
    buf = memoryview(data).cast("B") if not isinstance(data, (bytes, bytearray)) else data
    out: dict = {}
    for field, wire, value in _fields(buf, 0, len(buf)):
        if field != 1 or wire != 2:
            continue
        for f2, w2, v2 in _fields(buf, *value):  # Features
            if f2 != 1 or w2 != 2:
                continue
            key, feat = None, (0, 0)
            for f3, w3, v3 in _fields(buf, *v2):  # map entry
                if f3 == 1 and w3 == 2:
                    try:
                        key = bytes(buf[v3[0]:v3[1]]).decode("utf-8")
                    except UnicodeDecodeError as e:
                        raise ValueError(f"feature key is not UTF-8: {e}") from e
                elif f3 == 2 and w3 == 2:
                    feat = v3
            if key is None:
                key = ""
            out[key] = _parse_feature(buf, *feat)
    return out


def read_examples(path: str | os.PathLike, *, verify: bool = True) -> Iterator[dict]:
    """The parsed ``tf.train.Example`` records of a TFRecord file.

    Raises:
        FormatError: framing/CRC errors, or a record that is not an ``Example`` (naming the
            file and the record index).
    """
    for i, rec in enumerate(iter_records(path, verify=verify)):
        try:
            yield parse_example(rec)
        except ValueError as e:
            raise FormatError(f"{where(path, i)}: not a valid tf.train.Example ({e})") from e


def _key(field: int, wire: int) -> bytes:
    return _enc_varint(field << 3 | wire)


def _enc_varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _len_delim(field: int, payload: bytes) -> bytes:
    return _key(field, 2) + _enc_varint(len(payload)) + payload


def _encode_feature(value, packed: bool) -> bytes:
    if isinstance(value, (bytes, bytearray, memoryview, str)):
        value = [value]
    if isinstance(value, np.ndarray):
        arr = value.reshape(-1)
        if arr.dtype.kind == "f":
            kind = "float"
        elif arr.dtype.kind in "iub":
            kind = "int"
        elif arr.dtype.kind in "SO":
            kind, value = "bytes", list(arr)
        else:
            raise TypeError(f"cannot encode an array of dtype {arr.dtype}")
    else:
        value = list(value)
        if all(isinstance(v, (bytes, bytearray, memoryview, str)) for v in value) and value:
            kind = "bytes"
        elif all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value):
            kind = "int"
        else:
            kind = "float"
        arr = np.asarray(value) if kind != "bytes" else None
    if kind == "bytes":
        body = b"".join(_len_delim(1, v.encode() if isinstance(v, str) else bytes(v)) for v in value)
        return _len_delim(1, body)
    if kind == "float":
        floats = np.asarray(arr, dtype="<f4")
        if packed:
            body = _len_delim(1, floats.tobytes()) if floats.size else b""
        else:
            body = b"".join(_key(1, 5) + f.tobytes() for f in floats)
        return _len_delim(2, body)
    ints = [int(v) for v in np.asarray(arr, dtype=np.int64)]
    if packed:
        body = _len_delim(1, b"".join(_enc_varint(v) for v in ints)) if ints else b""
    else:
        body = b"".join(_key(1, 0) + _enc_varint(v) for v in ints)
    return _len_delim(3, body)


def encode_example(features: Mapping[str, object], *, packed: bool = True) -> bytes:
    """Serialize ``{key: value}`` as a ``tf.train.Example``.

    Values: ``bytes``/``str`` or a list of them -> ``bytes_list``; float arrays/lists ->
    ``float_list``; integer arrays/lists -> ``int64_list``. ``packed=False`` writes repeated
    numbers unpacked (valid protobuf that TensorFlow also reads).
    """
    entries = b"".join(
        _len_delim(1, _len_delim(1, str(k).encode("utf-8")) + _len_delim(2, _encode_feature(v, packed)))
        for k, v in features.items()
    )
    return _len_delim(1, entries)
