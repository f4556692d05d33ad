"""The paper preset (`soma synth --preset paper`): its suit layout, its studio, and the bounded-memory path
that makes its shots (synthetic.chunked, synthetic.views), on the layout alone and on a one-shot tiny subject."""

from dataclasses import replace

import numpy as np
import pytest

from soma_cli.synthetic.subject import EXCLUDED_JOINTS, HOOD_JOINTS, presets


@pytest.fixture(scope="module")
def paper_suit():
    """The paper preset's body and suit layout (no atlas, no shots): ~10 s."""
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.suit import place_markers, suit_coverage

    preset = presets()["paper"]
    body = load_body(preset.n_vertices, seed=0)
    covered = suit_coverage(body.vertices, body.faces, body.weights, body.joint_names, EXCLUDED_JOINTS,
                            head_joints=HOOD_JOINTS)
    layout = place_markers(body.vertices, body.faces, preset.n_markers, preset.marker_side_m, allowed=covered,
                           seed=0)
    return preset, body, covered, layout


def _dominant_joint(body, layout) -> np.ndarray:
    """(M,) name of the joint that drives each marker centre's face most."""
    weights = np.einsum("mk,mkj->mj", layout.bary, body.weights[body.faces[layout.face]])
    return np.asarray(body.joint_names)[weights.argmax(axis=1)]


def test_paper_preset_parameters():
    table = presets()
    paper = table["paper"]
    assert table["studio"] == paper  # the former name, an alias
    assert paper.n_markers == 2310 and paper.n_vertices == 6000 and len(paper.shots) == 20
    assert not paper.render and paper.hood and paper.chunked


def test_paper_suit_has_2310_markers_with_duplicates_told_apart(paper_suit):
    preset, body, covered, layout = paper_suit
    assert layout.n_markers == 2310 >= 2000
    assert layout.ids.min() >= 0 and layout.ids.max() <= 999
    pairs = set(zip(layout.ids.tolist(), layout.instances.tolist()))
    assert len(pairs) == layout.n_markers  # (id, instance) names every marker once
    # as few ids as possible repeated (three times), so that 345 stay unique: triangulation tells the copies
    # of an id apart by the unique ones nearby
    assert np.bincount(layout.instances).tolist() == [1000, 655, 655]
    copies = np.bincount(layout.ids, minlength=1000)
    assert (copies == 1).sum() == 345 and (copies == 3).sum() == 655
    # markers sharing an id lie far apart (triangulation tells the instances apart by where they are)
    centres = layout.centres(body.vertices, body.faces)
    closest = np.inf
    for marker_id in range(1000):
        same = np.flatnonzero(layout.ids == marker_id)
        if len(same) > 1:
            d = np.linalg.norm(centres[same][:, None] - centres[same][None], axis=-1)
            closest = min(closest, d[np.triu_indices(len(same), 1)].min())
    assert closest > 0.25, closest


def test_paper_suit_covers_forearms_shins_and_back_of_head_only(paper_suit):
    preset, body, covered, layout = paper_suit
    joint = _dominant_joint(body, layout)
    counts = {name: int((joint == name).sum()) for name in set(joint.tolist())}
    for limb in ("LeftForeArm", "RightForeArm", "LeftLeg", "RightLeg"):
        assert counts.get(limb, 0) >= 40, (limb, counts.get(limb, 0))
    assert counts.get("Head", 0) >= 15
    # the hood: every head marker on the back of the head (the body faces +z), none on the face
    centres = layout.centres(body.vertices, body.faces)
    head = joint == "Head"
    assert (layout.normal[head, 2] < 0).all()
    head_vertices = body.weights[:, body.joint_names.index("Head")] > 0.5
    assert centres[head, 2].max() < np.median(body.vertices[head_vertices, 2])
    # hands and feet stay bare
    bare = {"LeftHand", "RightHand", "LeftFoot", "RightFoot", "LeftToeBase", "RightToeBase", "LeftFingerBase",
            "RightFingerBase", "LeftHandIndex1", "RightHandIndex1", "LThumb", "RThumb"}
    assert not bare & set(counts)
    # without the hood nothing lands on the head (the demo's rule)
    from soma_cli.synthetic.suit import suit_coverage

    no_hood = suit_coverage(body.vertices, body.faces, body.weights, body.joint_names, EXCLUDED_JOINTS)
    assert no_hood.sum() < covered.sum()
    assert not no_hood[head_vertices & (body.weights[:, body.joint_names.index("Head")] > 0.9)].any()


