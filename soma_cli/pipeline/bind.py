"""The bind stage: the subject's canonical template -> canonical store (paper 3.2-3.3, supplementary "Individual
Muscle Deformation").

Reads the three layers, the skin weights, the bind skeleton, the individual muscles, the skin mesh with the
atlas UVs, the suit and the marker annotation (or searches the atlas itself), and writes everything the later
stages need into one canonical store. The work is done by `soma_cli.anatomy` (atlas -> surface, landmark
binding, ray casts, muscle binding, layer checks); this module reads the files and writes the store.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from soma_cli.anatomy.atlas import DEFAULT_SNAP_PX
from soma_cli.errors import InputError
from soma_cli.runtime import log

UV_MESH_TOLERANCE_M = 1e-5  # the UV mesh must be the skin mesh: same faces, vertices equal to OBJ precision
SUIT_POSITION_REACH_SIDES = 3.0  # a detection farther than this many marker sides from its suit position ...
SUIT_POSITION_REACH_MIN_M = 0.02  # ... (and than this) is not that marker
JOINT_BOX_MARGIN = 0.1  # bind joints may lie this fraction of the skin's size outside its bounding box


def bind(subject: Path | None = None, *, skin: Path | None = None, muscle: Path | None = None,
         bone: Path | None = None, skin_weights: Path | None = None, skeleton: Path | None = None,
         muscles: Path | None = None, uv_mesh: Path | None = None, suit: Path | None = None,
         atlas: Path | None = None, annotation: Path | None = None, bvh_units: str = "auto",
         snap_px: float = DEFAULT_SNAP_PX, inverted: bool = False, out: Path | None = None,
         force: bool = False) -> dict:
    """Bind the suit's markers and the individual muscles to the template and write the canonical store ->
    its manifest record {"kind": "canonical", "path", "vertices", "faces", "joints", "markers",
    "bound_markers", "missing_markers", "landmarks_without_muscle", "muscles", "muscle_vertices"}.

    subject: a subject folder, whose files the keyword paths replace one by one (None: every template file
    given, or the last subject manifest line on stdin). bvh_units: the skeleton BVH's unit ("auto": the unit in
    which its bind joints lie within the skin, metres first for a subject folder's). The others are `soma bind`'s options (`soma bind --help`).
    """
    import numpy as np

    from soma_cli.formats.manifest import default_output
    from soma_cli.formats.store import create_store

    explicit = {"skin": skin, "muscle": muscle, "bone": bone, "skin_weights": skin_weights, "skeleton": skeleton,
                "muscles": muscles, "uv_mesh": uv_mesh, "suit": suit, "atlas": atlas, "annotation": annotation}
    paths = resolve_inputs(None if subject is None else Path(subject), explicit)
    if out is None:
        out = default_output(paths.subject if paths.subject is not None else paths.skin, "canonical")
    out = Path(out)
    if out.exists() and not force:  # before the work; create_store checks again
        raise InputError(f"{out}: output exists; pass --force to replace it, or choose another --out")
    template = read_template(paths, bvh_units)
    markers = read_markers(paths, template, snap_px, inverted)
    binding = bind_template(template, markers, snap_px)

    n_markers = len(markers.suit_markers)
    bound_markers = np.isfinite(binding.landmarks.p_bind).all(axis=1).reshape(n_markers, 4).all(axis=1)
    missing = markers.suit_markers[~bound_markers]
    bound_landmarks = binding.landmarks.face >= 0
    without_muscle = int((bound_landmarks & (binding.muscle_of < 0)).sum())
    attrs = {
        "joint_names": template.joint_names, "muscle_names": template.muscle_names,
        "n_markers": int(n_markers), "n_landmarks": int(4 * n_markers), "n_bound_markers": int(bound_markers.sum()),
        "n_missing_markers": int(len(missing)), "missing_markers": missing.tolist(),
        "n_landmarks_without_muscle": without_muscle, "dictionary": markers.dictionary,
        "marker_size_m": markers.marker_size_m, "annotation": markers.source, "skeleton_units_m": template.units_m,
    }
    inputs = [p for p in (paths.subject, paths.skin, paths.muscle, paths.bone, paths.skin_weights, paths.skeleton,
                          paths.muscles, paths.uv_mesh, paths.suit, markers.annotation_path) if p is not None]
    with create_store(out, "canonical", force=force, inputs=inputs, attrs=attrs) as writer:
        writer.write("skin", template.skin)
        writer.write("muscle", template.muscle)
        writer.write("bone", template.bone)
        writer.write("faces", template.faces)
        writer.write("skin_weights", template.skin_weights)
        writer.write("joint_parents", template.parents)
        writer.write("joint_offsets", template.offsets)
        writer.write("bind_transforms", template.bind_transforms)
        writer.write("p_bind", binding.landmarks.p_bind)
        writer.write("marker_face", binding.landmarks.face)
        writer.write("marker_bary", binding.landmarks.bary)
        writer.write("marker_weights", binding.landmarks.weights)
        writer.write("marker_normal", binding.landmarks.normal)
        writer.write("muscle_of", binding.muscle_of)
        writer.write("suit_markers", markers.suit_markers)
        writer.write("atlas_corners", markers.corners)
        writer.write("marker_source", markers.source_code)
        if template.muscle_names:
            writer.write("muscle_vertices", np.concatenate([v for v, _ in template.muscles]))
            writer.write("muscle_faces", np.concatenate([f for _, f in template.muscles]))
            writer.write("muscle_vertex_offsets", np.cumsum([0] + [len(v) for v, _ in template.muscles]))
            writer.write("muscle_face_offsets", np.cumsum([0] + [len(f) for _, f in template.muscles]))
            writer.write("muscle_bind_face", binding.muscle_face)
            writer.write("muscle_bind_bary", binding.muscle_bary)
            writer.write("muscle_bind_offset", binding.muscle_offset)
    if template.units_note:
        log.info(template.units_note)
    return {"kind": "canonical", "path": str(out), "vertices": int(len(template.skin)),
            "faces": int(len(template.faces)), "joints": len(template.joint_names), "markers": int(n_markers),
            "bound_markers": int(bound_markers.sum()), "missing_markers": int(len(missing)),
            "landmarks_without_muscle": without_muscle, "muscles": len(template.muscle_names),
            "muscle_vertices": int(sum(len(v) for v, _ in template.muscles))}




# ------------------------------------------------------------------------------------------ paths

@dataclass(frozen=True)
class BindPaths:
    """Where each input is. muscles: a folder (or None: no individual muscles); muscle_names: the muscles to
    read from it, in index order; atlas, annotation: None when not given and not found."""

    subject: Path | None
    skin: Path
    muscle: Path
    bone: Path
    skin_weights: Path
    skeleton: Path
    skeleton_from_subject: bool
    muscles: Path | None
    muscle_names: list[str]
    uv_mesh: Path
    suit: Path
    atlas: Path | None
    annotation: Path | None


def resolve_inputs(subject: Path | None, explicit: dict) -> BindPaths:
    """The input paths: the subject folder's, replaced by the explicit ones given (InputError naming the
    options still missing)."""
    from soma_cli.formats.subject import load_subject

    needed = ("skin", "muscle", "bone", "skin_weights", "skeleton", "uv_mesh", "suit")
    if subject is None and all(explicit[key] is None for key in needed):
        from soma_cli.formats.manifest import input_path

        subject = input_path(None, "subject", "subject folder")
    found: dict = {}
    muscle_names: list[str] | None = None
    if subject is not None:
        record = load_subject(subject)
        layers = record.meta.get("layers")
        if not isinstance(layers, dict):
            raise InputError(f"{subject / 'subject.json'}: missing field 'layers'")
        for key in ("skin", "muscle", "bone", "skin_weights", "skeleton"):
            found[key] = record.path("layers", key)
        if "individual_muscles" in layers:
            found["muscles"] = record.path("layers", "individual_muscles")
            muscle_names = record.muscle_names
        for key in ("uv_mesh", "suit"):
            found[key] = record.path(key)
        if "atlas" in record.meta:
            found["atlas"] = record.path("atlas")
        if "annotation" in record.meta:
            found["annotation"] = record.path("annotation")
    skeleton_from_subject = explicit["skeleton"] is None and "skeleton" in found
    for key, value in explicit.items():
        if value is not None:
            found[key] = Path(value)
    if explicit["muscles"] is not None:
        muscle_names = None  # a folder given by hand: every OBJ in it
    lacking = [f"--{key.replace('_', '-')}" for key in needed if key not in found]
    if lacking:
        raise InputError(f"missing inputs {', '.join(lacking)}: give a subject folder or every one of them")
    folder = found.get("muscles")
    if folder is not None:
        if not folder.is_dir():
            raise InputError(f"{folder}: no such folder of individual muscles")
        if muscle_names is None:
            muscle_names = sorted(p.stem for p in folder.glob("*.obj"))
            if not muscle_names:
                raise InputError(f"{folder}: holds no individual muscle (NAME.obj)")
    atlas_path = found.get("atlas")
    annotation_path = found.get("annotation")
    return BindPaths(subject=Path(subject) if subject is not None else None, skin=found["skin"],
                     muscle=found["muscle"], bone=found["bone"], skin_weights=found["skin_weights"],
                     skeleton=found["skeleton"], skeleton_from_subject=skeleton_from_subject, muscles=folder,
                     muscle_names=list(muscle_names or []), uv_mesh=found["uv_mesh"], suit=found["suit"],
                     atlas=atlas_path, annotation=annotation_path)


# --------------------------------------------------------------------------------------- template

@dataclass(frozen=True)
class Template:
    """The template as read and checked. skin, muscle, bone (N, 3) float64; faces (F, 3) int64; skin_weights
    (N, J); joint_names, parents (J,), offsets (J, 3) metres, bind_transforms (J, 4, 4); corner_uv (F, 3, 2);
    muscles: list of (vertices (Nk, 3), faces (Fk, 3)) in muscle_names order; units_m of the skeleton BVH,
    units_note: what --bvh-units auto chose (None when a unit was given)."""

    skin: object
    muscle: object
    bone: object
    faces: object
    skin_weights: object
    joint_names: list[str]
    parents: object
    offsets: object
    bind_transforms: object
    corner_uv: object
    muscle_names: list[str]
    muscles: list
    units_m: float
    units_note: str | None = None


def read_template(paths: BindPaths, units: str) -> Template:
    """Read and check layers, skin weights, skeleton, UV mesh and individual muscles."""
    import numpy as np

    from soma_cli.anatomy.binding import check_layers
    from soma_cli.formats.bvh import AUTO_BVH_UNITS, UNITS_IN_METRES, bvh_units_to_metres, read_bvh
    from soma_cli.formats.mesh import read_mesh, read_obj_uv
    from soma_cli.formats.subject import load_skin_weights

    skin, faces = read_mesh(paths.skin)
    faces = faces.astype(np.int64)
    layers = [skin]
    for path in (paths.muscle, paths.bone):
        vertices, layer_faces = read_mesh(path)
        if len(vertices) == len(skin):
            _same_faces(path, layer_faces, paths.skin, faces)
        layers.append(vertices)
    check_layers(*layers, faces, names=(str(paths.skin), str(paths.muscle), str(paths.bone)))

    raw = read_bvh(paths.skeleton)
    if raw.n_frames < 1:
        raise InputError(f"{paths.skeleton}: the skeleton BVH has no frame; frame 0 must hold the bind pose")
    units_note = None
    if str(units).strip().lower() == AUTO_BVH_UNITS:
        # the subject format says metres, so a subject folder's skeleton is tried in metres first
        order = sorted(UNITS_IN_METRES, key=lambda u: (u != "m") if paths.skeleton_from_subject else 0)
        chosen = next((u for u in order
                       if _joints_inside(raw.scaled(UNITS_IN_METRES[u]).world_transforms()[0, :, :3, 3], skin)), None)
        if chosen is None:
            raise InputError(f"{paths.skeleton}: in no unit ({', '.join(UNITS_IN_METRES)}) do its bind joints lie "
                             f"within the skin {paths.skin}; give the subject's skeleton in its bind pose")
        units, units_note = chosen, f"{paths.skeleton}: --bvh-units auto: {chosen} (the bind joints lie within the skin)"
    units_m = bvh_units_to_metres(units)
    motion = raw.scaled(units_m)
    bind_transforms = motion.world_transforms()[0]
    if not _joints_inside(bind_transforms[:, :3, 3], skin):
        hint = [unit for unit, metres in UNITS_IN_METRES.items()
                if _joints_inside(raw.scaled(metres).world_transforms()[0, :, :3, 3], skin)]
        raise InputError(f"{paths.skeleton}: read with --bvh-units {units}, the bind joints do not lie within the skin "
                         f"{paths.skin}" + (f"; with --bvh-units {hint[0]} they do" if hint else
                                            "; give the subject's skeleton in its bind pose"))
    joint_names = list(motion.skeleton.names)
    if motion.n_frames > 1:
        log.detail(f"{paths.skeleton}: {motion.n_frames} frames; frame 0 is the bind pose")

    weights, _ = load_skin_weights(paths.skin_weights, joint_names)
    if len(weights) != len(skin):
        raise InputError(f"{paths.skin_weights}: weights of {len(weights)} vertices, but {paths.skin} has "
                         f"{len(skin)}; give the weights of this mesh")

    uv_vertices, uv_faces_3d, uv, uv_faces = read_obj_uv(paths.uv_mesh)
    if len(uv_vertices) != len(skin):
        raise InputError(f"{paths.uv_mesh}: {len(uv_vertices)} vertices, the skin {paths.skin} {len(skin)}; the UV "
                         "mesh must be the skin mesh with texture coordinates")
    _same_faces(paths.uv_mesh, uv_faces_3d, paths.skin, faces)
    gap = float(np.abs(uv_vertices - skin).max())
    if gap > UV_MESH_TOLERANCE_M:
        raise InputError(f"{paths.uv_mesh}: vertices differ from {paths.skin} by up to {gap * 1e3:.3g} mm; the UV "
                         "mesh must be the skin mesh in the bind pose")

    muscles = []
    for name in paths.muscle_names:
        vertices, muscle_faces = read_mesh(paths.muscles / f"{name}.obj")
        muscles.append((vertices, muscle_faces.astype(np.int64)))
    if not muscles:
        log.warn("no individual muscles given (--muscles, or layers.individual_muscles of the subject): every "
                 "landmark's muscle is -1")
    return Template(skin=skin, muscle=layers[1], bone=layers[2], faces=faces, skin_weights=weights,
                    joint_names=joint_names, parents=motion.skeleton.parents, offsets=motion.skeleton.offsets,
                    bind_transforms=bind_transforms, corner_uv=uv[uv_faces], muscle_names=list(paths.muscle_names),
                    muscles=muscles, units_m=units_m, units_note=units_note)


def _joints_inside(joints, skin, margin: float = JOINT_BOX_MARGIN) -> bool:
    """Does the skeleton fit the skin? joints (J, 3), skin (N, 3) metres. Every joint must lie in the skin's
    bounding box grown by `margin` of its size, and (J > 1) the joints must span at least half the skin's
    largest extent: a skeleton read in the wrong units lies far outside the body or shrinks to a point."""
    import numpy as np

    lo, hi = skin.min(axis=0), skin.max(axis=0)
    grow = margin * (hi - lo)
    inside = bool(((joints >= lo - grow) & (joints <= hi + grow)).all())
    if len(joints) < 2:
        return inside
    return inside and float(np.ptp(joints, axis=0).max()) >= 0.5 * float(np.ptp(skin, axis=0).max())


def _same_faces(path: Path, layer_faces, reference: Path, faces) -> None:
    import numpy as np

    if layer_faces.shape != faces.shape:
        raise InputError(f"{path}: {len(layer_faces)} faces, {reference} {len(faces)}; the layers must share one "
                         "topology")
    differ = np.flatnonzero((layer_faces != faces).any(axis=1))
    if len(differ):
        raise InputError(f"{path}: face {int(differ[0])} differs from {reference}'s ({len(differ)} faces differ); "
                         "the layers must share one topology")


# ---------------------------------------------------------------------------------------- markers

@dataclass(frozen=True)
class Markers:
    """The marker corners to bind. suit_markers (M, 2) int64 (id, instance); corners (M, 4, 2) atlas pixels
    in suit order, NaN rows for missing markers; source_code (M,) uint8 0 missing, 1 detected, 2 manual;
    width, height of the atlas; source: the annotation path or "detected"; label: the file named in messages."""

    suit_markers: object
    corners: object
    source_code: object
    width: int
    height: int
    dictionary: str
    marker_size_m: float
    source: str
    label: str
    annotation_path: Path | None


def read_markers(paths: BindPaths, template: Template, snap_px: float, inverted: bool) -> Markers:
    """The annotation's corners, or (none given or found) the markers found by searching the atlas."""
    import numpy as np

    from soma_cli.anatomy.atlas import AtlasMarkers, marker_label, merge_annotations, suit_corners
    from soma_cli.formats.suit import load_suit, read_atlas_image

    suit = load_suit(paths.suit)
    suit_markers = np.stack([suit.ids, suit.instances], axis=1)
    atlas = paths.atlas
    if atlas is None and suit.atlas is not None:
        atlas = suit.resolve(suit.atlas.image)
    annotation_path = paths.annotation
    if annotation_path is None and atlas is not None:
        beside = atlas.with_name(f"{atlas.stem}.annotation.json")
        if beside.is_file():
            annotation_path = beside
            log.info(f"markers from {beside} (the annotation beside the atlas)")

    if annotation_path is not None:
        from soma_cli.formats.annotation import load_annotation

        record = load_annotation(annotation_path)
        if record.dictionary != suit.dictionary:
            raise InputError(f"{annotation_path}: dictionary {record.dictionary}, but the suit {paths.suit} uses "
                             f"{suit.dictionary}")
        if suit.atlas is not None and (record.width, record.height) != (suit.atlas.width, suit.atlas.height):
            raise InputError(f"{annotation_path}: made on a {record.width}x{record.height} atlas, but the suit's "
                             f"atlas is {suit.atlas.width}x{suit.atlas.height}")
        try:
            corners = suit_corners(record.markers, suit_markers)
        except InputError as err:
            raise InputError(f"{annotation_path}: {err}") from None
        width, height, chosen = record.width, record.height, record.markers
        source = str(annotation_path)
    else:
        if atlas is None:
            raise InputError(f"no annotation and no atlas image: give --annotation (from soma annotate) or --atlas "
                             f"(the suit {paths.suit} names none)")
        image = read_atlas_image(atlas)[0]
        height, width = image.shape[:2]
        if suit.atlas is not None and (width, height) != (suit.atlas.width, suit.atlas.height):
            raise InputError(f"{atlas}: the atlas is {width}x{height} pixels but {paths.suit} says "
                             f"{suit.atlas.width}x{suit.atlas.height}; is it the suit's atlas?")
        chosen = _search_atlas(image, suit, template, snap_px, inverted)
        chosen, missing, _ = merge_annotations(chosen, AtlasMarkers.empty(), suit_markers)
        corners = suit_corners(chosen, suit_markers)
        source = "detected"
        if len(missing):
            log.warn(f"no annotation given: the search of {atlas} found {len(chosen)} of {len(suit_markers)} markers; "
                     f"{len(missing)} are missing ({', '.join(marker_label(*m) for m in missing[:10])}"
                     f"{' ...' if len(missing) > 10 else ''}) and stay unbound: give them by hand with "
                     f"`soma annotate {atlas} --mesh {paths.uv_mesh} --suit {paths.suit}` and pass --annotation")
    found = np.isfinite(corners).all(axis=(1, 2))
    if not found.any():
        raise InputError(f"{source if annotation_path is not None else atlas}: not one of the {len(suit_markers)} "
                         "suit markers is located; annotate the atlas with soma annotate")
    code = np.zeros(len(suit_markers), dtype=np.uint8)
    code[found] = 1
    manual_rows = _rows_of(chosen.ids[chosen.manual], chosen.instances[chosen.manual], suit_markers)
    code[manual_rows] = 2
    return Markers(suit_markers=suit_markers, corners=corners, source_code=code, width=int(width),
                   height=int(height), dictionary=suit.dictionary, marker_size_m=float(suit.marker_size_m),
                   source=source, label=str(annotation_path if annotation_path is not None else atlas),
                   annotation_path=annotation_path)


