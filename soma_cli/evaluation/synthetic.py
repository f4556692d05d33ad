"""Scores that need a synthetic subject's truth: how detectable its rendered markers are, and how far plain
LBS of the bind markers (driven by each shot's motion.bvh) is from the true landmarks."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EASY_SIDE_PX = 20.0
EASY_ANGLE_DEG = 45.0
RIGHT_READ_PX = 5.0


@dataclass
class DetectionRates:
    easy: int            # marker views the truth calls easy (side >= 20 px, angle <= 45 deg)
    easy_found: int      # of those, found with their id
    reads: int           # all reads
    wrong_reads: int     # reads with no marker of that id projecting within 5 px

    @property
    def recall(self) -> float:
        return self.easy_found / max(self.easy, 1)

    @property
    def wrong_rate(self) -> float:
        return self.wrong_reads / max(self.reads, 1)


def detection_rates(subject: Path, *, shots=None, every: int = 10, detector=None) -> DetectionRates:
    """Run an ArUco detector (default: soma detect's, MarkerDetector with DetectorSettings()) on every
    `every`-th frame of the rendered videos of `shots` (default all) and score it against the truth."""
    from soma_cli.capture.camera_model import project
    from soma_cli.capture.detection import DetectorSettings, MarkerDetector
    from soma_cli.formats.cameras import load_cameras
    from soma_cli.formats.store import open_store
    from soma_cli.formats.suit import load_suit
    from soma_cli.formats.video import open_video

    subject = Path(subject)
    meta = json.loads((subject / "subject.json").read_text())
    truth = open_store(subject / "truth/truth.zarr", "truth")
    suit = load_suit(subject / meta["suit"])
    rig = load_cameras(subject / meta["cameras"])
    offsets = truth.read("shot_offsets")
    side, angle = truth["marker_side_px"], truth["marker_angle_deg"]
    landmarks = truth["landmarks"]
    detector = detector or MarkerDetector(DetectorSettings())
    rates = DetectionRates(0, 0, 0, 0)
    for s, shot in enumerate(meta["shots"]):
        if shots is not None and shot["name"] not in shots:
            continue
        for c, camera in enumerate(rig):
            video = next((subject / shot["videos"]).glob(f"{camera.name}.*"))
            for t, image in open_video(video):
                if t % every:
                    continue
                g = offsets[s] + t
                found = detector.detect(image)
                ids = found.ids.tolist()
                true = project(landmarks[g], camera.K[None], camera.dist[None], camera.R[None], camera.t[None])[0]
                centres = true.reshape(-1, 4, 2).mean(axis=1)
                for k, i in enumerate(ids):
                    rates.reads += 1
                    same = np.flatnonzero(suit.ids == i)
                    d = np.linalg.norm(centres[same] - found.corners[k].mean(axis=0), axis=1)
                    rates.wrong_reads += int(not (len(same) and np.nanmin(np.nan_to_num(d, nan=np.inf)) < RIGHT_READ_PX))
                easy = np.flatnonzero((side[g, c] >= EASY_SIDE_PX) & (angle[g, c] <= EASY_ANGLE_DEG))
                rates.easy += len(easy)
                rates.easy_found += sum(int(suit.ids[m]) in ids for m in easy)
    return rates


def lbs_marker_errors(subject: Path) -> np.ndarray:
    """Distances (m) between the true landmarks and the true bind corners posed by LBS with each shot's
    motion.bvh (the mocap motion, not the true one), all shots and landmarks: the LBS baseline's difficulty."""
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.formats.bvh import read_bvh
    from soma_cli.formats.mesh import read_mesh
    from soma_cli.formats.store import open_store
    from soma_cli.formats.subject import load_skin_weights

    subject = Path(subject)
    meta = json.loads((subject / "subject.json").read_text())
    truth = open_store(subject / "truth/truth.zarr", "truth")
    skin, faces = read_mesh(subject / meta["layers"]["skin"])
    weights, _ = load_skin_weights(subject / meta["layers"]["skin_weights"], truth.attrs["joint_names"])
    face, bary = truth.read("corner_face"), truth.read("corner_bary").astype(np.float64)
    p_bind = np.einsum("lkd,lk->ld", skin[faces[face]], bary)
    w = np.einsum("lk,lkj->lj", bary, weights[faces[face]])
    rest = read_bvh(subject / meta["layers"]["skeleton"]).world_transforms()[0]
    offsets = truth.read("shot_offsets")
    errors = []
    for s, shot in enumerate(meta["shots"]):
        motion = read_bvh(subject / shot["motion"])
        pred = linear_blend_skinning(p_bind, w, relative_transforms(motion.world_transforms(), rest))
        true = truth["landmarks"][offsets[s]:offsets[s + 1]]
        errors.append(np.linalg.norm(pred - true, axis=-1).ravel())
    return np.concatenate(errors)
