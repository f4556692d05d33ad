"""BVH files read a block of frames at a time, so a long motion never sits in memory whole.

`open_bvh_stream(path)` reads the HIERARCHY and the MOTION header (with `formats.bvh.parse_bvh`, so the
skeleton, the conventions and the error messages are those of `read_bvh`) and remembers where the frame
lines start; `BvhStream.chunks(n)` then yields `Motion`s of up to n frames in file order, each frame line
checked as `read_bvh` checks it (count of values, numbers, finite), errors naming the file and line.
For work split into tasks, `BvhStream.frame_index()` finds where every frame line starts (one pass, nothing
parsed) and `read_range` reads any range of frames from it (a worker reads its own).
A mismatch between the frame count of the header and the frame lines is found when the stream reaches
it: a reader has then consumed the frames before it, so a command writing outputs must write them
atomically (as every soma command does).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from soma_cli.errors import InputError
from soma_cli.formats import bvh


@dataclass
class BvhStream:
    """path; skeleton (file units); frame_time (s); n_frames (the header's count); header: a Motion with the
    skeleton and no frames (for checks that need only the skeleton); data_offset, first_data_line: where
    the frame lines start (byte offset, 0-based line index)."""

    path: Path
    skeleton: bvh.Skeleton
    frame_time: float
    n_frames: int
    data_offset: int
    first_data_line: int

    @property
    def header(self) -> bvh.Motion:
        return bvh.Motion(self.skeleton, self.frame_time, np.zeros((0, self.skeleton.n_channels)))

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def chunks(self, n_frames: int) -> Iterator[bvh.Motion]:
        """Motions of up to `n_frames` consecutive frames (file units, degrees), in order, covering the file."""
        n_channels = self.skeleton.n_channels
        seen = 0
        with open(self.path, "rb") as stream:
            stream.seek(self.data_offset)
            block: list[str] = []
            block_start = self.first_data_line
            line_index = self.first_data_line - 1
            filled = 0
            for raw in stream:
                line_index += 1
                if b"\x00" in raw:
                    raise InputError(f"{self.path}:{line_index + 1}: binary data (NUL byte) in what should be a "
                                     "BVH text file")
                line = raw.decode("latin-1").rstrip("\r\n")
                if not block:
                    block_start = line_index
                block.append(line)
                if line.strip():
                    filled += 1
                    if seen + filled > self.n_frames:
                        raise InputError(f"{self.path}:{line_index + 1}: more frame lines than 'Frames: "
                                         f"{self.n_frames}' says; fix the count or remove them")
                if filled == n_frames:
                    yield self._motion(block, block_start, filled, n_channels, seen)
                    seen += filled
                    block, filled = [], 0
            if filled:
                yield self._motion(block, block_start, filled, n_channels, seen)
                seen += filled
        if seen != self.n_frames:
            raise InputError(f"{self.path}:{line_index + 1}: the file has {seen} frame lines but 'Frames: "
                             f"{self.n_frames}' says {self.n_frames}; is it truncated?")

    def frame_index(self) -> "FrameIndex":
        """One pass over the frame lines (nothing parsed) -> where each frame line starts, so that tasks can
        read their own frame ranges (`read_range`). Checks the count of frame lines against the header's
        'Frames:' (and NUL bytes) as `chunks` does."""
        offsets = np.empty(self.n_frames + 1, dtype=np.int64)
        lines = np.empty(self.n_frames, dtype=np.int64)
        seen = 0
        line_index = self.first_data_line - 1
        with open(self.path, "rb") as stream:
            stream.seek(self.data_offset)
            position = self.data_offset
            for raw in stream:
                line_index += 1
                if b"\x00" in raw:
                    raise InputError(f"{self.path}:{line_index + 1}: binary data (NUL byte) in what should be a "
                                     "BVH text file")
                if raw.strip():
                    if seen == self.n_frames:
                        raise InputError(f"{self.path}:{line_index + 1}: more frame lines than 'Frames: "
                                         f"{self.n_frames}' says; fix the count or remove them")
                    offsets[seen], lines[seen] = position, line_index
                    seen += 1
                position += len(raw)
        if seen != self.n_frames:
            raise InputError(f"{self.path}:{line_index + 1}: the file has {seen} frame lines but 'Frames: "
                             f"{self.n_frames}' says {self.n_frames}; is it truncated?")
        offsets[seen] = position
        return FrameIndex(offsets, lines)

    def read_range(self, frames: "FrameRange") -> bvh.Motion:
        """The frames of `frames` (a `FrameIndex.range`): a Motion in file units and degrees, each line checked
        as `chunks` checks it."""
        with open(self.path, "rb") as stream:
            stream.seek(frames.start_byte)
            raw = stream.read(frames.stop_byte - frames.start_byte)
        lines = raw.decode("latin-1").replace("\r\n", "\n").split("\n")
        if lines and not lines[-1]:
            lines.pop()
        return self._motion(lines, frames.first_line, frames.n_frames, self.skeleton.n_channels, frames.first_frame)

    def _motion(self, lines: list[str], first_index: int, count: int, n_channels: int, before: int) -> bvh.Motion:
        values = bvh._fast_values(lines, n_channels)
        if values is None or values.shape[0] != count or not np.all(np.isfinite(values)):
            def error(index: int, message: str) -> InputError:
                # the reader counts frames from the block's start; the user counts from the file's
                message = re.sub(r"^frame (\d+)", lambda m: f"frame {int(m.group(1)) + before}", message)
                return InputError(f"{self.path}:{index + 1}: {message}")

            values = bvh._checked_values(lines, first_index, count, n_channels, error)
        return bvh.Motion(self.skeleton, self.frame_time, values)


@dataclass(frozen=True)
class FrameRange:
    """Frames [first_frame, first_frame + n_frames) of a BVH file: bytes [start_byte, stop_byte), the first
    frame on 0-based line first_line. Small and picklable: what a worker needs to read them."""

    start_byte: int
    stop_byte: int
    first_line: int
    first_frame: int
    n_frames: int


@dataclass(frozen=True)
class FrameIndex:
    """offsets (n_frames + 1,) int64: the byte offset where each frame line starts (the last: the end of the
    file); lines (n_frames,) int64: each frame's 0-based line index (for error messages). 16 bytes a frame."""

    offsets: np.ndarray
    lines: np.ndarray

    def range(self, first: int, stop: int) -> FrameRange:
        """Frames [first, stop) (0 <= first < stop <= n_frames)."""
        if not 0 <= first < stop <= len(self.lines):
            raise ValueError(f"frames [{first}, {stop}) are not in [0, {len(self.lines)})")
        return FrameRange(int(self.offsets[first]), int(self.offsets[stop]), int(self.lines[first]), int(first),
                          int(stop - first))


def open_bvh_stream(path) -> BvhStream:
    """Read a BVH file's hierarchy and MOTION header; the frames stay on disk (`BvhStream.chunks`).
    Raises InputError as `read_bvh` does for a bad header."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a BVH file")
    header: list[str] = []
    frames_line = None
    data_offset = None
    try:
        with open(path, "rb") as stream:
            in_motion = False
            for raw in stream:
                if b"\x00" in raw:
                    break  # read_bvh below names the line
                line = _decode(raw).rstrip("\r\n")
                header.append(line)
                words = line.split()
                if words[:1] == ["MOTION"]:
                    in_motion = True
                elif in_motion and frames_line is None and bvh._FRAMES.match(line):
                    frames_line = len(header) - 1
                elif in_motion and frames_line is not None and line.strip():
                    data_offset = stream.tell()
                    break
    except OSError as err:
        raise InputError(f"{path}: cannot read: {err.strerror or err}") from None
    if data_offset is None or frames_line is None:
        bvh.read_bvh(path)  # a file with no frame section: read_bvh says what is wrong (or it is empty)
        raise InputError(f"{path}: no 'Frames:' and 'Frame Time:' lines after MOTION")
    count = bvh._FRAMES.match(header[frames_line]).group(1)
    if not bvh._COUNT.fullmatch(count):
        bvh.parse_bvh("\n".join(header), str(path))  # raises the reader's message for a bad count
    without_frames = list(header)
    without_frames[frames_line] = "Frames: 0"
    motion = bvh.parse_bvh("\n".join(without_frames) + "\n", str(path))
    return BvhStream(path, motion.skeleton, motion.frame_time, int(count), data_offset, len(header))


def _decode(raw: bytes) -> str:
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")  # old exporters write joint names in Latin-1