def _rows_of(ids, instances, suit_markers):
    import numpy as np

    table = {(int(i), int(j)): m for m, (i, j) in enumerate(suit_markers.tolist())}
    return np.asarray([table[(int(i), int(j))] for i, j in zip(ids, instances)], dtype=np.int64)


def _search_atlas(image, suit, template: Template, snap_px: float, inverted: bool):
    """ArUco search of the atlas -> AtlasMarkers of the reads that became suit markers (`soma_cli.anatomy.atlas`).

    With the suit's marker positions, a read is matched to the instance of its id nearest to it, and refused
    when that is farther than max(3 marker sides, 2 cm) (a wrong decode of an id printed elsewhere); without
    them, an id printed more than once cannot be told apart and is left for manual annotation."""
    from soma_cli.anatomy.atlas import detect_atlas_markers, detections_to_markers

    height, width = image.shape[:2]
    ids, corners = detect_atlas_markers(image, suit.dictionary, inverted)
    reach = max(SUIT_POSITION_REACH_SIDES * suit.marker_size_m, SUIT_POSITION_REACH_MIN_M)
    detected, report = detections_to_markers(ids, corners, template.corner_uv, width, height, template.skin,
                                             template.faces, suit.ids, suit.instances, suit.positions,
                                             max_distance=reach if suit.positions is not None else float("inf"),
                                             snap_px=snap_px)
    log.detail(f"atlas search: {len(ids)} reads, {len(detected)} suit markers; dropped {len(report.off_surface)} "
               f"off the surface, {len(report.extrapolated)} extrapolated beyond a chart border, "
               f"{len(report.mirrored)} mirrored, {len(report.unassigned)} unassigned")
    if len(report.extrapolated):
        from soma_cli.anatomy.atlas import DEFAULT_MAX_EXTRAPOLATION_M

        log.warn(f"atlas search: {len(report.extrapolated)} reads have a corner beyond a chart border by more than "
                 f"{DEFAULT_MAX_EXTRAPOLATION_M * 1e3:g} mm on the surface (markers cut by a seam): dropped, their "
                 "markers stay missing")
    return detected