def test_paper_studio_has_120_cameras_at_25_hz_resolving_its_markers(paper_suit):
    from soma_cli.synthetic.studio import required_marker_side_px, studio_preset, subject_marker_side_px

    preset, body, covered, layout = paper_suit
    ys = body.vertices[:, 1]
    base = (0.0, float(ys.min()), 0.0)
    rig = studio_preset(preset.studio, width=preset.width, height=preset.height,
                        subject_height_m=float(np.ptp(ys)), subject_base=base, fps=25.0, seed=0)
    assert len(rig) == 120 and all(c.fps == 25.0 for c in rig)
    # a marker facing a camera at the subject's distance spans what ArUco needs at 45 degrees
    side = subject_marker_side_px(rig, preset.marker_side_m, subject_base=base)
    assert side.min() >= float(required_marker_side_px(45.0)), side.min()


def test_landmark_views_match_pose_truth_views():
    """synthetic.views (one projection, the paper preset's path) gives pose_truth's visibility, corners, sides
    and angles, on a posed body seen by the demo studio."""
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.capture.camera_model import project
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.motions import make_motion
    from soma_cli.synthetic.studio import studio_preset
    from soma_cli.synthetic.subject import landmark_points, landmark_visibility, marker_view_geometry
    from soma_cli.synthetic.suit import marker_corners, place_markers, suit_coverage
    from soma_cli.synthetic.views import landmark_views

    body = load_body(2500, seed=0)
    covered = suit_coverage(body.vertices, body.faces, body.weights, body.joint_names, EXCLUDED_JOINTS)
    layout = place_markers(body.vertices, body.faces, 120, 0.03, allowed=covered, seed=0)
    corner_face, corner_bary = marker_corners(body.vertices, body.faces, layout)
    faces = body.faces.astype(np.int64)
    motion = make_motion("squats", body, duration_s=5.0, seed=1)
    frames = [20, 70]
    R = motion.local_rotations[frames]
    local_t = np.broadcast_to(body.offsets, R.shape[:2] + (3,)).copy()
    local_t[:, 0] = motion.root_translation[frames]
    transforms = relative_transforms(forward_kinematics(body.parents, R, local_t), body.bind_world)
    posed = linear_blend_skinning(np.repeat(body.vertices[None], len(frames), 0), body.weights, transforms)
    ys = body.vertices[:, 1]
    rig = studio_preset("demo", subject_height_m=float(np.ptp(ys)), subject_base=(0.0, float(ys.min()), 0.0))
    landmarks = landmark_points(posed, faces, corner_face, corner_bary)
    point_faces = corner_face.reshape(-1)
    side_ref, angle_ref = marker_view_geometry(landmarks, rig)
    for i in range(len(frames)):
        visible, corners2d, side, angle = landmark_views(posed[i], faces, landmarks[i], point_faces, rig)
        reference = landmark_visibility(posed[i], faces, landmarks[i], rig, point_faces)
        assert reference.sum() > 1000 and np.array_equal(visible, reference)
        pixels = project(landmarks[i], rig.K, rig.dist, rig.R, rig.t)
        assert np.array_equal(np.isfinite(corners2d).all(-1), visible)
        np.testing.assert_allclose(corners2d[visible], pixels[visible], atol=1e-3)
        whole = visible.reshape(len(rig), -1, 4).all(-1)
        assert np.array_equal(np.isfinite(side), whole)
        np.testing.assert_allclose(side[whole], side_ref[i][whole], atol=1e-3)
        np.testing.assert_allclose(angle[whole], angle_ref[i][whole], atol=1e-3)


