"""eval.png16: round trips, each filter type against a naive pure-Python encoder, Pillow's 8-bit (and 16-bit
greyscale) files, hand-built bytes, and the refusals (each naming the file)."""

import io
import os
import struct
import zlib

import numpy as np
import pytest

from eval.png16 import PngError, decode_png, encode_png, read_png, write_png
from tests._proc import reader_error_on

SIG = b"\x89PNG\r\n\x1a\n"
COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}


def chunk(ctype: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + ctype + body + struct.pack(">I", zlib.crc32(ctype + body) & 0xFFFFFFFF)


def paeth(a, b, c, seen=None):
    """The specification's Paeth predictor, written out; ``seen`` collects which neighbour it chose."""
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        pick = "a"
    elif pb <= pc:
        pick = "b"
    else:
        pick = "c"
    if seen is not None:
        seen.add(pick)
    return {"a": a, "b": b, "c": c}[pick]


def naive_filter(ftype, row, prev, bpp, seen=None):
    """One row (list of ints 0..255) filtered with ``ftype`` (prev: the row above, unfiltered, or zeros);
    an unknown type copies the bytes (for the refusal test)."""
    out = []
    for i, x in enumerate(row):
        a = row[i - bpp] if i >= bpp else 0
        b = prev[i]
        c = prev[i - bpp] if i >= bpp else 0
        if ftype == 1:
            pred = a
        elif ftype == 2:
            pred = b
        elif ftype == 3:
            pred = (a + b) // 2
        elif ftype == 4:
            pred = paeth(a, b, c, seen)
        else:
            pred = 0
        out.append((x - pred) % 256)
    return out


def naive_png(arr, filters=(0,), *, ihdr=None, extra_chunks=(), idat_parts=1, seen=None, raw_override=None):
    """PNG bytes for ``arr`` (uint8/uint16, (H, W) or (H, W, C)), written with plain loops: row y gets filter
    ``filters[y % len(filters)]``. ``ihdr``: fields to override (dict); ``extra_chunks``: (type, data) put
    before the IDAT chunks; ``idat_parts``: how many IDAT chunks the data are split into."""
    arr = np.asarray(arr)
    h, w = arr.shape[:2]
    ch = 1 if arr.ndim == 2 else arr.shape[2]
    nbytes = arr.dtype.itemsize
    bpp = ch * nbytes
    rows = []
    for y in range(h):
        row = []
        for x in range(w):
            for k in range(ch):
                v = int(arr[y, x] if arr.ndim == 2 else arr[y, x, k])
                row.extend([v >> 8, v & 0xFF] if nbytes == 2 else [v])
        rows.append(row)
    raw = bytearray()
    prev = [0] * (w * bpp)
    for y, row in enumerate(rows):
        ftype = filters[y % len(filters)]
        raw.append(ftype)
        raw.extend(naive_filter(ftype, row, prev, bpp, seen))
        prev = row
    if raw_override is not None:
        raw = raw_override
    fields = dict(width=w, height=h, depth=8 * nbytes, colour=COLOUR_TYPE[ch], compression=0, filter=0,
                  interlace=0)
    fields.update(ihdr or {})
    body = struct.pack(">IIBBBBB", fields["width"], fields["height"], fields["depth"], fields["colour"],
                       fields["compression"], fields["filter"], fields["interlace"])
    comp = zlib.compress(bytes(raw))
    step = -(-len(comp) // idat_parts)
    out = SIG + chunk(b"IHDR", body)
    for ctype, data in extra_chunks:
        out += chunk(ctype, data)
    for i in range(0, len(comp), step):
        out += chunk(b"IDAT", comp[i:i + step])
    return out + chunk(b"IEND", b"")


def random_image(rng, shape, dtype):
    return rng.integers(0, np.iinfo(dtype).max + 1, size=shape).astype(dtype)


def smooth_image(rng, shape, dtype):
    """Gradients plus a little noise: neighbours close, so the Paeth predictor picks each neighbour."""
    h, w = shape[:2]
    y, x = np.mgrid[0:h, 0:w]
    top = np.iinfo(dtype).max
    base = (x * 37 + y * 53) * (1 if dtype == np.uint8 else 251)
    if len(shape) == 3:
        base = base[..., None] + np.arange(shape[2]) * (top // 5)
    return ((base + rng.integers(0, 9, size=shape)) % (top + 1)).astype(dtype)


SHAPES = [(1, 1), (3, 7), (1, 1, 1), (3, 7, 1), (1, 1, 2), (3, 7, 2), (1, 1, 3), (3, 7, 3), (1, 1, 4), (3, 7, 4),
          (16, 5, 3), (5, 16)]


# ---------------------------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", SHAPES)
def test_round_trip_bit_identical(tmp_path, shape, dtype):
    rng = np.random.default_rng(1234)
    for make in (random_image, smooth_image):
        arr = make(rng, shape, dtype)
        path = write_png(tmp_path / "img.png", arr)
        got = read_png(path)
        want = arr[..., 0] if arr.ndim == 3 and arr.shape[2] == 1 else arr  # C = 1 is greyscale: (H, W)
        assert got.dtype == dtype and got.dtype.isnative
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)


def test_written_bytes_start_as_the_format_says():
    arr = np.array([[[1, 2, 3], [4, 5, 6]]], dtype=np.uint16)
    data = encode_png(arr)
    assert data[:8] == SIG
    assert data[8:16] == b"\x00\x00\x00\x0dIHDR"
    assert struct.unpack(">IIBBBBB", data[16:29]) == (2, 1, 16, 2, 0, 0, 0)
    assert data[-12:] == b"\x00\x00\x00\x00IEND\xaeB`\x82"


def test_big_endian_and_strided_input_arrays():
    rng = np.random.default_rng(7)
    arr = random_image(rng, (9, 11, 4), np.uint16)
    np.testing.assert_array_equal(decode_png(encode_png(arr.astype(">u2"))), arr)
    view = arr[::2, ::3, 1:]  # not contiguous
    np.testing.assert_array_equal(decode_png(encode_png(view)), view)


@pytest.mark.parametrize("level", [0, 1, 9])
def test_compress_levels(level):
    arr = smooth_image(np.random.default_rng(3), (20, 30, 3), np.uint16)
    np.testing.assert_array_equal(decode_png(encode_png(arr, compress_level=level)), arr)


def test_dsec_flow_encoding_survives_exactly(tmp_path):
    rng = np.random.default_rng(2024)
    arr = rng.choice(np.array([0, 1, 32768, 65535], dtype=np.uint16), size=(48, 64, 3))
    arr[..., 2] = rng.integers(0, 2, size=(48, 64))  # the valid flag
    got = read_png(write_png(tmp_path / "flow.png", arr))
    np.testing.assert_array_equal(got, arr)
    flow_x = (got[..., 0].astype(np.float64) - 2**15) / 128.0
    assert set(np.unique(flow_x)) <= {-256.0, (1 - 2**15) / 128.0, 0.0, (65535 - 2**15) / 128.0}
    # and flow values written as DSEC does read back to the same flow
    fx = np.array([[-3.5, 0.0, 12.25, 255.9921875]])
    enc = np.stack([fx * 128 + 2**15, -fx * 128 + 2**15, np.ones_like(fx)], axis=-1).astype(np.uint16)
    back = read_png(write_png(tmp_path / "flow2.png", enc))
    np.testing.assert_array_equal((back[..., 0].astype(np.float64) - 2**15) / 128.0, fx)
    np.testing.assert_array_equal((back[..., 1].astype(np.float64) - 2**15) / 128.0, -fx)


def test_write_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "out.png"
    write_png(path, np.zeros((2, 2), np.uint8))
    write_png(path, np.full((3, 3), 9, np.uint8))
    np.testing.assert_array_equal(read_png(path), np.full((3, 3), 9, np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]
    with pytest.raises(PngError):
        write_png(path, np.zeros((3, 3), np.float32))
    np.testing.assert_array_equal(read_png(path), np.full((3, 3), 9, np.uint8))  # untouched


# ---------------------------------------------------------------------------------------------- filters


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("ftype", [0, 1, 2, 3, 4])
def test_each_filter_type_decodes(tmp_path, ftype, dtype, channels):
    rng = np.random.default_rng(100 + ftype)
    shape = (6, 7) if channels == 1 else (6, 7, channels)
    for make in (random_image, smooth_image):
        arr = make(rng, shape, dtype)
        seen = set()
        path = tmp_path / f"f{ftype}.png"
        path.write_bytes(naive_png(arr, filters=(ftype,), seen=seen))
        got = read_png(path)
        assert got.dtype == dtype
        np.testing.assert_array_equal(got, arr)
        if ftype == 4 and make is random_image:
            assert seen == {"a", "b", "c"}  # every branch of the predictor was taken


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_mixed_filters_split_idat_and_ancillary_chunks(dtype):
    arr = smooth_image(np.random.default_rng(5), (11, 9, 3), dtype)
    data = naive_png(arr, filters=(4, 0, 3, 1, 2, 4, 3), idat_parts=4,
                     extra_chunks=[(b"tEXt", b"Comment\x00hello"), (b"gAMA", struct.pack(">I", 45455)),
                                   (b"PLTE", bytes(range(6)))])
    np.testing.assert_array_equal(decode_png(data + b"anything after IEND"), arr)


def test_hand_built_16_bit_sub_row():
    # 1 x 2 greyscale, 16-bit, samples 0x0102 and 0xFFFE; filter Sub over 2 bytes per pixel:
    # 01 02 | FF-01=FE FE-02=FC
    raw = bytes([1, 0x01, 0x02, 0xFE, 0xFC])
    data = SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 1, 16, 0, 0, 0, 0)) + \
        chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    got = decode_png(data)
    assert got.dtype == np.uint16 and got.shape == (1, 2)
    assert got.tolist() == [[0x0102, 0xFFFE]]


def test_hand_built_8_bit_paeth_rows():
    # 2 x 2 greyscale 8-bit [[10, 20], [30, 25]]. Row 0 Paeth: a=b=c=0 -> pred 0 at x=0; at x=1 a=10, b=c=0:
    # p=10, pa=0 -> a=10, so 20-10=10. Row 1 Paeth: x=0: a=0, b=10, c=0: p=10, pa=10, pb=0 -> b, 30-10=20;
    # x=1: a=30, b=20, c=10: p=40, pa=10, pb=20, pc=30 -> a, 25-30 = -5 = 251
    raw = bytes([4, 10, 10, 4, 20, 251])
    data = SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 0, 0, 0, 0)) + \
        chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    assert decode_png(data).tolist() == [[10, 20], [30, 25]]


