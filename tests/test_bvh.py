"""BVH reading/writing, the root-translation convention, FK against a peer library's output, MakeHuman
skeletons, malformed files, speed, and `soma info` on BVH files."""

import csv
import json
import math
import time

import numpy as np
import pytest
from conftest import DATA, run_soma
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from soma_cli.errors import InputError
from soma_cli.formats import bvh

WALK = DATA / "bvh" / "bvh-toolbox-walk01" / "walk01.bvh"
WALK_POS = DATA / "bvh" / "bvh-toolbox-walk01" / "walk01_pos.csv"
TPOSE = DATA / "bvh" / "makehuman-hm08" / "tpose.bvh"
BENCHMARK = DATA / "bvh" / "makehuman-hm08" / "benchmark.bvh"

SMALL = """HIERARCHY
ROOT Hips
{
	OFFSET 0 100 0
	CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
	JOINT Chest
	{
		OFFSET 0 10 0
		CHANNELS 3 Zrotation Xrotation Yrotation
		End Site
		{
			OFFSET 0 5 0
		}
	}
}
MOTION
Frames: 2
Frame Time: 0.04
0 100 0 0 0 0 0 0 0
1 100 0 10 20 30 5 0 0
"""


def peer_positions():
    """walk01_pos.csv (bvhtoolbox's bvh2csv output): header time,Hips.x,..., rows per frame."""
    with open(WALK_POS) as f:
        rows = list(csv.reader(f))
    header = [h.strip() for h in rows[0]]
    return header, np.array(rows[1:], dtype=np.float64)


# ---------------------------------------------------------------------------------------------------------
# real files


def test_walk01_structure():
    motion = bvh.read_bvh(WALK)
    sk = motion.skeleton
    assert (sk.n_joints, sk.end_site_parents.size, motion.n_frames) == (19, 5, 101)
    assert motion.frame_time == 0.0416667 and motion.values.shape == (101, 60)
    assert sk.names[:4] == ["Hips", "RightUpLeg", "RightLeg", "RightFoot"]
    assert sk.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert all(sk.rotation_order(j) == "ZXY" for j in range(19))
    assert sk.parents[:5].tolist() == [-1, 0, 1, 2, 0]
    np.testing.assert_array_equal(sk.offsets[2], [-0.804744, -44.0398, -0.130783])
    assert sk.end_site_names[0] == "RightFoot_End"
    # first two values of the first frame line: -9.23872e-007 103.511
    assert motion.values[0, 0] == -9.23872e-7 and motion.values[0, 1] == 103.511


def test_walk01_fk_matches_bvhtoolbox_all_frames():
    motion = bvh.read_bvh(WALK)
    positions, names = motion.positions(include_end_sites=True)
    header, peer = peer_positions()
    assert header[1:] == [f"{n}.{a}" for n in names for a in "xyz"]  # same nodes, same (file) order
    assert positions.shape == (101, 24, 3)
    error = np.abs(positions.reshape(101, -1) - peer[:, 1:])
    assert error.max() < 1e-4  # the CSV has 5 decimals (measured max 5e-6)
    np.testing.assert_allclose(peer[:, 0], np.arange(101) * motion.frame_time, atol=1e-5)


def test_root_convention_channels_alone_is_the_peer_one():
    """Adding the root OFFSET to the root position channels is off by exactly that OFFSET (103.511 cm)."""
    motion = bvh.read_bvh(WALK)
    default, _ = motion.positions()
    added, _ = motion.positions(add_root_offset=True)
    np.testing.assert_allclose(added - default, np.broadcast_to([0, 103.511, 0], default.shape), atol=1e-9)


def test_positions_csv_matches_peer(tmp_path):
    out = tmp_path / "walk.csv"
    bvh.write_positions_csv(WALK, out)
    header_line = out.read_text().split("\n", 1)[0]
    header, peer = peer_positions()
    assert header_line.split(",") == [h.replace(".", "_") for h in header[1:]]
    ours = np.loadtxt(out, delimiter=",", skiprows=1)
    assert ours.shape == (101, 72)
    assert np.abs(ours - peer[:, 1:]).max() < 1e-4


def _mirror_pairs(names):
    index = {n: i for i, n in enumerate(names)}
    return [(index[n], index[n[:-2] + ".R"]) for n in names if n.endswith(".L") and n[:-2] + ".R" in index]


