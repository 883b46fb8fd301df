"""Dense and sparse voxel forms and a compact, checksummed binary serialisation.

A blob is a fixed header (magic ``RVOX``, format version, element kind, compression flag, rank, dims,
payload length, CRC-32 of the payload) followed by the payload: boolean arrays as packed bits
(little-endian bit order), uint8 arrays as bytes, then optionally zlib-compressed. Damaged, truncated
or foreign blobs are refused with a ``ValueError`` that says what is wrong.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

MAGIC = b"RVOX"
FORMAT_VERSION = 1
_HEADER = struct.Struct("<4sBBBB")  # magic, version, kind, compressed, ndim
_TRAILER = struct.Struct("<QI")  # payload length, crc32
_KIND_BITS, _KIND_BYTES = 0, 1
_MAX_NDIM = 8


def pack_voxels(array: np.ndarray, *, compress: bool = True) -> bytes:
    """Serialise a boolean or uint8 array of any shape (up to 8 dimensions) to bytes."""
    array = np.asarray(array)
    if array.dtype == bool:
        kind, payload = _KIND_BITS, np.packbits(array.ravel(), bitorder="little").tobytes()
    elif array.dtype == np.uint8:
        kind, payload = _KIND_BYTES, np.ascontiguousarray(array).tobytes()
    else:
        raise ValueError(f"pack_voxels takes bool or uint8 arrays, got {array.dtype}")
    if not 1 <= array.ndim <= _MAX_NDIM:
        raise ValueError(f"pack_voxels takes 1 to {_MAX_NDIM} dimensions, got {array.ndim}")
    if compress:
        payload = zlib.compress(payload, level=6)
    header = _HEADER.pack(MAGIC, FORMAT_VERSION, kind, int(compress), array.ndim)
    dims = struct.pack(f"<{array.ndim}I", *array.shape)
    return header + dims + _TRAILER.pack(len(payload), zlib.crc32(payload)) + payload


def unpack_voxels(blob: bytes) -> np.ndarray:
    """Inverse of :func:`pack_voxels`; bit-exact."""
    blob = bytes(blob)
    if len(blob) < _HEADER.size:
        raise ValueError(f"voxel blob too short: {len(blob)} bytes, a header needs {_HEADER.size}")
    magic, version, kind, compressed, ndim = _HEADER.unpack_from(blob)
    if magic != MAGIC:
        raise ValueError(f"not a relvox voxel blob: magic {magic!r}, expected {MAGIC!r}")
    if version != FORMAT_VERSION:
        raise ValueError(f"voxel blob format version {version} is not supported (this relvox reads {FORMAT_VERSION})")
    if kind not in (_KIND_BITS, _KIND_BYTES) or compressed not in (0, 1) or not 1 <= ndim <= _MAX_NDIM:
        raise ValueError(f"corrupt voxel blob header: kind={kind} compressed={compressed} ndim={ndim}")
    offset = _HEADER.size
    header_end = offset + 4 * ndim + _TRAILER.size
    if len(blob) < header_end:
        raise ValueError(f"voxel blob truncated inside its header ({len(blob)} of {header_end} bytes)")
    shape = struct.unpack_from(f"<{ndim}I", blob, offset)
    length, crc = _TRAILER.unpack_from(blob, offset + 4 * ndim)
    payload = blob[header_end:]
    if len(payload) != length:
        state = "truncated" if len(payload) < length else "has trailing bytes"
        raise ValueError(f"voxel blob {state}: payload is {len(payload)} bytes, header says {length}")
    if zlib.crc32(payload) != crc:
        raise ValueError("voxel blob is damaged: payload checksum (CRC-32) does not match")
    if compressed:
        try:
            payload = zlib.decompress(payload)
        except zlib.error as error:
            raise ValueError(f"voxel blob is damaged: {error}") from None
    count = int(np.prod(shape))
    if kind == _KIND_BITS:
        expected = (count + 7) // 8
        if len(payload) != expected:
            raise ValueError(f"voxel blob payload holds {len(payload)} bytes, shape {shape} needs {expected}")
        bits = np.unpackbits(np.frombuffer(payload, dtype=np.uint8), count=count, bitorder="little")
        return bits.astype(bool).reshape(shape)
    if len(payload) != count:
        raise ValueError(f"voxel blob payload holds {len(payload)} bytes, shape {shape} needs {count}")
    return np.frombuffer(payload, dtype=np.uint8).reshape(shape).copy()


@dataclass(frozen=True)
class SparseVoxels:
    """The occupied entries of a dense array.

    Attributes:
        shape: shape of the dense array, e.g. (C, L, W, H).
        indices: (N, ndim) int32 indices of the non-zero entries, in C order.
        values: (N,) uint8 values for uint8 arrays; None for boolean arrays (all True).
    """

    shape: tuple[int, ...]
    indices: np.ndarray
    values: np.ndarray | None = None

    def __post_init__(self) -> None:
        indices = np.asarray(self.indices)
        if indices.ndim != 2 or indices.shape[1] != len(self.shape):
            raise ValueError(f"sparse.indices must have shape (N, {len(self.shape)}), got {indices.shape}")
        if len(indices) and (indices.min() < 0 or np.any(indices.max(axis=0) >= np.array(self.shape))):
            raise ValueError(f"sparse.indices fall outside the shape {self.shape}")
        if self.values is not None and np.shape(self.values) != (len(indices),):
            raise ValueError(f"sparse.values must have shape ({len(indices)},), got {np.shape(self.values)}")


def to_sparse(dense: np.ndarray) -> SparseVoxels:
    """The sparse form of a boolean or uint8 array (zeros are dropped)."""
    dense = np.asarray(dense)
    if dense.dtype not in (np.dtype(bool), np.dtype(np.uint8)):
        raise ValueError(f"to_sparse takes bool or uint8 arrays, got {dense.dtype}")
    indices = np.argwhere(dense).astype(np.int32)
    values = None if dense.dtype == bool else dense[tuple(indices.T)].astype(np.uint8)
    return SparseVoxels(tuple(dense.shape), indices, values)


def to_dense(sparse: SparseVoxels) -> np.ndarray:
    """Inverse of :func:`to_sparse`."""
    dtype = bool if sparse.values is None else np.uint8
    dense = np.zeros(sparse.shape, dtype=dtype)
    dense[tuple(np.asarray(sparse.indices, dtype=np.int64).T)] = True if sparse.values is None else sparse.values
    return dense
