"""`soma export` and what it is made of: retargeting, streamed BVH, the PC2/GLB/OBJ/PLY writers, the renders.

The CLI tests use test_train_infer_cmd's 0.6 m limb (64 vertices, 3 joints, two individual muscles of 10
vertices) and a linear model with random weights (so displacements are a few millimetres and differ per
vertex), predicted by the real `soma infer` once; every exported number is checked against that store.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from conftest import DATA, REPO
from render_checks import silhouette as _silhouette
from test_model import limb
from test_train_infer_cmd import JOINTS, limb_rotations, manifest, one_line_error, run_together, write_canonical

from soma_cli.body.kinematics import forward_kinematics
from soma_cli.body.retarget import plan_retarget, retarget_motion, up_rotation
from soma_cli.body.rotations import axis_rotation
from soma_cli.formats import bvh
from soma_cli.formats.store import create_store, open_store

WALK = DATA / "bvh" / "bvh-toolbox-walk01" / "walk01.bvh"
BACKGROUND = (64, 64, 64)
SCALE_M = 0.01
NEUTRAL, INWARD, OUTWARD = np.array([232, 232, 232.0]), np.array([33, 102, 172.0]), np.array([178, 24, 43.0])


# ---------------------------------------------------------------------------------------------------------
# retargeting (pure)

def _walk():
    motion = bvh.read_bvh(WALK).scaled(0.01)
    return motion, motion.skeleton, motion.local_rotations(), motion.local_translations()


def _fk_positions(parents, rotations, offsets, root):
    translations = np.broadcast_to(offsets, rotations.shape[:2] + (3,)).copy()
    translations[:, 0] = root
    return forward_kinematics(parents, rotations, translations)[..., :3, 3]


def _a_pose(skeleton):
    """walk01's skeleton re-posed: arms 45 degrees down, the left forearm turned 20 degrees -> (rest local
    rotations (J, 3, 3), rest world transforms (J, 4, 4))."""
    rest = np.tile(np.eye(3), (skeleton.n_joints, 1, 1))
    rest[skeleton.names.index("LeftArm")] = axis_rotation("Z", np.deg2rad(-45))
    rest[skeleton.names.index("RightArm")] = axis_rotation("Z", np.deg2rad(45))
    rest[skeleton.names.index("LeftForeArm")] = axis_rotation("Y", np.deg2rad(20))
    return rest, forward_kinematics(skeleton.parents, rest, skeleton.offsets)


def test_retarget_t_pose_motion_onto_an_a_pose_skeleton_keeps_world_bone_directions():
    motion, sk, rotations, translations = _walk()
    source = _fk_positions(sk.parents, rotations, sk.offsets, translations[:, 0])
    rest, bind_world = _a_pose(sk)
    positions = bind_world[:, :3, 3]
    a_offsets = positions - np.where(sk.parents[:, None] >= 0, positions[np.maximum(sk.parents, 0)], 0.0)
    identity_rest = np.tile(np.eye(4), (sk.n_joints, 1, 1))
    identity_rest[:, :3, 3] = positions
    # the A-pose skeleton written two ways: BVH-like (identity rest, re-posed OFFSETs), and the original
    # OFFSETs with rest rotations in the bind transforms
    for offsets, bind in ((a_offsets, identity_rest), (sk.offsets, bind_world)):
        plan = plan_retarget(sk.names, sk.parents, sk.offsets, sk.names, sk.parents, offsets, bind)
        local, root = retarget_motion(plan, rotations, translations[:, 0])
        target = _fk_positions(sk.parents, local, offsets, root)
        # same bone lengths, so same world bone directions = same joint positions, every frame
        np.testing.assert_allclose(target, source, atol=1e-9)
        assert plan.root_scale == pytest.approx(1.0) and plan.dropped == [] and plan.at_rest == []
    # without the rest-pose correction the arms would point elsewhere: the test is not about identities
    naive = _fk_positions(sk.parents, rotations, a_offsets, translations[:, 0])
    hand = sk.names.index("LeftHand")
    assert np.linalg.norm(naive[:, hand] - source[:, hand], axis=1).min() > 0.1


def test_retarget_scaled_skeleton_scales_everything_and_equal_rest_takes_local_rotations_over():
    motion, sk, rotations, translations = _walk()
    source = _fk_positions(sk.parents, rotations, sk.offsets, translations[:, 0])
    rest_world = forward_kinematics(sk.parents, np.tile(np.eye(3), (sk.n_joints, 1, 1)), sk.offsets)
    plan = plan_retarget(sk.names, sk.parents, sk.offsets, sk.names, sk.parents, sk.offsets, rest_world)
    local, root = retarget_motion(plan, rotations, translations[:, 0])
    np.testing.assert_allclose(local, rotations, atol=1e-12)
    np.testing.assert_allclose(root, translations[:, 0], atol=1e-12)
    half = rest_world.copy()
    half[:, :3, 3] *= 0.5
    plan = plan_retarget(sk.names, sk.parents, sk.offsets, sk.names, sk.parents, 0.5 * sk.offsets, half)
    local, root = retarget_motion(plan, rotations, translations[:, 0])
    assert plan.root_scale == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_allclose(_fk_positions(sk.parents, local, 0.5 * sk.offsets, root), 0.5 * source, atol=1e-9)


def test_retarget_from_a_z_up_world():
    motion, sk, rotations, translations = _walk()
    source = _fk_positions(sk.parents, rotations, sk.offsets, translations[:, 0])
    turn = axis_rotation("X", np.deg2rad(90.0))  # y -> z: the same motion in a Z-up world
    np.testing.assert_allclose(turn @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(up_rotation("z", "y"), turn.T, atol=1e-15)
    z_rotations = turn @ rotations @ turn.T
    z_offsets, z_root = sk.offsets @ turn.T, translations[:, 0] @ turn.T
    rest_world = forward_kinematics(sk.parents, np.tile(np.eye(3), (sk.n_joints, 1, 1)), sk.offsets)
    plan = plan_retarget(sk.names, sk.parents, z_offsets, sk.names, sk.parents, sk.offsets, rest_world,
                         source_up="z", target_up="y")
    local, root = retarget_motion(plan, z_rotations, z_root)
    np.testing.assert_allclose(_fk_positions(sk.parents, local, sk.offsets, root), source, atol=1e-9)


def test_retarget_walk01_onto_the_makehuman_a_pose_rig():
    """A real T-pose capture (walk01, 19 joints) onto the bundled CMU rig in MakeHuman's A-pose (31 joints)."""
    from soma_cli.synthetic.body import JOINT_NAMES, read_base_mesh, read_rig

    motion, sk, rotations, translations = _walk()
    parents, heads, _, _ = read_rig(read_base_mesh()[0])
    parents = parents.astype(np.int64)
    offsets = heads - np.where(parents[:, None] >= 0, heads[np.maximum(parents, 0)], 0.0)
    bind_world = np.tile(np.eye(4), (len(parents), 1, 1))
    bind_world[:, :3, 3] = heads
    plan = plan_retarget(sk.names, sk.parents, sk.offsets, JOINT_NAMES, parents, offsets, bind_world)
    assert plan.dropped == []
    assert set(plan.at_rest) == set(JOINT_NAMES) - set(sk.names) and len(plan.at_rest) == 12
    # leg length: the root's rest height above the lowest mapped joint (an ankle), subject over motion
    lowest = min(("LeftFoot", "RightFoot"), key=lambda name: heads[JOINT_NAMES.index(name), 1])
    rest_s = _fk_positions(sk.parents, np.tile(np.eye(3), (1, sk.n_joints, 1, 1)), sk.offsets, sk.offsets[:1])[0]
    expected = (heads[0, 1] - heads[JOINT_NAMES.index(lowest), 1]) / (rest_s[0, 1] - rest_s[sk.names.index(lowest), 1])
    local, root = retarget_motion(plan, rotations, translations[:, 0])
    np.testing.assert_allclose(root, plan.root_scale * translations[:, 0], atol=1e-12)
    target = _fk_positions(parents, local, offsets, root)
    source = _fk_positions(sk.parents, rotations, sk.offsets, translations[:, 0])
    # joints with one mapped bone below them point it where the capture points it, in every frame
    for top, bottom in (("LeftUpLeg", "LeftLeg"), ("LeftLeg", "LeftFoot"), ("RightLeg", "RightFoot"),
                        ("LeftShoulder", "LeftArm"), ("LeftArm", "LeftForeArm"), ("LeftForeArm", "LeftHand"),
                        ("RightArm", "RightForeArm"), ("Neck", "Head"), ("Spine", "Spine1")):
        t = target[:, JOINT_NAMES.index(bottom)] - target[:, JOINT_NAMES.index(top)]
        s = source[:, sk.names.index(bottom)] - source[:, sk.names.index(top)]
        cosine = np.sum(t * s, axis=1) / np.linalg.norm(t, axis=1) / np.linalg.norm(s, axis=1)
        assert cosine.min() > 1 - 1e-9, (top, bottom, cosine.min())


