"""The annotate stage: the suit's ArUco markers in the texture atlas of the bind scan -> annotation JSON.

Paper section 3.2 and the supplementary's "ArUco Annotation": markers are detected in the unwrapped
texture atlas; those the detector misses (UV distortion, markers cut by a texture seam) are given by hand,
corner by corner, possibly on different UV islands; the manual corners are validated and merged with the
detections into the annotation JSON that `soma bind` reads.

Choices where the paper says nothing:
- every corner, detected or manual, must lie on a UV triangle of the bind mesh (within --snap-px):
  a detection with a corner in the atlas padding is dropped and counted, a manual corner there is refused;
- a detection with a corner beyond its chart's border by more than 2 mm on the surface (a marker cut by a
  seam, read partly in the padding) is dropped and counted too: the marker goes to the missing list, for
  manual corners (`soma_cli.anatomy.atlas.DEFAULT_MAX_EXTRAPOLATION_M`);
- manual markers must turn the right way on the surface (`soma_cli.anatomy.atlas.upright_markers`):
  corners clicked in mirrored order are refused, as mirrored detections are dropped;
- from a --manual file only records with source "manual" are taken, so the output of an earlier run can
  be given back as --manual to go on annotating; its detected records are detected again.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from soma_cli.anatomy.atlas import DEFAULT_SNAP_PX
from soma_cli.errors import InputError
from soma_cli.runtime import log

if TYPE_CHECKING:
    import numpy as np

    from soma_cli.anatomy.atlas import AtlasMarkers

DEFAULT_HOST = "127.0.0.1"


def annotate(atlas: Path, *, mesh: Path, suit: Path, manual: Path | None = None, out: Path | None = None,
             force: bool = False, inverted: bool = False, snap_px: float = DEFAULT_SNAP_PX, serve: bool = False,
             port: int | None = None, host: str | None = None, once: bool = False) -> dict:
    """Detect the suit's markers in the atlas, merge the corners given by hand, write the annotation JSON ->
    its manifest record {"kind": "annotation", "path", "detected", "manual", "missing", "markers",
    "suit_markers", "unassigned_reads", "off_surface_reads", "extrapolated_reads", "atlas"}.

    mesh: the bind skin OBJ with UVs; suit: the suit file; manual: an annotation JSON of corners given by
    hand. out: None for ATLAS_NAME.annotation.json beside the atlas. serve: run the web annotation tool
    (on host:port, DEFAULT_HOST and a free port by default; its address on stderr) until Finish, or the
    first save with `once`, and return the manifest of what was saved.
    """
    if not serve:
        for name, value in (("--port", port), ("--host", host)):
            if value is not None:
                raise InputError(f"{name} applies with --serve only")
        if once:
            raise InputError("--once applies with --serve only")
    out = Path(out) if out is not None else default_output(atlas)
    if out.is_dir():
        raise InputError(f"{out}: is a directory; give a file name with -o")
    if out.exists() and not force:
        raise InputError(f"{out}: exists; pass --force to overwrite it or -o for another name")
    from soma_cli.formats.store import check_output_parent

    check_output_parent(out)

    manual = None if manual is None else Path(manual)
    inputs = load_inputs(atlas, mesh, suit, inverted, snap_px)
    manual_markers = read_manual(manual, inputs) if manual is not None else None
    session = AnnotateSession(inputs, out)
    annotation = session.merge(manual_markers, str(manual) if manual is not None else "manual annotation")
    session.annotation = annotation
    _log_detections(inputs, mesh)  # after every input check: a bad input prints one line only
    if not serve:
        session.write(annotation)
        return _manifest(session)

    from soma_cli.web.annotate_server import AnnotatorBackend, is_loopback, make_server

    host = DEFAULT_HOST if host is None else host
    if not is_loopback(host):
        log.warn(f"serving on {host}: every machine that can reach this one can read the atlas and write {out}")
    backend = AnnotatorBackend(state=session.state, save=session.save_request, atlas_image=inputs.image_bytes,
                               atlas_type=inputs.image_type)
    server = make_server(backend, host, 0 if port is None else port, once=once)
    # printed even with --quiet: without the address the tool cannot be used
    print(f"soma annotate: serving {server.url} (Ctrl-C to stop; Finish on the page saves and stops)",
          file=sys.stderr, flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        server.server_close()
    return _manifest(session)  # serve_forever returns only after a Finish (or --once save) has written the output



def _log_detections(inputs: "AnnotateInputs", mesh: Path) -> None:
    n_unassigned = len(inputs.unassigned_ids)
    log.info(f"{inputs.atlas_path}: {len(inputs.detected)} of {len(inputs.suit_markers)} suit markers detected"
             + (f"; {n_unassigned} read{'s' * (n_unassigned != 1)} of repeated ids left to assign by hand"
                if n_unassigned else ""))
    if inputs.off_surface:
        log.warn(f"{inputs.atlas_path}: {inputs.off_surface} detected markers have a corner in the atlas padding "
                 f"(off every UV triangle of {mesh} by more than {inputs.snap_px:g} px): dropped")
    if inputs.extrapolated:
        from soma_cli.anatomy.atlas import DEFAULT_MAX_EXTRAPOLATION_M

        log.warn(f"{inputs.atlas_path}: {inputs.extrapolated} detected markers have a corner beyond a chart border "
                 f"by more than {DEFAULT_MAX_EXTRAPOLATION_M * 1e3:g} mm on the surface (cut by a seam, read partly "
                 "in the atlas padding): dropped, listed missing for manual annotation")
    if inputs.mirrored:
        log.detail(f"{inputs.atlas_path}: {inputs.mirrored} mirrored reads dropped")


def default_output(atlas: Path) -> Path:
    """`skin_atlas.png` -> `skin_atlas.annotation.json` beside it."""
    return Path(atlas).with_name(f"{Path(atlas).stem}.annotation.json")


def _manifest(session: "AnnotateSession") -> dict:
    return {"kind": "annotation", "path": str(session.out), **session.summary()}


# ---------------------------------------------------------------------------------------- inputs

@dataclass(frozen=True)
class AnnotateInputs:
    """Everything `soma annotate` reads, and the detections.

    image_bytes/image_type: the atlas as the web page gets it (the file itself when it is PNG or JPEG).
    suit_markers: (M, 2) int64 (id, instance) in suit order. vertices (N, 3), faces (F, 3), corner_uv
    (F, 3, 2): the bind mesh. detected: AtlasMarkers of the reads that became suit markers;
    unassigned_ids (U,), unassigned_corners (U, 4, 2): reads of suit ids that no instance took (an id
    printed several times can only be told apart by hand). off_surface, extrapolated, mirrored: counts of
    dropped reads (`soma_cli.anatomy.atlas.DetectionReport`).
    """

    atlas_path: Path
    width: int
    height: int
    image_bytes: bytes
    image_type: str
    dictionary: str
    suit_markers: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    corner_uv: np.ndarray
    snap_px: float
    detected: AtlasMarkers
    unassigned_ids: np.ndarray
    unassigned_corners: np.ndarray
    off_surface: int
    mirrored: int
    extrapolated: int = 0


def load_inputs(atlas: Path, mesh: Path, suit: Path, inverted: bool, snap_px: float) -> AnnotateInputs:
    """Read the suit, the atlas and the mesh, and detect the markers (`soma_cli.anatomy.atlas`)."""
    import numpy as np

    from soma_cli.anatomy.atlas import detect_atlas_markers, detections_to_markers
    from soma_cli.formats.mesh import read_obj_uv
    from soma_cli.formats.suit import load_suit

    suit_record = load_suit(suit)
    suit_markers = np.stack([suit_record.ids, suit_record.instances], axis=1)
    image, image_bytes, image_type = read_atlas_image(atlas)
    height, width = image.shape[:2]
    if suit_record.atlas is not None and (suit_record.atlas.width, suit_record.atlas.height) != (width, height):
        raise InputError(f"{atlas}: the atlas is {width}x{height} pixels but {suit} says "
                         f"{suit_record.atlas.width}x{suit_record.atlas.height}; is it the suit's atlas?")
    if Path(mesh).suffix.lower() != ".obj":
        raise InputError(f"{mesh}: the mesh must be an OBJ with texture coordinates (faces v/vt), to map the atlas")
    vertices, faces, uv, uv_faces = read_obj_uv(mesh)
    corner_uv = uv[uv_faces]

    ids, corners = detect_atlas_markers(image, suit_record.dictionary, inverted)
    detected, report = detections_to_markers(ids, corners, corner_uv, width, height, vertices, faces,
                                             suit_record.ids, suit_record.instances, suit_record.positions,
                                             snap_px=snap_px)
    unassigned = report.unassigned[np.isin(ids[report.unassigned], suit_record.ids)]
    return AnnotateInputs(Path(atlas), int(width), int(height), image_bytes, image_type, suit_record.dictionary,
                          suit_markers, vertices, faces, corner_uv, float(snap_px), detected, ids[unassigned],
                          corners[unassigned], len(report.off_surface), len(report.mirrored),
                          len(report.extrapolated))


def read_atlas_image(path: Path):
    """An 8-bit atlas image (formats.suit.read_atlas_image) -> (image (H, W) or (H, W, 3|4) uint8, bytes for
    the browser, their MIME type)."""
    import cv2

    from soma_cli.formats.suit import read_atlas_image as read_image

    path = Path(path)
    image, data = read_image(path)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return image, data, "image/png"
    if data[:3] == b"\xff\xd8\xff":
        return image, data, "image/jpeg"
    ok, encoded = cv2.imencode(".png", image)  # TIFF, BMP...: browsers cannot show them
    if not ok:
        raise InputError(f"{path}: cannot convert the atlas to PNG for the web page")
    return image, encoded.tobytes(), "image/png"


def read_manual(path: Path, inputs: AnnotateInputs):
    """The --manual file -> AtlasMarkers of its manual records (NaN corners where a record gives none)."""
    import numpy as np

    from soma_cli.formats.annotation import load_annotation

    annotation = load_annotation(path, partial=True)
    if annotation.dictionary != inputs.dictionary:
        raise InputError(f"{path}: dictionary {annotation.dictionary} but the suit's is {inputs.dictionary}")
    if annotation.width is not None and (annotation.width, annotation.height) != (inputs.width, inputs.height):
        raise InputError(f"{path}: made on a {annotation.width}x{annotation.height} atlas, but {inputs.atlas_path} "
                         f"is {inputs.width}x{inputs.height}")
    markers = annotation.markers
    n_detected = int((~markers.manual).sum())
    if n_detected:
        log.detail(f"{path}: {n_detected} detected records ignored (markers are detected again)")
    markers = markers.take(np.flatnonzero(markers.manual))
    outside = _outside_atlas(markers.corners, inputs.width, inputs.height)
    if outside:
        raise InputError(f"{path}: corners outside the {inputs.width}x{inputs.height} atlas: {outside}")
    return markers


def _outside_atlas(corners, width: int, height: int) -> str:
    """'ID/INSTANCE corner C, ...' of given corners outside -0.5..W-0.5 x -0.5..H-0.5 ('' when none)."""
    import numpy as np

    from soma_cli.anatomy.atlas import listed

    x, y = corners[..., 0], corners[..., 1]
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(x) & ~((x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5))
    return listed(f"corner {c} at ({corners[m, c, 0]:g}, {corners[m, c, 1]:g})" for m, c in zip(*np.nonzero(bad)))


# --------------------------------------------------------------------------------------- session

class AnnotateSession:
    """The merge of detections and manual corners, shared by the command line and the web server.

    `merge` validates manual markers (merge rule, on the mesh, upright) and returns the Annotation;
    `state` and `save_request` are the web server's backend (called from its threads, one at a time).
    """

    def __init__(self, inputs: AnnotateInputs, out: Path):
        import threading

        self.inputs = inputs
        self.out = Path(out)
        self.annotation = None
        self.saves = 0
        self._lock = threading.RLock()

    def merge(self, manual, source: str):
        """Manual AtlasMarkers (or None) -> the Annotation; InputError naming every bad manual marker by
        id/instance."""
        import numpy as np

        from soma_cli.anatomy.atlas import AtlasMarkers, merge_annotations
        from soma_cli.formats.annotation import Annotation

        inputs = self.inputs
        manual = AtlasMarkers.empty() if manual is None else manual
        markers, missing, _unused = merge_annotations(inputs.detected, manual, inputs.suit_markers, source)
        problems = manual_surface_problems(markers.take(np.flatnonzero(markers.manual)), inputs)
        if problems:
            raise InputError(f"{source}: {problems}")
        return Annotation.make(markers, self._atlas_reference(), inputs.width, inputs.height, inputs.dictionary,
                               missing)

    def write(self, annotation) -> None:
        """Write the output (atomically) and make `annotation` the current one."""
        from soma_cli.formats.annotation import save_annotation

        save_annotation(self.out, annotation)
        self.annotation = annotation
        self.saves += 1

    def summary(self) -> dict:
        """The manifest's counts for the current annotation."""
        markers = self.annotation.markers
        n_manual = int(markers.manual.sum())
        return {"detected": len(markers) - n_manual, "manual": n_manual, "missing": int(len(self.annotation.missing)),
                "markers": len(markers), "suit_markers": int(len(self.inputs.suit_markers)),
                "unassigned_reads": int(len(self.inputs.unassigned_ids)),
                "off_surface_reads": self.inputs.off_surface, "extrapolated_reads": self.inputs.extrapolated,
                "atlas": str(self.inputs.atlas_path)}

    def _atlas_reference(self) -> str:
        """The atlas path as the annotation stores it: relative to the output's folder."""
        return os.path.relpath(self.inputs.atlas_path.resolve(), self.out.parent.resolve())

    # --- web backend

    def state(self) -> dict:
        """What the page shows (GET /api/state): the atlas, the suit's markers, every detection assigned to a
        suit marker ("detected", also those a manual marker replaces), the reads left to assign by hand
        ("unassigned"), the manual markers and the markers missing from the current annotation, and the
        manifest's counts."""
        import numpy as np

        with self._lock:
            inputs, annotation = self.inputs, self.annotation
            markers = annotation.markers
            manual = markers.take(np.flatnonzero(markers.manual))
            return {
                "atlas": {"url": "/atlas", "width": inputs.width, "height": inputs.height,
                          "path": str(inputs.atlas_path)},
                "dictionary": inputs.dictionary,
                "output": str(self.out),
                "saves": self.saves,
                "suit": [{"id": int(i), "instance": int(j)} for i, j in inputs.suit_markers],
                "detected": _marker_list(inputs.detected),
                "unassigned": [{"id": int(i), "corners": c.tolist()}
                               for i, c in zip(inputs.unassigned_ids, inputs.unassigned_corners)],
                "manual": _marker_list(manual),
                "missing": [{"id": int(i), "instance": int(j)} for i, j in annotation.missing],
                "counts": self.summary(),
            }

    def save_request(self, body) -> dict:
        """A POSTed body {"manual": [{"id", "instance", "corners": [[x, y] | null] * 4}, ...]} -> merged,
        validated and written to the output; returns the new state. InputError says what is wrong."""
        with self._lock:  # one save at a time: the file written is the state kept
            self.write(self.parse_request(body))
            return self.state()

    def parse_request(self, body):
        """Type-check and validate a request body (see `save_request`) -> the merged Annotation."""
        import numpy as np

        from soma_cli.anatomy.atlas import AtlasMarkers, listed, marker_label
        from soma_cli.formats.annotation import FORMAT_NAME, FORMAT_VERSION, annotation_from_json_dict

        if not isinstance(body, dict) or set(body) != {"manual"}:
            raise InputError('request: the body must be the JSON object {"manual": [...]} and nothing else')
        entries = body["manual"]
        if not isinstance(entries, list):
            raise InputError('request: "manual" must be an array of {"id", "instance", "corners"} objects')
        for position, entry in enumerate(entries):
            extra = set(entry) - {"id", "instance", "corners", "source"} if isinstance(entry, dict) else set()
            if extra:
                raise InputError(f"request: manual[{position}]: unknown fields {', '.join(sorted(map(str, extra)))}")
            if isinstance(entry, dict) and entry.get("source", "manual") != "manual":
                raise InputError(f"request: manual[{position}]: \"source\" must be \"manual\"")
        inputs = self.inputs
        document = {"format": FORMAT_NAME, "version": FORMAT_VERSION,
                    "atlas": {"path": str(inputs.atlas_path), "width": inputs.width, "height": inputs.height},
                    "dictionary": inputs.dictionary, "markers": entries}
        parsed = annotation_from_json_dict(document, "request", partial=True).markers
        keys, counts = np.unique(np.stack([parsed.ids, parsed.instances], axis=1).reshape(-1, 2), axis=0,
                                 return_counts=True)
        twice = [marker_label(*k) for k in keys[counts > 1]]
        if twice:
            raise InputError(f"request: markers {listed(twice)} are annotated more than once; "
                             "keep one annotation per (id, instance)")
        manual = AtlasMarkers(parsed.ids, parsed.instances, parsed.corners, np.ones(len(parsed), dtype=bool))
        return self.merge(manual, "request")


