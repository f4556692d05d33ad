"""BVH (Biovision hierarchy) motion files: read, write, describe, world positions as CSV.

Data model
- `Skeleton`: joints in file (depth-first) order with `parents` (-1 for the root), `offsets` (J, 3) from the
  OFFSET lines, `channels` per joint (canonical names, file order), and End Sites (parent joint, offset).
- `Motion`: a skeleton, `frame_time` (seconds) and the raw channel `values` (T, C) exactly as in the file
  (degrees for rotations, file units for positions), columns in file order.

Conventions (documented choices where BVH itself is vague)
- Rotation channels may come in any order and any subset of X/Y/Z; a joint's local rotation is the
  product of the elementary rotations in listed order, R = R_a1 @ R_a2 @ R_a3 (intrinsic; "ZXY" means
  R_Z R_X R_Y), angles in degrees. See body/rotations.py.
- Position channels on a non-root joint ADD to its OFFSET (MakeHuman writes zero position channels on every
  joint; letting them replace OFFSET would collapse the skeleton).
- Root: by default the root translation is the root's position channels alone; OFFSET is ignored on the
  axes that have a position channel (what the peer library bvhtoolbox does; its walk01 example has the same
  value in the root OFFSET and in the frame-0 position channels, and adding both doubles the hip height).
  `add_root_offset=True` gives OFFSET + channels instead. A root without position channels sits at OFFSET.
- A joint's local transform is x_parent = R_local x_joint + t_local, t_local = OFFSET (+ position channels).
- Units: BVH has none. Values stay in file units here; `Motion.scaled(bvh_units_to_metres(name))` converts.
- End Sites: fixed points in their parent's frame, named `<Parent>_End` (`<Parent>_End2`, ... when a joint
  has several). In node order (`Skeleton.node_order`), a joint's End Sites follow its child joints; in every
  common file a joint with an End Site has no child joints, so this is the file's order.

Errors: every problem with a file raises `InputError("FILE:LINE: what is wrong; what to do")`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soma_cli.errors import InputError

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
CHANNEL_NAMES = POSITION_CHANNELS + ROTATION_CHANNELS
_CANONICAL_CHANNEL = {name.upper(): name for name in CHANNEL_NAMES}

UNITS_IN_METRES = {"mm": 0.001, "cm": 0.01, "dm": 0.1, "m": 1.0, "in": 0.0254}
AUTO_BVH_UNITS = "auto"
"""`--bvh-units auto`: the unit of UNITS_IN_METRES under which the file's skeleton matches a reference skeleton
(the bind skeleton); the stage that reads the file decides and says which."""


def bvh_units_to_metres(name) -> float:
    """Metres per BVH file unit: a unit name ('mm', 'cm', 'dm', 'm', 'in') or a positive number
    (e.g. '0.0254'). Raises InputError for anything else."""
    text = str(name).strip()
    if text.lower() in UNITS_IN_METRES:
        return UNITS_IN_METRES[text.lower()]
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if math.isfinite(value) and value > 0:
        return value
    raise InputError(f"unknown BVH unit {text!r}; use one of {', '.join(UNITS_IN_METRES)} "
                     f"or a number of metres per file unit")


@dataclass
class Skeleton:
    """A BVH joint hierarchy.

    names: J unique joint names in file order; parents: (J,) int64, -1 for the root (index 0), every parent
    before its children; offsets: (J, 3) float64 OFFSET per joint (file units); channels: J tuples of
    canonical channel names (e.g. ("Xposition", ..., "Zrotation", "Xrotation", "Yrotation")), in file order;
    end_site_parents: (E,) int64 joint index of each End Site; end_site_offsets: (E, 3) float64.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    end_site_parents: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    end_site_offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def __post_init__(self):
        from soma_cli.body.kinematics import check_parents

        self.names = [str(n) for n in self.names]
        self.parents = check_parents(self.parents)
        self.offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1, 3)
        self.channels = [tuple(c) for c in self.channels]
        self.end_site_parents = np.asarray(self.end_site_parents, dtype=np.int64).reshape(-1)
        self.end_site_offsets = np.asarray(self.end_site_offsets, dtype=np.float64).reshape(-1, 3)
        n = len(self.names)
        if not (self.parents.size == len(self.channels) == len(self.offsets) == n) or n == 0:
            raise ValueError("a skeleton needs at least one joint and one parent, OFFSET and channel list each")
        if len(set(self.names)) != n:
            raise ValueError("joint names must be unique")
        if self.parents[0] != -1 or np.any(self.parents[1:] < 0):
            raise ValueError("joint 0 must be the only root (parent -1)")
        for name, chans in zip(self.names, self.channels):
            if any(c not in CHANNEL_NAMES for c in chans) or len(set(chans)) != len(chans):
                raise ValueError(f"joint {name}: channels must be distinct names from {CHANNEL_NAMES}")
        if self.end_site_parents.size != len(self.end_site_offsets) or np.any(
                (self.end_site_parents < 0) | (self.end_site_parents >= n)):
            raise ValueError("each End Site needs a valid parent joint and an OFFSET")

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def n_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    @property
    def channel_starts(self) -> np.ndarray:
        """(J,) column of each joint's first channel in `Motion.values`."""
        sizes = np.array([len(c) for c in self.channels], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(sizes)[:-1]])

    def rotation_order(self, joint: int) -> str:
        """The joint's rotation channel axes in file order, e.g. "ZXY" ("" for none)."""
        return "".join(c[0] for c in self.channels[joint] if c in ROTATION_CHANNELS)

    @property
    def end_site_names(self) -> list[str]:
        names, seen = [], {}
        for p in self.end_site_parents.tolist():
            seen[p] = seen.get(p, 0) + 1
            names.append(f"{self.names[p]}_End" + ("" if seen[p] == 1 else str(seen[p])))
        return names

    def node_order(self) -> list[tuple[str, int]]:
        """Depth-first order of all nodes as ("joint", j) / ("end", e): each joint, then its child joints'
        subtrees, then its End Sites. This is the order BVH writes them (and `write_bvh` does)."""
        children = [[] for _ in self.names]
        for j, p in enumerate(self.parents.tolist()):
            if p >= 0:
                children[p].append(j)
        ends = [[] for _ in self.names]
        for e, p in enumerate(self.end_site_parents.tolist()):
            ends[p].append(e)
        order, stack = [], [("joint", 0)]
        while stack:
            kind, index = stack.pop()
            order.append((kind, index))
            if kind == "joint":
                stack.extend(reversed([("joint", c) for c in children[index]] + [("end", e) for e in ends[index]]))
        return order


