"""Binary PLY of georeferenced soundings, written with numpy (no open3d on the main path).

Each vertex has x, y, z (float64, exact) and the fields a user filters on: the ping index,
the survey line and the ping time. Little-endian, readable by CloudCompare, MeshLab, open3d
and plyfile.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bathyslam.outputs import atomic_path

_PLY_TYPES = {"f8": "double", "f4": "float", "u4": "uint", "i4": "int", "u2": "ushort",
              "i2": "short", "u1": "uchar", "i1": "char"}
_CHUNK = 1 << 20


def write_ply(path: str | Path, points: np.ndarray, comments: tuple[str, ...] = (),
              **fields: np.ndarray) -> Path:
    """Write `points` (N, 3) and per-point `fields` (each (N,), e.g. ping=, line=, time=) as a
    binary little-endian PLY, atomically, with header `comments` (one line each); a full disk
    raises OSError and leaves `path` as it was."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    columns = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    for name, values in fields.items():
        values = np.asarray(values)
        if values.shape != (len(points),):
            raise ValueError(f"PLY field {name}: shape {values.shape}, expected ({len(points)},)")
        columns[name] = values
    dtype = np.dtype([(name, v.dtype.newbyteorder("<")) for name, v in columns.items()])
    header = ["ply", "format binary_little_endian 1.0", "comment written by bathyslam",
              *(f"comment {c}" for c in comments), f"element vertex {len(points)}"]
    header += [f"property {_PLY_TYPES[dtype[name].str[1:]]} {name}" for name in columns]
    header.append("end_header\n")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write("\n".join(header).encode("ascii"))
            for start in range(0, len(points), _CHUNK):  # bounded memory on large surveys
                rows = slice(start, start + _CHUNK)
                vertices = np.empty(len(points[rows]), dtype=dtype)
                for name, values in columns.items():
                    vertices[name] = values[rows]
                fh.write(vertices.tobytes())
    return Path(path)


_NUMPY_TYPES = {v: k for k, v in _PLY_TYPES.items()}


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """The vertex properties of a binary little-endian PLY (as `write_ply` writes), by name."""
    from bathyslam.errors import BathyslamError

    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise BathyslamError(f"{path}: cannot read ({err.strerror})") from None
    head, sep, body = raw.partition(b"end_header\n")
    lines = head.decode("ascii", errors="replace").splitlines()
    if not sep or not lines or lines[0] != "ply" or "format binary_little_endian 1.0" not in lines:
        raise BathyslamError(f"{path}: not a binary little-endian PLY file")
    try:
        n = int(next(line for line in lines if line.startswith("element vertex")).split()[2])
        fields = [(name, "<" + _NUMPY_TYPES[kind]) for kind, name in
                  (line.split()[1:3] for line in lines if line.startswith("property "))]
    except (StopIteration, KeyError, ValueError, IndexError):
        raise BathyslamError(f"{path}: unsupported PLY header") from None
    dtype = np.dtype(fields)
    if len(body) != n * dtype.itemsize:
        raise BathyslamError(f"{path}: {n} vertices of {dtype.itemsize} bytes announced, "
                             f"{len(body)} bytes present (truncated?)")
    vertices = np.frombuffer(body, dtype=dtype)
    return {name: vertices[name] for name in dtype.names}
