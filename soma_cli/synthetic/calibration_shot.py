"""The calibration shot of a synthetic subject: a ChArUco board waved through the studio, filmed by the true cameras.

`soma synth --calibration` writes it so that `soma calibrate` has a known truth: the cameras of cameras.json
and the board pose of every frame. The board is a textured rectangle (OpenCV's image of the board, with a
white margin) rendered by the capture renderer (render.raster.render_textured: the cameras' lens distortion,
mip-mapped texture, Lambert shading) and degraded like the subject's videos (render.raster.degrade: optical
blur and sensor noise of the preset, then the same video codec).

The motion. The board's centre wanders smoothly (sums of slow sinusoids, seeded) in a box around the point
the cameras look at (`studio_target`); its printed face turns about the world's up axis through full turns,
so that it faces every camera of a ring in turn, while it tilts up and down by up to 60 degrees and rolls
in its plane by up to 45 degrees: each camera sees it at many angles, as calibration needs.

Conventions: board frame as soma_cli.capture.calibration (x along a row of squares, y down the rows, z into
the board, its printed face looking along -z); poses are board -> world (x = R p + t), metres.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soma_cli.capture.calibration import Board

BOARD = Board(kind="charuco", squares=(9, 6), square_size=0.1, marker_size=0.075, dictionary="DICT_4X4_50")
MARGIN_M = 0.04               # white border around the squares (a printed board's quiet zone)
TEXELS_PER_M = 2000           # texture resolution: 200 texels per square
DEFAULT_FRAMES = 250          # 10 s at 25 Hz
WANDER_M = (0.6, 0.55, 0.6)    # half-extent of the centre's box: horizontal, up, horizontal
MAX_TILT_DEG, MAX_ROLL_DEG = 60.0, 45.0
TURNS = 3.0                   # full turns of the printed face about the up axis over the shot
UP_AXES = {"x": 0, "y": 1, "z": 2}


def board_texture(board: Board = BOARD, texels_per_m: float = TEXELS_PER_M, margin_m: float = MARGIN_M) -> np.ndarray:
    """OpenCV's image of the board with a white margin: (H, W, 3) uint8, texel (column, row) covering board
    points x in [col, col + 1) / texels_per_m - margin_m, y likewise."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    cv_board = cv2.aruco.CharucoBoard(tuple(board.squares), board.square_size, board.marker_size, dictionary)
    if board.legacy:
        cv_board.setLegacyPattern(True)
    margin = int(round(margin_m * texels_per_m))
    width = int(round(board.squares[0] * board.square_size * texels_per_m)) + 2 * margin
    height = int(round(board.squares[1] * board.square_size * texels_per_m)) + 2 * margin
    grey = cv_board.generateImage((width, height), marginSize=margin, borderBits=1)
    return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


def board_mesh(board: Board = BOARD, margin_m: float = MARGIN_M):
    """The board as two triangles: vertices (4, 3) in the board frame, faces (2, 3) counter-clockwise seen
    from the printed side (-z), corner_uv (2, 3, 2) normalised (v up) into `board_texture`."""
    width = board.squares[0] * board.square_size
    height = board.squares[1] * board.square_size
    x0, y0, x1, y1 = -margin_m, -margin_m, width + margin_m, height + margin_m
    vertices = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    faces = np.array([[0, 2, 1], [0, 3, 2]], dtype=np.int32)
    uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])  # texture rows run down the board's y
    return vertices, faces, uv[faces]


def studio_target(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The point nearest every camera's optical axis (least squares): R (C, 3, 3), t (C, 3) -> (3,)."""
    centres = -np.einsum("cji,cj->ci", R, t)
    axes = R[:, 2, :]                                                   # viewing directions in the world
    projector = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]   # (C, 3, 3) onto each axis' normal plane
    return np.linalg.solve(projector.sum(axis=0), np.einsum("cij,cj->i", projector, centres))


