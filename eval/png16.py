"""A small PNG reader and writer for 8- and 16-bit images, with no dependency beyond numpy, numba and zlib.

Written for DSEC's optical-flow ground truth: 16-bit, 3-channel PNGs whose red and green samples are
``flow_x * 128 + 2**15`` and ``flow_y * 128 + 2**15`` and whose blue sample is the valid flag (0/1). OpenCV
and imageio read those; Pillow does not (it turns 48-bit RGB into 8-bit RGB), so the toolkit reads and
writes them itself.

The format is that of the PNG specification (ISO/IEC 15948:2004, the W3C's "Portable Network Graphics
(PNG) Specification (Second Edition)", https://www.w3.org/TR/png/). Its scope here:

- Read: colour types 0 (greyscale), 2 (RGB), 4 (greyscale + alpha) and 6 (RGBA) at bit depths 8 and 16,
  not interlaced, with any of the five filter types (None, Sub, Up, Average, Paeth) on each row. Every
  chunk's CRC and the IHDR fields are checked; the IDAT chunks are concatenated and decompressed (zlib);
  ancillary chunks (gAMA, tEXt, ...; a suggested palette, PLTE, in an RGB image) are skipped and nothing
  after IEND is read. Refused, with a :class:`PngError` naming the file: a wrong signature, a truncated
  file (a chunk cut short, no IEND, no IDAT), a bad CRC, an unknown critical chunk, Adam7 interlacing,
  palette images and bit depths 1, 2 and 4 ("not supported"), decompressed data whose size is not
  ``H * (1 + W * bytes_per_pixel)``, and an unknown filter type (the row is named).
- Write: uint8 or uint16 arrays of shape (H, W) or (H, W, C) with C in 1..4 (C = 1 and (H, W): greyscale,
  2: greyscale + alpha, 3: RGB, 4: RGBA); 16-bit samples are stored big-endian, as the format has them.
  Each row gets filter None, Sub or Up, whichever leaves the smallest sum of absolute (signed byte) values
  (the specification's suggested heuristic, restricted to the filters that numpy computes at once).

:func:`read_png` returns (H, W) for greyscale and (H, W, C) otherwise, dtype uint8 for bit depth 8 and
uint16 (native byte order) for 16. The unfiltering is one numba kernel (Average and Paeth depend on the
bytes just decoded): a few milliseconds for a 480 x 640 x 3 16-bit image once compiled (cached on disk).
"""

from __future__ import annotations

import os
import struct
import sys
import zlib
from pathlib import Path

import numpy as np
from numba import njit

from cmax import _numba_setup  # noqa: F401  (threading layer and cache folder before the kernel compiles)
from cmax.atomic import atomic_path

__all__ = ["PngError", "decode_png", "encode_png", "read_png", "write_png"]

SIGNATURE = b"\x89PNG\r\n\x1a\n"

#: Colour type -> samples per pixel, for the colour types read and written here
_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}
_COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}  # channels -> colour type
_COLOUR_NAME = {0: "greyscale", 2: "RGB", 3: "palette", 4: "greyscale + alpha", 6: "RGBA"}
#: The bit depths the specification allows for each colour type
_ALLOWED_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
_MAX_DIM = 2**31 - 1
_MAX_CHUNK = 2**31 - 1
_IDAT_CHUNK = 1 << 20  # bytes of compressed data per IDAT chunk written


class PngError(ValueError):
    """A PNG that cannot be read (corrupt, truncated, or of a kind not supported), or an array that cannot
    be written as one."""


# ---------------------------------------------------------------------------------------------- reading