def test_joint_map_renames_drops_and_refuses_bad_maps():
    names, parents = ["hip", "spine", "elbow", "tip"], [-1, 0, 1, 2]
    offsets = np.array([[0, 1.0, 0], [0, 0.2, 0], [0.3, 0, 0], [0.1, 0, 0]])
    target_names = ["root", "spine", "elbow"]
    world = forward_kinematics([-1, 0, 1], np.tile(np.eye(3), (3, 1, 1)), offsets[:3])
    plan = plan_retarget(names, parents, offsets, target_names, [-1, 0, 1], offsets[:3], world, {"hip": "root",
                                                                                                  "spine": None})
    assert plan.pairs == [("hip", "root"), ("elbow", "elbow")] and plan.dropped == ["spine", "tip"]
    assert plan.at_rest == ["spine"]
    with pytest.raises(ValueError, match="'knee' is not in the motion"):
        plan_retarget(names, parents, offsets, target_names, [-1, 0, 1], offsets[:3], world, {"knee": "root"})
    with pytest.raises(ValueError, match="both go to"):
        plan_retarget(names, parents, offsets, target_names, [-1, 0, 1], offsets[:3], world, {"tip": "elbow"})


# ---------------------------------------------------------------------------------------------------------
# streamed BVH, PC2

def test_streamed_bvh_equals_the_whole_file_and_reports_bad_lines(tmp_path):
    from soma_cli.errors import InputError
    from soma_cli.formats.bvh_stream import open_bvh_stream

    for path in (WALK, DATA / "bvh" / "makehuman-hm08" / "tpose.bvh"):
        whole = bvh.read_bvh(path)
        stream = open_bvh_stream(path)
        assert stream.n_frames == whole.n_frames and stream.skeleton.names == whole.skeleton.names
        np.testing.assert_array_equal(np.concatenate([c.values for c in stream.chunks(7)]), whole.values)
    lines = WALK.read_text().splitlines()
    bad = tmp_path / "bad.bvh"
    bad.write_text("\n".join(lines[:-3] + [lines[-3][:20]] + lines[-2:]) + "\n")
    with pytest.raises(InputError) as whole_error:
        bvh.read_bvh(bad)
    with pytest.raises(InputError) as stream_error:
        list(open_bvh_stream(bad).chunks(10))
    assert str(stream_error.value) == str(whole_error.value)  # same file:line and frame number
    short = tmp_path / "short.bvh"
    short.write_text("\n".join(lines[:-5]) + "\n")
    with pytest.raises(InputError, match="96 frame lines but 'Frames: 101'"):
        list(open_bvh_stream(short).chunks(10))