# ---------------------------------------------------------------------------------------------- Pillow


def _filter_types(data):
    """The filter byte of each row of a PNG (8-bit, C channels), read by hand."""
    pos, idat, width, bpp = 8, b"", None, None
    while pos < len(data):
        length, ctype = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        if ctype == b"IHDR":
            width, _, depth, colour = struct.unpack(">IIBB", body[:10])
            bpp = {0: 1, 2: 3, 4: 2, 6: 4}[colour] * depth // 8
        elif ctype == b"IDAT":
            idat += body
        pos += 12 + length
    raw = zlib.decompress(idat)
    return set(raw[:: 1 + width * bpp])


@pytest.mark.parametrize("channels", [3, 4])
def test_reads_pillow_8_bit_files(tmp_path, channels):
    Image = pytest.importorskip("PIL.Image")
    rng = np.random.default_rng(11)
    y, x = np.mgrid[0:40, 0:50]
    arr = ((x[..., None] * 3 + y[..., None] * 5 + np.arange(channels) * 40 + rng.integers(0, 20, (40, 50, channels)))
           % 256).astype(np.uint8)
    path = tmp_path / "pil.png"
    Image.fromarray(arr).save(path)
    assert {1, 4} <= _filter_types(path.read_bytes())  # Pillow's adaptive filtering used Sub and Paeth
    np.testing.assert_array_equal(read_png(path), arr)