@njit(cache=True)
def _unfilter(raw, bpp):
    """Undo the per-row filters of ``raw`` ((H, 1 + stride) uint8: each row's filter type, then its filtered
    bytes) for ``bpp`` bytes per complete pixel; returns the (H, stride) image bytes. The filter types must
    have been checked to lie in 0..4."""
    h, n = raw.shape
    stride = n - 1
    out = np.empty((h, stride), dtype=np.uint8)
    for y in range(h):
        ftype = raw[y, 0]
        for x in range(stride):
            v = np.int32(raw[y, x + 1])
            a = np.int32(out[y, x - bpp]) if x >= bpp else np.int32(0)  # left
            b = np.int32(out[y - 1, x]) if y > 0 else np.int32(0)  # up
            if ftype == 0:
                pred = np.int32(0)
            elif ftype == 1:
                pred = a
            elif ftype == 2:
                pred = b
            elif ftype == 3:
                pred = (a + b) >> 1
            else:
                c = np.int32(out[y - 1, x - bpp]) if (y > 0 and x >= bpp) else np.int32(0)  # up-left
                p = a + b - c
                pa = abs(p - a)
                pb = abs(p - b)
                pc = abs(p - c)
                if pa <= pb and pa <= pc:
                    pred = a
                elif pb <= pc:
                    pred = b
                else:
                    pred = c
            out[y, x] = np.uint8((v + pred) & 0xFF)
    return out


def _chunks(data: bytes, name: str):
    """Yield (type, data, offset) for each chunk of ``data`` after the signature, up to and including IEND,
    with the CRCs checked."""
    pos = len(SIGNATURE)
    end = len(data)
    while True:
        if pos + 8 > end:
            raise PngError(f"{name}: truncated PNG: the file ends at byte {end} before the IEND chunk")
        length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
        if not all(65 <= ch <= 90 or 97 <= ch <= 122 for ch in ctype):
            raise PngError(f"{name}: corrupt PNG: invalid chunk type {ctype!r} at byte {pos}")
        label = ctype.decode("ascii")
        if length > _MAX_CHUNK:
            raise PngError(f"{name}: corrupt PNG: chunk {label} at byte {pos} claims {length} bytes "
                           f"(at most 2**31 - 1 allowed)")
        if pos + 12 + length > end:
            raise PngError(f"{name}: truncated PNG: chunk {label} at byte {pos} claims {length} bytes of data, "
                           f"but the file ends at byte {end}")
        body = data[pos + 8:pos + 8 + length]
        (stored,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        computed = zlib.crc32(body, zlib.crc32(ctype)) & 0xFFFFFFFF
        if stored != computed:
            raise PngError(f"{name}: corrupt PNG: chunk {label} at byte {pos} has a bad CRC "
                           f"(stored 0x{stored:08x}, computed 0x{computed:08x})")
        yield label, body, pos
        if label == "IEND":
            return
        pos += 12 + length


def _parse_ihdr(body: bytes, name: str) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) of an IHDR chunk's data, its fields checked."""
    if len(body) != 13:
        raise PngError(f"{name}: corrupt PNG: IHDR has {len(body)} bytes of data, not 13")
    width, height, depth, ctype, compression, filter_method, interlace = struct.unpack(">IIBBBBB", body)
    if not (1 <= width <= _MAX_DIM and 1 <= height <= _MAX_DIM):
        raise PngError(f"{name}: corrupt PNG: IHDR gives an image size of {width} x {height} "
                       f"(each must be 1 .. 2**31 - 1)")
    if ctype not in _ALLOWED_DEPTHS:
        raise PngError(f"{name}: corrupt PNG: IHDR has colour type {ctype} (valid: 0, 2, 3, 4, 6)")
    if depth not in _ALLOWED_DEPTHS[ctype]:
        raise PngError(f"{name}: corrupt PNG: IHDR has bit depth {depth} for colour type {ctype} "
                       f"({_COLOUR_NAME[ctype]}: valid depths {', '.join(map(str, _ALLOWED_DEPTHS[ctype]))})")
    if compression != 0:
        raise PngError(f"{name}: corrupt PNG: IHDR has compression method {compression} (only 0 is defined)")
    if filter_method != 0:
        raise PngError(f"{name}: corrupt PNG: IHDR has filter method {filter_method} (only 0 is defined)")
    if interlace not in (0, 1):
        raise PngError(f"{name}: corrupt PNG: IHDR has interlace method {interlace} (only 0 and 1 are defined)")
    if ctype == 3:
        raise PngError(f"{name}: palette (colour type 3) PNGs are not supported (only greyscale, greyscale + "
                       f"alpha, RGB and RGBA at bit depth 8 or 16)")
    if depth not in (8, 16):
        raise PngError(f"{name}: bit depth {depth} is not supported (only 8 and 16)")
    if interlace == 1:
        raise PngError(f"{name}: interlaced (Adam7) PNGs are not supported")
    return width, height, depth, ctype