def board_motion(target: np.ndarray, up: str, n_frames: int, fps: float, seed: int = 0,
                 board: Board = BOARD) -> tuple[np.ndarray, np.ndarray]:
    """The board's pose in every frame (module docstring): -> R (F, 3, 3), t (F, 3) board -> world."""
    rng = np.random.default_rng(seed)
    u = np.zeros(3)
    u[UP_AXES[up]] = 1.0
    e1 = np.roll(u, 1)                      # two horizontal axes
    e2 = np.cross(u, e1)
    time = np.arange(n_frames) / fps
    duration = max(n_frames / fps, 1.0)

    def wander(amplitude):
        """A smooth signal in [-amplitude, amplitude]: three sinusoids of 1-3 cycles per shot."""
        cycles = rng.uniform(1.0, 3.0, 3)
        phases = rng.uniform(0, 2 * np.pi, 3)
        weights = rng.dirichlet(np.ones(3))
        return amplitude * np.sum(weights[:, None] * np.sin(2 * np.pi * cycles[:, None] * time[None] / duration
                                                            + phases[:, None]), axis=0)

    centre = (target[None] + wander(WANDER_M[0])[:, None] * e1 + wander(WANDER_M[1])[:, None] * u
              + wander(WANDER_M[2])[:, None] * e2)
    yaw = rng.uniform(0, 2 * np.pi) + 2 * np.pi * TURNS * time / duration
    tilt = np.radians(wander(MAX_TILT_DEG))
    roll = np.radians(wander(MAX_ROLL_DEG))
    flat = np.cos(yaw)[:, None] * e1 + np.sin(yaw)[:, None] * e2
    normal = np.cos(tilt)[:, None] * flat + np.sin(tilt)[:, None] * u   # the printed face's outward normal
    z = -normal
    down = u[None] - (normal @ u)[:, None] * normal
    down = -down / np.linalg.norm(down, axis=1, keepdims=True)          # the rows run down the board
    x = np.cross(down, z)
    x_rolled = np.cos(roll)[:, None] * x + np.sin(roll)[:, None] * down
    y_rolled = np.cross(z, x_rolled)
    R = np.stack([x_rolled, y_rolled, z], axis=2)                        # columns: the board's axes in the world
    middle = np.array([board.squares[0] * board.square_size / 2, board.squares[1] * board.square_size / 2, 0.0])
    t = centre - np.einsum("fij,j->fi", R, middle)
    return R, t


@dataclass(frozen=True)
class CameraTask:
    """Render every frame of the shot through one camera and write its video."""

    path: str
    camera: object
    board_R: np.ndarray
    board_t: np.ndarray
    fps: float
    blur_sigma_px: float
    noise_sigma: float
    seed: int


def render_camera(task: CameraTask) -> tuple[str, int]:
    """Worker: the shot through one camera -> (video path, frames written)."""
    import cv2

    from soma_cli.formats.video import write_video
    from soma_cli.render.raster import atlas_pyramid, degrade, render_textured

    cv2.setNumThreads(1)
    pyramid = atlas_pyramid(board_texture())
    vertices, faces, corner_uv = board_mesh()

    def frames():
        for f in range(len(task.board_R)):
            world = vertices @ task.board_R[f].T + task.board_t[f]
            image = render_textured(world, faces, corner_uv, pyramid, task.camera, cull_back_faces=True)
            yield degrade(image, blur_sigma_px=task.blur_sigma_px, noise_sigma=task.noise_sigma, seed=task.seed + f)

    return task.path, write_video(task.path, frames(), task.fps)


def calibrate_options(board: Board = BOARD) -> list[str]:
    """The `soma calibrate` options that describe the board."""
    return ["--squares", f"{board.squares[0]}x{board.squares[1]}", "--square-size", f"{board.square_size:g}",
            "--marker-size", f"{board.marker_size:g}", "--dictionary", board.dictionary]


