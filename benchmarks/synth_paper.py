"""The paper preset's checks (issue 17): how its studio was chosen, how long it takes to build, and what
coverage and LBS error it gives.

    python benchmarks/synth_paper.py rigs [--suit paper|demo]
    python benchmarks/synth_paper.py build OUT [--shots LIST]
    python benchmarks/synth_paper.py triangulate DETECTIONS --canonical CANONICAL --work DIR [--before REV]
        [--before-options "-j 1 --chunk-frames 25"] [--options "..."]
    SOMA_TIMES=DIR bash examples/pipeline.sh paper WORK; python benchmarks/synth_paper.py stages DIR

rigs: for candidate studios, the share of marker-frames (6 frames of each of the ten exercises, posed by
LBS) that the detection model (synthetic.detection_model: black side >= what ArUco needs at the view angle,
all four corners visible) lets at least two cameras decode, beside the share the truth has in view of two
cameras, and the median projected black side (px). The paper suit: 2,310 markers of 8.5 mm over the
suit (hood included) of the 6,000-vertex body; the demo suit: 110 of 3.5 cm, no hood.

build: `soma synth OUT --preset paper --no-render` timed (wall, CPU of all its processes, load average
before and after: on a shared machine the wall time says as much about the neighbours as about synth),
then, on --shots (default bicep_curls_1,squats_1), annotate, bind, triangulate, filter, residuals and
examples/score_capture.py (coverage as the paper counts it, LBS against the truth at the markers).

triangulate: `soma triangulate DETECTIONS --canonical CANONICAL` of one paper-size shot, with this tree's
code and default settings (plus --options), and, with --before REV, the code of commit REV (its soma_cli
package, `git archive`d into DIR and run from there) with --before-options (the old code's defaults held
two workers of 6-7 GB: -j 1 --chunk-frames 25 is what fitted). For each: wall time, CPU time of all its
processes, the peak resident memory of the main process and of its largest worker (psutil, polled every
0.1 s), the load average; then the two tracks stores compared (same points missing, n_views, largest
point difference in mm).
stages: the /usr/bin/time -v reports examples/pipeline.sh writes with SOMA_TIMES=DIR (one per command: synth,
annotate, bind, SHOT.triangulate/filter/residuals, score_capture, train, train_linear, export, eval) as a
Markdown table: wall, CPU (user + system) and peak resident memory of each, in the order they finished.
Results: benchmarks/results/synth_paper.md.
"""

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

EXERCISES = ("walking", "squats", "lunges", "push_ups", "arm_rotation", "bicep_curls", "overhead_triceps_extension",
             "military_press", "bent_over_rows", "deadlifts")


def candidate_rigs(suit: str):
    """(label, rings, width, height) of the studios compared for a suit."""
    from soma_cli.synthetic.studio import PRESETS, Ring

    def zoom(rings, view_height_m):
        return tuple(Ring(r.n_cameras, r.height_m, r.radius_m, r.aim_height_m, view_height_m, r.azimuth_offset_deg)
                     for r in rings)

    if suit == "paper":
        old = PRESETS["studio"]
        return [("studio (4 x 30, 0.8 m views)", old, 1280, 720),
                ("studio (4 x 30, 0.8 m views)", old, 2048, 1536),
                ("4 x 30, 0.6 m views", zoom(old, 0.6), 2048, 1536),
                ("4 x 30, 0.8 m views", zoom(old, 0.8), 2448, 2048),
                ("4 x 30, 1.0 m views", zoom(old, 1.0), 2448, 2048),
                ("paper (5 x 24, 0.7 m views)", PRESETS["paper"], 2448, 2048)]
    two_rings = (Ring(6, 0.7, 2.8, 0.6, 1.35, 0.0), Ring(6, 2.0, 2.8, 1.2, 1.35, 30.0))
    three = (Ring(6, 0.5, 2.8, 0.35, 1.0, 0.0), Ring(6, 1.3, 2.8, 0.85, 1.0, 20.0), Ring(6, 2.1, 2.8, 1.3, 1.0, 40.0))
    return [("demo before (2 x 6, 1.35 m views)", two_rings, 1280, 720),
            ("2 x 6, 1.35 m views", two_rings, 1600, 900),
            ("2 x 6, 1.35 m views", two_rings, 1920, 1080),
            ("2 x 8, 1.0 m views", (Ring(8, 0.7, 2.8, 0.5, 1.0, 0.0), Ring(8, 2.0, 2.8, 1.25, 1.0, 22.5)), 1280, 720),
            ("3 x 6, 0.9 m views", zoom(three, 0.9), 1280, 720),
            ("demo (3 x 6, 1.0 m views)", three, 1280, 720),
            ("4 x 6, 0.8 m views", (Ring(6, 0.4, 2.8, 0.3, 0.8, 0.0), Ring(6, 1.0, 2.8, 0.7, 0.8, 15.0),
                                    Ring(6, 1.6, 2.8, 1.05, 0.8, 30.0), Ring(6, 2.2, 2.8, 1.4, 0.8, 45.0)), 1280, 720)]