def test_reads_pillow_16_bit_greyscale(tmp_path):
    Image = pytest.importorskip("PIL.Image")
    arr = smooth_image(np.random.default_rng(12), (17, 23), np.uint16)
    path = tmp_path / "pil16.png"
    Image.fromarray(arr).save(path)
    depth = path.read_bytes()[24]
    if depth != 16:
        pytest.skip(f"this Pillow writes an 'I;16' image with bit depth {depth}, not 16")
    np.testing.assert_array_equal(read_png(path), arr)


@pytest.mark.parametrize("shape", [(13, 9), (13, 9, 2), (13, 9, 3), (13, 9, 4)])
def test_pillow_reads_our_8_bit_files(shape):
    Image = pytest.importorskip("PIL.Image")
    arr = smooth_image(np.random.default_rng(13), shape, np.uint8)
    with Image.open(io.BytesIO(encode_png(arr))) as im:
        assert im.mode == {2: "L", 3: {2: "LA", 3: "RGB", 4: "RGBA"}.get(shape[-1])}[len(shape)]
        np.testing.assert_array_equal(np.asarray(im), arr)


def test_pillow_reads_our_16_bit_greyscale():
    Image = pytest.importorskip("PIL.Image")
    arr = random_image(np.random.default_rng(14), (8, 5), np.uint16)
    with Image.open(io.BytesIO(encode_png(arr))) as im:
        np.testing.assert_array_equal(np.asarray(im).astype(np.uint16), arr)