def _inflate(compressed: bytes, expected: int, name: str, what: str) -> bytes:
    """The zlib stream ``compressed`` decompressed, which must give exactly ``expected`` bytes (``what``
    says how that number comes about); at most ``expected + 1`` bytes are ever produced."""
    d = zlib.decompressobj()
    try:
        # (an IHDR of a size beyond memory asks for more than zlib's max_length can say: the stream, at most about
        # 1032 times the data, gives what it gives and is refused below)
        out = d.decompress(compressed, min(expected + 1, sys.maxsize))
    except zlib.error as exc:
        raise PngError(f"{name}: corrupt PNG: the IDAT data cannot be decompressed ({exc})") from None
    if len(out) > expected or d.unconsumed_tail:
        raise PngError(f"{name}: corrupt PNG: the IDAT data decompress to more than the {expected} bytes "
                       f"expected ({what})")
    if len(out) < expected:
        raise PngError(f"{name}: corrupt PNG: the IDAT data decompress to {len(out)} bytes, not the "
                       f"{expected} expected ({what})" + ("" if d.eof else "; the zlib stream is cut short"))
    if not d.eof:
        raise PngError(f"{name}: corrupt PNG: the IDAT data's zlib stream does not end (truncated?)")
    return out


def decode_png(data: bytes, name: str = "PNG data") -> np.ndarray:
    """The image in the PNG file content ``data`` (see the module docstring for what is read and the shape
    and dtype returned); ``name`` names it in errors."""
    data = bytes(data)
    if data[:len(SIGNATURE)] != SIGNATURE:
        raise PngError(f"{name}: not a PNG file (its first bytes are {data[:8]!r}, "
                       f"not the PNG signature {SIGNATURE!r})")
    header = None
    idat = []
    for label, body, pos in _chunks(data, name):
        if header is None:
            if label != "IHDR":
                raise PngError(f"{name}: corrupt PNG: the first chunk is {label}, not IHDR")
            header = _parse_ihdr(body, name)
        elif label == "IHDR":
            raise PngError(f"{name}: corrupt PNG: a second IHDR chunk at byte {pos}")
        elif label == "IDAT":
            idat.append(body)
        elif label in ("IEND", "PLTE"):  # (PLTE: a suggested palette for an RGB image; ignored)
            pass
        elif label[0].isupper():
            raise PngError(f"{name}: unknown critical chunk {label} at byte {pos}: not supported")
    if header is None:
        raise PngError(f"{name}: corrupt PNG: no IHDR chunk")
    if not idat:
        raise PngError(f"{name}: corrupt PNG: no IDAT chunk (no image data)")
    width, height, depth, ctype = header
    channels = _CHANNELS[ctype]
    bpp = channels * depth // 8
    row = 1 + width * bpp
    raw = _inflate(b"".join(idat), height * row, name,
                   f"H * (1 + W * bytes per pixel) = {height} * (1 + {width} * {bpp})")
    raw = np.frombuffer(raw, dtype=np.uint8).reshape(height, row)
    bad = np.flatnonzero(raw[:, 0] > 4)
    if bad.size:
        y = int(bad[0])
        raise PngError(f"{name}: corrupt PNG: row {y} (of {height}, counted from 0) has unknown filter type "
                       f"{int(raw[y, 0])} (valid: 0-4)")
    pixels = _unfilter(raw, bpp)
    if depth == 16:
        pixels = pixels.view(">u2").astype(np.uint16)
    shape = (height, width) if channels == 1 else (height, width, channels)
    return pixels.reshape(shape)


