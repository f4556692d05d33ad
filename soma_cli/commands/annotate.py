"""`soma annotate`: the suit's ArUco markers in the texture atlas of the bind scan -> annotation JSON
(soma_cli.pipeline.annotate)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (force_option, host_option, inverted_option, out_option, port_option,
                                       snap_px_option, suit_option)
from soma_cli.pipeline.annotate import DEFAULT_HOST


def annotate(
    atlas: Path = typer.Argument(..., metavar="ATLAS", show_default=False,
                                 help="The texture atlas image of the bind scan (8-bit PNG or JPEG)."),
    mesh: Path = typer.Option(..., "--mesh", metavar="MESH.obj", show_default=False,
                              help="The bind skin mesh the atlas belongs to: OBJ with UVs (faces v/vt)."),
    suit: Path = suit_option(
        "The suit file: dictionary and markers (id, instance).", required=True),
    manual: Optional[Path] = typer.Option(
        None, "--manual", metavar="FILE", show_default=False,
        help="Corners given by hand (annotation JSON; a marker may span several records, corners may be null), "
             "merged with the detections: a marker given by hand replaces its detection."),
    out: Optional[Path] = out_option('OUT.json', 'The annotation JSON to write. Default: beside ATLAS, named ATLAS_NAME.annotation.json.'),
    force: bool = force_option('Overwrite OUT if it exists.'),
    inverted: bool = inverted_option('The markers are printed white on black.'),
    snap_px: float = snap_px_option(
        "A corner off every UV triangle by at most this many atlas pixels (a seam, the border of a chart) "
        "counts as on the nearest one; farther, it lies in the padding and is refused."),
    serve: bool = typer.Option(
        False, "--serve",
        help="Open the web annotation tool: the atlas with the detected markers outlined and the missing ones listed; "
             "click the four corners of a missing marker, pick its id/instance, Save or Finish."),
    port: Optional[int] = port_option(
        None, "With --serve: the TCP port (default 0: a free port; the address is printed on stderr)."),
    host: Optional[str] = host_option(
        None, f"With --serve: the address to listen on (default {DEFAULT_HOST}, this machine only). Any other "
        "address lets other machines read the atlas and write OUT; a warning is printed."),
    once: bool = typer.Option(False, "--once", help="With --serve: stop after the first successful save."),
) -> None:
    """Locate the suit's markers in the texture atlas of the bind scan, detected and given by hand (paper 3.2).

    ArUco markers are detected in the atlas (sub-pixel corners) and merged with the corners given by hand
    into the annotation JSON that `soma bind` reads. Markers cut by texture seams cannot be found by the
    detector: they are listed as missing, for --manual corners or the web tool (--serve) to give; so are
    markers read with a corner beyond a chart's border by more than 2 mm on the surface (read partly in the
    atlas padding, such a corner is continued from one side of the seam and loses accuracy with the
    distance). Every marker ends with exactly four corners in OpenCV order (top-left, top-right,
    bottom-right, bottom-left of the marker image), each on a UV triangle of the mesh. Prints one manifest
    line with the counts of detected, manual and missing markers.
    """
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.annotate import annotate as annotate_atlas

    emit(**annotate_atlas(atlas, mesh=mesh, suit=suit, manual=manual, out=out, force=force, inverted=inverted,
                          snap_px=snap_px, serve=serve, port=port, host=host, once=once))