def test_streamed_bvh_frame_ranges_equal_the_whole_file_and_report_bad_lines(tmp_path):
    from soma_cli.errors import InputError
    from soma_cli.formats.bvh_stream import open_bvh_stream

    whole = bvh.read_bvh(WALK)
    lines = WALK.read_text().splitlines()
    first_frame_line = next(i for i, line in enumerate(lines) if line.startswith("Frame Time")) + 1
    # CRLF line ends and blank lines between frames: offsets are bytes, frames count non-blank lines
    spaced = tmp_path / "spaced.bvh"
    spaced.write_bytes(("\r\n".join(lines[:first_frame_line + 10] + ["", "  "] + lines[first_frame_line + 10:])
                        + "\r\n").encode())
    for path in (WALK, spaced):
        stream = open_bvh_stream(path)
        index = stream.frame_index()
        assert len(index.lines) == whole.n_frames and index.offsets[-1] == path.stat().st_size
        for first, stop in ((0, whole.n_frames), (0, 1), (9, 12), (37, 64), (whole.n_frames - 1, whole.n_frames)):
            np.testing.assert_array_equal(stream.read_range(index.range(first, stop)).values,
                                          whole.values[first:stop])
        with pytest.raises(ValueError):
            index.range(5, 5)
    bad = tmp_path / "bad.bvh"  # frame 51 cut short: the range holding it names the file line and frame
    bad.write_text("\n".join(lines[:first_frame_line + 50] + [lines[first_frame_line + 50][:20]]
                             + lines[first_frame_line + 51:]) + "\n")
    stream = open_bvh_stream(bad)
    index = stream.frame_index()
    stream.read_range(index.range(0, 50))  # the frames before it read fine
    with pytest.raises(InputError, match=rf"bad.bvh:{first_frame_line + 51}: frame 51 has"):
        stream.read_range(index.range(40, 60))
    short = tmp_path / "short.bvh"
    short.write_text("\n".join(lines[:-5]) + "\n")
    with pytest.raises(InputError, match="96 frame lines but 'Frames: 101'"):
        open_bvh_stream(short).frame_index()
    long = tmp_path / "long.bvh"
    long.write_text("\n".join(lines + lines[-2:]) + "\n")
    with pytest.raises(InputError, match="more frame lines than 'Frames: 101'"):
        open_bvh_stream(long).frame_index()


def test_pc2_layout(tmp_path):
    from soma_cli.formats.pc2 import Pc2Writer, read_pc2

    points = np.random.default_rng(0).normal(size=(5, 7, 3)).astype(np.float32)
    writer = Pc2Writer(tmp_path / "a.pc2", 7, start_frame=3, sample_rate=2)
    writer.add(points[:2])
    writer.add(points[2:])
    writer.close()
    data = (tmp_path / "a.pc2").read_bytes()
    assert data[:12] == b"POINTCACHE2\x00" and struct.unpack("<iiffi", data[12:32]) == (1, 7, 3.0, 2.0, 5)
    np.testing.assert_array_equal(np.frombuffer(data[32:], "<f4").reshape(5, 7, 3), points)
    again, start, rate = read_pc2(tmp_path / "a.pc2")
    np.testing.assert_array_equal(again, points)
    assert (start, rate) == (3.0, 2.0)