def test_makehuman_tpose_is_a_sane_human():
    motion = bvh.read_bvh(TPOSE)
    sk = motion.skeleton
    assert (sk.n_joints, sk.end_site_parents.size, motion.n_frames) == (173, 49, 1)
    assert sk.channels[1] == ("Xrotation", "Yrotation", "Zrotation")
    assert sk.channels[2] == ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
    positions, names = motion.positions()
    p = positions[0]
    extent = p.max(0) - p.min(0)
    assert 16.0 < extent[2] < 17.0  # Z-up, decimetres: a 1.66 m body
    assert extent[1] < 4.0  # thin in depth
    assert 0.95 < extent[0] / extent[2] < 1.1  # T-pose: arm span about the height
    head, feet = p[names.index("head"), 2], p[[names.index("foot.L"), names.index("foot.R")], 2]
    assert np.all(head - feet > 14.0)
    pairs = _mirror_pairs(names)
    assert len(pairs) > 70
    left, right = p[[a for a, _ in pairs]], p[[b for _, b in pairs]]
    assert np.abs(left * [-1, 1, 1] - right).max() < 1e-3  # left/right mirror images across x = 0


def test_makehuman_position_channels_add_to_offset():
    """benchmark.bvh (an extreme pose): every bone keeps its length |OFFSET + channels| under FK, left and
    right bones are equally long, and at zero rotations the rest skeleton stands 16.57 dm tall along Z."""
    motion = bvh.read_bvh(BENCHMARK)
    sk = motion.skeleton
    assert sk.n_joints == 163
    world = motion.world_transforms()[0, :, :3, 3]
    local = motion.local_translations()[0]
    lengths = np.linalg.norm(world[1:] - world[sk.parents[1:]], axis=1)
    np.testing.assert_allclose(lengths, np.linalg.norm(local[1:], axis=1), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(local[1:], axis=1), np.linalg.norm(sk.offsets[1:], axis=1), atol=1e-3)
    for a, b in _mirror_pairs(sk.names):
        assert abs(lengths[a - 1] - lengths[b - 1]) < 1e-3
    rest = bvh.Motion(sk, motion.frame_time, np.zeros_like(motion.values))
    p = rest.positions()[0][0]
    assert 16.5 < p[:, 2].max() - p[:, 2].min() < 16.7


# ---------------------------------------------------------------------------------------------------------
# channel conventions on a hand-made file


def test_any_channel_order_and_position_channels_on_any_joint():
    """Root with rotation channels before position ones, a YXZ joint whose position channels add to its
    OFFSET, a joint with only a Z rotation and one with no channels; checked against scipy by hand."""
    text = """HIERARCHY
ROOT Base
{
  OFFSET 7 7 7
  CHANNELS 6 Yrotation Xrotation Zrotation Xposition Yposition Zposition
  JOINT Arm
  {
    OFFSET 1 0 0
    CHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation
    JOINT Hand
    {
      OFFSET 0 2 0
      CHANNELS 1 Zrotation
      JOINT Tip
      {
        OFFSET 0 0 3
        End Site
        {
          OFFSET 1 1 1
        }
      }
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.01
10 20 30 4 5 6 0.5 0.25 0 40 50 60 90
"""
    motion = bvh.parse_bvh(text, "hand.bvh")
    positions, names = motion.positions()
    assert names == ["Base", "Arm", "Hand", "Tip", "Tip_End"]
    r_base = Rotation.from_euler("YXZ", [10, 20, 30], degrees=True).as_matrix()
    r_arm = Rotation.from_euler("YXZ", [40, 50, 60], degrees=True).as_matrix()
    r_hand = Rotation.from_euler("Z", 90, degrees=True).as_matrix()
    base = np.array([4.0, 5, 6])  # root position channels replace the root OFFSET (7, 7, 7)
    arm = base + r_base @ np.array([1.5, 0.25, 0.0])  # OFFSET + position channels
    hand = arm + r_base @ r_arm @ np.array([0.0, 2, 0])
    tip = hand + r_base @ r_arm @ r_hand @ np.array([0.0, 0, 3])
    end = tip + r_base @ r_arm @ r_hand @ np.array([1.0, 1, 1])
    np.testing.assert_allclose(positions[0], [base, arm, hand, tip, end], atol=1e-12)
    assert motion.skeleton.channels[3] == ()
    # write -> read keeps everything, including the unusual channel layouts
    again = bvh.parse_bvh(bvh.format_bvh(motion), "again.bvh")
    assert again.skeleton.channels == motion.skeleton.channels
    np.testing.assert_array_equal(again.values, motion.values)


