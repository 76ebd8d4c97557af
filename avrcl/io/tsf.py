"""MRtrix track scalar files (``.tsf``): one value per point of each streamline of a ``.tck``.

nibabel (5.x) reads ``.tck`` but not ``.tsf``, so this is a small reader and writer of
the format as MRtrix documents it (mrtrix.readthedocs.io, "Track Scalar File format"):
a text header that starts ``mrtrix track scalars``, ``key: value`` lines and ``END``;
``file: . OFFSET`` gives the data's byte offset and ``datatype`` its type
(``Float32LE``, ``Float32BE``, ``Float64LE``, ``Float64BE``). The data are the values of
each track's points in order, each track followed by a NaN, the file by an Inf, as in
the ``.tck`` it goes with.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence

import numpy as np

from ..core.errors import InputError

MAGIC = "mrtrix track scalars"
DTYPES = {"float32le": "<f4", "float32be": ">f4", "float64le": "<f8", "float64be": ">f8"}
MAX_HEADER = 1 << 20  # bytes of header text read at most
WINDOW = 1 << 20  # values scanned for track ends at a time


def read_tsf_header(path: str) -> tuple[dict[str, str], int, np.dtype]:
    """The header's keys, the data's byte offset and value type; InputError naming the file."""
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER)
    text = head.split(b"\nEND\n", 1)
    if len(text) < 2 or not head.startswith(MAGIC.encode()):
        raise InputError(path, None, f"not a track scalar file: expected a header starting {MAGIC!r} and ending END")
    keys: dict[str, str] = {}
    for line in text[0].decode("latin-1").splitlines()[1:]:
        k, sep, v = line.partition(":")
        if sep:
            keys[k.strip().lower()] = v.strip()
    dt = DTYPES.get(keys.get("datatype", "").lower())
    if dt is None:
        raise InputError(path, None, f"track scalar datatype {keys.get('datatype')!r} is not one of "
                                     "Float32LE, Float32BE, Float64LE, Float64BE")
    fileval = keys.get("file", "").split()
    try:
        if len(fileval) != 2 or fileval[0] != ".":
            raise ValueError
        offset = int(fileval[1])
    except ValueError:
        raise InputError(path, None, f"track scalar 'file: . OFFSET' expected, got {keys.get('file')!r}") from None
    if not len(text[0]) + 5 <= offset <= os.path.getsize(path):
        raise InputError(path, None, f"track scalar data offset {offset} is outside the file")
    return keys, offset, np.dtype(dt)


def read_tsf(path: str) -> Iterator[np.ndarray]:
    """Each track's values (float64), in file order, streamed (a window of values at a time).

    A file that ends without its Inf is truncated: InputError after the last whole track."""
    _, offset, dt = read_tsf_header(path)
    n = (os.path.getsize(path) - offset) // dt.itemsize
    data = np.memmap(path, dtype=dt, mode="r", offset=offset, shape=(n,)) if n else np.zeros(0, dt)
    start = 0
    track = 0
    pos = 0
    while pos < n:
        win = np.asarray(data[pos : pos + WINDOW], dtype=np.float64)
        ends = np.flatnonzero(~np.isfinite(win))
        for e in ends:
            v = win[e]
            if np.isinf(v):
                return
            yield np.asarray(data[start : pos + e], dtype=np.float64)
            track += 1
            start = pos + e + 1
        pos += len(win)
    raise InputError(path, track, "truncated track scalar file: no Inf after the last track")


def write_tsf(path: str | os.PathLike[str], tracks: Sequence[np.ndarray]) -> None:
    """Write per-track values as a Float32LE track scalar file (for tests and demos)."""
    body = np.concatenate([np.append(np.asarray(t, np.float32), np.float32(np.nan)) for t in tracks]
                          + [np.array([np.inf], np.float32)]).astype("<f4")
    lines = [MAGIC, f"count: {len(tracks)}", "datatype: Float32LE"]
    head = "\n".join(lines) + "\nfile: . {}\nEND\n"
    off = len(head.format(0))
    while len(head.format(off)) != off:
        off = len(head.format(off))
    with open(path, "wb") as f:
        f.write(head.format(off).encode())
        f.write(body.tobytes())


def tsf_path(tck: str, field: str) -> tuple[str, list[str]]:
    """The ``.tsf`` file of scalar ``field`` for the tractogram ``tck``: ``field`` itself
    when it names a ``.tsf`` file (relative to the tractogram's folder), else
    ``STEM.FIELD.tsf`` or ``FIELD.tsf`` beside it; returns the first that exists (or
    the first candidate) and the candidates."""
    folder = os.path.dirname(tck)
    stem = os.path.splitext(tck)[0]
    if field.lower().endswith(".tsf"):
        cands = [os.path.join(folder, field)]
    else:
        cands = [f"{stem}.{field}.tsf", os.path.join(folder, f"{field}.tsf")]
    return next((c for c in cands if os.path.isfile(c)), cands[0]), cands