def test_turntable_camera_looks_at_the_centre():
    from soma_cli.render.cameras import turntable_camera
    from soma_cli.render.raster import project_points

    centre = np.array([0.1, 1.0, -0.2])
    for angle in (0.0, 1.0, math.pi):
        camera = turntable_camera(centre, 0.5, angle, 200, 300)
        pixels, depth = project_points(centre[None], camera)
        np.testing.assert_allclose(pixels[0], [99.5, 149.5], atol=1e-9)
        eye = -camera["R"].T @ camera["t"]
        assert eye[1] == pytest.approx(centre[1]) and depth[0] > 0.5
    front = -turntable_camera(centre, 0.5, 0.0, 200, 300)["R"].T @ turntable_camera(centre, 0.5, 0.0, 200, 300)["t"]
    assert front[2] > centre[2]  # angle 0 sees the body from the front (+Z)


# ---------------------------------------------------------------------------------------------------------
# the command

def _write_model(folder: Path, canonical_path: Path):
    """A linear model of the limb with random weights, so every vertex moves a few millimetres."""
    import torch

    from soma_cli.formats.residual_source import canonical_arrays
    from soma_cli.model import checkpoint
    from soma_cli.model.networks import OUTPUT_UNIT_M

    arrays = canonical_arrays(open_store(canonical_path, "canonical"))
    config = checkpoint.ModelConfig("linear", 18, 64, JOINTS, checkpoint.canonical_digest(arrays),
                                    training={"canonical": str(canonical_path)})
    model = checkpoint.build_model(config, seed=0)
    generator = torch.Generator().manual_seed(0)
    for network in (model.muscle, model.skin_residual):
        network.head.weight.data = torch.randn(network.head.weight.shape, generator=generator) * 3e-3 / OUTPUT_UNIT_M
    checkpoint.save_model(folder, model, config)
    return folder


def _write_bvh(path, n_frames, seed, names=JOINTS, extra_joint=False):
    canonical = limb(8, 8, 24)
    _, local = limb_rotations(n_frames, seed)
    offsets, parents = canonical["joint_offsets"], canonical["joint_parents"]
    if extra_joint:
        local = np.concatenate([local, np.tile(np.eye(3), (n_frames, 1, 1, 1))], axis=1)
        offsets, parents = np.vstack([offsets, [0.05, 0, 0]]), np.r_[parents, 2]
    skeleton = bvh.make_skeleton(names, parents, offsets)
    bvh.write_bvh(path, bvh.motion_from_rotations(skeleton, local, np.zeros((n_frames, 3)), 1 / 30))
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("export")
    canonical = limb(8, 8, 24)
    write_canonical(folder / "c.zarr", canonical)
    _write_model(folder / "m", folder / "c.zarr")
    motion = _write_bvh(folder / "x.bvh", 12, 9)
    record = run_in_process("infer", folder / "m", "--motion", motion, "--bvh-units", "m", "--individual-muscles", "-o",
                            folder / "p.zarr")
    assert record["frames"] == 12
    store = open_store(folder / "p.zarr", "predictions")
    arrays = {name: store.read(name) for name in ("skin", "muscle", "bone", "muscles", "d_musc", "d_res", "faces")}
    # the colours below are about real displacements, of a size that keeps the surface smooth
    assert 1e-3 < np.abs(arrays["d_musc"]).max() < 0.02
    return {"folder": folder, "canonical": canonical, "predictions": folder / "p.zarr", "motion": motion, **arrays}


def run_in_process(*args):
    """Run `soma ARGS` in this process (no CLI start-up; errors raise) -> its manifest record."""
    import io
    from contextlib import redirect_stdout

    import typer

    from soma_cli.app import app

    buffer = io.StringIO()
    with redirect_stdout(buffer):
        typer.main.get_command(app).main([*map(str, args)], standalone_mode=False)
    return json.loads(buffer.getvalue().strip().splitlines()[-1])


def export(*args):
    return run_in_process("export", *args)


def expected_colours(signed):
    t = np.clip(signed / SCALE_M, -1, 1)[..., None]
    return np.rint(NEUTRAL + np.abs(t) * (np.where(t < 0, INWARD, OUTWARD) - NEUTRAL))


def skin_signed(data):
    from soma_cli.geometry.mesh_ops import vertex_normals

    normals = vertex_normals(data["canonical"]["skin"].astype(np.float32), data["faces"])
    return np.einsum("tnc,nc->tn", data["d_musc"].astype(np.float64) + data["d_res"], normals)


def muscles_faces(data):
    local = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8]])
    return np.concatenate([local, local + 1 + 10])  # triceps' faces are local_faces + 1, its vertices from 10


