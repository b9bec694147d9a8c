"""Image files: what a JPEG or PNG header says, without decoding the image (numpy-free).

The service checks an upload's size before decoding it (an image bomb of a few hundred
bytes can claim 16000^2 pixels) and the dataset reader refuses truncated files with the
same function.
"""
from __future__ import annotations

from .errors import InputError


def image_header(data: bytes, field: str = "image") -> tuple[str, int, int]:
    """(format "jpeg" | "png", width, height) read from the file's header, without
    decoding it; anything that is not a whole JPEG or PNG is an ``InputError``."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise InputError(field, "a PNG image", "a PNG without an IHDR header")
        w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        if b"IEND" not in data[-16:]:
            raise InputError(field, "a whole PNG image", "a truncated PNG (no IEND chunk at the end)")
        return "png", w, h
    if data[:3] == b"\xff\xd8\xff":
        i, n = 2, len(data)
        while i + 4 <= n:
            if data[i] != 0xFF:
                raise InputError(field, "a JPEG image", f"a corrupt JPEG (no marker at byte {i})")
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            seg = int.from_bytes(data[i + 2:i + 4], "big")
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # a start-of-frame
                if i + 9 > n:
                    break
                h, w = int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
                if b"\xff\xd9" not in data[-16:]:
                    raise InputError(field, "a whole JPEG image", "a truncated JPEG (no end-of-image marker)")
                return "jpeg", w, h
            i += 2 + seg
        raise InputError(field, "a JPEG image", "a JPEG without a frame header")
    raise InputError(field, "a JPEG or PNG image (by its magic bytes)", "another format" if data else "an empty body")