def test_chunked_shots_write_the_truth_and_detections(tmp_path):
    """The paper preset's bounded-memory path (synthetic.chunked) on a one-shot tiny subject: the truth store
    holds every shot array but the per-camera 2D ones, the visibility is pose_truth's, the detections are
    the detection model's on the true corners."""
    from soma_cli.formats.cameras import load_cameras
    from soma_cli.formats.store import open_store
    from soma_cli.synthetic.subject import build_subject

    preset = replace(presets()["tiny"], shots=("bicep_curls_1",), duration_s=5.0, render=False, chunked=True)
    out = tmp_path / "tiny-chunked"
    meta = build_subject(out, preset, seed=0, workers=1)
    assert [s["name"] for s in meta["shots"]] == ["bicep_curls_1"]
    truth = open_store(out / "truth/truth.zarr", "truth")
    T, L, C = 125, meta["counts"]["landmarks"], meta["counts"]["cameras"]
    assert truth.read("shot_offsets").tolist() == [0, T]
    assert truth["landmarks"].shape == (T, L, 3) and truth["visible"].shape == (T, C, L)
    assert "corners2d" not in truth and "marker_side_px" not in truth
    visible = truth.read("visible")
    assert 0.1 < visible.mean() < 0.9
    # the visibility is pose_truth's (synthetic.subject.landmark_visibility) on the posed true skin
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.body.rotations import rot6d_to_matrix
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.subject import landmark_visibility

    body = load_body(preset.n_vertices, seed=0)
    rig = load_cameras(out / "cameras.json")
    point_faces = truth.read("corner_face")
    for t in (0, 60):
        R = rot6d_to_matrix(truth["pose6d"][t][None].astype(np.float64))
        local_t = body.offsets[None].copy()
        local_t[:, 0] = truth["root_translation"][t]
        transforms = relative_transforms(forward_kinematics(body.parents, R, local_t), body.bind_world)
        posed = linear_blend_skinning(body.vertices[None] + truth["d_skin"][t][None], body.weights, transforms)[0]
        reference = landmark_visibility(posed, body.faces.astype(np.int64), truth["landmarks"][t].astype(np.float64),
                                        rig, point_faces)
        assert (reference != visible[t]).mean() < 0.002  # float32 storage of the skin moves a ray cast or two
    detections = open_store(out / "shots/bicep_curls_1/detections.zarr", "detections")
    camera, frame, marker = detections.read("camera"), detections.read("frame"), detections.read("marker")
    assert len(frame) > 1000 and frame.max() == T - 1 and camera.max() == C - 1
    # every detection of a suit marker is of a marker the truth has wholly in view (wrong ids aside)
    ok = marker >= 0
    whole = visible.reshape(T, C, L // 4, 4).all(-1)
    assert whole[frame[ok], camera[ok], marker[ok]].mean() > 0.97
    corners = detections.read("corners")[ok]
    landmarks = truth.read("landmarks")
    for c in range(C):
        rows = np.flatnonzero(camera[ok] == c)[:200]
        true = landmarks[frame[ok][rows][:, None], 4 * marker[ok][rows][:, None] + np.arange(4)]
        from soma_cli.capture.camera_model import project

        pixels = project(true.reshape(-1, 3), rig.K[c:c + 1], rig.dist[c:c + 1], rig.R[c:c + 1],
                         rig.t[c:c + 1])[0].reshape(-1, 4, 2)
        error = np.linalg.norm(corners[rows] - pixels, axis=-1)
        assert np.median(error) < 0.5  # the detection model's 0.15 px noise (wrong ids aside)