def make_skeleton(names, parents, offsets, rotation_order: str = "ZYX", end_site_parents=(),
                  end_site_offsets=()) -> Skeleton:
    """A skeleton with the usual channels: the root Xposition Yposition Zposition + 3 rotations, every other
    joint 3 rotations, all in `rotation_order` (e.g. "ZYX" -> Zrotation Yrotation Xrotation)."""
    from soma_cli.body.rotations import check_order

    order = check_order(rotation_order)
    rotations = tuple(f"{a}rotation" for a in order)
    channels = [POSITION_CHANNELS + rotations] + [rotations] * (len(names) - 1)
    return Skeleton(list(names), np.asarray(parents), np.asarray(offsets, dtype=np.float64), channels,
                    np.asarray(end_site_parents, dtype=np.int64),
                    np.asarray(end_site_offsets, dtype=np.float64).reshape(-1, 3))


@dataclass
class Motion:
    """A skeleton with its raw channel values. values: (T, C) float64, columns in file channel order."""

    skeleton: Skeleton
    frame_time: float
    values: np.ndarray

    def __post_init__(self):
        self.values = np.asarray(self.values, dtype=np.float64).reshape(-1, self.skeleton.n_channels)
        self.frame_time = float(self.frame_time)
        if not (math.isfinite(self.frame_time) and self.frame_time > 0):
            raise ValueError(f"frame_time must be positive, got {self.frame_time}")

    @property
    def n_frames(self) -> int:
        return self.values.shape[0]

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def _channel_columns(self, kind: tuple[str, ...]):
        """(joint, axis 0..2, column) for every channel of the given kind, as three int arrays."""
        joints, axes, columns = [], [], []
        for j, (start, chans) in enumerate(zip(self.skeleton.channel_starts.tolist(), self.skeleton.channels)):
            for k, c in enumerate(chans):
                if c in kind:
                    joints.append(j)
                    axes.append("XYZ".index(c[0]))
                    columns.append(start + k)
        return (np.array(joints, dtype=np.int64), np.array(axes, dtype=np.int64),
                np.array(columns, dtype=np.int64))

    def local_rotations(self) -> np.ndarray:
        """(T, J, 3, 3) local joint rotations (identity for a joint without rotation channels)."""
        from soma_cli.body.rotations import euler_to_matrix

        skeleton = self.skeleton
        rotations = np.broadcast_to(np.eye(3), (self.n_frames, skeleton.n_joints, 3, 3)).copy()
        groups: dict[str, list[int]] = {}
        for j in range(skeleton.n_joints):
            order = skeleton.rotation_order(j)
            if order:
                groups.setdefault(order, []).append(j)
        starts = skeleton.channel_starts
        for order, joints in groups.items():
            columns = np.array([[starts[j] + skeleton.channels[j].index(f"{a}rotation") for a in order]
                                for j in joints])
            rotations[:, joints] = euler_to_matrix(self.values[:, columns], order, degrees=True)
        return rotations

    def local_translations(self, add_root_offset: bool = False) -> np.ndarray:
        """(T, J, 3) local joint translations: OFFSET plus position channels, except that the root's position
        channels replace its OFFSET on their axes unless `add_root_offset` (see the module docstring)."""
        translations = np.broadcast_to(self.skeleton.offsets, (self.n_frames, self.skeleton.n_joints, 3)).copy()
        joints, axes, columns = self._channel_columns(POSITION_CHANNELS)
        is_root = self.skeleton.parents[joints] < 0
        replace = is_root & (not add_root_offset)
        translations[:, joints[replace], axes[replace]] = self.values[:, columns[replace]]
        translations[:, joints[~replace], axes[~replace]] += self.values[:, columns[~replace]]
        return translations

    def world_transforms(self, add_root_offset: bool = False) -> np.ndarray:
        """(T, J, 4, 4) world joint transforms (file units) by forward kinematics."""
        from soma_cli.body.kinematics import forward_kinematics

        return forward_kinematics(self.skeleton.parents, self.local_rotations(),
                                  self.local_translations(add_root_offset))

    def positions(self, include_end_sites: bool = True, add_root_offset: bool = False):
        """World positions (T, N, 3) and their names (N,), in `Skeleton.node_order` (End Sites included
        unless `include_end_sites` is False, then the J joints in file order)."""
        from soma_cli.body.kinematics import end_site_positions

        world = self.world_transforms(add_root_offset)
        joints = world[..., :3, 3]
        if not include_end_sites:
            return joints, list(self.skeleton.names)
        ends = end_site_positions(world, self.skeleton.end_site_parents, self.skeleton.end_site_offsets)
        end_names = self.skeleton.end_site_names
        order = self.skeleton.node_order()
        stacked = np.concatenate([joints, ends], axis=1)
        index = [i if kind == "joint" else self.skeleton.n_joints + i for kind, i in order]
        names = [self.skeleton.names[i] if kind == "joint" else end_names[i] for kind, i in order]
        return stacked[:, index], names

    def scaled(self, metres_per_unit: float) -> "Motion":
        """The same motion with every length (OFFSETs, End Sites, position channels) times `metres_per_unit`."""
        s = float(metres_per_unit)
        sk = self.skeleton
        skeleton = Skeleton(list(sk.names), sk.parents.copy(), sk.offsets * s, list(sk.channels),
                            sk.end_site_parents.copy(), sk.end_site_offsets * s)
        values = self.values.copy()
        _, _, columns = self._channel_columns(POSITION_CHANNELS)
        values[:, columns] *= s
        return Motion(skeleton, self.frame_time, values)