def rigs(suit: str) -> None:
    from soma_cli.body.kinematics import forward_kinematics
    from soma_cli.body.lbs import linear_blend_skinning, relative_transforms
    from soma_cli.synthetic.body import load_body
    from soma_cli.synthetic.motions import FPS, make_motion
    from soma_cli.synthetic.studio import make_studio, required_marker_side_px
    from soma_cli.synthetic.subject import EXCLUDED_JOINTS, HOOD_JOINTS, landmark_points, presets
    from soma_cli.synthetic.suit import marker_corners, place_markers, suit_coverage
    from soma_cli.synthetic.views import landmark_views

    preset = presets()["paper" if suit == "paper" else "demo"]
    body = load_body(preset.n_vertices, seed=0)
    faces = body.faces.astype(np.int64)
    covered = suit_coverage(body.vertices, faces, body.weights, body.joint_names, EXCLUDED_JOINTS,
                            head_joints=HOOD_JOINTS if preset.hood else ())
    layout = place_markers(body.vertices, faces, preset.n_markers, preset.marker_side_m, allowed=covered, seed=0)
    corner_face, corner_bary = marker_corners(body.vertices, faces, layout)
    posed = {}
    for exercise in EXERCISES:
        motion = make_motion(exercise, body, duration_s=6.5, fps=FPS, seed=1)
        frames = np.linspace(10, len(motion.local_rotations) - 10, 6).astype(int)
        R = motion.local_rotations[frames]
        local_t = np.broadcast_to(body.offsets, R.shape[:2] + (3,)).copy()
        local_t[:, 0] = motion.root_translation[frames]
        transforms = relative_transforms(forward_kinematics(body.parents, R, local_t), body.bind_world)
        posed[exercise] = linear_blend_skinning(np.repeat(body.vertices[None], len(frames), 0), body.weights,
                                                transforms)
    ys = body.vertices[:, 1]
    print(f"suit: {layout.n_markers} markers of {preset.marker_side_m * 1000:.1f} mm; share of marker-frames "
          "decodable in >= 2 cameras / in view of >= 2 / median side px")
    for label, rings, width, height in candidate_rigs(suit):
        rig = make_studio(sum(r.n_cameras for r in rings), rings=rings, width=width, height=height,
                          subject_height_m=float(np.ptp(ys)), subject_base=(0.0, float(ys.min()), 0.0), seed=0)
        started = time.perf_counter()
        cells = []
        shares = []
        for exercise, skins in posed.items():
            landmarks = landmark_points(skins, faces, corner_face, corner_bary)
            decodable, in_view, sides = [], [], []
            for t in range(len(skins)):
                visible, _, side, angle = landmark_views(skins[t], faces, landmarks[t], corner_face.reshape(-1), rig)
                ok = np.isfinite(side) & (side >= required_marker_side_px(np.nan_to_num(angle, nan=90.0)))
                decodable.append((ok.sum(0) >= 2).mean())
                in_view.append((visible.reshape(len(rig), -1, 4).all(-1).sum(0) >= 2).mean())
                sides.append(side[np.isfinite(side)])
            shares.append(np.mean(decodable))
            cells.append(f"{exercise} {np.mean(decodable):.0%}/{np.mean(in_view):.0%}/{np.median(np.concatenate(sides)):.0f}")
        print(f"| {label} | {len(rig)} | {width}x{height} | {np.mean(shares):.1%} | " + ", ".join(cells) +
              f" | {time.perf_counter() - started:.0f} s |", flush=True)


