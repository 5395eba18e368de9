"""Decoding a PNG's top rows only (``read_png(..., rows=r)``): the same pixels as the whole
decode, zeros below, and the whole file still checked (truncation, CRC damage anywhere)."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest

from handbench.datasets import nyu
from handbench.datasets._text import decode_top_rows, read_png
from handbench.errors import InputFormatError

H, W = 120, 96


def _image(channels: int, dtype, seed: int = 0) -> np.ndarray:
    """Smooth ramps plus noise: every PNG filter type gets used, and the file has several IDATs."""
    rng = np.random.default_rng(seed)
    top = np.iinfo(dtype).max
    vv, uu = np.mgrid[0:H, 0:W]
    base = (vv * 37 + uu * 11) % (top // 2)
    shape = (H, W) if channels == 1 else (H, W, channels)
    noise = rng.integers(0, top // 4, size=shape)
    return ((base if channels == 1 else base[..., None]) + noise).astype(dtype)


def _write(path, img, level: int = 3) -> bytes:
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, level])
    return path.read_bytes()


def _chunks(data: bytes) -> list[tuple[bytes, int, int]]:
    """(type, start of the chunk, end of its data) of each chunk."""
    out, pos = [], 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        out.append((data[pos + 4 : pos + 8], pos, pos + 8 + length))
        pos += 12 + length
    return out


@pytest.mark.parametrize(("channels", "dtype"), [(1, np.uint16), (1, np.uint8), (3, np.uint8)])
@pytest.mark.parametrize("level", [1, 9])
def test_top_rows_are_the_whole_decode_and_the_rest_is_zero(tmp_path, channels, dtype, level):
    img = _image(channels, dtype)
    path = tmp_path / "d.png"
    _write(path, img, level)
    full = read_png(path, height=H, width=W, channels=channels, dtype=dtype)
    np.testing.assert_array_equal(full, img)  # cv2's BGR order in, the same out
    for rows in (1, 2, 37, H - 1):
        part = read_png(path, height=H, width=W, channels=channels, dtype=dtype, rows=rows)
        assert part.shape == full.shape and part.dtype == full.dtype
        np.testing.assert_array_equal(part[:rows], full[:rows])
        assert not part[rows:].any()
    # 0 rows decodes one; the image's height or more is the whole decode.
    part = read_png(path, height=H, width=W, channels=channels, dtype=dtype, rows=0)
    np.testing.assert_array_equal(part[:1], full[:1])
    for rows in (H, H + 5):
        part = read_png(path, height=H, width=W, channels=channels, dtype=dtype, rows=rows)
        np.testing.assert_array_equal(part, full)


def test_nyu_top_rows_decode_to_the_same_depths(tmp_path):
    depth = (_image(1, np.uint16) % 3000).astype(np.uint16)
    depth = np.pad(depth, ((0, 480 - H), (0, 640 - W)))
    path = tmp_path / "depth_1_0000001.png"
    cv2.imwrite(str(path), nyu.encode_depth(depth))
    part = nyu.load_depth(path, rows=50)
    np.testing.assert_array_equal(part[:50], depth[:50])
    assert not part[50:].any() and part.dtype == np.uint16


def _damage_cases(data: bytes):
    """(name, damaged bytes, message) for damage below the first rows' data."""
    chunks = _chunks(data)
    idats = [c for c in chunks if c[0] == b"IDAT"]
    assert len(idats) >= 2, "the test image should span several IDAT chunks"
    end = idats[-1][2]
    flipped = bytearray(data)
    flipped[end - 3] ^= 0x40  # in the last IDAT's data, far below the first rows
    yield "flipped bit", bytes(flipped), "corrupt PNG"
    yield "cut in the last IDAT", data[: end - 10], "truncated PNG"
    yield "cut before IEND", data[:-12], "truncated PNG"
    yield "not a PNG", b"GIF89a" + data[6:], "not a PNG"