def read_png(path: str | os.PathLike) -> np.ndarray:
    """The image of the PNG file ``path``: (H, W) for greyscale, (H, W, C) for greyscale + alpha (C = 2), RGB
    (3) and RGBA (4); uint8 for bit depth 8, uint16 (native byte order) for 16. :class:`PngError` (naming
    the file) for a file that is not a PNG, is corrupt, or is of a kind not supported (module docstring), and for a
    path that is not a regular file (a folder; a named pipe, whose read would wait for a writer for ever)."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise PngError(f"{path}: not a regular file")
    return decode_png(path.read_bytes(), name=str(path))


# ---------------------------------------------------------------------------------------------- writing


def _chunk(ctype: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + ctype + body + struct.pack(">I", zlib.crc32(body, zlib.crc32(ctype)))


def _filter_rows(img: np.ndarray, bpp: int) -> np.ndarray:
    """(H, 1 + stride) uint8: each row of ``img`` ((H, stride) bytes) with filter None, Sub or Up, whichever
    gives the smallest sum of absolute values of its bytes read as signed, preceded by its filter type."""
    h, stride = img.shape
    sub = img.copy()
    sub[:, bpp:] -= img[:, :-bpp]  # (uint8: modulo 256, as the format has it)
    up = img.copy()
    up[1:] -= img[:-1]
    candidates = np.stack([img, sub, up])  # filter types 0, 1, 2
    cost = np.stack([np.abs(c.view(np.int8).astype(np.int16)).sum(axis=1, dtype=np.int64) for c in candidates])
    choice = np.argmin(cost, axis=0)
    out = np.empty((h, 1 + stride), dtype=np.uint8)
    out[:, 0] = choice
    out[:, 1:] = candidates[choice, np.arange(h)]
    return out


def encode_png(array: np.ndarray, compress_level: int = 6) -> bytes:
    """The PNG file content for ``array``: uint8 or uint16, shape (H, W) or (H, W, C) with C in 1..4 (1:
    greyscale, 2: greyscale + alpha, 3: RGB, 4: RGBA); ``compress_level`` is zlib's, 0..9."""
    if isinstance(compress_level, bool) or not isinstance(compress_level, (int, np.integer)) \
            or not 0 <= compress_level <= 9:
        raise PngError(f"compress_level must be an integer 0..9, got {compress_level!r}")
    if not isinstance(array, np.ndarray):
        raise PngError(f"a PNG is written from a numpy array (uint8 or uint16), got {type(array).__name__}")
    dt = array.dtype
    if dt.kind != "u" or dt.itemsize not in (1, 2):
        raise PngError(f"a PNG is written from a uint8 or uint16 array, got dtype {dt}")
    if array.ndim == 2:
        channels = 1
    elif array.ndim == 3 and 1 <= array.shape[2] <= 4:
        channels = array.shape[2]
    else:
        raise PngError(f"a PNG is written from an array of shape (H, W) or (H, W, C) with C in 1..4, got "
                       f"shape {array.shape}")
    height, width = array.shape[:2]
    if height == 0 or width == 0:
        raise PngError(f"an empty image (shape {array.shape}) cannot be written as a PNG")
    if height > _MAX_DIM or width > _MAX_DIM:
        raise PngError(f"an image of {height} x {width} pixels is too large for a PNG (at most 2**31 - 1 each)")
    depth = 8 * dt.itemsize
    samples = np.ascontiguousarray(array, dtype=">u2" if depth == 16 else np.uint8)
    bpp = channels * dt.itemsize
    img = samples.view(np.uint8).reshape(height, width * bpp)
    compressed = zlib.compress(_filter_rows(img, bpp).tobytes(), int(compress_level))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, _COLOUR_TYPE[channels], 0, 0, 0)
    parts = [SIGNATURE, _chunk(b"IHDR", ihdr)]
    for start in range(0, len(compressed), _IDAT_CHUNK):
        parts.append(_chunk(b"IDAT", compressed[start:start + _IDAT_CHUNK]))
    parts.append(_chunk(b"IEND", b""))
    return b"".join(parts)


def write_png(path: str | os.PathLike, array: np.ndarray, compress_level: int = 6) -> Path:
    """Write ``array`` (see :func:`encode_png`) to the PNG file ``path``, atomically; returns the path."""
    data = encode_png(array, compress_level)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)