# ---------------------------------------------------------------------------------------------------------
# writing


def _assert_same_motion(a: bvh.Motion, b: bvh.Motion):
    assert a.skeleton.names == b.skeleton.names and a.skeleton.channels == b.skeleton.channels
    np.testing.assert_array_equal(a.skeleton.parents, b.skeleton.parents)
    np.testing.assert_array_equal(a.skeleton.offsets, b.skeleton.offsets)
    np.testing.assert_array_equal(a.skeleton.end_site_parents, b.skeleton.end_site_parents)
    np.testing.assert_array_equal(a.skeleton.end_site_offsets, b.skeleton.end_site_offsets)
    assert a.frame_time == b.frame_time
    np.testing.assert_array_equal(a.values, b.values)


@pytest.mark.parametrize("path", [WALK, TPOSE], ids=["walk01", "tpose"])
def test_write_read_round_trip_is_exact(tmp_path, path):
    motion = bvh.read_bvh(path)
    out = tmp_path / "copy.bvh"
    bvh.write_bvh(out, motion)
    _assert_same_motion(motion, bvh.read_bvh(out))


def test_motion_from_rotations_round_trip(tmp_path):
    """Random rotations written as Euler angles in several channel orders read back to 1e-12, with the
    root translation in the root position channels; values survive a second write bit for bit."""
    rng = np.random.default_rng(3)
    names = ["Root", "A", "B", "C", "D"]
    parents = [-1, 0, 1, 0, 3]
    offsets = rng.normal(size=(5, 3))
    skeleton = bvh.make_skeleton(names, parents, offsets, "ZYX", end_site_parents=[2, 4],
                                 end_site_offsets=[[0, 1, 0], [0, 0, 1]])
    for j, order in enumerate(["ZYX", "XYZ", "YZX", "ZXY", "XZY"]):
        chans = list(skeleton.channels[j])
        chans[-3:] = [f"{a}rotation" for a in order]
        skeleton.channels[j] = tuple(chans)
    rotations = Rotation.random(20 * 5, random_state=4).as_matrix().reshape(20, 5, 3, 3)
    translation = rng.normal(size=(20, 3)) * 50
    motion = bvh.motion_from_rotations(skeleton, rotations, translation, 1 / 30)
    np.testing.assert_allclose(motion.local_rotations(), rotations, atol=1e-12)
    np.testing.assert_allclose(motion.local_translations()[:, 0], translation, atol=0)
    out = tmp_path / "synthetic.bvh"
    bvh.write_bvh(out, motion)
    back = bvh.read_bvh(out)
    _assert_same_motion(motion, back)
    with pytest.raises(ValueError, match="root joint"):
        bvh.motion_from_rotations(bvh.Skeleton(["R"], [-1], [[0, 0, 0]], [("Zrotation", "Xrotation", "Yrotation")]),
                                  rotations[:, :1], translation, 0.1)


def test_units_and_scaling():
    assert bvh.bvh_units_to_metres("cm") == 0.01
    assert bvh.bvh_units_to_metres("mm") == 0.001
    assert bvh.bvh_units_to_metres("dm") == 0.1
    assert bvh.bvh_units_to_metres("m") == 1.0
    assert bvh.bvh_units_to_metres("in") == 0.0254
    assert bvh.bvh_units_to_metres("0.5") == 0.5
    for bad in ("furlong", "", "-1", "nan", "0"):
        with pytest.raises(InputError, match="unknown BVH unit"):
            bvh.bvh_units_to_metres(bad)
    motion = bvh.read_bvh(WALK)
    metres = motion.scaled(bvh.bvh_units_to_metres("cm"))
    np.testing.assert_allclose(metres.positions()[0], motion.positions()[0] * 0.01, atol=1e-12)
    np.testing.assert_allclose(metres.local_rotations(), motion.local_rotations(), atol=0)