def test_damage_anywhere_is_rejected_though_only_the_top_is_decoded(tmp_path):
    path = tmp_path / "d.png"
    data = _write(path, _image(1, np.uint16), level=1)
    for name, damaged, message in _damage_cases(data):
        path.write_bytes(damaged)
        for rows in (1, None):  # the same verdict as the whole decode's
            with pytest.raises(InputFormatError, match=message) as info:
                read_png(path, height=H, width=W, channels=1, dtype=np.uint16, rows=rows)
            assert str(path) in str(info.value) and "\n" not in str(info.value), name
    path.write_bytes(next(_damage_cases(data))[1])
    with pytest.raises(InputFormatError, match=r"wrong CRC of its IDAT chunk at byte \d+"):
        read_png(path, height=H, width=W, channels=1, dtype=np.uint16, rows=1)
    with pytest.raises(InputFormatError, match="depth image not found"):
        read_png(tmp_path / "missing.png", height=H, width=W, channels=1, dtype=np.uint16, rows=3)


def test_an_unexpected_image_gets_the_whole_decode_message(tmp_path):
    path = tmp_path / "d.png"
    _write(path, _image(1, np.uint8))
    with pytest.raises(InputFormatError, match="expected a 16-bit 1-channel PNG, found 8-bit"):
        read_png(path, height=H, width=W, channels=1, dtype=np.uint16, rows=5)
    with pytest.raises(InputFormatError, match=f"expected a 64x{H} image, found {W}x{H}"):
        read_png(path, height=H, width=64, channels=1, dtype=np.uint8, rows=5)
    assert decode_top_rows(path, 5, height=H, width=W, channels=1, dtype=np.uint16) is None


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _adam7_png(img: np.ndarray) -> bytes:
    """An interlaced 8-bit grey PNG (OpenCV and Pillow write none): the 7 passes of Adam7."""
    passes = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2)]
    passes.append((0, 1, 1, 2))
    raw = b""
    for x0, y0, dx, dy in passes:
        sub = img[y0::dy, x0::dx]
        if sub.size:
            raw += b"".join(b"\x00" + row.tobytes() for row in sub)  # filter type 0 per row
    ihdr = struct.pack(">IIBBBBB", img.shape[1], img.shape[0], 8, 0, 0, 0, 1)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(raw))
        + _png_chunk(b"IEND", b"")
    )


def test_an_interlaced_png_is_decoded_whole(tmp_path):
    img = _image(1, np.uint8)
    path = tmp_path / "d.png"
    path.write_bytes(_adam7_png(img))
    assert decode_top_rows(path, 5, height=H, width=W, channels=1, dtype=np.uint8) is None
    out = read_png(path, height=H, width=W, channels=1, dtype=np.uint8, rows=5)
    np.testing.assert_array_equal(out, img)  # every row: the top of Adam7 needs all passes


def test_pillow_truncated_images_setting_does_not_hide_damage(tmp_path, monkeypatch):
    from PIL import ImageFile

    monkeypatch.setattr(ImageFile, "LOAD_TRUNCATED_IMAGES", True)
    path = tmp_path / "d.png"
    data = _write(path, _image(1, np.uint16))
    assert decode_top_rows(path, 5, height=H, width=W, channels=1, dtype=np.uint16) is None
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputFormatError, match="truncated PNG"):
        read_png(path, height=H, width=W, channels=1, dtype=np.uint16, rows=5)


def test_a_pillow_that_copies_the_buffer_still_gives_the_rows(tmp_path, monkeypatch):
    from PIL import Image

    def copying_frombuffer(mode, size, data, *args):
        return Image.frombytes(mode, size, bytes(data), *args)  # not readonly: a copy

    monkeypatch.setattr(Image, "frombuffer", copying_frombuffer)
    img = _image(1, np.uint16)
    path = tmp_path / "d.png"
    _write(path, img)
    part = read_png(path, height=H, width=W, channels=1, dtype=np.uint16, rows=40)
    np.testing.assert_array_equal(part[:40], img[:40])
    assert not part[40:].any()


def test_a_big_endian_host_takes_the_whole_decode_for_16_bit(tmp_path, monkeypatch):
    import sys

    img = _image(1, np.uint16)
    path = tmp_path / "d.png"
    _write(path, img)
    monkeypatch.setattr(sys, "byteorder", "big")
    assert decode_top_rows(path, 5, height=H, width=W, channels=1, dtype=np.uint16) is None
    np.testing.assert_array_equal(
        read_png(path, height=H, width=W, channels=1, dtype=np.uint16, rows=5), img
    )