def build(out: Path, shots: str) -> None:
    load_before = os.getloadavg()
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "soma_cli", "synth", str(out / "subject"), "--preset", "paper",
                    "--no-render", "--force"], check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - started
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu_after.ru_utime - cpu_before.ru_utime) + (cpu_after.ru_stime - cpu_before.ru_stime)
    print(f"build: {wall / 60:.1f} min wall, {cpu / 60:.1f} min CPU (all processes); load average "
          f"{load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after (1 min), {os.getloadavg()[1]:.1f} (5 min)",
          flush=True)
    subject = out / "subject"

    def soma(*args):
        subprocess.run([sys.executable, "-m", "soma_cli", *map(str, args)], check=True, stdout=subprocess.DEVNULL)

    soma("annotate", subject / "suit/suit_atlas.png", "--mesh", subject / "suit/skin_bind_uv.obj", "--suit",
         subject / "suit/suit.json", "-o", out / "annotation.json", "--force")
    soma("bind", subject, "--annotation", out / "annotation.json", "-o", out / "canonical.zarr", "--force")
    for shot in shots.split(","):
        soma("triangulate", subject / "shots" / shot / "detections.zarr", "--canonical", out / "canonical.zarr", "-o",
             out / f"{shot}.tracks.zarr", "--force")
        soma("filter", out / f"{shot}.tracks.zarr", "-o", out / f"{shot}.filtered.zarr", "--force")
        soma("residuals", out / f"{shot}.filtered.zarr", "--bind", out / "canonical.zarr", "--motion",
             subject / "shots" / shot / "motion.bvh", "--bvh-units", "m", "-o", out / f"{shot}.residuals.zarr",
             "--force")
        (out / f"{shot}.detections.zarr").unlink(missing_ok=True)
        (out / f"{shot}.detections.zarr").symlink_to((subject / "shots" / shot / "detections.zarr").resolve())
    subprocess.run([sys.executable, str(Path(__file__).resolve().parents[1] / "examples/score_capture.py"),
                    str(subject), str(out)], check=True)


def measured_run(command: list[str], env: dict, cwd: Path) -> dict:
    """Run `command`; wall and CPU seconds (all its processes), peak RSS of the main process and of its
    largest descendant (worker), peak of their sum, load average before and after."""
    import psutil

    load = os.getloadavg()[0]
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    process = psutil.Popen(command, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    peaks: dict[int, int] = {}
    total_peak = 0
    while process.poll() is None:
        total = 0
        try:
            tree = [process] + process.children(recursive=True)
        except psutil.NoSuchProcess:
            tree = []
        for p in tree:
            try:
                rss = p.memory_info().rss
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            peaks[p.pid] = max(peaks.get(p.pid, 0), rss)
            total += rss
        total_peak = max(total_peak, total)
        time.sleep(0.1)
    wall = time.perf_counter() - started
    stderr = process.stderr.read().decode(errors="replace")
    if process.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({process.returncode}):\n{stderr[-2000:]}")
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu_after.ru_utime - cpu_before.ru_utime) + (cpu_after.ru_stime - cpu_before.ru_stime)
    workers = [rss for pid, rss in peaks.items() if pid != process.pid]
    return {"wall_s": wall, "cpu_s": cpu, "main_gb": peaks.get(process.pid, 0) / 1e9,
            "worker_gb": max(workers) / 1e9 if workers else None, "n_workers": len(workers),
            "total_gb": total_peak / 1e9, "load": (load, os.getloadavg()[0])}


def compare_tracks(before: Path, after: Path) -> str:
    import zarr

    a, b = zarr.open_group(str(before), mode="r"), zarr.open_group(str(after), mode="r")
    pa, pb = a["points"][:].astype(np.float64), b["points"][:].astype(np.float64)
    fa, fb = np.isfinite(pa).all(-1), np.isfinite(pb).all(-1)
    both = fa & fb
    distance = np.linalg.norm(pa - pb, axis=-1)[both]
    error = np.abs(a["reproj_error"][:].astype(np.float64) - b["reproj_error"][:])[both]
    return (f"points: {int(fa.sum())} before, {int(fb.sum())} after, {int((fa != fb).sum())} present in one only; "
            f"n_views identical: {np.array_equal(a['n_views'][:], b['n_views'][:])}; points bit-identical: "
            f"{int((distance == 0).sum())}, differing: {int((distance > 0).sum())}, largest difference "
            f"{distance.max(initial=0) * 1e3:.2g} mm; largest reprojection-error difference {error.max(initial=0):.2g} px")


