"""PC2 point caches (the Maya/3ds Max/Blender "Point Cache 2" format): every frame's vertex positions of one
mesh in a single file, applied in a DCC tool to a mesh of the same vertex order.

Layout (little-endian, no padding):
    char[12]  "POINTCACHE2" and a NUL
    int32     file version, 1
    int32     number of points N
    float32   start frame
    float32   sample rate (frames between samples)
    int32     number of samples T
    float32   T x N x 3 positions, sample-major
No library in soma's dependencies writes it, so it is written here: the header first with T = 0, then
each block of frames as it comes, then T patched in, so a long motion streams to disk in bounded memory.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from soma_cli.errors import InputError

MAGIC = b"POINTCACHE2\x00"
VERSION = 1
_HEADER = struct.Struct("<12siiffi")
HEADER_BYTES = _HEADER.size  # 32


class Pc2Writer:
    """Stream frames into a PC2 file: `add(points (t, N, 3))` any number of times, then `close()`."""

    def __init__(self, path, n_points: int, start_frame: float = 0.0, sample_rate: float = 1.0):
        self.path = Path(path)
        self.n_points = int(n_points)
        self.start_frame = float(start_frame)
        self.sample_rate = float(sample_rate)
        self.n_samples = 0
        self._stream = open(self.path, "wb")
        self._stream.write(_HEADER.pack(MAGIC, VERSION, self.n_points, self.start_frame, self.sample_rate, 0))

    def add(self, points: np.ndarray) -> None:
        points = np.asarray(points, dtype="<f4")
        points = points.reshape(-1, self.n_points, 3)
        self._stream.write(np.ascontiguousarray(points).tobytes())
        self.n_samples += points.shape[0]

    def close(self) -> None:
        if self._stream.closed:
            return
        self._stream.seek(0)
        self._stream.write(_HEADER.pack(MAGIC, VERSION, self.n_points, self.start_frame, self.sample_rate,
                                        self.n_samples))
        self._stream.close()


def read_pc2(path) -> tuple[np.ndarray, float, float]:
    """Read a PC2 file -> (points (T, N, 3) float32, start frame, sample rate). InputError for a file that is
    not PC2 or whose size does not match its header."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: cannot read: {err.strerror or err}") from None
    if len(data) < HEADER_BYTES or data[:12] != MAGIC:
        raise InputError(f"{path}: not a PC2 point cache (no POINTCACHE2 header)")
    _, version, n_points, start, rate, n_samples = _HEADER.unpack_from(data)
    expected = HEADER_BYTES + 12 * n_points * n_samples
    if version != VERSION or n_points < 0 or n_samples < 0 or len(data) != expected:
        raise InputError(f"{path}: PC2 header (version {version}, {n_points} points, {n_samples} samples) does not "
                         f"match the file's {len(data)} bytes")
    points = np.frombuffer(data, dtype="<f4", offset=HEADER_BYTES).reshape(n_samples, n_points, 3)
    return points.astype(np.float32), float(start), float(rate)