def test_describe(tmp_path):
    summary = bvh.describe_bvh(WALK)
    assert summary["n_joints"] == 19 and summary["n_end_sites"] == 5 and summary["n_frames"] == 101
    assert math.isclose(summary["fps"], 1 / 0.0416667) and math.isclose(summary["duration_s"], 101 * 0.0416667)
    assert summary["joints"][0] == {"name": "Hips", "parent": None, "offset": [0.0, 103.511, 0.0],
                                    "channels": ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation",
                                                 "Yrotation"]}
    assert summary["joints"][1]["parent"] == "Hips"
    json.dumps(summary)


# ---------------------------------------------------------------------------------------------------------
# malformed files

SMALL_LINES = SMALL.split("\n")


def _edit(line: int, new: str | None) -> str:
    """SMALL with 1-based `line` replaced by `new` (None deletes it)."""
    lines = list(SMALL_LINES)
    if new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    return "\n".join(lines)


MALFORMED = {
    "empty": ("", 1, "empty file"),
    "blank": ("  \n\n\t\n", 1, "empty file"),
    "no HIERARCHY": (_edit(1, None), 1, "expected HIERARCHY"),
    "no ROOT name": (_edit(2, "ROOT"), 3, "ROOT has no name"),
    "no MOTION": ("\n".join(SMALL_LINES[:15]), 15, "no MOTION section"),
    "truncated hierarchy": ("\n".join(SMALL_LINES[:9]), 9, "file ends while expecting"),
    "truncated MOTION": (SMALL[: SMALL.rindex("5 0 0")], 20,
                         "frame 2 has 6 values but the hierarchy declares 9 channels (truncated file?)"),
    "no frames line": ("\n".join(SMALL_LINES[:16]), 16, "file ends before the 'Frames:' line"),
    "wrong channel count": (_edit(20, "1 100 0 10 20 30 5 0"), 20, "frame 2 has 8 values"),
    "not a number": (_edit(19, "0 100 abc 0 0 0 0 0 0"), 19, "'abc' is not a number"),
    "nan": (_edit(19, "0 100 nan 0 0 0 0 0 0"), 19, "non-finite"),
    "too few frames": (_edit(17, "Frames: 3"), 20, "2 frame lines but 'Frames: 3'"),
    "too many frames": (_edit(17, "Frames: 1"), 20, "more frame lines than 'Frames: 1'"),
    "bad frame count": (_edit(17, "Frames: -1"), 17, "expected 'Frames: <count>'"),
    "bad frame time": (_edit(18, "Frame Time: 0"), 18, "expected 'Frame Time: <seconds>'"),
    "missing frame time": (_edit(18, None), 18, "expected 'Frame Time: <seconds>'"),
    "bad channel name": (_edit(9, "CHANNELS 3 Zrotation Xrot Yrotation"), 9, "bad channel name 'Xrot'"),
    "duplicate channel": (_edit(9, "CHANNELS 3 Zrotation Zrotation Yrotation"), 9, "listed twice"),
    "channel count": (_edit(5, "CHANNELS 7 Xposition"), 5, "count from 0 to 6"),
    "short OFFSET": (_edit(8, "OFFSET 0 10"), 9, "expected a number for OFFSET z of Chest"),
    "infinite OFFSET": (_edit(8, "OFFSET 0 inf 0"), 8, "must be finite"),
    "missing brace": (_edit(14, None), 15, "MOTION reached while expecting"),
    "extra brace": (_edit(14, "}\n}"), 16, "unexpected '}' after the hierarchy closed"),
    "second ROOT": (_edit(15, "}\nROOT Other"), 16, "a second ROOT"),
    "End Site with channels": (_edit(12, "OFFSET 0 5 0\nCHANNELS 1 Xrotation"), 13, "closing the End Site"),
    "duplicate joint": (_edit(6, "JOINT Hips"), 6, "used twice"),
    "stray word": (_edit(10, "Joint2 Site"), 10, "expected JOINT, End Site or '}' inside Chest"),
    "text after MOTION": (_edit(16, "MOTION Frames: 2"), 16, "text after MOTION"),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_file_names_the_line(tmp_path, name):
    text, line, message = MALFORMED[name]
    path = tmp_path / "bad.bvh"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        bvh.read_bvh(path)
    assert str(info.value).startswith(f"{path}:{line}: "), str(info.value)
    assert message in str(info.value)


def test_binary_garbage_and_missing_files(tmp_path):
    path = tmp_path / "garbage.bvh"
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(InputError, match=rf"^{path}:1: binary data"):
        bvh.read_bvh(path)
    path.write_bytes(bytes(range(128, 256)) * 4)  # no NUL: decoded as Latin-1, then rejected as text
    with pytest.raises(InputError, match=rf"^{path}:1: expected HIERARCHY"):
        bvh.read_bvh(path)
    with pytest.raises(InputError, match="no such file"):
        bvh.read_bvh(tmp_path / "missing.bvh")
    with pytest.raises(InputError, match="is a directory"):
        bvh.read_bvh(tmp_path)


def _short_walk() -> str:
    """walk01 cut to 3 frames, so random mutations mostly hit the hierarchy and the MOTION header."""
    lines = WALK.read_text().split("\n")
    start = next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    lines[start - 2] = "Frames: 3"
    return "\n".join(lines[: start + 3]) + "\n"


SHORT_WALK = _short_walk()
_PIECES = ["{", "}", "JOINT", "ROOT", "End", "Site", "OFFSET", "CHANNELS", "3", "6", "7", "Xrotation", "Zposition",
           "MOTION", "Frames:", "Frame", "Time:", "nan", "1e999", "-", "\n", "\t", " ", "0.5", "x", "\x00", "\xff",
           "\r", "\u2028", "1_0", "HIERARCHY"]


@st.composite
def mutated_walk(draw):
    text = SHORT_WALK
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(text)))
        j = min(len(text), i + draw(st.integers(0, 40)))
        kind = draw(st.sampled_from(["delete", "insert", "replace", "truncate", "duplicate"]))
        piece = draw(st.one_of(st.sampled_from(_PIECES), st.text(max_size=6)))
        if kind == "delete":
            text = text[:i] + text[j:]
        elif kind == "insert":
            text = text[:i] + piece + text[i:]
        elif kind == "replace":
            text = text[:i] + piece + text[j:]
        elif kind == "truncate":
            text = text[:i]
        else:
            text = text[:i] + text[i:j] + text[i:]
    return text


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated_walk())
def test_random_mutations_parse_or_raise_input_error(text):
    try:
        motion = bvh.parse_bvh(text, "mutant.bvh")
    except InputError as err:
        message = str(err)
        assert message.startswith("mutant.bvh:") and "\n" not in message
        assert message.split(":")[1].isdigit()
        return
    positions, _ = motion.positions()
    assert np.all(np.isfinite(positions))
    _assert_same_motion(motion, bvh.parse_bvh(bvh.format_bvh(motion), "again.bvh"))