def test_obj_sequence_positions_normals_and_colours(data):
    import trimesh

    from soma_cli.geometry.mesh_ops import vertex_normals

    out = data["folder"] / "obj"
    record = export(data["predictions"], "-o", out, "-l", "skin", "-l", "muscles", "--colors")
    assert record == {"kind": "export", "path": str(out), "format": "obj", "layers": ["skin", "muscles"],
                      "frames": 12, "files": 25, "vertices": {"skin": 64, "muscles": 20}}
    assert sorted(p.name for p in out.iterdir())[:2] == ["export.json", "muscles_000000.obj"]
    assert not list(data["folder"].glob(".obj*"))  # no partial folder or lock left
    colours = expected_colours(skin_signed(data))
    assert (colours[..., 2] > colours[..., 0]).any() and (colours[..., 0] > colours[..., 2]).any()
    for t in (0, 7, 11):
        mesh = trimesh.load(out / f"skin_{t:06d}.obj", process=False, maintain_order=True)
        assert len(mesh.vertices) == 64
        np.testing.assert_allclose(mesh.vertices, data["skin"][t], atol=1e-6)
        np.testing.assert_array_equal(mesh.faces, data["faces"])
        lines = (out / f"skin_{t:06d}.obj").read_text().splitlines()
        rows = np.array([line.split()[1:] for line in lines if line.startswith("v ")], float)
        np.testing.assert_allclose(rows[:, 3:] * 255, colours[t], atol=1e-4)
        normals = np.array([line.split()[1:] for line in lines if line.startswith("vn ")], float)
        np.testing.assert_allclose(normals, vertex_normals(data["skin"][t], data["faces"]), atol=2e-6)
        muscles = trimesh.load(out / f"muscles_{t:06d}.obj", process=False, maintain_order=True)
        np.testing.assert_allclose(muscles.vertices, data["muscles"][t], atol=1e-6)
        np.testing.assert_array_equal(muscles.faces, muscles_faces(data))
    info = json.loads((out / "export.json").read_text())
    assert info["muscles"] == [{"name": "biceps", "vertices": [0, 10]}, {"name": "triceps", "vertices": [10, 20]}]
    assert info["frames"] == {"first": 0, "last": 11, "step": 1, "count": 12} and info["color_scale_mm"] == 10.0


def test_ply_sequence(data):
    import trimesh

    from soma_cli.geometry.mesh_ops import vertex_normals

    out = data["folder"] / "ply"
    export(data["predictions"], "-o", out, "-f", "ply", "-l", "skin", "--colors", "--frames", "3:6")
    assert sorted(p.name for p in out.glob("*.ply")) == ["skin_000003.ply", "skin_000004.ply", "skin_000005.ply"]
    colours = expected_colours(skin_signed(data))
    for t in (3, 5):
        mesh = trimesh.load(out / f"skin_{t:06d}.ply", process=False)
        np.testing.assert_allclose(mesh.vertices, data["skin"][t], atol=1e-6)
        np.testing.assert_array_equal(mesh.faces, data["faces"])
        np.testing.assert_allclose(mesh.vertex_normals, vertex_normals(data["skin"][t], data["faces"]), atol=1e-6)
        np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], colours[t])


def test_pc2_cache_and_its_mesh(data):
    from soma_cli.formats.mesh import read_mesh

    out = data["folder"] / "pc2"
    export(data["predictions"], "-o", out, "-f", "pc2", "-l", "skin", "-l", "bone", "--frames", "2::3")
    for layer in ("skin", "bone"):
        raw = (out / f"{layer}.pc2").read_bytes()
        assert raw[:12] == b"POINTCACHE2\x00"
        assert struct.unpack("<iiffi", raw[12:32]) == (1, 64, 2.0, 3.0, 4)  # frames 2, 5, 8, 11
        np.testing.assert_allclose(np.frombuffer(raw[32:], "<f4").reshape(4, 64, 3), data[layer][2::3], atol=1e-6)
        vertices, faces = read_mesh(out / f"{layer}.obj")
        np.testing.assert_allclose(vertices, data[layer][2], atol=1e-6)
        np.testing.assert_array_equal(faces, data["faces"])