def motion_from_rotations(skeleton: Skeleton, local_rotations, root_translation, frame_time: float) -> Motion:
    """Build a Motion from arrays, e.g. to write a synthetic motion as BVH.

    local_rotations: (T, J, 3, 3); root_translation: (T, 3) in file units (the root's position channels,
    which by this module's convention are the root translation); frame_time: seconds.
    Every joint needs 3 distinct rotation channels (any order) and the root all 3 position channels;
    other position channels are written as 0, so those joints sit at their OFFSET. Angles are written in
    each joint's channel order, in degrees, so `local_rotations()` gives the input back (to ~1e-13).
    """
    from soma_cli.body.rotations import matrix_to_euler

    local_rotations = np.asarray(local_rotations, dtype=np.float64)
    root_translation = np.asarray(root_translation, dtype=np.float64)
    n_frames = local_rotations.shape[0]
    if local_rotations.shape != (n_frames, skeleton.n_joints, 3, 3) or root_translation.shape != (n_frames, 3):
        raise ValueError(f"expected rotations (T, {skeleton.n_joints}, 3, 3) and root translation (T, 3), got "
                         f"{local_rotations.shape} and {root_translation.shape}")
    if not all(c in skeleton.channels[0] for c in POSITION_CHANNELS):
        raise ValueError(f"root joint {skeleton.names[0]} needs Xposition, Yposition and Zposition channels")
    values = np.zeros((n_frames, skeleton.n_channels))
    starts = skeleton.channel_starts
    for j, chans in enumerate(skeleton.channels):
        order = skeleton.rotation_order(j)
        if len(order) != 3:
            raise ValueError(f"joint {skeleton.names[j]} has rotation channels {order!r}; 3 distinct axes needed")
        angles = matrix_to_euler(local_rotations[:, j], order, degrees=True)
        for k, axis in enumerate(order):
            values[:, starts[j] + chans.index(f"{axis}rotation")] = angles[:, k]
    for k, c in enumerate(POSITION_CHANNELS):
        values[:, starts[0] + skeleton.channels[0].index(c)] = root_translation[:, k]
    return Motion(skeleton, frame_time, values)