# ---------------------------------------------------------------------------------------------- refusals


def _png(tmp_path, data, name="bad.png"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _refused(path, *words):
    with pytest.raises(PngError) as info:
        read_png(path)
    msg = str(info.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, msg
    return msg


SMALL = np.arange(24, dtype=np.uint8).reshape(4, 6)


def test_refuses_bad_signature(tmp_path):
    _refused(_png(tmp_path, b"GIF89a" + bytes(40)), "not a PNG")
    _refused(_png(tmp_path, b""), "not a PNG")
    good = naive_png(SMALL)
    _refused(_png(tmp_path, good[:1] + b"p" + good[2:]), "not a PNG")


def test_refuses_bad_crc(tmp_path):
    good = naive_png(SMALL)
    pos = good.index(b"IDAT") + 6  # a byte of the compressed data
    bad = good[:pos] + bytes([good[pos] ^ 0x10]) + good[pos + 1:]
    _refused(_png(tmp_path, bad), "IDAT", "bad CRC")
    pos = good.index(b"IHDR") + 5
    bad = good[:pos] + bytes([good[pos] ^ 0x01]) + good[pos + 1:]
    _refused(_png(tmp_path, bad), "IHDR", "bad CRC")


def test_refuses_truncated_files(tmp_path):
    good = naive_png(SMALL)
    idat = good.index(b"IDAT")
    for cut in (10, 20, idat + 10, len(good) - 12, len(good) - 1):
        _refused(_png(tmp_path, good[:cut], f"cut{cut}.png"), "truncated")
    no_idat = SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", 6, 4, 8, 0, 0, 0, 0)) + chunk(b"IEND", b"")
    _refused(_png(tmp_path, no_idat), "no IDAT")
    # a zlib stream cut short inside valid chunks
    comp = zlib.compress(bytes(4 * 7))
    short = SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", 6, 4, 8, 0, 0, 0, 0)) + chunk(b"IDAT", comp[:-6]) + \
        chunk(b"IEND", b"")
    _refused(_png(tmp_path, short), "IDAT")


def test_refuses_wrong_decompressed_size(tmp_path):
    raw = bytes(4 * 7)  # 4 rows of 1 + 6 bytes: right for 6 x 4
    for h, w in ((5, 6), (4, 5)):
        data = SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)) + \
            chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
        _refused(_png(tmp_path, data, f"size{h}x{w}.png"), f"{h} * (1 + {w} * 1)")


def test_refuses_interlaced(tmp_path):
    good = bytearray(naive_png(SMALL))
    good[28] = 1  # IHDR's interlace byte (8 signature + 8 length/type + 12)
    good[29:33] = struct.pack(">I", zlib.crc32(bytes(good[12:29])) & 0xFFFFFFFF)
    assert decode_png(naive_png(SMALL)).tolist() == SMALL.tolist()
    _refused(_png(tmp_path, bytes(good)), "interlaced", "not supported")


def test_refuses_palette_and_low_bit_depths(tmp_path):
    palette = SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 3, 0, 0, 0)) + \
        chunk(b"PLTE", bytes(range(6))) + chunk(b"IDAT", zlib.compress(bytes(6))) + chunk(b"IEND", b"")
    _refused(_png(tmp_path, palette, "pal.png"), "palette", "not supported")
    for depth in (1, 2, 4):
        data = naive_png(SMALL, ihdr={"depth": depth})
        _refused(_png(tmp_path, data, f"d{depth}.png"), f"bit depth {depth}", "not supported")
    _refused(_png(tmp_path, naive_png(SMALL, ihdr={"depth": 16, "colour": 3}), "p16.png"), "bit depth 16")
    _refused(_png(tmp_path, naive_png(SMALL, ihdr={"colour": 5}), "c5.png"), "colour type 5")
    _refused(_png(tmp_path, naive_png(SMALL, ihdr={"compression": 1}), "m1.png"), "compression method")
    _refused(_png(tmp_path, naive_png(SMALL, ihdr={"width": 0}), "w0.png"), "0 x 4")


