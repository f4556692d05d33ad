"""`soma filter`: the paper's 3D marker refinement of a tracks store (supplementary, "Marker Refinement")."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import typer

from soma_cli.errors import InputError
from soma_cli.runtime import log


def filter(  # noqa: A001 - the subcommand's name
    tracks: Optional[Path] = typer.Argument(
        None, help="A tracks store (from soma triangulate or soma filter). Omitted: the last tracks manifest "
                   "line on stdin.", show_default=False),
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Output tracks store. Default: the input's name with .filtered.tracks.zarr "
                                  "(shot.tracks.zarr -> shot.filtered.tracks.zarr).", show_default=False),
    force: bool = typer.Option(False, "--force", help="Replace the output if it exists."),
    consensus: bool = typer.Option(True, "--consensus/--no-consensus", help="Run the local motion consensus filter."),
    neighbours: int = typer.Option(8, "--neighbours", metavar="K",
                                   help="Neighbouring markers compared by the consensus filter."),
    outlier_threshold: float = typer.Option(
        0.02, "--outlier-threshold", metavar="M",
        help="tau_out, metres: a marker whose frame-to-frame motion differs from its neighbours' median motion "
             "by more is removed from that frame."),
    gap_fill: bool = typer.Option(True, "--gap-fill/--no-gap-fill", help="Fill short gaps by 3D linear interpolation."),
    max_gap: int = typer.Option(2, "--max-gap", metavar="FRAMES", help="Longest gap filled (the paper's tau_max)."),
    median: bool = typer.Option(True, "--median/--no-median", help="Run the temporal median filter."),
    window: int = typer.Option(5, "--window", metavar="FRAMES", help="Median window, an odd number of frames."),
    chunk_frames: int = typer.Option(256, "--chunk-frames", metavar="N", help="Frames per time chunk (memory)."),
) -> None:
    """Refine 3D landmark tracks as the paper's supplementary material does ("Marker Refinement").

    Three steps, each of which can be switched off, run in this order:

    - Local motion consensus (`--consensus`): for every frame t and marker m, the displacement of
      m's centroid (mean of its corners) since frame t - 1 is compared with the median displacement of
      its K nearest markers in frame t - 1 (`--neighbours`, k-d tree); when they differ by more than
      tau_out (`--outlier-threshold`) all corners of m are removed from frame t. The default, 2 cm,
      is set for 25 Hz captures: neighbours on one patch of skin move together up to its rotation,
      about a centimetre per frame in fast exercises, while a wrong reconstruction (a misread id, a
      wrong copy of a repeated id) jumps by a marker's size or more.
    - 3D linear interpolation (`--gap-fill`): a run of at most tau_max missing frames (`--max-gap`,
      the paper's 2) between two valid frames t1 < t2 is filled with
      x_t = ((t2 - t) x_t1 + (t - t1) x_t2) / (t2 - t1).
    - Temporal median (`--median`): each coordinate becomes the median over a centred window of w
      frames (`--window`, odd, default 5) of the valid samples; the window shrinks symmetrically at
      the ends of the capture and missing samples stay missing.

    Consensus runs first, on the triangulated points, where an outlier is one clean jump; its holes
    are then closed by the interpolation and neither step feeds an outlier to the median, which runs
    last. (The consensus filter also removes the frame after a one-frame spike, whose jump back
    disagrees as well; interpolation restores it when the hole is at most `--max-gap` frames long.)

    The capture is processed `--chunk-frames` frames at a time, each chunk read with the frames of
    context the three steps need (1 + max_gap + (w - 1) / 2 before, max_gap + (w - 1) / 2 after), so
    the result equals filtering the whole capture at once.

    The output tracks store has the input's arrays with the refined points and a `changed` bit mask
    (T, L): 1 gap filled, 2 moved by the median, 4 removed by the consensus filter (OR-ed with the
    input's mask, when it has one). Interpolated and removed points have no reprojection error (NaN)
    and no views (0); points moved by the median keep those of their triangulation. The attribute
    filter_log lists the steps of every filter run that made the store, with the number of points each
    changed; the manifest line gives the same counts.
    """
    import numpy as np

    from soma_cli.capture import tracks as tracks_core
    from soma_cli.capture.filters import apply_chunked, markers_of_landmarks
    from soma_cli.formats.manifest import default_output, emit, input_path
    from soma_cli.formats.store import create_store, open_store

    source = input_path(tracks, "tracks", "tracks store")
    if window < 1 or window % 2 == 0:
        raise InputError(f"--window must be an odd number of frames >= 1 (the median is centred), got {window}")
    if max_gap < 0:
        raise InputError(f"--max-gap must be >= 0 frames, got {max_gap}")
    if neighbours < 1:
        raise InputError(f"--neighbours must be >= 1, got {neighbours}")
    if not outlier_threshold > 0 or math.isinf(outlier_threshold):
        raise InputError(f"--outlier-threshold must be a positive number of metres, got {outlier_threshold}")
    if chunk_frames < 1:
        raise InputError(f"--chunk-frames must be >= 1, got {chunk_frames}")
    store = open_store(source, "tracks")
    n_frames, n_landmarks = store["points"].shape[:2]
    if consensus and n_landmarks % tracks_core.CORNERS_PER_MARKER:
        raise InputError(f"{source}: {n_landmarks} landmarks are not 4 corners per marker; the consensus filter "
                         "needs whole markers (--no-consensus to skip it)")
    settings = tracks_core.FilterSettings(consensus=consensus, outlier_threshold_m=outlier_threshold,
                                          neighbours=neighbours, gap_fill=gap_fill, max_gap=max_gap,
                                          median=median, window=window)
    marker_of_landmark = markers_of_landmarks(n_landmarks) if consensus else None
    out = out or _default_output(source, default_output)

    steps = []
    if consensus:
        steps.append({"step": "consensus", "outlier_threshold_m": outlier_threshold, "neighbours": neighbours})
    if gap_fill:
        steps.append({"step": "gap_fill", "max_gap": max_gap})
    if median:
        steps.append({"step": "median", "window": window})
    counts = {"removed_points": 0, "removed_marker_frames": 0, "filled_points": 0, "median_changed_points": 0}
    has_changed = "changed" in store

    def read(start: int, stop: int):
        return store["points"][start:stop]

    def refine(block):
        return tracks_core.refine_tracks(block, settings, marker_of_landmark)

    attrs = {key: value for key, value in store.attrs.items()
             if key not in ("soma_kind", "soma_version", "created_by", "inputs", "soma_complete",
                            "soma_fingerprint", "filter_log")}
    log_entries = list(store.attrs.get("filter_log") or [])
    with create_store(out, "tracks", force=force, inputs=[source], attrs=attrs) as writer:
        chunks = (min(chunk_frames, n_frames) or 1, n_landmarks)
        points_out = writer.create_array("points", (n_frames, n_landmarks, 3), chunks=chunks + (3,),
                                         fill_value=np.nan)
        error_out = writer.create_array("reproj_error", (n_frames, n_landmarks), chunks=chunks, fill_value=np.nan)
        views_out = writer.create_array("n_views", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        changed_out = writer.create_array("changed", (n_frames, n_landmarks), chunks=chunks, fill_value=0)
        halo = tracks_core.refine_tracks_halo(settings)
        with log.progress("filtering", total=n_frames, unit="frames") as advance:
            for start, stop, (points, changed) in apply_chunked(refine, read, n_frames, chunk_frames, halo):
                error = store["reproj_error"][start:stop]
                views = store["n_views"][start:stop]
                no_observation = ~np.all(np.isfinite(points), axis=2) | ((changed & tracks_core.CHANGED_GAP_FILLED) > 0)
                points_out[start:stop] = points.astype(np.float32)
                error_out[start:stop] = np.where(no_observation, np.nan, error)
                views_out[start:stop] = np.where(no_observation, 0, views)
                previous = store["changed"][start:stop] if has_changed else 0
                changed_out[start:stop] = changed | previous
                removed = (changed & tracks_core.CHANGED_CONSENSUS) > 0
                counts["removed_points"] += int(np.count_nonzero(removed))
                if consensus:
                    counts["removed_marker_frames"] += int(np.count_nonzero(
                        removed.reshape(removed.shape[0], -1, tracks_core.CORNERS_PER_MARKER).any(axis=2)))
                counts["filled_points"] += int(np.count_nonzero(changed & tracks_core.CHANGED_GAP_FILLED))
                counts["median_changed_points"] += int(np.count_nonzero(changed & tracks_core.CHANGED_MEDIAN))
                advance(stop - start)
        for step in steps:
            step["changed_points"] = {"consensus": counts["removed_points"], "gap_fill": counts["filled_points"],
                                      "median": counts["median_changed_points"]}[step["step"]]
        writer.attrs["filter_log"] = log_entries + [{"steps": steps}]

    log.info(f"{out}: {counts['removed_marker_frames']} marker-frames removed by consensus, "
             f"{counts['filled_points']} points gap-filled, {counts['median_changed_points']} moved by the median")
    emit("tracks", out, frames=n_frames, landmarks=n_landmarks, **counts)


def _default_output(source: Path, default_output) -> Path:
    """shot.tracks.zarr -> shot.filtered.tracks.zarr (the input's name must not be reused)."""
    plain = default_output(source, "tracks")
    return plain.with_name(plain.name[: -len(".tracks.zarr")] + ".filtered.tracks.zarr")
