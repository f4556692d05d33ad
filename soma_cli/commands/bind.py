"""`soma bind`: the subject's canonical template -> canonical store (soma_cli.pipeline.bind)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (bvh_units_option, force_option, inverted_option, out_option, snap_px_option,
                                       suit_option)


def bind(
    subject: Optional[Path] = typer.Argument(
        None, metavar="SUBJECT", show_default=False,
        help="A subject folder (with subject.json, as soma synth writes it). Its files can be replaced one by one "
             "with the options below; without it every template file (--skin ... --suit) must be given. Omitted "
             "with none of them given: the last subject manifest line on stdin."),
    skin: Optional[Path] = typer.Option(None, "--skin", metavar="MESH", show_default=False,
                                        help="Skin layer S_bind in the bind pose (OBJ/PLY, metres)."),
    muscle: Optional[Path] = typer.Option(None, "--muscle", metavar="MESH", show_default=False,
                                          help="Muscle layer M_bind (same vertex order and faces as the skin)."),
    bone: Optional[Path] = typer.Option(None, "--bone", metavar="MESH", show_default=False,
                                        help="Bone layer B_bind (same vertex order and faces as the skin)."),
    skin_weights: Optional[Path] = typer.Option(None, "--skin-weights", metavar="FILE.json", show_default=False,
                                                help="Skin weights JSON (soma-skin-weights) of the skin vertices."),
    skeleton: Optional[Path] = typer.Option(
        None, "--skeleton", metavar="FILE.bvh", show_default=False,
        help="The bind skeleton: frame 0 of this BVH is the bind (rest) pose."),
    muscles: Optional[Path] = typer.Option(
        None, "--individual-muscles", metavar="DIR", show_default=False,
        help="Folder of individual muscles, one closed mesh NAME.obj per muscle (all *.obj, sorted by name)."),
    uv_mesh: Optional[Path] = typer.Option(
        None, "--uv-mesh", metavar="MESH.obj", show_default=False,
        help="The skin mesh with the texture atlas UVs (faces v/vt): same faces and vertices as --skin."),
    suit: Optional[Path] = suit_option(
        "The suit: dictionary and markers (id, instance) in suit order."),
    atlas: Optional[Path] = typer.Option(
        None, "--atlas", metavar="IMAGE", show_default=False,
        help="The suit's texture atlas image (searched for markers when no annotation is given). Default: the "
             "subject's, else the image the suit file names."),
    annotation: Optional[Path] = typer.Option(
        None, "--annotation", metavar="FILE.json", show_default=False,
        help="The annotation JSON of soma annotate (marker corners in the atlas). Default: ATLAS_NAME.annotation.json "
             "beside the atlas when it exists, else the atlas is searched for markers here (missing markers stay "
             "unbound, with a warning)."),
    bvh_units: str = bvh_units_option("the skeleton BVH"),
    snap_px: float = snap_px_option(
        "A corner off every UV triangle by at most this many atlas pixels (a seam, a chart border) is placed "
        "on the nearest triangle; farther is an error."),
    inverted: bool = inverted_option('Atlas search: the markers are printed white on black.'),
    out: Optional[Path] = out_option('OUT.zarr', 'The canonical store to write. Default: SUBJECT.canonical.zarr beside the subject folder (or beside the skin mesh).'),
    force: bool = force_option('Replace the output if it exists.'),
) -> None:
    """Bind the suit's markers and the individual muscles to the subject's canonical template and write the
    canonical store.

    Steps (paper 3.2-3.3):

    1. Layers: skin, muscle and bone must share one topology and nest without inverted or flat prisms (skin
    over muscle over bone); otherwise an error names the two layers and the first faces.

    2. Markers: each corner of the annotation (atlas pixels) is placed on the skin through the UV triangle
    that holds it and its barycentrics there, p_k = l1 v_a + l2 v_b + l3 v_c (p_bind); its LBS weights are
    the same barycentric blend of the skin weights. Without an annotation the atlas is searched here (both
    reading directions; printed-twice ids told apart by the suit's marker positions) and the markers not
    found stay unbound (NaN), with a warning: give them with soma annotate. Reads with a corner beyond a
    chart's border by more than 2 mm on the surface are refused (markers cut by a seam, read partly in the
    atlas padding: such a corner is continued from one side of the seam and loses accuracy with the
    distance).

    3. Marker -> muscle: a ray from each landmark along the negative normal of its skin triangle; the first
    individual muscle it meets is the landmark's muscle. The bone layer is a barrier (a choice the paper
    leaves open): a ray that reaches the bone before any muscle has none (-1) instead of crossing the body
    to a muscle on the far side.

    4. Individual muscles: every muscle vertex is bound to its closest point on the muscle layer (face,
    barycentrics, offset), so that it follows the layer's canonical displacement.

    5. Skeleton: joint names, parents and OFFSETs of the skeleton BVH, and the joints' world transforms at
    its frame 0, the bind pose (rest = bind pose).

    Prints one manifest line (kind "canonical") with the counts of vertices, joints, markers bound and
    missing, landmarks without a muscle, and muscles.
    """
    from soma_cli.formats.manifest import emit
    from soma_cli.pipeline.bind import bind as bind_subject

    emit(**bind_subject(subject, skin=skin, muscle=muscle, bone=bone, skin_weights=skin_weights, skeleton=skeleton,
                        muscles=muscles, uv_mesh=uv_mesh, suit=suit, atlas=atlas, annotation=annotation,
                        bvh_units=bvh_units, snap_px=snap_px, inverted=inverted, out=out, force=force))