# ---------------------------------------------------------------------------------------------------------
# reading

_FRAMES = re.compile(r"^\s*Frames\s*:\s*(\S+)\s*$", re.IGNORECASE)
_FRAME_TIME = re.compile(r"^\s*Frame\s+Time\s*:\s*(\S+)\s*$", re.IGNORECASE)
_COUNT = re.compile(r"[0-9]{1,12}")


class _Tokens:
    """Whitespace tokens of the HIERARCHY part, each with its 1-based line number."""

    def __init__(self, path: str, lines: list[str], motion_line: int | None):
        self.path = path
        self.items = [(tok, number) for number, line in enumerate(lines, start=1) for tok in line.split()]
        self.pos = 0
        self.motion_line = motion_line
        self.last_line = max(len(lines), 1)

    def error(self, line: int, message: str) -> InputError:
        return InputError(f"{self.path}:{line}: {message}")

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            if self.motion_line is not None:
                raise self.error(self.motion_line, f"MOTION reached while expecting {what}; "
                                                   f"the HIERARCHY is incomplete (missing '}}'?)")
            raise self.error(self.last_line, f"file ends while expecting {what}; is it truncated?")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def keyword(self, word: str) -> int:
        tok, line = self.next(word)
        if tok.upper() != word.upper():
            raise self.error(line, f"expected {word}, found {_show(tok)}")
        return line

    def name(self, what: str) -> str:
        tok, line = self.next(f"a {what} name")
        if tok in ("{", "}"):
            raise self.error(line, f"{what} has no name (found {_show(tok)}); write '{what} <name>'")
        return tok

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise self.error(line, f"expected a number for {what}, found {_show(tok)}") from None
        if not math.isfinite(value):
            raise self.error(line, f"{what} is {tok}; values must be finite")
        return value


def _show(token: str, limit: int = 40) -> str:
    text = token if len(token) <= limit else token[:limit] + "..."
    return repr(text)


def read_bvh(path) -> Motion:
    """Read a BVH file -> Motion (values in file units and degrees). Raises InputError on any problem."""
    path = Path(path)
    return parse_bvh(_read_text(path), str(path))


