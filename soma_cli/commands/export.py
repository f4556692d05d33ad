"""`soma export`: predictions (or a model and a motion, in one go) -> files for graphics tools and previews.

The stage is `soma_cli.pipeline.export`; this module declares the options.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from soma_cli.commands.options import (PREDICTED_CHUNK_HELP, bind_option, bvh_units_option, cameras_option,
                                       chunk_frames_option, color_scale_option, device_option, force_option,
                                       frames_option, joint_map_option, layer_option, model_option, motion_option,
                                       motion_up_option, out_option, retarget_option, size_option,
                                       skeleton_tolerance_option, threads_option, up_option)
from soma_cli.pipeline.export import (DEFAULT_CHUNK_FRAMES, DEFAULT_COLOR_SCALE_MM, DEFAULT_THREADS,  # noqa: F401
                                      FORMATS, MARKER_FORMATS)
from soma_cli.pipeline.prediction import DEFAULT_SIZE, LAYERS  # noqa: F401 - app.py completes FORMATS, LAYERS


def export(
    predictions: Optional[Path] = typer.Argument(
        None, metavar="PREDICTIONS|TRACKS", show_default=False,
        help="A predictions store (soma infer), or a tracks store (soma triangulate, filter or import) for -f "
             "trc, c3d or csv, or with --videos a detections or tracks store. Omitted without --model: the last "
             "predictions (tracks, for those formats; detections or tracks, with --videos) manifest line on "
             "stdin."),
    out: Path = out_option('DIR|FILE', 'The folder to write; for trc, c3d and csv the file (it must not exist, unless --force).', required=True),
    fmt: Optional[str] = typer.Option(
        None, "--format", "-f", metavar="FORMAT",
        show_default="obj; for a tracks store the -o file's suffix if it is one of these, else trc",
        help="obj or ply (one mesh file per frame and layer), pc2 (a point cache per layer), glb (one file, "
             "every layer animated; with --rig skinned, with morph targets), usd (a USD stage, every layer a "
             "time-sampled mesh), png (images) or mp4 (a video per view); of a tracks store: trc (OpenSim, "
             "Pose2Sim), c3d (Vicon, Qualisys, OpenSim) or csv, one marker file."),
    layers: Optional[List[str]] = layer_option(
        "skin, muscle, bone or muscles (the individual muscles, in one mesh as named parts, or one file "
        "each with --split); repeat for several. Default: skin."),
    split: bool = typer.Option(
        False, "--split",
        help="With obj or ply and the muscles layer: one file per muscle and frame (muscles_NAME_F.obj) instead "
             "of one file whose parts are named."),
    rig: bool = typer.Option(
        False, "--rig",
        help="With -f glb or usd: each layer one skinned mesh (the template, its joints and skin weights) played "
             "by the motion's joint rotations, the learned deformation as morph targets (USD blend shapes) and "
             "their weights per frame, instead of one mesh per frame: what game engines and Blender play."),
    morph_error: Optional[float] = typer.Option(
        None, "--morph-error", metavar="MM", show_default="1",
        help="With --rig: the largest distance (millimetres) allowed between a rigged vertex and its prediction, "
             "over every vertex and frame; the morph targets are as many as that takes."),
    videos: Optional[Path] = typer.Option(
        None, "--videos", metavar="DIR", show_default=False,
        help="Of a detections or tracks store, with -f png or mp4: draw the detected corners and ids and the "
             "reprojected tracks on the frames of these videos (one per camera, named after it, as soma detect "
             "reads them)."),
    error_scale: Optional[float] = typer.Option(
        None, "--error-scale", metavar="PX", show_default="2",
        help="With --videos: the reprojection error (pixels) drawn red; 0 is green, half of it yellow."),
    up: Optional[str] = up_option(
        "The up axis of the input's world. Tracks: turned onto TRC's Y (default: the store's up_axis, else "
        "y); C3D and CSV keep the world axes and state it. Meshes: stated in the files' headers (default: "
        "y, soma synth's world); with --retarget, the subject's up axis the motion is turned onto."),
    units: Optional[str] = typer.Option(
        None, "--units", metavar="m|cm|mm", show_default=False,
        help="For trc, c3d and csv: the units of the file. Default: m for trc and csv, mm for c3d."),
    colors: bool = typer.Option(
        False, "--colors",
        help="Colour vertices by their canonical displacement along the bind layer's outward normal: blue "
             "inward, near-white none, red outward (see --color-scale)."),
    color_scale: float = color_scale_option(DEFAULT_COLOR_SCALE_MM),
    frames: Optional[str] = frames_option(
        "Export only these frames (Python slice, frame numbers from 0; e.g. 0:100, ::10). Default: all."),
    model_dir: Optional[Path] = model_option(
        "Predict from this model folder (soma train) and --motion instead of reading a predictions store."),
    motion: Optional[Path] = motion_option(
        "With --model: the motion to deform the body with (on the bind skeleton, or any with --retarget)."),
    bvh_units: str = bvh_units_option('--motion'),
    bind: Optional[Path] = bind_option('The canonical store (for --colors and the muscles layer, and for --model). Default: the one the predictions or the model record.'),
    retarget: bool = retarget_option(),
    joint_map: Optional[Path] = joint_map_option(),
    motion_up: str = motion_up_option(),
    skeleton_tolerance: float = skeleton_tolerance_option("Without --retarget: largest difference (metres) allowed between a joint OFFSET of the motion and the bind skeleton's."),
    cameras: Optional[Path] = cameras_option(
        "For png and mp4: render from these studio cameras (a cameras JSON or calibration file) instead "
        "of a turntable; with --videos, the calibration to reproject the tracks with (default: the one "
        "the detections store embeds)."),
    views: Optional[List[str]] = typer.Option(
        None, "--camera", metavar="CAMERA", show_default=False,
        help="With --cameras, or --videos: only this camera (repeat for several). Default: every camera."),
    size: str = size_option(
        DEFAULT_SIZE, "For the turntable: the size in pixels of each layer's panel."),
    chunk_frames: int = chunk_frames_option(DEFAULT_CHUNK_FRAMES, PREDICTED_CHUNK_HELP),
    threads: int = threads_option(DEFAULT_THREADS, "CPU threads of torch (with --model)."),
    device: str = device_option('With --model: where to run; auto = cuda when a GPU is available.'),
    force: bool = force_option('Replace the output folder if it exists.'),
) -> None:
    """Write predicted layers as files for graphics tools, or render them; or a tracks store's markers.

    Input: a predictions store (soma infer), or --model MODEL --motion MOTION.bvh to predict and export in
    one go (what soma infer then soma export do, without the store in between). The motion is read and
    predicted --chunk-frames frames at a time and every frame written as it comes, so memory does not grow
    with the length of the motion.

    Markers (a tracks store of soma triangulate, filter or import; -f trc, c3d or csv, by default the
    suffix of -o FILE when it is one of them, else trc):
    one file -o FILE with every landmark as a marker, named by the store's landmark_names (soma import's)
    or Lk for landmark k, at the store's frame rate (divided by the --frames step). trc is OpenSim's
    format, Y up as Pose2Sim writes it: the world's up axis (--up; default the store's up_axis, else y)
    is turned onto Y by a cyclic permutation of the axes (up z: TRC X Y Z = world y z x), in metres
    (--units), a missing marker three empty fields. c3d (through ezc3d) keeps the world axes and names
    the up axis in POINT:Y_SCREEN, in millimetres by default, a missing point with residual -1. csv keeps
    the world axes, with "#" lines saying source, units, axes and rate. Layouts in soma-formats(5),
    "Marker files".

    Formats (the files are listed in soma-formats(5), "Export folders"; export.json in the folder says
    what was written):

    - obj, ply: LAYER_FFFFFF.obj or .ply per frame (F the frame number), the store's vertex order, vertex
      normals of the posed mesh; with --colors vertex colours. Each file starts with comments saying the
      layer, frame, source, units (metres) and up axis (--up). The individual muscles (--layer muscles)
      are named parts: in OBJ an `o NAME` and a `g NAME` line before each muscle's faces (Blender, Maya
      and trimesh make one object each); in PLY a face property `part` (the muscle's index) and a
      comment `part K NAME` per muscle; with --split one file per muscle instead,
      muscles_NAME_FFFFFF.obj or .ply, holding that muscle's vertices and faces alone.
    - pc2: LAYER.pc2, a Point Cache 2 file of all frames, and LAYER.obj, the first frame, to apply it to.
    - glb: motion.glb, one binary glTF 2.0 file holding every chosen layer as one node per frame (each
      with its own mesh, POSITION, NORMAL and with --colors COLOR_0; indices shared), shown one at a time
      by an animation named "motion": a STEP sampler on each frame node's scale, 1 during its frame and 0
      otherwise. Per-frame nodes, not morph targets: a morph-target animation needs a weight for every
      target at every keyframe (T x T numbers), per-frame nodes need 3 keys per frame. Without the
      animation the scene shows the first frame.
    - glb --rig: motion.glb holding each layer as one skinned mesh: nodes for the template's joints (named,
      parented as the skeleton), a skin with their inverse bind matrices, per layer POSITION (the canonical
      rest layer), NORMAL, JOINTS_0/WEIGHTS_0 (each vertex's four largest skin weights, renormalised) and
      K morph targets (canonical displacements); the animation "motion" keys every frame: joint rotations,
      the root's translation, the morph weights. The targets are a truncated SVD of the displacements each
      predicted frame needs under the file's own skinning, as many as keep every vertex of every frame
      within --morph-error mm of the prediction after skinning (glTF applies morph targets before
      skinning, as soma's LBS adds canonical displacements). export.json's "rig" says the target count and
      the error reached per layer. Needs the canonical store and the motion the predictions record (or
      --model with --motion); --colors does not apply.
    - usd: motion.usdc, a USD stage (usd-core): /soma/LAYER a mesh whose points are time-sampled at every
      exported frame (time code = frame number, timeCodesPerSecond = the frame rate), metres, up axis
      --up (y or z); the individual muscles one mesh each under /soma/muscles; --colors as a time-sampled
      per-vertex displayColor.
    - usd --rig: motion.usdc as a UsdSkel stage, the same rig as glb --rig: /soma/rig a SkelRoot with the
      Skeleton (joints, bind and rest transforms), its SkelAnimation (local joint translations and
      rotations per frame, the blend-shape weights) and per layer a Mesh of the rest layer with its four
      joint indices and weights per vertex and its morph targets as BlendShapes.

    Overlays (--videos DIR, of a detections or a tracks store, -f png or mp4, default mp4): per camera
    with a video in DIR (matched to the calibration's cameras by name, as soma detect does; --view picks
    some), the original frames with each detected marker's outline, id and corners (light blue; magenta
    for rows made by 2D gap filling), and each landmark of the tracks reprojected through the camera
    (distortion included) as a ring coloured by its reprojection error: green 0, yellow --error-scale/2,
    red --error-scale px and more, grey unknown. The error is the ring's distance to the same corner
    detected in this image, else the track's RMS error over its views. A tracks store draws the corners
    of the detections store it was made from when that store is still there. Cameras: --cameras, else the
    detections store's embedded calibration. CAMERA_FFFFFF.png per frame or CAMERA.mp4 at the store's
    frame rate (over the --frames step).
    - png, mp4: the chosen layers side by side (in --layer order), rendered by the OpenCV rasteriser of
      soma synth: VIEW_FFFFFF.png per frame, or VIEW.mp4 (MPEG-4, at the motion's frame rate over the
      --frames step). VIEW is "turntable" (one camera circling the body once over the exported frames,
      starting in front, at the height of the body's centre) or, with --cameras, each studio camera.

    Colours (--colors): s = D . n, the layer's canonical displacement D (D_skin = D_musc + D_res for skin,
    D_musc for the muscle layer, the carried displacement of each individual-muscle vertex, zero for
    bone) along the outward unit normal n of the canonical (bind) layer, the paper's figures' convention:
    t = clip(s / --color-scale, -1, 1), the colour a straight sRGB blend from near-white (232, 232, 232)
    at t = 0 to blue (33, 102, 172) at t = -1 (inward) or red (178, 24, 43) at t = 1 (outward); the same
    map as soma view.

    Retargeting (--retarget, with --model): joints correspond by name or through --joint-map; motion
    joints the subject lacks are dropped, subject joints the motion lacks keep their bind local
    rotation; both lists are printed on stderr and recorded in export.json. Each mapped joint takes the
    motion's world rotation relative to its rest pose, corrected by the rotation between the two rest
    poses' bone directions (the motion's rest bones, to the nearest mapped joints below, onto the
    subject's: a least-squares rotation for several bones, the shortest arc for one, the parent's for a
    leaf), so a T-pose motion drives an A-pose subject with the same world bone directions; with equal
    rest poses the local rotations are taken over unchanged. The root's position is scaled by the ratio of
    the leg lengths (the rest height of the root above the lowest mapped joint, subject over motion) and
    turned from --motion-up to --up.

    Bad input (an unknown layer, a missing muscles array, a skeleton that is not the subject's without
    --retarget, an existing output) exits 2 with one line before anything is written; a problem found on
    the way (a BVH frame line that is bad, fewer frames than its header says) exits 2 too and removes
    what was written. Prints one manifest line (kind "export") with the folder, format, layers, frame
    count and file count.
    """
    from soma_cli.formats.manifest import emit, input_path
    from soma_cli.pipeline import export as stage

    if model_dir is None:  # the input, else the last manifest of its kind on stdin
        markers = fmt is not None and fmt.lower() in MARKER_FORMATS
        kinds = ("tracks",) if markers else ("predictions", "tracks") if fmt is None else ("predictions",)
        what = "tracks store" if markers else "predictions or tracks store" if fmt is None else "predictions store"
        if videos is not None:
            kinds, what = ("detections", "tracks"), "detections or tracks store"
        predictions = input_path(predictions, kinds, what)
    emit(**stage.export(predictions, out, format=fmt, layers=layers, split=split, up=up, units=units, colors=colors,
                        color_scale=color_scale, frames=frames, model=model_dir, motion=motion, bvh_units=bvh_units,
                        bind=bind, retarget=retarget, joint_map=joint_map, motion_up=motion_up,
                        skeleton_tolerance=skeleton_tolerance, cameras=cameras, views=views,
                        size=size, chunk_frames=chunk_frames, threads=threads, device=device, force=force,
                        rig=rig, morph_error=morph_error, videos=videos, error_scale=error_scale))
