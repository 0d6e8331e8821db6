"""LZF (the liblzf format), as PCL's ``binary_compressed`` PCD data uses it.

A stream is a sequence of chunks, each starting with a control byte:

- ``ctrl < 32``: a literal run of ``ctrl + 1`` bytes follows;
- otherwise a back-reference: length ``(ctrl >> 5) + 2`` (a following byte extends length 7),
  offset ``((ctrl & 0x1f) << 8) + next byte + 1`` bytes back into the output.
"""

from __future__ import annotations

import bisect

import numpy as np

__all__ = ["lzf_compress", "lzf_decompress"]

_LZF_MAX_OFF = 1 << 13  # 13-bit back-reference offset (+1)
_LZF_MAX_REF = (1 << 8) + (1 << 3)  # longest match: 264 bytes
_LZF_MAX_LIT = 1 << 5  # longest literal run: 32 bytes


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decompresses liblzf ``data`` to exactly ``expected_size`` bytes.

    Raises:
        ValueError: corrupt input (a run or reference past either end) or a size mismatch.
    """
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            run = ctrl + 1
            if i + run > n:
                raise ValueError("LZF literal run goes past the end of the data")
            out += data[i : i + run]
            i += run
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("LZF data ends inside a back-reference")
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError("LZF data ends inside a back-reference")
        ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise ValueError("LZF back-reference points before the start of the data")
        end = ref + length
        if end <= len(out):
            out += out[ref:end]
        else:  # overlapping copy: the last (len(out) - ref) bytes repeat
            pattern = bytes(out[ref:])
            out += (pattern * (length // len(pattern) + 1))[:length]
        if len(out) > expected_size:
            raise ValueError("LZF data decompresses to more bytes than the header says")
    if len(out) != expected_size:
        raise ValueError(
            f"LZF data decompresses to {len(out)} bytes; the header says {expected_size}"
        )
    return bytes(out)


def lzf_compress(data: bytes) -> bytes:
    """Compresses to the liblzf format (greedy matches of >= 3 bytes within 8 KiB).

    The match finder is vectorised with numpy: for every position, the most recent earlier
    position starting with the same 3 bytes is found by one stable sort of the 3-byte keys,
    so the Python loop runs once per emitted match, not once per input byte.
    """
    buf = np.frombuffer(data, dtype=np.uint8)
    n = len(buf)
    out = bytearray()

    def literals(start: int, stop: int) -> None:
        for s in range(start, stop, _LZF_MAX_LIT):
            chunk = data[s : min(s + _LZF_MAX_LIT, stop)]
            out.append(len(chunk) - 1)
            out.extend(chunk)

    if n < 3:
        literals(0, n)
        return bytes(out)
    b = buf.astype(np.int64)
    keys = (b[:-2] << 16) | (b[1:-1] << 8) | b[2:]
    order = np.argsort(keys, kind="stable")
    same = np.r_[False, keys[order][1:] == keys[order][:-1]]
    prev = np.full(len(keys), -1, dtype=np.int64)
    prev[order[same]] = order[np.flatnonzero(same) - 1]
    valid = (prev >= 0) & (np.arange(len(keys)) - prev <= _LZF_MAX_OFF)
    candidates = np.flatnonzero(valid).tolist()
    cand_prev = prev[valid].tolist()
    i = lit_start = k = 0
    n_cand = len(candidates)
    while True:
        # Python scalars and bytes slices here: this loop runs once per match, and numpy's
        # per-call overhead would dominate on the short matches that are the common case.
        k = bisect.bisect_left(candidates, i, lo=k)
        if k >= n_cand:
            break
        j, p = candidates[k], cand_prev[k]
        maxlen = min(_LZF_MAX_REF, n - j)
        if data[j : j + maxlen] == data[p : p + maxlen]:
            length = maxlen
        else:
            length = 3
            while data[j + length] == data[p + length]:
                length += 1
        literals(lit_start, j)
        off = j - p - 1
        code = length - 2
        if code < 7:
            out.append((code << 5) | (off >> 8))
        else:
            out.append((7 << 5) | (off >> 8))
            out.append(code - 7)
        out.append(off & 0xFF)
        i = lit_start = j + length
    literals(lit_start, n)
    return bytes(out)