def _read_text(path: Path) -> str:
    from soma_cli.formats.textfile import read_file_bytes

    data = read_file_bytes(path, "a BVH file")
    if b"\x00" in data:
        line = data[: data.index(b"\x00")].count(b"\n") + 1
        raise InputError(f"{path}:{line}: binary data (NUL byte) in what should be a BVH text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        return data.decode("latin-1")  # old exporters write joint names in Latin-1


def parse_bvh(text: str, path: str = "<bvh>") -> Motion:
    """Parse BVH text (see `read_bvh`); `path` only names the source in error messages."""
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if not text.strip():
        raise InputError(f"{path}:1: empty file; a BVH file starts with HIERARCHY")
    motion_index = next((i for i, line in enumerate(lines) if line.split()[:1] == ["MOTION"]), None)
    hierarchy_lines = lines if motion_index is None else lines[:motion_index]
    skeleton = _parse_hierarchy(_Tokens(path, hierarchy_lines, None if motion_index is None else motion_index + 1))
    if motion_index is None:
        raise InputError(f"{path}:{len(lines)}: no MOTION section after the HIERARCHY; is the file truncated?")
    frame_time, values = _parse_motion(path, lines, motion_index, skeleton.n_channels)
    return Motion(skeleton, frame_time, values)


def _parse_hierarchy(tokens: _Tokens) -> Skeleton:
    names, parents, offsets, channels = [], [], [], []
    end_parents, end_offsets = [], []
    seen: dict[str, int] = {}

    def joint_body(name: str, line: int, parent: int) -> int:
        if name in seen:
            raise tokens.error(line, f"joint name {_show(name)} used twice (first on line {seen[name]}); "
                                     f"joint names must be unique")
        seen[name] = line
        tokens.keyword("{")
        tokens.keyword("OFFSET")
        offset = [tokens.number(f"OFFSET {axis} of {name}") for axis in "xyz"]
        chans: tuple[str, ...] = ()
        if (tokens.peek() or "").upper() == "CHANNELS":
            chans = channel_list(name)
        names.append(name)
        parents.append(parent)
        offsets.append(offset)
        channels.append(chans)
        return len(names) - 1

    def channel_list(name: str) -> tuple[str, ...]:
        _, line = tokens.next("CHANNELS")
        tok, count_line = tokens.next("the number of channels")
        if not _COUNT.fullmatch(tok) or not 0 <= int(tok) <= 6:
            raise tokens.error(count_line, f"CHANNELS of {name} needs a count from 0 to 6, found {_show(tok)}")
        count, chans = int(tok), []
        for _ in range(count):
            tok, chan_line = tokens.next(f"{count} channel names for {name}")
            canonical = _CANONICAL_CHANNEL.get(tok.upper())
            if canonical is None:
                raise tokens.error(chan_line, f"bad channel name {_show(tok)} for {name} (CHANNELS {count} on line "
                                              f"{line}); channels are {' '.join(CHANNEL_NAMES)}")
            if canonical in chans:
                raise tokens.error(chan_line, f"channel {canonical} listed twice for {name}")
            chans.append(canonical)
        return tuple(chans)

    tokens.keyword("HIERARCHY")
    root_line = tokens.keyword("ROOT")
    stack = [joint_body(tokens.name("ROOT"), root_line, -1)]
    while stack:
        tok, line = tokens.next(f"JOINT, End Site or '}}' closing {names[stack[-1]]}")
        word = tok.upper()
        if word == "JOINT":
            stack.append(joint_body(tokens.name("JOINT"), line, stack[-1]))
        elif word == "END":
            tokens.keyword("Site")
            tokens.keyword("{")
            tokens.keyword("OFFSET")
            parent = stack[-1]
            end_offsets.append([tokens.number(f"End Site OFFSET {axis} under {names[parent]}") for axis in "xyz"])
            end_parents.append(parent)
            close, close_line = tokens.next("'}' closing the End Site")
            if close != "}":
                raise tokens.error(close_line, f"expected '}}' closing the End Site under {names[parent]}, "
                                               f"found {_show(close)}; an End Site holds only an OFFSET")
        elif tok == "}":
            stack.pop()
        elif word == "ROOT":
            raise tokens.error(line, "a second ROOT: only one skeleton per file is supported "
                                     "(or a '}' is missing before it)")
        else:
            raise tokens.error(line, f"expected JOINT, End Site or '}}' inside {names[stack[-1]]}, found {_show(tok)}")
    if tokens.peek() is not None:
        tok, line = tokens.next("MOTION")
        if tok.upper() == "ROOT":
            raise tokens.error(line, "a second ROOT: only one skeleton per file is supported")
        raise tokens.error(line, f"unexpected {_show(tok)} after the hierarchy closed; expected MOTION "
                                 f"(an extra '}}' earlier?)")
    skeleton = Skeleton(names, np.array(parents, dtype=np.int64), np.array(offsets, dtype=np.float64), channels,
                        np.array(end_parents, dtype=np.int64), np.array(end_offsets, dtype=np.float64).reshape(-1, 3))
    if skeleton.n_channels == 0:
        raise tokens.error(root_line, "the hierarchy declares no channels, so there is no motion to read")
    return skeleton


def _parse_motion(path: str, lines: list[str], motion_index: int, n_channels: int) -> tuple[float, np.ndarray]:
    def error(index: int, message: str) -> InputError:
        return InputError(f"{path}:{index + 1}: {message}")

    if len(lines[motion_index].split()) != 1:
        raise error(motion_index, "text after MOTION on its line; MOTION stands alone")

    def next_nonblank(i: int, what: str) -> int:
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise error(len(lines) - 1, f"file ends before the {what} line; is it truncated?")
        return i

    i = next_nonblank(motion_index + 1, "'Frames:'")
    match = _FRAMES.match(lines[i])
    if not match or not _COUNT.fullmatch(match.group(1)):
        raise error(i, f"expected 'Frames: <count>', found {_show(lines[i].strip())}")
    n_frames = int(match.group(1))
    i = next_nonblank(i + 1, "'Frame Time:'")
    match = _FRAME_TIME.match(lines[i])
    try:
        frame_time = float(match.group(1)) if match else float("nan")
    except ValueError:
        frame_time = float("nan")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise error(i, f"expected 'Frame Time: <seconds>' with a positive number, found {_show(lines[i].strip())}")
    data = lines[i + 1:]
    values = _fast_values(data, n_channels)
    if values is None or values.shape[0] != n_frames or not np.all(np.isfinite(values)):
        values = _checked_values(data, i + 1, n_frames, n_channels, error)
    return frame_time, values


def _fast_values(data: list[str], n_channels: int) -> np.ndarray | None:
    """The frame block via numpy's C parser; None when anything is off (the checked path then says what)."""
    if not any(line.strip() for line in data):
        return np.zeros((0, n_channels))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            values = np.loadtxt(io.StringIO("\n".join(data)), dtype=np.float64, comments=None, ndmin=2)
    except ValueError:
        return None
    return values if values.shape[1] == n_channels else None


def _checked_values(data: list[str], first_index: int, n_frames: int, n_channels: int, error) -> np.ndarray:
    """Frame lines parsed one by one, raising at the first bad line (slow path, only on bad files)."""
    rows = []
    last = first_index - 1
    for offset, line in enumerate(data):
        tokens = line.split()
        if not tokens:
            continue
        index = first_index + offset
        last = index
        if len(rows) == n_frames:
            raise error(index, f"more frame lines than 'Frames: {n_frames}' says; fix the count or remove them")
        if len(tokens) != n_channels:
            is_last = not any(rest.strip() for rest in data[offset + 1:])
            hint = " (truncated file?)" if is_last else ""
            raise error(index, f"frame {len(rows) + 1} has {len(tokens)} values but the hierarchy declares "
                               f"{n_channels} channels{hint}")
        try:
            row = [float(t) for t in tokens]
        except ValueError:
            bad = next(t for t in tokens if not _is_float(t))
            raise error(index, f"frame {len(rows) + 1}: {_show(bad)} is not a number") from None
        if not all(math.isfinite(v) for v in row):
            raise error(index, f"frame {len(rows) + 1} has a non-finite value (nan or inf)")
        rows.append(row)
    if len(rows) != n_frames:
        raise error(last, f"the file has {len(rows)} frame lines but 'Frames: {n_frames}' says {n_frames}; "
                          f"is it truncated?")
    return np.array(rows, dtype=np.float64).reshape(n_frames, n_channels)


def _is_float(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


# ---------------------------------------------------------------------------------------------------------
# writing


def format_bvh(motion: Motion) -> str:
    """BVH text for a motion; numbers in Python's shortest round-trip form, so reading it back gives the
    same values bit for bit."""
    sk = motion.skeleton
    if not np.all(np.isfinite(motion.values)) or not np.all(np.isfinite(sk.offsets)) or not np.all(
            np.isfinite(sk.end_site_offsets)):
        raise ValueError("cannot write non-finite values to BVH")
    depth = np.zeros(sk.n_joints, dtype=np.int64)
    for j in range(1, sk.n_joints):
        depth[j] = depth[sk.parents[j]] + 1
    out = ["HIERARCHY"]
    open_joints: list[int] = []

    def close_until(level: int) -> None:
        while len(open_joints) > level:
            open_joints.pop()
            out.append("\t" * len(open_joints) + "}")

    for kind, index in sk.node_order():
        if kind == "joint":
            close_until(int(depth[index]))
            pad = "\t" * int(depth[index])
            keyword = "ROOT" if index == 0 else "JOINT"
            out += [f"{pad}{keyword} {sk.names[index]}", f"{pad}{{", f"{pad}\tOFFSET {_numbers(sk.offsets[index])}"]
            if sk.channels[index]:
                out.append(f"{pad}\tCHANNELS {len(sk.channels[index])} {' '.join(sk.channels[index])}")
            open_joints.append(index)
        else:
            parent = int(sk.end_site_parents[index])
            close_until(int(depth[parent]) + 1)
            pad = "\t" * (int(depth[parent]) + 1)
            out += [f"{pad}End Site", f"{pad}{{", f"{pad}\tOFFSET {_numbers(sk.end_site_offsets[index])}", f"{pad}}}"]
    close_until(0)
    out += ["MOTION", f"Frames: {motion.n_frames}", f"Frame Time: {motion.frame_time!r}"]
    out += [_numbers(row) for row in motion.values]
    return "\n".join(out) + "\n"


def _numbers(row) -> str:
    return " ".join(map(repr, np.asarray(row, dtype=np.float64).tolist()))


def write_bvh(path, motion: Motion) -> None:
    """Write a motion as BVH (tab-indented, one frame per line), via a temporary file renamed into place."""
    path = Path(path)
    _write_text(path, format_bvh(motion))


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as err:
        with contextlib.suppress(OSError):  # a read-only file system refuses even this unlink (EROFS)
            tmp.unlink(missing_ok=True)
        raise InputError(f"{path}: cannot write: {err.strerror or err}") from None


# ---------------------------------------------------------------------------------------------------------
# summaries for `soma info`


def describe_bvh(path) -> dict:
    """Summary of a BVH file: path, n_joints, n_end_sites, n_channels, n_frames, frame_time, fps,
    duration_s (= n_frames * frame_time), joints: [{name, parent (name or None), channels, offset}]."""
    motion = read_bvh(path)
    sk = motion.skeleton
    joints = [{"name": name, "parent": None if p < 0 else sk.names[p], "channels": list(chans),
               "offset": sk.offsets[j].tolist()}
              for j, (name, p, chans) in enumerate(zip(sk.names, sk.parents.tolist(), sk.channels))]
    return {"path": str(path), "n_joints": sk.n_joints, "n_end_sites": int(sk.end_site_parents.size),
            "n_channels": sk.n_channels, "n_frames": motion.n_frames, "frame_time": motion.frame_time,
            "fps": motion.fps, "duration_s": motion.n_frames * motion.frame_time, "joints": joints}


def write_positions_csv(bvh_path, csv_path) -> None:
    """World position of every joint and End Site in every frame -> CSV, in the file's own units.

    One header line `JOINT_x,JOINT_y,JOINT_z,...` over all nodes in file order (End Sites named
    `<Parent>_End`, placed where the file has them), then one row per frame. Root convention: the default
    of `Motion.local_translations` (root position channels alone).
    """
    motion = read_bvh(bvh_path)
    positions, names = motion.positions(include_end_sites=True)
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow([f"{n}_{axis}" for n in names for axis in "xyz"])
    np.savetxt(buffer, positions.reshape(motion.n_frames, -1), fmt="%.12g", delimiter=",")
    _write_text(Path(csv_path), buffer.getvalue())
