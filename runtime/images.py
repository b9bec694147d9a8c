"""Image files: what a JPEG or PNG header says, without decoding the image (numpy-free).

The service checks an upload's size before decoding it (an image bomb of a few hundred
bytes can claim 16000^2 pixels) and the dataset reader refuses truncated files with the
same function. ``jpeg_integrity`` is the one exception to "without decoding": it
entropy-decodes a JPEG (through simplejpeg, at 1/8 scale) to hear libjpeg's warnings.
"""
from __future__ import annotations

from .errors import InputError


def _jpeg_markers(data: bytes):
    """(offset, marker) of each marker segment of a JPEG after its start-of-image, in file
    order (fill bytes, restart and stand-alone markers skipped); (offset, None) and the end
    where the bytes at a segment's end are not a marker."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            yield i, None
            return
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        yield i, marker
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")


def _is_frame_header(marker: int) -> bool:
    """A start-of-frame marker (SOF0-SOF15 but DHT, JPG and DAC)."""
    return 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC)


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
        for i, marker in _jpeg_markers(data):
            if marker is None:
                raise InputError(field, "a JPEG image", f"a corrupt JPEG (no marker at byte {i})")
            if _is_frame_header(marker):
                if i + 9 > len(data):
                    break
                h, w = int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
                if b"\xff\xd9" not in data[-16:]:
                    raise InputError(field, "a whole JPEG image", "a truncated JPEG (no end-of-image marker)")
                return "jpeg", w, h
        raise InputError(field, "a JPEG image", "a JPEG without a frame header")
    raise InputError(field, "a JPEG or PNG image (by its magic bytes)", "another format" if data else "an empty body")


#: JPEGs with more scans (start-of-scan markers) than this are refused before decoding: a
#: progressive file can repeat a tiny scan thousands of times and each one costs the
#: decoder a pass over the whole frame (a 2400 x 2400 frame: about 9 ms a scan on a 2-core
#: AMD EPYC, so 1,000 repeats of a 15-byte scan, 52 KB, decode for 8.8 s). Encoders write
#: 1 (baseline) to about 10-20 (progressive; libjpeg's default script: 10 in colour, 6 in grey).
MAX_JPEG_SCANS = 32

_HUFFMAN_FRAMES = (0xC0, 0xC1, 0xC2)  # baseline, extended and progressive Huffman-coded JPEG


def _jpeg_frame(data: bytes) -> tuple[int, int, int, list[tuple[int, int]], int, int] | None:
    """(SOF marker, width, height, [(h, v) sampling per component], offset of the frame
    header, offset of the first start-of-scan) of a JPEG, or None where the markers do not
    lead to both (``image_header`` says why such a file is refused)."""
    n = len(data)
    sof = None
    for i, marker in _jpeg_markers(data):
        if marker is None:
            return None
        if _is_frame_header(marker) and sof is None:
            if i + 10 > n:
                return None
            h, w, nc = (int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big"),
                        data[i + 9])
            comps = [(data[j + 1] >> 4, data[j + 1] & 15) for j in range(i + 10, min(i + 10 + 3 * nc, n - 2), 3)]
            sof = (marker, w, h, comps, i)
        if marker == 0xDA:
            return None if sof is None else (*sof, i)
    return None


def check_image_data(data: bytes, field: str = "image", max_scans: int = MAX_JPEG_SCANS) -> None:
    """What ``image_header`` does not look at, still without decoding: a JPEG's scan count
    (more than ``max_scans``: ``TooLargeError``, the decode would be a CPU bomb) and whether
    its compressed data can cover its frame at all (a Huffman-coded JPEG spends at least one
    bit on every 8x8 block; a file with less, e.g. 16 x 16 of data under a header that
    claims 2400 x 2400, would decode to a mostly grey picture without an error:
    ``InputError``). PNGs pass (zlib is bounded by the pixel count)."""
    from .errors import TooLargeError

    if data[:3] != b"\xff\xd8\xff":
        return
    frame = _jpeg_frame(data)
    if frame is None:
        return
    marker, w, h, comps, sof_at, sos_at = frame
    scans = data.count(b"\xff\xda", sof_at)  # (entropy-coded data stuffs every 0xFF, so these are markers)
    if scans > max_scans:
        raise TooLargeError(field, f"a JPEG of at most {max_scans} scans", f"{scans} scans")
    if marker in _HUFFMAN_FRAMES and comps and w and h:
        hmax, vmax = max(c[0] for c in comps) or 1, max(c[1] for c in comps) or 1
        blocks = sum(-(-(-(-w * hs // hmax)) // 8) * -(-(-(-h * vs // vmax)) // 8) for hs, vs in comps)
        need = blocks // 8
        have = len(data) - sos_at
        if have < need:
            raise InputError(field, "a whole JPEG image (compressed data for every 8x8 block of its frame)",
                             f"{have} bytes of scan data for a {w}x{h} frame, which needs at least {need}")


def jpeg_integrity(data: bytes) -> str | None:
    """libjpeg's one-line complaint about a JPEG whose data is damaged but still decodes
    (e.g. "Corrupt JPEG data: premature end of data segment", "... 22 extraneous bytes
    before marker 0xd9"), or None: a clean JPEG, a PNG, or a file this check cannot judge.

    OpenCV's ``imdecode`` decodes such a file without saying so (part of the picture grey
    or shifted). Here libjpeg-turbo (simplejpeg) decodes the whole entropy-coded data with
    warnings as errors at its smallest scale (1/8: DC-only IDCT, grey), so the check costs
    the Huffman decoding alone: 1.9-3.0 ms for an 88 KB 1600x900 frame of the simulator
    (``cv2.imdecode``: 13.5-16 ms), 6.6 ms for a 433 KB noisy one (13-27 ms), medians of 20
    on a shared 2-core AMD EPYC. libjpeg sees damage only where the bit stream loses its
    step (a marker inside the data, a scan that ends early or leaves bytes over): 15-35 %
    of random single-bit flips in the scan (200 each on three test JPEGs); the others
    change a few blocks and pass unseen."""
    if data[:3] != b"\xff\xd8\xff":
        return None
    import simplejpeg

    colorspace = "GRAY"
    try:
        if simplejpeg.decode_jpeg_header(data)[2] in ("CMYK", "YCCK"):
            colorspace = "CMYK"  # (libjpeg converts these to nothing else)
        simplejpeg.decode_jpeg(data, colorspace=colorspace, min_height=1, min_width=1, strict=True)
        return None
    except ValueError as e:
        complaint = " ".join(str(e).split())[:200]
    try:  # a warning (the data is damaged) or an error (libjpeg-turbo cannot judge this file)?
        simplejpeg.decode_jpeg(data, colorspace=colorspace, min_height=1, min_width=1, strict=False)
    except ValueError:
        return None
    return complaint or "libjpeg reported a recoverable error"


def image_warnings(data: bytes, field: str = "image") -> list[str]:
    """The ``warnings`` entries a prediction from this image file carries: corrupt JPEG data
    (``jpeg_integrity``), or none."""
    complaint = jpeg_integrity(data)
    if complaint is None:
        return []
    prefix = "Corrupt JPEG data: "
    complaint = complaint[len(prefix):] if complaint.startswith(prefix) else complaint
    return [f"{field}: corrupt JPEG data (libjpeg: {complaint}); the frame was mapped from what decoded, "
            "expect a damaged camera input and lower accuracy"]
