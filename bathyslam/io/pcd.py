"""PCD point-cloud files (PCL's format, the Seaward pings): x, y, z read and written with numpy.

`DATA ascii` and `DATA binary` are read; the row count must match the header's POINTS
(a truncated file, or one with rows beyond the header, is an error, never padded or cut).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bathyslam.errors import SurveyFormatError

_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
          ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_MAX_HEADER = 4096


def read_pcd(path: str | Path) -> np.ndarray:
    """Points (M, 3) float64 of one PCD file; raises SurveyFormatError on a bad file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise SurveyFormatError(f"{path}: cannot read ({err.strerror})") from None
    header, body = _split_header(path, raw)
    fields = header.get("FIELDS", [])
    for axis in "xyz":
        if axis not in fields:
            raise SurveyFormatError(f"{path}: no {axis!r} field (FIELDS {' '.join(fields)})")
    n = _int(path, header, "POINTS",
             _int(path, header, "WIDTH", 0) * _int(path, header, "HEIGHT", 1))
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
    sizes, types = header.get("SIZE", []), header.get("TYPE", [])
    if not (len(counts) == len(sizes) == len(types) == len(fields)):
        raise SurveyFormatError(f"{path}: FIELDS, SIZE, TYPE and COUNT differ in length")
    data = header.get("DATA", [""])[0].lower()
    start = [0, *np.cumsum(counts)]
    columns = [start[fields.index(axis)] for axis in "xyz"]
    if data == "ascii":
        try:
            values = np.array(body.split(), dtype=np.float64)
        except ValueError:
            raise SurveyFormatError(f"{path}: a value in the ASCII data is not a number") from None
        if values.size != n * start[-1]:
            raise SurveyFormatError(f"{path}: header says {n} points of {start[-1]} values, "
                                    f"the data holds {values.size} values (truncated or garbled)")
        return values.reshape(n, start[-1])[:, columns]
    if data == "binary":
        try:
            dtype = np.dtype([(f"f{k}", "<" + _TYPES[(t.upper(), int(s))], (c,))
                              for k, (t, s, c) in enumerate(zip(types, sizes, counts))])
        except (KeyError, ValueError):
            raise SurveyFormatError(f"{path}: unsupported TYPE/SIZE {types} {sizes}") from None
        if len(body) != n * dtype.itemsize:
            raise SurveyFormatError(f"{path}: header says {n} points ({n * dtype.itemsize} bytes), "
                                    f"the data has {len(body)} bytes (truncated or garbled)")
        rows = np.frombuffer(body, dtype=dtype, count=n)
        columns = [rows[f"f{fields.index(a)}"][:, 0] for a in "xyz"]
        return np.column_stack(columns).astype(np.float64)
    raise SurveyFormatError(f"{path}: DATA {data or '(missing)'} is not supported (ascii, binary)")


def _split_header(path: Path, raw: bytes) -> tuple[dict[str, list[str]], bytes]:
    """The header's keywords and the bytes after its DATA line."""
    if not raw:
        raise SurveyFormatError(f"{path}: empty file")
    header: dict[str, list[str]] = {}
    offset = 0
    while offset < min(len(raw), _MAX_HEADER):
        end = raw.find(b"\n", offset)
        end = len(raw) if end < 0 else end
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, raw[offset:]
    raise SurveyFormatError(f"{path}: not a PCD file (no DATA line in the header)")


def _int(path: Path, header: dict, key: str, default: int) -> int:
    try:
        value = int(header[key][0]) if key in header else default
    except (ValueError, IndexError):
        raise SurveyFormatError(f"{path}: {key} is not an integer") from None
    if value < 0:
        raise SurveyFormatError(f"{path}: {key} is negative")
    return value


def write_pcd(path: str | Path, points: np.ndarray, binary: bool = False) -> Path:
    """Write points (M, 3) as a PCD v0.7 file: ASCII float64 (exact), or binary float32 (what
    PCL and open3d write, and all that open3d reads back correctly)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    size = 4 if binary else 8
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\n"
              f"SIZE {size} {size} {size}\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {len(points)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(points)}\n"
              f"DATA {'binary' if binary else 'ascii'}\n")
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        if binary:
            fh.write(points.astype("<f4").tobytes())
        else:
            fh.write("".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist()).encode())
    return Path(path)