def test_glb_structure_field_by_field(data):
    import pygltflib
    import trimesh

    out = data["folder"] / "glb"
    export(data["predictions"], "-o", out, "-f", "glb", "-l", "skin", "-l", "muscles", "--colors")
    path = out / "motion.glb"
    scene = trimesh.load(path)
    assert len(scene.geometry) == 24
    for t in (0, 6, 11):
        np.testing.assert_allclose(scene.geometry[f"skin_{t:06d}"].vertices, data["skin"][t], atol=1e-6)
        np.testing.assert_allclose(scene.geometry[f"muscles_{t:06d}"].vertices, data["muscles"][t], atol=1e-6)

    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob()

    def read(index):
        accessor = gltf.accessors[index]
        view = gltf.bufferViews[accessor.bufferView]
        width = {"SCALAR": 1, "VEC3": 3}[accessor.type]
        dtype = {pygltflib.FLOAT: "<f4", pygltflib.UNSIGNED_INT: "<u4"}[accessor.componentType]
        start = view.byteOffset + accessor.byteOffset
        return np.frombuffer(blob, dtype, accessor.count * width, start).reshape(accessor.count, width)

    assert gltf.asset.version == "2.0" and gltf.scene == 0 and gltf.scenes[0].nodes == [0, 13]
    assert [gltf.nodes[0].name, gltf.nodes[13].name] == ["skin", "muscles"]
    assert gltf.nodes[0].children == list(range(1, 13)) and gltf.nodes[13].children == list(range(14, 26))
    assert len(gltf.buffers) == 1 and gltf.buffers[0].byteLength == len(blob)
    colours = expected_colours(skin_signed(data)) / 255
    linear = np.where(colours <= 0.04045, colours / 12.92, ((colours + 0.055) / 1.055) ** 2.4)
    for k, node_index in enumerate(gltf.nodes[0].children):
        node = gltf.nodes[node_index]
        assert node.name == f"skin_{k:06d}" and node.extras == {"frame": k, "time_s": pytest.approx(k / 30)}
        assert node.scale == ([1.0, 1.0, 1.0] if k == 0 else [0.0, 0.0, 0.0])
        primitive = gltf.meshes[node.mesh].primitives[0]
        assert primitive.mode == 4 and {name for name, value in vars(primitive.attributes).items()
                                          if value is not None} == {"POSITION", "NORMAL", "COLOR_0"}
        position = gltf.accessors[primitive.attributes.POSITION]
        assert (position.componentType, position.type, position.count) == (pygltflib.FLOAT, "VEC3", 64)
        assert gltf.bufferViews[position.bufferView].byteStride == 12
        assert gltf.bufferViews[position.bufferView].target == pygltflib.ARRAY_BUFFER
        np.testing.assert_array_equal(read(primitive.attributes.POSITION), data["skin"][k])
        np.testing.assert_allclose(position.min, data["skin"][k].min(0), atol=1e-7)
        np.testing.assert_allclose(position.max, data["skin"][k].max(0), atol=1e-7)
        np.testing.assert_allclose(np.linalg.norm(read(primitive.attributes.NORMAL), axis=1), 1.0, atol=1e-6)
        np.testing.assert_allclose(read(primitive.attributes.COLOR_0), linear[k], atol=1e-6)
        indices = gltf.accessors[primitive.indices]
        assert indices.componentType == pygltflib.UNSIGNED_INT and primitive.indices == \
            gltf.meshes[gltf.nodes[1].mesh].primitives[0].indices
        np.testing.assert_array_equal(read(primitive.indices).reshape(-1, 3), data["faces"])
    animation = gltf.animations[0]
    assert animation.name == "motion" and len(animation.channels) == 24 and len(animation.samplers) == 24
    for channel in animation.channels[:12]:
        k = gltf.nodes[0].children.index(channel.target.node)
        sampler = animation.samplers[channel.sampler]
        assert channel.target.path == "scale" and sampler.interpolation == "STEP"
        keys, values = read(sampler.input)[:, 0], read(sampler.output)
        if k == 0:
            expected_keys, shown = [0, 1 / 30], [1, 0]
        elif k == 11:
            expected_keys, shown = [0, 11 / 30], [0, 1]
        else:
            expected_keys, shown = [0, k / 30, (k + 1) / 30], [0, 1, 0]
        np.testing.assert_allclose(keys, expected_keys, atol=1e-6)
        np.testing.assert_array_equal(values, np.repeat(np.array(shown, float)[:, None], 3, axis=1))
        assert gltf.accessors[sampler.input].min == [pytest.approx(keys[0])]


@pytest.mark.skipif(not os.environ.get("GLTF_VALIDATOR_DIR"),
                    reason="set GLTF_VALIDATOR_DIR to a folder where `npm install gltf-validator` ran")
def test_glb_passes_the_khronos_validator(data):
    out = data["folder"] / "glb_validated"
    export(data["predictions"], "-o", out, "-f", "glb", "-l", "skin", "-l", "muscles", "--colors")
    script = ("const v = require('gltf-validator'); const fs = require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1]))).then(r => "
              "console.log(JSON.stringify(r.issues)));")
    result = subprocess.run(["node", "-e", script, str(out / "motion.glb")], capture_output=True, text=True,
                            cwd=os.environ["GLTF_VALIDATOR_DIR"], timeout=120)
    issues = json.loads(result.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_png_turntable_and_studio_cameras_cover_the_projected_mesh(data):
    import cv2

    from soma_cli.render.cameras import look_at_camera, turntable_camera

    out = data["folder"] / "png"
    export(data["predictions"], "-o", out, "-f", "png", "-l", "skin", "-l", "muscle", "--frames", "0:12:4")
    skin = data["skin"].astype(np.float64)
    centre0 = skin[0].mean(0)
    radius = 1.1 * np.linalg.norm(skin[0] - centre0, axis=1).max()
    for k, t in enumerate((0, 4, 8)):
        image = cv2.imread(str(out / f"turntable_{t:06d}.png"))
        assert image.shape == (640, 960, 3)  # two panels of 480 x 640
        camera = turntable_camera(skin[t].mean(0), radius, 2 * math.pi * k / 3, 480, 640)
        iou, area = _silhouette(image[:, :480], skin[t], data["faces"], camera)
        assert iou > 0.93 and area > 2000, (t, iou, area)
        iou, _ = _silhouette(image[:, 480:], data["muscle"][t].astype(float), data["faces"], camera)
        assert iou > 0.9
    # studio cameras from a cameras file, one with lens distortion
    cameras = []
    for name, eye, dist in (("front", [0.3, 0.2, 1.6], [0.0, 0.0, 0.0, 0.0]),
                            ("back", [0.5, 0.6, -1.3], [-0.15, 0.05, 0.001, -0.001, 0.0])):
        c = look_at_camera(eye, [0.3, 0.0, 0.0], [0, 1, 0], 320, 240, 40.0)
        cameras.append({"name": name, "size": [320, 240], "K": c["K"].tolist(), "dist": dist,
                        "R": c["R"].tolist(), "t": c["t"].tolist()})
    rig = data["folder"] / "cameras.json"
    rig.write_text(json.dumps({"format": "soma-cameras", "version": 1, "cameras": cameras}))
    out = data["folder"] / "studio"
    export(data["predictions"], "-o", out, "-f", "png", "-l", "skin", "--cameras", rig, "--frames", "5:6")
    assert sorted(p.name for p in out.glob("*.png")) == ["back_000005.png", "front_000005.png"]
    for entry in cameras:
        camera = {"K": entry["K"], "dist": entry["dist"], "R": entry["R"], "t": entry["t"], "width": 320, "height": 240}
        iou, area = _silhouette(cv2.imread(str(out / f"{entry['name']}_000005.png")), skin[5], data["faces"], camera)
        assert iou > 0.9 and area > 1000, (entry["name"], iou, area)


def test_mp4_video(data):
    import cv2

    out = data["folder"] / "mp4"
    export(data["predictions"], "-o", out, "-f", "mp4", "-l", "skin", "--frames", "::3")
    video = cv2.VideoCapture(str(out / "turntable.mp4"))
    assert video.get(cv2.CAP_PROP_FRAME_COUNT) == 4 and video.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)
    ok, first = video.read()
    assert ok and first.shape == (640, 480, 3)
    # frame 0 of any turntable is the same view: compare with a PNG of it (the video is lossy)
    export(data["predictions"], "-o", data["folder"] / "mp4_png", "-f", "png", "-l", "skin", "--frames", "0:1")
    still = cv2.imread(str(data["folder"] / "mp4_png" / "turntable_000000.png"))
    body = (still != BACKGROUND).any(axis=2)
    assert body.sum() > 2000 and np.abs(first.astype(int) - still.astype(int)).mean() < 8.0
    # the codec shifts colours a little (4:2:0 YUV): find the body as what differs from the video's background
    seen = (np.abs(first.astype(int) - np.median(first[~body], axis=0)) > 20).any(axis=2)
    assert (seen & body).sum() / (seen | body).sum() > 0.8


