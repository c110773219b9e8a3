"""A zstd codec for the sample store that inflates no chunk past what its shape can hold.

zarr's own zstd codec allocates whatever a frame's header claims: a 61 KB chunk can claim 1e9
bytes, and a frame that states no size is inflated as a stream, without any bound. A chunk of the
store always decodes to exactly ``prod(chunk shape) * itemsize`` bytes, so this codec reads the
frame's content size from its header and refuses a frame that states none or more than that,
before anything is allocated. It is what ``zstd`` means in every store the package opens
(:func:`use_bounded_zstd`, called by :mod:`datasets.shards`); the bytes on disk are plain zstd.
"""

from __future__ import annotations

import math

import numpy as np
from zarr.codecs import ZstdCodec

_MAGIC = 0xFD2FB528
#: Bytes of the Frame_Content_Size field by its flag (RFC 8878, 3.1.1.1.1).
_FCS_BYTES = (0, 2, 4, 8)


class ChunkSizeError(ValueError):
    """A chunk's zstd frame claims more bytes than its chunk holds, or no size at all."""


def frame_content_size(head: bytes) -> int | None:
    """The content size a zstd frame's header states, or None where it states none.

    :param head: the frame's first bytes (18 suffice).
    :raises ChunkSizeError: for bytes that do not start a zstd frame.
    """
    if len(head) < 5 or int.from_bytes(head[:4], "little") != _MAGIC:
        raise ChunkSizeError("not a zstd frame (bad magic number)")
    descriptor = head[4]
    single_segment = bool(descriptor & 0x20)
    fcs_flag = descriptor >> 6
    fcs_bytes = 1 if (fcs_flag == 0 and single_segment) else _FCS_BYTES[fcs_flag]
    if fcs_bytes == 0:
        return None
    start = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[descriptor & 0x03]
    field = head[start : start + fcs_bytes]
    if len(field) < fcs_bytes:
        raise ChunkSizeError("a zstd frame header cut short")
    return int.from_bytes(field, "little") + (256 if fcs_bytes == 2 else 0)


class BoundedZstdCodec(ZstdCodec):
    """``ZstdCodec`` that checks a frame's stated size against the chunk before inflating it."""

    async def _decode_single(self, chunk_bytes, chunk_spec):
        limit = math.prod(chunk_spec.shape) * np.dtype(chunk_spec.dtype.to_native_dtype()).itemsize
        head = bytes(chunk_bytes.as_numpy_array()[:18])
        size = frame_content_size(head)
        if size is None or size > limit:
            said = "states no size" if size is None else f"claims {size} bytes"
            raise ChunkSizeError(f"a zstd chunk {said}; its chunk holds {limit}: refused before inflating it")
        return await super()._decode_single(chunk_bytes, chunk_spec)


def use_bounded_zstd() -> None:
    """Make ``zstd`` in every zarr array opened from now on mean :class:`BoundedZstdCodec`."""
    import zarr
    from zarr.registry import register_codec

    register_codec("zstd", BoundedZstdCodec)
    zarr.config.set({"codecs.zstd": f"{BoundedZstdCodec.__module__}.{BoundedZstdCodec.__qualname__}"})
