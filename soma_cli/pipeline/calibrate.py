"""The calibrate stage: videos or image folders of a calibration board in, a camera calibration file out.

`calibrate` finds the board in every input (one worker process per camera, `find_board_task`), calibrates
each camera's intrinsics and, for several synchronised cameras, their poses by a bundle adjustment
(soma_cli.capture.calibration), writes the calibration in the format asked for and returns the manifest
record. The per-camera table and warnings go to the log (stderr); bad input is an InputError.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from soma_cli.errors import InputError
from soma_cli.runtime import log

POOR_FIT_FACTOR, POOR_FIT_PX = 3.0, 1.0  # a camera whose RMS is above both (factor x the median): warned about
DEFAULT_OUTPUTS = {"soma": "cameras.json", "aniposelib": "calibration.toml", "pose2sim": "calibration.toml",
                   "caliscope": "camera_array.toml"}


def calibrate(inputs: list[Path], *, squares: str, square_size: float, out: Path | None = None, force: bool = False,
              output_format: str = "soma", board_kind: str = "charuco", marker_size: float | None = None,
              dictionary: str = "DICT_4X4_1000", inverted: bool = False, legacy_pattern: bool = False,
              distortion: int = 5, max_views: int = 40, every: int = 1, intrinsics: Path | None = None,
              fix_intrinsics: bool = False, intrinsics_only: bool = False, origin_frame: int | None = None,
              fps: float | None = None, workers: int | None = None, scheduler: str | None = None,
              task_frames: int | None = None) -> dict:
    """Calibrate the cameras of `inputs` (one video or image folder per camera, or one folder of them; see
    `soma calibrate --help` for every option) and write the calibration to `out` -> the manifest record
    {"kind": "cameras", "path", "format", "cameras", "rms_px", "extrinsics", "origin_frame", "per_camera"}.
    The board is found by tasks of `task_frames` frames of one camera (None: all its frames) on `workers`
    local processes or the Dask `scheduler`; the calibration does not depend on either."""
    import numpy as np

    from soma_cli.capture import calibration as core
    from soma_cli.capture.camera_model import Camera, CameraRig
    from soma_cli.formats.recording import camera_inputs as _camera_inputs, match_cameras
    from soma_cli.formats.cameras import WRITE_FORMATS, load_cameras, save_cameras_as
    from soma_cli.formats.video import open_video
    from soma_cli.runtime.parallel import absolute, run_tasks, scheduler_address

    if output_format not in WRITE_FORMATS:
        raise InputError(f"--format must be one of {', '.join(WRITE_FORMATS)}, got {output_format!r}")
    if distortion not in core.DISTORTION_MODELS:
        raise InputError(f"--distortion must be 4, 5 or 8, got {distortion}")
    if fix_intrinsics and intrinsics is None:
        raise InputError("--fix-intrinsics needs --intrinsics FILE (the intrinsics to keep)")
    board = _board(board_kind, squares, square_size, marker_size, dictionary, inverted, legacy_pattern)
    camera_inputs = _camera_inputs([Path(p) for p in inputs], openpose=False)
    names = [name for name, _path in camera_inputs]
    together = len(camera_inputs) > 1 and not intrinsics_only
    if together and board.kind == "checkerboard":
        raise InputError("extrinsics need a ChArUco board: a checkerboard's corners are ordered ambiguously "
                         "between cameras; calibrate with --board charuco, or each camera alone with --intrinsics-only")
    if fps is not None and not fps > 0:
        raise InputError(f"--fps must be a positive number, got {fps}")
    if task_frames is not None and task_frames < 1:
        raise InputError(f"--task-frames must be >= 1, got {task_frames}")
    out = out or (camera_inputs[0][1].parent / DEFAULT_OUTPUTS[output_format])
    if out.exists() and not force:
        raise InputError(f"{out}: already exists; pass --force to replace it")
    if out.parent and not out.parent.exists():
        raise InputError(f"{out.parent}: no such folder for the output")

    given = None
    if intrinsics is not None and not together:
        raise InputError("--intrinsics is the start of a calibration of several cameras together (their poses); "
                         "to calibrate one camera's intrinsics, leave it out")
    if intrinsics is not None:
        rig = load_cameras(intrinsics)
        given = [rig[i] for i in match_cameras(names, rig, intrinsics)]

    sources = [open_video(path, fps=fps) for _name, path in camera_inputs]
    for name, source, camera in zip(names, sources, given or [None] * len(names)):
        if camera is not None and (camera.width, camera.height) != (source.width, source.height):
            raise InputError(f"{intrinsics}: camera {camera.name}: image size {camera.width}x{camera.height}, "
                             f"but {source.path} is {source.width}x{source.height}")
    counts = [len(range(0, source.frame_count, every)) for source in sources]
    if together and len(set(source.frame_count for source in sources)) > 1:
        log.warn("the inputs have different frame counts (" + ", ".join(
            f"{name} {source.frame_count}" for name, source in zip(names, sources))
                 + "); frames are matched by index from the first")
    n_frames = max(counts)
    observations = np.full((len(sources), n_frames, board.n_corners, 2), np.nan)
    try:
        core.BoardDetector(board)
    except ValueError as error:
        raise InputError(f"the board cannot be built: {error}") from None
    tasks = []
    for c, ((_name, path), source) in enumerate(zip(camera_inputs, sources)):
        step = task_frames or max(source.frame_count, 1)
        tasks += [BoardTask(absolute(path), board, every, c, start, min(start + step, source.frame_count))
                  for start in range(0, source.frame_count, step)]
    with log.progress("finding the board", total=sum(task.stop - task.start for task in tasks),
                      unit="frames") as advance:
        for index, found in run_tasks(find_board_task, tasks, workers=workers, scheduler=scheduler_address(scheduler)):
            task = tasks[index]
            for frame, corners in found.items():
                if frame // every < n_frames:
                    observations[task.camera, frame // every] = corners
            advance(task.stop - task.start)
    sizes = [(source.width, source.height) for source in sources]
    for c, name in enumerate(names):
        found = int(np.count_nonzero(np.isfinite(observations[c, :, :, 0]).any(axis=1)))
        log.detail(f"camera {name}: the board found in {found} of {counts[c]} frames")

    try:
        cameras, rows, rms, world_frame = _solve(core, board, observations, names, sizes, given, distortion,
                                                 max_views, fix_intrinsics, together, origin_frame, every)
    except core.CalibrationError as error:
        raise InputError(str(error)) from None
    frame_rates = [fps if fps is not None else source.fps for source in sources]
    built = [Camera(name=name, width=size[0], height=size[1], K=K, dist=dist, R=R, t=t,
                    fps=None if rate is None else float(rate))
             for name, size, (K, dist, R, t), rate in zip(names, sizes, cameras, frame_rates)]
    rig = CameraRig(tuple(built), up="z" if together else None, source=str(out))
    save_cameras_as(out, rig, output_format, errors=[row["rms_px"] for row in rows])
    _print_table(rig, rows)
    log.info(f"{out}: {len(rig)} camera(s), reprojection RMS {rms:.3f} px ({output_format})")
    return {"kind": "cameras", "path": str(out), "format": output_format, "cameras": len(rig),
            "rms_px": round(rms, 4), "extrinsics": together, "origin_frame": world_frame,
            "per_camera": [{"name": camera.name, **row} for camera, row in zip(rig, rows)]}


@dataclass(frozen=True)
class BoardTask:
    """Find the board in every `every`-th frame (counted from frame 0) of frames [start, stop) of one camera's
    video or image folder (`path`, input `camera`)."""

    path: str
    board: object
    every: int
    camera: int
    start: int
    stop: int


def find_board_task(task: BoardTask) -> dict:
    """-> {frame: (N, 2) the board's corners (NaN = not found)} for the task's frames that are multiples of
    `every` and decode."""
    from soma_cli.capture.calibration import BoardDetector
    from soma_cli.formats.video import iter_frame_range, open_video

    detector = BoardDetector(task.board)
    # from frame 0 the stream is read as one piece (FrameSource also reports damaged frames); a later share
    # starts with a seek
    frames = open_video(task.path) if task.start == 0 else iter_frame_range(task.path, task.start, task.stop)
    found = {}
    for index, image in frames:
        if index >= task.stop:
            break
        if index % task.every == 0:
            found[index] = detector.detect(image)
    return found


def _board(kind, squares, square_size, marker_size, dictionary, inverted, legacy):
    from soma_cli.capture.calibration import BOARD_KINDS, Board, board_problem
    from soma_cli.capture.detection import predefined_dictionary_names

    if kind not in BOARD_KINDS:
        raise InputError(f"--board must be one of {', '.join(BOARD_KINDS)}, got {kind!r}")
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", squares)
    if not match:
        raise InputError(f"--squares must be WxH (squares along the board's width and height, e.g. 5x7), got {squares!r}")
    if kind == "charuco":
        names = predefined_dictionary_names()
        upper = {name.upper(): name for name in names}
        if dictionary.upper() not in upper:
            raise InputError(f"--dictionary {dictionary!r} is not an OpenCV dictionary name "
                             f"({', '.join(names[:6])} ...)")
        dictionary = upper[dictionary.upper()]
    board = Board(kind=kind, squares=(int(match.group(1)), int(match.group(2))), square_size=float(square_size),
                  marker_size=None if marker_size is None else float(marker_size), dictionary=dictionary,
                  inverted=inverted, legacy=legacy)
    problem = board_problem(board)
    if problem is not None:
        raise InputError(f"--board: {problem}")
    if kind == "charuco":
        import cv2

        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
        needed = board.squares[0] * board.squares[1] // 2
        if needed > size:
            raise InputError(f"--dictionary {dictionary} has {size} markers; a {squares} ChArUco board needs {needed}")
    return board


def _solve(core, board, observations, names, sizes, given, distortion, max_views, fix_intrinsics, together,
           origin_frame, every):
    """-> ([(K, dist, R, t) per camera], [table row per camera], overall RMS px, the world's frame or None)."""
    import numpy as np

    n_cameras = len(names)
    if not together:
        cameras, rows, squares, counts = [], [], 0.0, 0
        for c in range(n_cameras):
            result = core.calibrate_intrinsics(board, observations[c], sizes[c], distortion=distortion,
                                               max_views=max_views, camera=names[c])
            cameras.append((result.K, result.dist, np.eye(3), np.zeros(3)))
            corners = int(np.isfinite(observations[c, result.views, :, 0]).sum())
            rows.append({"views": int(result.views.size), "rms_px": round(result.rms, 4)})
            squares += result.rms ** 2 * corners
            counts += corners
        return cameras, rows, float(np.sqrt(squares / counts)), None

    if given is not None:
        K = np.stack([camera.K for camera in given])
        size = max(camera.dist.size for camera in given)
        dist = np.stack([np.pad(camera.dist, (0, size - camera.dist.size)) for camera in given])
    else:
        results = [core.calibrate_intrinsics(board, observations[c], sizes[c], distortion=distortion,
                                             max_views=max_views, camera=names[c]) for c in range(n_cameras)]
        K = np.stack([result.K for result in results])
        dist = np.stack([result.dist for result in results])
    board_R, board_t, _rms = core.board_poses(board, observations, K, dist)
    R, t, frame_R, frame_t = core.initial_rig(board_R, board_t, names)
    with log.progress("bundle adjustment", total=None):
        result = core.bundle_adjust(board, observations, K, dist, R, t, frame_R, frame_t,
                                    fix_intrinsics=fix_intrinsics)
    log.detail(f"bundle adjustment: {result.iterations} iterations, RMS {result.rms:.3f} px")
    median = float(np.median(result.camera_rms))
    for c in range(n_cameras):
        if result.camera_rms[c] > max(POOR_FIT_FACTOR * median, POOR_FIT_PX):
            log.warn(f"camera {names[c]}: reprojection RMS {result.camera_rms[c]:.2f} px, the other cameras' median "
                     f"{median:.2f} px: is it out of sync with them (a frame offset), or did it move during the recording?")
    seen = np.isfinite(observations).all(axis=-1).any(axis=-1)           # (C, F)
    posed = np.isfinite(result.frame_t).all(axis=1)
    if origin_frame is None:
        cameras_per_frame = np.where(posed, seen.sum(axis=0), -1)
        frame = int(np.argmax(cameras_per_frame))
    else:
        if origin_frame < 0 or origin_frame % every:
            raise InputError(f"--origin-frame {origin_frame}: must be a frame used (0, {every}, {2 * every}, ...)")
        frame = origin_frame // every
        if frame >= len(posed) or not posed[frame]:
            raise InputError(f"--origin-frame {origin_frame}: the board is not found in a usable view at that "
                             "frame; choose a frame where the cameras see it")
    R, t = core.board_world(result.R, result.t, result.frame_R, result.frame_t, frame, board.object_points()[0])
    log.detail(f"world: the board at frame {frame * every} (seen by {int(seen[:, frame].sum())} cameras)")
    cameras = [(result.K[c], result.dist[c], R[c], t[c]) for c in range(n_cameras)]
    rows = [{"views": int(result.camera_views[c]), "rms_px": round(float(result.camera_rms[c]), 4)}
            for c in range(n_cameras)]
    return cameras, rows, result.rms, frame * every


def _print_table(rig, rows) -> None:
    width = max(6, *(len(camera.name) for camera in rig))
    log.info(f"{'camera':<{width}}  {'size':>10}  {'views':>5}  {'RMS px':>7}  {'fx':>9}  {'fy':>9}  {'cx':>8}  {'cy':>8}")
    for camera, row in zip(rig, rows):
        K = camera.K
        log.info(f"{camera.name:<{width}}  {f'{camera.width}x{camera.height}':>10}  {row['views']:>5}  "
                 f"{row['rms_px']:>7.3f}  {K[0, 0]:>9.2f}  {K[1, 1]:>9.2f}  {K[0, 2]:>8.2f}  {K[1, 2]:>8.2f}")