def triangulate_shot(detections: Path, canonical: Path, work: Path, before: str | None, before_options: str,
                     options: str) -> None:
    import shlex

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "SOMA_NO_PROGRESS": "1"}
    runs = []
    if before:
        source = work / "before_src"
        subprocess.run(["rm", "-rf", str(source)], check=True)
        source.mkdir(parents=True)
        archive = subprocess.run(["git", "-C", str(repo), "archive", before, "soma_cli"], check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(source)], input=archive, check=True)
        before_env = {**env, "PYTHONPATH": str(source)}
        where = subprocess.run([sys.executable, "-c", "import soma_cli; print(soma_cli.__file__)"], env=before_env,
                               cwd=work, capture_output=True, text=True, check=True).stdout.strip()
        if not where.startswith(str(source)):
            raise RuntimeError(f"the code of {before} did not load (soma_cli from {where})")
        runs.append((f"before ({before}) {before_options}", before_env, shlex.split(before_options),
                     work / "before.tracks.zarr"))
    runs.append((f"after (this tree) {options or 'defaults'}", env, shlex.split(options), work / "after.tracks.zarr"))
    print(f"shot: {detections}\n")
    print("| code, options | wall | CPU (all processes) | peak RSS main | peak RSS largest worker | peak RSS all | "
          "load average |")
    print("|---|---|---|---|---|---|---|")
    for label, run_env, extra, out in runs:
        command = [sys.executable, "-m", "soma_cli", "triangulate", str(detections.resolve()), "--canonical",
                   str(canonical.resolve()), "-o", str(out.resolve()), "--force", *extra]
        m = measured_run(command, run_env, work)
        worker = "-" if m["worker_gb"] is None else f"{m['worker_gb']:.2f} GB ({m['n_workers']} workers)"
        print(f"| {label} | {m['wall_s'] / 60:.1f} min | {m['cpu_s'] / 60:.1f} min | {m['main_gb']:.2f} GB | {worker} | "
              f"{m['total_gb']:.2f} GB | {m['load'][0]:.1f} -> {m['load'][1]:.1f} |", flush=True)
    if before:
        print("\n" + compare_tracks(runs[0][3], runs[1][3]))


def time_report(path: Path) -> dict:
    """One /usr/bin/time -v report -> wall and CPU seconds, peak resident memory in GB."""
    fields = {}
    for line in path.read_text().splitlines():
        key, _, value = line.strip().rpartition(": ")
        fields[key] = value
    wall = 0.0
    for part in fields["Elapsed (wall clock) time (h:mm:ss or m:ss)"].split(":"):
        wall = wall * 60 + float(part)
    return {"wall": wall, "cpu": float(fields["User time (seconds)"]) + float(fields["System time (seconds)"]),
            "rss_gb": int(fields["Maximum resident set size (kbytes)"]) / 1e6, "status": int(fields["Exit status"])}


def stages(folder: Path) -> None:
    reports = sorted(folder.glob("*.time"), key=lambda path: path.stat().st_mtime)
    if not reports:
        sys.exit(f"synth_paper.py: no *.time reports in {folder}; run SOMA_TIMES={folder} bash examples/pipeline.sh")
    print("| stage | wall (s) | CPU (s) | CPU / wall | peak RSS (largest process) | exit |")
    print("|---|---|---|---|---|---|")
    total_wall = total_cpu = 0.0
    for path in reports:
        if "Exit status" not in path.read_text():  # time writes its report when the command ends
            print(f"| {path.stem} | running | | | | |")
            continue
        r = time_report(path)
        total_wall, total_cpu = total_wall + r["wall"], total_cpu + r["cpu"]
        share = r["cpu"] / max(r["wall"], 1e-9)
        print(f"| {path.stem} | {r['wall']:.0f} | {r['cpu']:.0f} | {share:.2f} "
              f"| {r['rss_gb']:.2f} GB | {r['status']} |")
    # the chain of a shot runs as one pipe: its stages overlap, so the sum of walls overstates the job's wall
    print(f"| all (sum; a shot's piped stages overlap) | {total_wall:.0f} | {total_cpu:.0f} | | | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="what", required=True)
    r = sub.add_parser("rigs")
    r.add_argument("--suit", choices=("paper", "demo"), default="paper")
    b = sub.add_parser("build")
    b.add_argument("out", type=Path)
    b.add_argument("--shots", default="bicep_curls_1,squats_1")
    t = sub.add_parser("triangulate")
    t.add_argument("detections", type=Path)
    t.add_argument("--canonical", type=Path, required=True)
    t.add_argument("--work", type=Path, required=True)
    t.add_argument("--before", default=None, help="a commit whose code is measured too")
    t.add_argument("--before-options", default="-j 1 --chunk-frames 25")
    t.add_argument("--options", default="")
    st = sub.add_parser("stages")
    st.add_argument("folder", type=Path)
    args = parser.parse_args()
    if args.what == "stages":
        stages(args.folder)
    elif args.what == "rigs":
        rigs(args.suit)
    elif args.what == "triangulate":
        args.work.mkdir(parents=True, exist_ok=True)
        triangulate_shot(args.detections, args.canonical, args.work, args.before, args.before_options, args.options)
    else:
        args.out.mkdir(parents=True, exist_ok=True)
        build(args.out, args.shots)


if __name__ == "__main__":
    main()