def test_ten_thousand_frames_parse_fast(tmp_path):
    lines = WALK.read_text().split("\n")
    start = next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    frames = [line for line in lines[start:] if line.strip()] * 100
    lines[start - 2] = f"Frames: {len(frames)}"
    path = tmp_path / "long.bvh"
    path.write_text("\n".join(lines[:start] + frames) + "\n")
    began = time.perf_counter()
    motion = bvh.read_bvh(path)
    elapsed = time.perf_counter() - began
    assert motion.values.shape == (10100, 60)
    np.testing.assert_array_equal(motion.values[101:202], motion.values[:101])
    assert elapsed < 1.0, f"parsing 10,100 frames took {elapsed:.2f} s"


# ---------------------------------------------------------------------------------------------------------
# soma info


def test_soma_info_text_json_and_positions(tmp_path):
    r = run_soma("info", WALK)
    assert r.returncode == 0, r.stderr
    assert "19 joints, 5 end sites, 101 frames at 24 Hz" in r.stdout
    assert "RightUpLeg" in r.stdout and "Zrotation Xrotation Yrotation" in r.stdout
    out = tmp_path / "pos.csv"
    r = run_soma("info", WALK, "--json", "--positions", out)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["n_frames"] == 101 and summary["positions_csv"] == str(out)
    assert [j["name"] for j in summary["joints"]][:2] == ["Hips", "RightUpLeg"]
    _, peer = peer_positions()
    assert np.abs(np.loadtxt(out, delimiter=",", skiprows=1) - peer[:, 1:]).max() < 1e-4


def test_soma_info_malformed_bvh_exit_2(tmp_path):
    path = tmp_path / "bad.bvh"
    path.write_text(_edit(20, "1 100 0 10 20 30 5 0"))
    r = run_soma("info", path)
    assert r.returncode == 2
    lines = r.stderr.strip().split("\n")
    assert len(lines) == 1 and f"{path}:20:" in lines[0] and "Traceback" not in r.stderr