def film_calibration_shot(folder: Path, truth_path: Path, rig, *, n_frames: int = DEFAULT_FRAMES, fps: float = 25.0,
                          blur_sigma_px: float = 0.6, noise_sigma: float = 2.0, video_ext: str = ".avi",
                          seed: int = 0, workers: int = 1, up: str | None = None) -> dict:
    """Write the calibration shot: folder/videos/<camera><video_ext> and folder/board.json (the board and the
    calibrate options), and its truth (the board poses) to truth_path (JSON). -> the summary written to
    board.json."""
    from soma_cli.runtime import log
    from soma_cli.runtime.parallel import run_tasks

    up = up or rig.up or "y"
    R, t = board_motion(studio_target(rig.R, rig.t), up, n_frames, fps, seed=seed)
    videos = Path(folder) / "videos"
    videos.mkdir(parents=True, exist_ok=True)
    tasks = [CameraTask(str(videos / f"{camera.name}{video_ext}"), camera, R, t, fps, blur_sigma_px, noise_sigma,
                        (seed * 7919 + c) * 100_000) for c, camera in enumerate(rig)]
    with log.progress("calibration shot", total=len(tasks), unit="cameras") as advance:
        for _index, _result in run_tasks(render_camera, tasks, workers=workers):
            advance()
    board = {"kind": BOARD.kind, "squares": list(BOARD.squares), "square_size_m": BOARD.square_size,
             "marker_size_m": BOARD.marker_size, "dictionary": BOARD.dictionary, "inverted": False,
             "margin_m": MARGIN_M}
    summary = {"format": "soma-calibration-shot", "version": 1, "board": board, "frames": n_frames, "fps": fps,
               "videos": "videos", "cameras": rig.names, "truth": str(truth_path),
               "calibrate": "soma calibrate videos " + " ".join(calibrate_options())}
    (Path(folder) / "board.json").write_text(json.dumps(summary, indent=1) + "\n")
    truth = {"format": "soma-calibration-truth", "version": 1, "frames": n_frames, "fps": fps, "up": up,
             "convention": "board -> world, x = R p + t (m); p in the board frame of soma_cli.capture.calibration",
             "R": np.round(R, 12).tolist(), "t": np.round(t, 12).tolist()}
    Path(truth_path).write_text(json.dumps(truth) + "\n")
    return summary


def load_truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The board poses of a calibration shot's truth file -> R (F, 3, 3), t (F, 3)."""
    truth = json.loads(Path(path).read_text())
    return np.asarray(truth["R"], dtype=np.float64), np.asarray(truth["t"], dtype=np.float64)


def add_calibration_shot(subject: Path, *, n_frames: int = DEFAULT_FRAMES, seed: int | None = None,
                         workers: int = 1) -> dict:
    """Film the calibration shot of the subject folder `subject` with its cameras (cameras.json) and its preset's
    degradations: writes subject/calibration/ (renamed into place when complete) and
    subject/truth/calibration.json, and records both in subject.json under "calibration". seed: default the
    subject's. -> the manifest record {"kind": "calibration-shot", "path": the videos folder, ...}."""
    import shutil

    from soma_cli.errors import InputError
    from soma_cli.formats.cameras import load_cameras
    from soma_cli.formats.subject import load_subject, write_subject_json
    from soma_cli.synthetic.subject import presets

    subject = Path(subject)
    meta = load_subject(subject).meta
    table = presets()
    preset = table.get(meta.get("preset"), table["tiny"])
    rig = load_cameras(subject / meta.get("cameras", "cameras.json"))
    fps = float(meta.get("fps") or rig[0].fps or 25.0)
    seed = int(meta.get("seed", 0)) if seed is None else int(seed)
    if n_frames < 10:
        raise InputError(f"--calibration-frames {n_frames}: a calibration needs views at many angles; give at least 10")
    final = subject / "calibration"
    partial = subject / ".calibration.partial"
    shutil.rmtree(partial, ignore_errors=True)
    (subject / "truth").mkdir(exist_ok=True)
    truth_path = subject / "truth" / "calibration.json"
    try:
        summary = film_calibration_shot(partial, truth_path, rig, n_frames=n_frames, fps=fps,
                                        blur_sigma_px=preset.blur_sigma_px, noise_sigma=preset.noise_sigma,
                                        video_ext=preset.video_ext, seed=seed, workers=workers,
                                        up=meta.get("up") or rig.up)
        summary["truth"] = "../truth/calibration.json"
        (partial / "board.json").write_text(json.dumps(summary, indent=1) + "\n")
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    shutil.rmtree(final, ignore_errors=True)
    partial.rename(final)
    meta["calibration"] = {"videos": "calibration/videos", "board": "calibration/board.json",
                           "truth": "truth/calibration.json", "frames": n_frames}
    write_subject_json(subject, {k: v for k, v in meta.items() if k not in ("format", "version")})
    return {"kind": "calibration-shot", "path": str(final / "videos"), "board": str(final / "board.json"),
            "truth": str(truth_path), "cameras": len(rig), "frames": n_frames,
            "calibrate": summary["calibrate"].replace("soma calibrate videos", f"soma calibrate {final / 'videos'}")}