def test_model_and_motion_in_one_go_equal_infer_then_export(data):
    out = data["folder"] / "one"
    record = export("--model", data["folder"] / "m", "--motion", data["motion"], "--bvh-units", "m", "-o", out,
                    "-l", "skin", "-l", "muscles", "--colors", "--chunk-frames", "5")
    assert record["frames"] == 12
    reference = data["folder"] / "obj"
    if not reference.exists():
        export(data["predictions"], "-o", reference, "-l", "skin", "-l", "muscles", "--colors")
    for name in ("skin_000000.obj", "skin_000007.obj", "muscles_000011.obj"):
        # the same numbers; float32 rounding may differ in the last digit with the batch size (5 here, 12 in infer)
        ours, theirs = ((folder / name).read_text().splitlines() for folder in (out, reference))
        assert [line.split()[0] for line in ours] == [line.split()[0] for line in theirs]
        assert [line for line in ours if line[0] == "f"] == [line for line in theirs if line[0] == "f"]
        vertex_rows = [np.array([line.split()[1:] for line in lines if line.startswith("v ")], float)
                       for lines in (ours, theirs)]
        np.testing.assert_allclose(vertex_rows[0][:, :3], vertex_rows[1][:, :3], atol=1e-6, err_msg=name)
        assert np.abs(vertex_rows[0][:, 3:] - vertex_rows[1][:, 3:]).max() <= 1 / 255 + 1e-9, name
    info = json.loads((out / "export.json").read_text())
    assert info["source"]["model"] == str(data["folder"] / "m") and "retarget" not in info


def test_retarget_a_renamed_skeleton_with_an_extra_joint(data, capsys):
    from soma_cli.formats.pc2 import read_pc2

    folder = data["folder"]
    motion = _write_bvh(folder / "other.bvh", 12, 9, names=["hip", "elbow", "wrist", "finger"], extra_joint=True)
    (folder / "map.json").write_text(json.dumps({"hip": "root"}))
    capsys.readouterr()
    record = export("--model", folder / "m", "--motion", motion, "--retarget", "--joint-map", folder / "map.json",
                    "-f", "pc2", "-o", folder / "retargeted")
    assert record["frames"] == 12
    stderr = capsys.readouterr().err
    assert "dropped (not in the subject): finger" in stderr and "kept at rest (not in the motion): none" in stderr
    info = json.loads((folder / "retargeted" / "export.json").read_text())["retarget"]
    assert info["pairs"] == [["hip", "root"], ["elbow", "elbow"], ["wrist", "wrist"]] and info["dropped"] == ["finger"]
    points, _, _ = read_pc2(folder / "retargeted" / "skin.pc2")
    np.testing.assert_allclose(points, data["skin"], atol=1e-6)  # the same rotations as x.bvh, so the same skin