def test_refuses_unknown_filter_type(tmp_path):
    data = naive_png(SMALL, filters=(0, 1, 5, 2))  # row 2 says filter 5
    _refused(_png(tmp_path, data), "row 2", "filter type 5")


def test_refuses_unknown_critical_chunk(tmp_path):
    data = naive_png(SMALL, extra_chunks=[(b"ABCD", b"x")])
    _refused(_png(tmp_path, data), "ABCD")
    assert decode_png(naive_png(SMALL, extra_chunks=[(b"aBCD", b"x")])).tolist() == SMALL.tolist()


def test_decode_png_names_its_data():
    with pytest.raises(PngError, match="^frame 7: not a PNG"):
        decode_png(b"nope", name="frame 7")


@pytest.mark.parametrize("array, words", [
    (np.zeros((3, 3), np.float32), ["uint8 or uint16", "float32"]),
    (np.zeros((3, 3), np.int16), ["uint8 or uint16", "int16"]),
    (np.zeros((3, 3), bool), ["uint8 or uint16", "bool"]),
    (np.zeros((3, 3), np.uint32), ["uint8 or uint16", "uint32"]),
    (np.zeros((0, 3), np.uint8), ["empty"]),
    (np.zeros((3, 0, 3), np.uint16), ["empty"]),
    (np.zeros(5, np.uint8), ["shape (5,)"]),
    (np.zeros((2, 2, 5), np.uint8), ["C in 1..4"]),
    (np.zeros((2, 2, 0), np.uint8), ["C in 1..4"]),
    (np.zeros((2, 2, 3, 1), np.uint8), ["(H, W)"]),
    ([[1, 2]], ["numpy array"]),
])
def test_write_refusals(tmp_path, array, words):
    with pytest.raises(PngError) as info:
        write_png(tmp_path / "x.png", array)
    for w in words:
        assert w in str(info.value)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("level", [-1, 10, 2.0, True])
def test_bad_compress_level(level):
    with pytest.raises(PngError, match="compress_level"):
        encode_png(np.zeros((2, 2), np.uint8), compress_level=level)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes")
def test_a_named_pipe_or_a_folder_is_named_not_read(tmp_path):
    """A named pipe among a GT folder's PNGs was opened and waited on for a writer for ever (hence a process of its
    own here); it and a folder are named as not regular files."""
    pipe = tmp_path / "000000.png"
    os.mkfifo(pipe)
    assert reader_error_on(pipe, "eval.png16", "read_png") == f"{pipe}: not a regular file\n"
    (tmp_path / "d.png").mkdir()
    with pytest.raises(PngError, match="d.png: not a regular file"):
        read_png(tmp_path / "d.png")


def test_a_header_claiming_an_image_beyond_memory_is_a_png_error():
    """2**31 - 1 x 2**31 - 1 RGBA at 16 bits: zlib's max_length of H * (1 + W * 8) + 1 bytes overflowed (a bare
    OverflowError); now the short stream is refused as such."""
    ihdr = struct.pack(">IIBBBBB", 2**31 - 1, 2**31 - 1, 16, 6, 0, 0, 0)
    body = zlib.compress(b"\x00" * 10)
    data = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body) + chunk(b"IEND", b"")
    with pytest.raises(PngError, match="big.png: corrupt PNG: the IDAT data decompress to 10 bytes, not the"):
        decode_png(data, "big.png")


def test_chunk_type_letters_are_the_four_ascii_letter_ranges_and_nothing_else(tmp_path):
    """A chunk type is four ASCII letters, A-Z (65-90) or a-z (97-122): the ends of both ranges are letters (an
    ancillary chunk named with them is skipped), the bytes just outside them ('@', '[', '`', '{') are not."""
    for name in (b"aAZz", b"zZaA"):
        assert decode_png(naive_png(SMALL, extra_chunks=[(name, b"x")])).tolist() == SMALL.tolist(), name
    for bad in (b"a@bc", b"a[bc", b"a`bc", b"a{bc"):
        _refused(_png(tmp_path, naive_png(SMALL, extra_chunks=[(bad, b"x")])), "invalid chunk type", repr(bad))
