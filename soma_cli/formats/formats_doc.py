"""The prose of soma-formats(5) that cannot be derived from code.

`python -m soma_cli.manpages` builds `man/soma-formats.5` from two sources: the store schemas
(`soma_cli.formats.store.SCHEMAS`: kinds, arrays, dtypes, dimensions, attributes) and the sections here
(conventions, root attributes, the files beside a store, the JSON formats). Keep the two together: a test
fails when the committed page differs from a fresh one, when a dimension name used by a schema is missing
from DIMENSIONS, or when a store written by `create_store` carries root attributes other than
ROOT_ATTRIBUTES.

JSON formats are documented where they are read and written: a module of `soma_cli.formats` that defines
a module-level constant `FORMAT_DOC` gets its own section in the page, with no change here or in the
generator. `FORMAT_DOC` is one of:
- a `(title, body)` tuple,
- a list of such tuples (a module with several formats),
- a str: the body, titled with the module's name.
Sections from `FORMAT_DOC` constants and from JSON_FORMATS below appear sorted by title.

Bodies use a small plain-text markup (the same as command docstrings), dedented with `inspect.cleandoc`:
paragraphs are separated by blank lines and re-filled; a paragraph whose lines are all indented, or
whose first line is a lone backslash-b (click's marker), is printed verbatim (examples, JSON); a
paragraph whose lines start with "- " is a bullet list (continuation lines indented); a paragraph made of
unindented lines each followed by indented lines is a definition list (term, then its meaning);
`backquoted` text is set in bold.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass

from soma_cli.formats.manifest import MAX_MANIFEST_BYTES


@dataclass(frozen=True)
class Section:
    title: str
    body: str


# Dimension names used in the store schemas' shapes (a test checks that every one in use is here).
DIMENSIONS: dict[str, str] = {
    "T": "frames of a shot (time), frame t at t / fps seconds",
    "T1": "T + 1 (row offsets per frame)",
    "L": "landmarks: 4 per suit marker, L = 4 M",
    "M": "markers on the suit",
    "C": "cameras",
    "D": "2D detections, all cameras and frames together",
    "N": "vertices of a layer (skin, muscle and bone share one topology)",
    "F": "triangles of the layers",
    "J": "joints of the skeleton, in BVH order",
    "P": "pose features, P = 9 (J - 1)",
    "K": "individual muscles",
    "K1": "K + 1 (offsets per muscle)",
    "S": "shots of a subject",
    "S1": "S + 1 (frame offsets per shot)",
    "Nm": "vertices of the individual muscles, all muscles concatenated",
    "Fm": "triangles of the individual muscles, all muscles concatenated",
}

# Root attributes every store carries (written by soma_cli.formats.store.StoreWriter), in writing order.
ROOT_ATTRIBUTES: dict[str, str] = {
    "soma_kind": "the store kind, one of the kinds below (string)",
    "soma_version": "version of soma that wrote the store (string)",
    "created_by": "the command line that wrote it (string)",
    "inputs": "paths of the stores and files it was made from, as given on the command line or read "
              "from stdin (list of strings)",
    "soma_complete": "false while the store is being written, set to true last: soma refuses to read a "
                     "store whose soma_complete is not true",
    "soma_fingerprint": "a string identifying the inputs and parameters of the run, or null; an "
                        "unfinished store is resumed (--resume) only by a run with the same fingerprint",
    "soma_integrity": "written with soma_complete: what a whole store holds, {\"version\": 1, \"arrays\": "
                      "{PATH: {\"grid\": chunks per dimension, \"crc32c\": whether its chunks end with a "
                      "CRC-32C, \"n_chunks\": chunks on disk, \"present\": \"all\" or which chunks exist, one "
                      "bit per chunk of the grid in C order, packed (numpy packbits), zlib-compressed, base64}}}; "
                      "absent in stores of soma versions that did not record it",
}

DESCRIPTION = """
This page describes every file soma reads or writes on its own account: the zarr stores that pass
results from one command to the next, the JSON files, and the manifest lines the commands print on
stdout. It is the authority on these formats: where another document disagrees, this page is right.
Standard formats that soma reads or writes (video, images, BVH motion, OBJ/PLY/GLB meshes) are not
described here, only the conventions soma applies to them.