def test_peak_memory_does_not_grow_with_the_motion(data, tmp_path):
    """10,000 frames stream through prediction and export like 2,000 do (Python/numpy allocations traced)."""
    folder = data["folder"]
    peaks = {}
    export("--model", folder / "m", "--motion", data["motion"], "--bvh-units", "m", "-f", "pc2", "-o",
           tmp_path / "warm")  # imports and first-call caches happen here, not in the measured runs
    for n_frames in (2000, 10000):
        motion = _write_bvh(tmp_path / f"long{n_frames}.bvh", n_frames, 5)
        tracemalloc.start()
        try:
            record = export("--model", folder / "m", "--motion", motion, "--bvh-units", "m", "-f", "pc2", "-o",
                            tmp_path / f"out{n_frames}")
            peaks[n_frames] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert record["frames"] == n_frames
        assert (tmp_path / f"out{n_frames}" / "skin.pc2").stat().st_size == 32 + n_frames * 64 * 12
    assert peaks[10000] < 1.2 * peaks[2000], peaks
    one_layer = 10000 * 64 * 3 * 4  # the skin of every frame, float32: what holding the motion would cost
    assert peaks[10000] < 0.5 * one_layer, peaks


def test_bad_inputs_exit_2_with_one_line_and_leave_nothing(data):
    from soma_cli.errors import InputError

    folder = data["folder"]
    no_muscles = folder / "nomuscles.zarr"
    with create_store(no_muscles, "predictions", attrs={"fps": 30.0}) as writer:
        for name in ("d_musc", "d_res", "skin", "muscle", "bone", "faces"):
            writer.write(name, data[name])
    lines = data["motion"].read_text().splitlines()
    truncated = folder / "truncated.bvh"  # the header says 12 frames; 9 are there: found after writing some
    truncated.write_text("\n".join(lines[:-3]) + "\n")
    (folder / "exists").mkdir(exist_ok=True)
    (folder / "exists" / "keep.txt").write_text("mine")
    model = ["--model", folder / "m", "--bvh-units", "m", "--chunk-frames", "4"]
    # through the CLI: the exit code and the single line, for an option and for a file found bad mid-way
    unknown_layer, late = run_together(
        (["export", data["predictions"], "-o", folder / "bad1", "-l", "fat"], None),
        (["export", *model, "--motion", truncated, "-o", folder / "bad2"], None))
    one_line_error(unknown_layer, "--layer 'fat'", "skin, muscle, bone, muscles")
    one_line_error(late, "truncated.bvh", "9 frame lines", "'Frames: 12'")
    cases = [
        ([data["predictions"], "--motion", data["motion"]], "need --model"),
        ([no_muscles, "-l", "muscles"], "nomuscles.zarr: holds no individual muscles; rerun soma infer with --individual-muscles"),
        ([*model, "--motion", _write_bvh(folder / "knee.bvh", 4, 1, names=["root", "knee", "wrist"])],
         "knee.bvh: not the bind skeleton .* 'knee'.* pass --retarget"),
        ([data["predictions"], "--frames", "5:2:-1"], "the step must be a positive integer"),
        ([data["predictions"], "--frames", "20:30"], "selects none of the 12 frames"),
        ([*model, "--motion", data["motion"], "--retarget", "--joint-map", folder / "missing.json"],
         "missing.json: no such file"),
        ([data["predictions"], "-f", "png", "--camera", "front"], "--camera names a camera of --cameras"),
        ([data["predictions"], "--size", "10"], "--size '10'"),
    ]
    for k, (args, message) in enumerate(cases, start=3):
        with pytest.raises(InputError, match=message):
            export(*args, "-o", folder / f"bad{k}")
    with pytest.raises(InputError, match="exists: output exists; pass --force"):
        export(data["predictions"], "-o", folder / "exists")
    assert (folder / "exists" / "keep.txt").read_text() == "mine"
    for k in range(1, len(cases) + 3):
        assert not (folder / f"bad{k}").exists(), k
    assert not list(folder.glob(".bad*")) and not list(folder.glob(".exists*"))


def test_force_replaces_an_export(data):
    out = data["folder"] / "again"
    export(data["predictions"], "-o", out, "-f", "pc2", "--frames", "0:2")
    export(data["predictions"], "-o", out, "-f", "pc2", "--frames", "0:5", "--force")
    info = json.loads((out / "export.json").read_text())
    assert info["frames"]["count"] == 5 and not list(data["folder"].glob(".again*"))


def test_bvh_to_obj_example(data, tmp_path):
    script = REPO / "examples" / "bvh_to_obj.sh"
    env = {**os.environ, "SOMA_NO_PROGRESS": "1",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    shutil.copy(data["motion"], tmp_path / "walk.bvh")
    result = subprocess.run(["bash", str(script), tmp_path / "walk.bvh", tmp_path / "objs", "--model",
                             data["folder"] / "m", "--bvh-units", "m"], capture_output=True, text=True,
                            timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    assert manifest(result)["layers"] == ["skin", "muscle"]
    files = sorted(p.name for p in (tmp_path / "objs").glob("*.obj"))
    assert len(files) == 24 and files[0] == "muscle_000000.obj" and files[-1] == "skin_000011.obj"
    lines = (tmp_path / "objs" / "skin_000004.obj").read_text().splitlines()
    assert next(line for line in lines if line.startswith("v ")).count(" ") == 6  # v x y z r g b
