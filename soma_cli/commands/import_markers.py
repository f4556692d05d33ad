"""`soma import`: a TRC or C3D marker file of another system -> a tracks store (soma_cli.pipeline.import_markers)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from soma_cli.commands.options import force_option, out_option, up_option


def import_markers(
    source: Path = typer.Argument(..., metavar="FILE", show_default=False,
                                  help="A marker file: FILE.trc (OpenSim, Pose2Sim) or FILE.c3d (Vicon, Qualisys, ...)."),
    out: Optional[Path] = out_option('TRACKS.zarr', "The tracks store to write. Default: the file's name with .tracks.zarr (walk.trc -> walk.tracks.zarr)."),
    marker_map: Optional[Path] = typer.Option(
        None, "--map", metavar="MAP.json", show_default=False,
        help="A JSON object {marker name: landmark index, or null to leave it out}. Default: file marker i is "
             "landmark i."),
    landmarks: Optional[int] = typer.Option(
        None, "--landmarks", metavar="L", min=1, show_default=False,
        help="Landmarks in the store (a canonical store's L, for soma residuals). Default: the largest landmark "
             "index + 1."),
    up: Optional[str] = up_option(
        "The up axis of the tracks' world. TRC is Y-up: its Y becomes this axis (z: Pose2Sim's world, "
        "world (x, y, z) = TRC (Z, X, Y)). C3D keeps its axes; this only records the up axis. Default: y "
        "for TRC; for C3D the one its POINT:Y_SCREEN names, else z."),
    force: bool = force_option('Replace the output if it exists.'),
) -> None:
    """Read a TRC or C3D marker file into a tracks store.

    Markers recorded by another system (Vicon, Qualisys, OpenSim's TRC, Pose2Sim) become the landmarks
    of a tracks store, so that they go through soma residuals with their skeleton's BVH and a canonical
    store whose landmarks they are: `--map` says which landmark each named marker is, `--landmarks` how
    many landmarks the store has (the canonical store's L). Without a map the file's markers are the
    landmarks 0, 1, ... in file order.

    Units are converted to metres (TRC's Units, C3D's POINT:UNITS: m, cm or mm). The store's world has
    the up axis `--up`: a TRC file (Y-up by convention) is turned by the cyclic permutation of axes that
    takes its Y onto that axis, the inverse of what soma export -f trc does; a C3D file keeps its axes.
    Missing markers (empty or nan fields in TRC, a negative residual in C3D) are NaN.

    The store records the file's marker names (landmark_names), up_axis, its first frame number and the
    time of its first frame, so that soma export -f trc or -f c3d writes the same file back: the
    numbers agree to the store's float32 (a 1e-7 relative step; 0.2 micrometres at 2 m). Its
    reprojection errors are NaN and view counts 0 (unknown). The layout and the attributes are in
    soma-formats(5), "Marker files". Prints one manifest line (kind "tracks").
    """
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.import_markers import import_markers as import_marker_file

    emit(**import_marker_file(source, out=out, marker_map=marker_map, landmarks=landmarks, up=up, force=force))