# ---------------------------------------------------------------------------------------- binding

@dataclass(frozen=True)
class TemplateBinding:
    """landmarks: soma_cli.anatomy.binding.LandmarkBinding (L = 4 M); muscle_of (L,) int64; muscle_face
    (Nm,), muscle_bary (Nm, 3), muscle_offset (Nm, 3): the individual muscles' binding to the muscle layer."""

    landmarks: object
    muscle_of: object
    muscle_face: object
    muscle_bary: object
    muscle_offset: object


def bind_template(template: Template, markers: Markers, snap_px: float) -> TemplateBinding:
    """Landmarks on the skin, their muscles (bone layer as barrier), the muscles on the muscle layer."""
    import numpy as np

    from soma_cli.anatomy.binding import bind_landmarks, bind_muscle_vertices, marker_muscle_map

    landmarks = bind_landmarks(markers.corners, template.corner_uv, markers.width, markers.height, template.skin,
                               template.faces, template.skin_weights, markers.suit_markers, snap_px=snap_px,
                               source=markers.label)
    if template.muscles:
        muscle_of, _ = marker_muscle_map(landmarks.p_bind, landmarks.normal, template.muscles,
                                         barrier=(template.bone, template.faces))
        face, bary, offset = bind_muscle_vertices(template.muscle, template.faces,
                                                  np.concatenate([v for v, _ in template.muscles]))
    else:
        muscle_of = np.full(len(landmarks.p_bind), -1, dtype=np.int64)
        face, bary, offset = np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    return TemplateBinding(landmarks, muscle_of, face, bary, offset)