def _marker_list(markers) -> list[dict]:
    import numpy as np

    return [{"id": int(markers.ids[m]), "instance": int(markers.instances[m]),
             "corners": [None if not np.isfinite(c).all() else [float(c[0]), float(c[1])] for c in markers.corners[m]]}
            for m in range(len(markers))]


def manual_surface_problems(markers, inputs: AnnotateInputs) -> str:
    """Complete manual markers -> '' or one phrase naming each marker with a corner off the mesh's UV
    triangles (in the padding) or with corners that turn the wrong way on the surface."""
    import numpy as np

    from soma_cli.anatomy.atlas import (atlas_corners_to_surface, listed, marker_label, surface_points,
                                        unit_face_normals, upright_markers)

    if len(markers) == 0:
        return ""
    face, bary = atlas_corners_to_surface(markers.corners, inputs.corner_uv, inputs.width, inputs.height,
                                          inputs.vertices, inputs.faces, inputs.snap_px)
    problems = []
    off = face < 0
    for m in np.flatnonzero(off.any(axis=1)):
        where = ", ".join(f"{c} at ({markers.corners[m, c, 0]:g}, {markers.corners[m, c, 1]:g})"
                          for c in np.flatnonzero(off[m]))
        problems.append(f"{marker_label(markers.ids[m], markers.instances[m])} has corner {where} in the atlas "
                        f"padding (on no UV triangle of the mesh, farther than {inputs.snap_px:g} px)")
    on = np.flatnonzero(~off.any(axis=1))
    if len(on):
        points = surface_points(inputs.vertices, inputs.faces, face[on].reshape(-1),
                                bary[on].reshape(-1, 3)).reshape(len(on), 4, 3)
        normals = unit_face_normals(inputs.vertices, inputs.faces)[face[on]].sum(axis=1)
        for m in on[~upright_markers(points, normals)]:
            problems.append(f"{marker_label(markers.ids[m], markers.instances[m])} has its corners in mirrored "
                            "order on the surface")
    if not problems:
        return ""
    return (f"{len(problems)} bad manual markers: {listed(problems)}; click the corners of the marker image in "
            "the order top-left, top-right, bottom-right, bottom-left, each on the mesh's UV islands")