Readers check what this page calls required and ignore what they do not know: a store may hold more
arrays and attributes than its kind lists, and a JSON object more fields.
"""

CONVENTIONS: list[Section] = [
    Section("Units", """
        Lengths are metres in every store and JSON file, times are seconds, frame rates hertz (the
        `fps` attribute), image coordinates pixels. Reports give errors in millimetres and say so in
        the field name. BVH files carry no unit: the commands that read BVH take the size of one BVH
        unit as an option.
    """),
    Section("World frame and cameras", """
        The world frame is the frame of the camera calibration. Cameras follow OpenCV: a world point
        x maps to camera coordinates x_cam = R x + t (x right, y down, z along the viewing direction),
        then to pixels through the intrinsic matrix K and the distortion coefficients
        (k1 k2 p1 p2 [k3 [k4 k5 k6]]). Pixel (0, 0) is the centre of the top-left pixel; x grows to
        the right, y downwards.
    """),
    Section("Rotations", """
        Rotation matrices act on column vectors (x' = R x) and are stored with R[row, column].
        Stored poses use the continuous 6D form of Zhou et al. (2019): the first two columns of R,
        column after column, that is (R00, R10, R20, R01, R11, R21); the matrix is recovered by
        Gram-Schmidt orthonormalisation, the third column being the cross product of the first two.
    """),
    Section("Joints and pose features", """
        Joints are in BVH file order (the order of the HIERARCHY section): the root first, every
        parent before its children, end sites not counted. The pose features of a frame are, for
        every joint but the root in that order, its rotation relative to its parent minus the
        identity, R_rel - I, flattened row by row: P = 9 (J - 1) numbers
        (207 for a 24-joint skeleton).
    """),
    Section("Markers and landmarks", """
        The suit lists its ArUco markers in a fixed order; marker m is the m-th entry of that list
        (counting from 0). Each marker gives four landmarks, its corners: landmark k = 4 m + c, where
        c is the OpenCV corner order of the marker image: 0 top-left, 1 top-right, 2 bottom-right,
        3 bottom-left. So L = 4 M.
    """),
    Section("Missing data", """
        A missing value is NaN in floating-point arrays (stores create float arrays with NaN as the
        fill value) and -1 in integer index arrays where the array's description says so. Where a
        boolean mask is part of a store (for example `mask` in residuals), it is the contract and
        NaN is only a convenience.
    """),
]

STORE_INTRO = """
A store is a directory holding a zarr version 3 group (its `zarr.json` at the top). Arrays are zarr
arrays in C order; how they are chunked and compressed is the writer's choice and readers must not
depend on it. Frame t of a shot is index t along the T axis, counting from 0.

Opening a store checks, before anything is read: the root attributes (soma_kind is the kind the
command needs and soma_complete is true); that every required array of the kind exists with exactly
the listed dtype and number of dimensions; that fixed sizes match and that a dimension name has the
same size in every array of the store; that the required attributes exist. Optional arrays are
checked the same way when present. A failed check ends the command with exit status 2 and a message
naming the store and the problem.

Integrity. The last codec of every array soma writes is zarr's crc32c codec: each chunk file ends with
the CRC-32C of the encoded bytes before it. Zarr leaves out chunks that hold only the fill value, so a
missing chunk file is not in itself an error: the root attribute soma_integrity records which chunks
exist. Every read checks what it reads: a chunk the record lists that is gone, a chunk whose checksum
fails (flipped bytes, a truncated file) and a zarr.json that is not valid JSON end the command with
exit status 2 and a message naming the store, the array and the chunk (or the file). soma info checks
that every recorded chunk is present; soma info --verify reads every chunk and checks its checksum.
"""

STORE_FILES = """
A command never writes a store in place. Beside the output path DIR/NAME it uses:

DIR/.NAME.partial
    the store while it is written. When it is complete, soma_complete is set to true and the
    directory is renamed to DIR/NAME. If the command fails or is interrupted, the partial store is
    deleted, unless the command was run with --resume: then it is kept, and a rerun with --resume
    and the same inputs and parameters (the same soma_fingerprint) continues it.
DIR/.NAME.lock
    an empty file locked (flock, exclusive) by the writer for as long as it writes, and deleted at
    the end. A second command writing the same output fails at once with exit status 2. The lock
    dies with its process, so a lock file left by a killed command is harmless.
DIR/.NAME.old-XXXXXXXX
    with --force, an existing DIR/NAME is renamed to this name, the new store is renamed into place
    and the old one is then deleted.

So a crash never leaves a store at DIR/NAME that looks finished, and an existing output is replaced
only with --force. A command killed outright may leave DIR/.NAME.partial behind: the next run writing
DIR/NAME deletes it, or continues it with --resume.
"""

MANIFEST_DOC = f"""
Every command that writes a result prints one line on stdout for it, when the result is complete: a
JSON object on a single line (UTF-8), flushed at once so that the next command of a pipe can start.
Logs, warnings and progress bars go to stderr, so stdout carries nothing but these lines.

kind
    what the result is: a store kind from this page (for example "tracks") or the name of another
    result the command documents (string, required).
path
    where the result is, as the command wrote it: relative to the current directory unless an
    absolute path was given (string, required).
other fields
    a small summary of the result, different for each command (numbers, strings, lists). Readers
    ignore the fields they do not know.

For example:

    {{"kind": "tracks", "path": "shot_001.tracks.zarr"}}

A command whose input argument is omitted reads its input from stdin instead, which must then not be a
terminal: it reads every line (at most {MAX_MANIFEST_BYTES // (1024 * 1024)} MiB in all), ignores blank
lines, requires every other line to be a JSON object with string fields kind and path, and takes the
last line of the kind it needs (every such line, for a command that takes several inputs). A line that
is not a manifest ends the command with exit status 2 and names the line number.

Default output names are derived from the input: a known .KIND.zarr suffix is replaced, a .zarr or file
suffix dropped, so videos/ gives videos.detections.zarr and shot.detections.zarr gives shot.tracks.zarr.
"""

# JSON formats without a module-level FORMAT_DOC of their own (see the module docstring).
JSON_FORMATS: list[Section] = [
    Section("Manifest lines", MANIFEST_DOC),
]


def _as_sections(value, module_name: str) -> list[Section]:
    """FORMAT_DOC (a (title, body) tuple, a list of them, or a str) -> Sections."""
    where = f"{module_name}.FORMAT_DOC"
    if isinstance(value, str):
        return [Section(module_name.rsplit(".", 1)[-1], value)]
    if isinstance(value, Section):
        return [value]
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, str) for v in value):
        return [Section(*value)]
    if isinstance(value, list) and all(isinstance(v, tuple) and len(v) == 2 and all(isinstance(s, str) for s in v)
                                       for v in value):
        return [Section(*v) for v in value]
    raise TypeError(f"{where}: expected a (title, body) tuple, a list of them, or a str; got {type(value).__name__}")


def collect_format_docs(package: str = "soma_cli.formats") -> list[Section]:
    """The sections of every module-level FORMAT_DOC in the modules of `package` (imports them)."""
    pkg = importlib.import_module(package)
    sections: list[Section] = []
    for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
        if info.ispkg:
            continue
        module = importlib.import_module(f"{package}.{info.name}")
        if hasattr(module, "FORMAT_DOC"):
            sections.extend(_as_sections(module.FORMAT_DOC, module.__name__))
    return sections


def json_format_sections(package: str = "soma_cli.formats") -> list[Section]:
    """JSON_FORMATS plus every collected FORMAT_DOC, sorted by title (case-insensitive)."""
    sections = [*JSON_FORMATS, *collect_format_docs(package)]
    titles = [s.title.casefold() for s in sections]
    duplicates = sorted({t for t in titles if titles.count(t) > 1})
    if duplicates:
        raise ValueError(f"two JSON format sections share a title: {', '.join(duplicates)}")
    return sorted(sections, key=lambda s: s.title.casefold())
