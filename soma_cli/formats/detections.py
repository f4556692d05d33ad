"""Writing a detections store's rows (the layout of formats/store.py's "detections" schema, soma-formats(5)).

Every producer of a detections store (soma detect's videos and its OpenPose import, the synthetic subject's
detection model) hands its rows to `DetectionRows` (block by block, memory bounded by a block) or to
`write_detections` (all rows at once), so that the row order, the offsets and the chunking are one code.
"""

from __future__ import annotations

import numpy as np

ROW_CHUNK = 1 << 16
"""Rows per chunk of the row columns (a smaller store has one chunk of its size)."""

ROW_COLUMNS = ("camera", "frame", "marker", "marker_id", "corners", "quality", "filled")


class DetectionRows:
    """The row columns of a detections store being written through `writer` (a formats.store.StoreWriter),
    appended in blocks, then closed by `finish`, which writes the offsets (and `decoded`).

    Each block holds every row of some frames of one camera, or of whole cameras, later in (camera, frame)
    than the blocks before it; its rows may come in any order (`append` sorts them by
    capture.detection.row_order). chunk_rows: rows per chunk (default ROW_CHUNK).
    """

    def __init__(self, writer, n_cameras: int, n_frames: int, *, chunk_rows: int = ROW_CHUNK):
        self.writer = writer
        self.n_frames = int(n_frames)
        chunk = (max(int(chunk_rows), 1),)
        tails = {"corners": (4, 2), "quality": (4,)}
        self.columns = {name: writer.create_array(name, (0,) + tails.get(name, ()), chunks=chunk + tails.get(name, ()),
                                                  fill_value=False if name == "filled" else None)
                        for name in ROW_COLUMNS}
        self.counts = np.zeros((int(n_cameras), self.n_frames), dtype=np.int64)
        self.rows = 0

    def append(self, camera, frame, marker, marker_id, corners, quality, filled=None, *, ordered: bool = False
               ) -> None:
        """One block of rows: camera, frame, marker, marker_id, filled (D,); corners (D, 4, 2); quality (D, 4)
        (filled None: no row is gap-filled). Sorted here before the columns' dtypes are applied, so the
        order is that of the values given; ordered: the rows are in that order already (a sorted spill read
        back), which saves the sort, and the block may then end inside a frame."""
        from soma_cli.capture.detection import row_order

        camera, frame = np.asarray(camera), np.asarray(frame)
        filled = np.zeros(frame.size, dtype=bool) if filled is None else np.asarray(filled)
        order = slice(None) if ordered else row_order(camera, frame, filled, np.asarray(marker_id),
                                                      np.asarray(corners))
        values = {"camera": camera, "frame": frame, "marker": marker, "marker_id": marker_id, "corners": corners,
                  "quality": quality, "filled": filled}
        for name, array in self.columns.items():
            array.append(np.asarray(np.asarray(values[name])[order], dtype=array.dtype))
        np.add.at(self.counts, (camera.astype(np.int64), frame.astype(np.int64)), 1)
        self.rows += int(frame.size)

    def finish(self, decoded=None) -> int:
        """Write the offsets ((C, T+1): the rows of camera c, frame t are offsets[c, t]:offsets[c, t+1]) and,
        when given, `decoded` ((C, T) bool) -> the number of rows."""
        ends = np.cumsum(self.counts.ravel()).reshape(self.counts.shape)
        if self.n_frames:
            offsets = np.concatenate([ends - self.counts, ends[:, -1:]], axis=1)
        else:
            offsets = np.zeros((len(self.counts), 1), dtype=np.int64)
        self.writer.write("offsets", offsets, chunks=(1, self.n_frames + 1))
        if decoded is not None:
            self.writer.write("decoded", decoded, chunks=(1, max(self.n_frames, 1)))
        return self.rows


def write_detections(writer, n_cameras: int, n_frames: int, *, camera, frame, marker, marker_id, corners, quality,
                     filled=None, decoded=None) -> int:
    """All rows of a detections store at once (in any order; `DetectionRows.append` for the arrays), then
    its offsets and, when given, `decoded` -> the number of rows."""
    rows = DetectionRows(writer, n_cameras, n_frames, chunk_rows=min(max(len(frame), 1), ROW_CHUNK))
    rows.append(camera, frame, marker, marker_id, corners, quality, filled)
    return rows.finish(decoded)
