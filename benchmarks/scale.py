"""Scale: peak memory and throughput of every pipeline stage at two recording lengths, extrapolated to a
45-minute, 120-camera capture (issue "Scale", DESIGN.md section 6).

    .venv/bin/python benchmarks/scale.py [--preset demo] [--minutes 1 10] [--workers 1 2] [--work DIR]
        [--detect-frames 50 200] [--detect-cameras 3] [--stages synth,detect,...] [--keep]

Fixtures (nothing here is timed but the stages):
- a recording of each length: `soma synth --preset PRESET --no-render --minutes M` (the protocol over and over,
  its detections store written from the truth: synthetic.detection_model); `soma annotate` and `soma bind` of the
  first (the recordings share the subject);
- for detect, rendered video: `soma synth --preset tiny` (6 cameras, 125 frames a shot), whose
  first --detect-cameras videos of the first shot are looped (frames repeated in order) to the two
  --detect-frames lengths.

Every stage is the real CLI in a fresh subprocess (one after the other, never two at a time), on the short
and the long recording with 1 worker (peak memory at both lengths) and on the long one with each --workers
count (throughput). Peak memory is the largest sum of the resident set sizes of the process and all its
descendants (workers included), polled every 50 ms with psutil, and, for comparison, getrusage's
ru_maxrss of the largest single process. Throughput: images/s (detect: frames x cameras), points/s
(triangulate: landmark-frames with a 3D point), frames/s (the rest), from the wall clock of the whole
command (start-up included; the machine may be shared).

Extrapolation to a 45-minute, 25 Hz, 120-camera capture with the studio suit (2,310 markers, 9,240
landmarks) and the full body (13,380 vertices): time linear in each stage's work (images for detect;
landmark-frames, T x L, for triangulate, filter, residuals and eval, and for the synth fixture T x C x L;
vertex-frames, T x N, for train (one epoch), infer and export) at the long run's throughput; memory linear
in frames through the two measured points (flat when streaming works; the per-frame sizes of the studio are
not extrapolated: a chunk of studio frames is larger, and so is its fixed part). A stage whose peak memory
grows by more than 20% from the short to the long recording is flagged (it holds something proportional to
the recording).

Prints one markdown table and writes it, with the machine (CPU model, cores, memory) and the commands'
sizes, to benchmarks/results/scale.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_FRAMES = 45 * 60 * 25
TARGET_CAMERAS = 120
TARGET_LANDMARKS = 4 * 2310
TARGET_VERTICES = 13380
GROWTH_LIMIT = 0.20
MEMORY_TARGET_GB = 4.0
STAGES = ("synth", "detect", "triangulate", "filter", "residuals", "train", "infer", "eval", "export")
PARALLEL = {"detect", "triangulate", "filter", "residuals", "eval"}


@dataclass
class Run:
    seconds: float
    peak_tree_bytes: int
    peak_single_bytes: int
    stdout: str


@dataclass
class Sizes:
    """What one recording holds: frames T, cameras C, landmarks L, vertices N."""

    frames: int
    cameras: int
    landmarks: int
    vertices: int


@dataclass
class StageResult:
    name: str
    unit: str
    work: dict = field(default_factory=dict)          # length label -> work units of the throughput
    scale_work: dict = field(default_factory=dict)    # length label -> work units of the extrapolation
    runs: dict = field(default_factory=dict)          # (length label, workers) -> Run
    frames: dict = field(default_factory=dict)        # length label -> frames (per camera for detect)


def soma_command(*args) -> list[str]:
    return [sys.executable, "-m", "soma_cli", "--quiet", *map(str, args)]


def measure(command: list[str], *, stdin: str | None = None, poll_s: float = 0.05) -> Run:
    """Run `command`; its wall time, the peak of the summed RSS of its process tree, the peak RSS of its
    largest process (ru_maxrss of a wrapper's children)."""
    import psutil

    # the wrapper reports ru_maxrss of its children only: a fresh process per measurement
    wrapper = ("import resource, subprocess, sys\n"
               "r = subprocess.run(sys.argv[1:])\n"
               "sys.stderr.write('\\nSCALE_MAXRSS_KB %d\\n' % resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
               "sys.exit(r.returncode)\n")
    env = {**os.environ, "SOMA_NO_PROGRESS": "1"}
    started = time.perf_counter()
    process = psutil.Popen([sys.executable, "-c", wrapper, *command], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    import threading

    out: dict[str, str] = {}

    def communicate():
        out["stdout"], out["stderr"] = process.communicate(stdin)

    reader = threading.Thread(target=communicate)
    reader.start()
    peak = 0
    while reader.is_alive():
        try:
            tree = process.children(recursive=True)  # soma and its workers (not the wrapper)
            total = 0
            for p in tree:
                try:
                    total += p.memory_info().rss
                except (psutil.NoSuchProcess, psutil.AccessDenied):
                    pass
            peak = max(peak, total)
        except psutil.NoSuchProcess:
            pass
        reader.join(poll_s)
    seconds = time.perf_counter() - started
    stderr = out.get("stderr", "")
    if process.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({process.returncode}):\n{stderr[-3000:]}")
    single = 0
    for line in stderr.splitlines():
        if line.startswith("SCALE_MAXRSS_KB"):
            single = int(line.split()[1]) * 1024
    return Run(seconds, max(peak, single), single, out.get("stdout", ""))


def store_sizes(subject: Path) -> Sizes:
    meta = json.loads((subject / "subject.json").read_text())
    counts = meta["counts"]
    frames = sum(s["frames"] for s in meta["shots"])
    return Sizes(frames, counts["cameras"], counts["landmarks"], counts["vertices"])


# --------------------------------------------------------------------------------------------- fixtures

def make_recordings(work: Path, preset: str, minutes: list[float], result: StageResult | None) -> dict:
    """label -> subject folder of each recording length (and, as the synth stage, their timings)."""
    subjects = {}
    for m in minutes:
        label = f"{m:g} min"
        subject = work / f"subject_{m:g}min"
        if not (subject / "subject.json").is_file():
            run = measure(soma_command("synth", subject, "--preset", preset, "--no-render", "--minutes", m,
                                       "--force"))
            if result is not None:
                result.runs[(label, 1)] = run
            print(f"  synth {label}: {run.seconds:.0f} s, peak {run.peak_tree_bytes / 2**30:.2f} GiB", file=sys.stderr)
        subjects[label] = subject
    return subjects


def make_detect_videos(work: Path, lengths: list[int], n_cameras: int) -> dict:
    """label -> (folder of looped videos, cameras JSON, suit JSON)."""
    import cv2

    from soma_cli.formats.video import write_video

    rendered = work / "rendered_tiny"
    if not (rendered / "subject.json").is_file():
        print("  rendering the tiny subject for detect (soma synth --preset tiny, 5 s shots)", file=sys.stderr)
        subprocess.run(soma_command("synth", rendered, "--preset", "tiny", "--force"), check=True,
                       stdout=subprocess.DEVNULL)
    meta = json.loads((rendered / "subject.json").read_text())
    shot = meta["shots"][0]
    videos = sorted((rendered / shot["videos"]).iterdir())[:n_cameras]
    out = {}
    for n in lengths:
        folder = work / f"detect_{n}frames"
        if not folder.is_dir() or len(list(folder.iterdir())) < len(videos):
            folder.mkdir(parents=True, exist_ok=True)
            for video in videos:
                capture = cv2.VideoCapture(str(video))
                frames = []
                while True:
                    ok, image = capture.read()
                    if not ok:
                        break
                    frames.append(image[..., 0] if image.ndim == 3 else image)
                capture.release()

                def looped():
                    for k in range(n):
                        yield frames[k % len(frames)]

                write_video(folder / video.name, looped(), 25.0)
        out[f"{n} frames"] = (folder, rendered / "cameras.json", rendered / "suit" / "suit.json")
    return out


# ------------------------------------------------------------------------------------------------ stages

def run_stage(name: str, result: StageResult, label: str, workers: int, work: Path, subject: Path, canonical: Path,
              detect_inputs=None, train_options=()) -> None:
    shot = subject / "shots" / "recording"
    tag = label.replace(" ", "")
    tracks, filtered = work / f"{tag}.tracks.zarr", work / f"{tag}.filtered.zarr"
    residuals, model = work / f"{tag}.residuals.zarr", work / f"{tag}.model"
    predictions = work / f"{tag}.predictions.zarr"
    j = ["-j", workers]
    if name == "detect":
        folder, cameras, suit = detect_inputs
        command = soma_command("detect", folder, "--cameras", cameras, "--suit", suit, "--threshold-windows", "3,13,23",
                               "-o", work / f"{tag}.detections.zarr", "--force", *j)
    elif name == "triangulate":
        command = soma_command("triangulate", shot / "detections.zarr", "-o", tracks, "--force", *j)
    elif name == "filter":
        command = soma_command("filter", tracks, "-o", filtered, "--force", *j)
    elif name == "residuals":
        command = soma_command("residuals", filtered, "--bind", canonical, "--motion", shot / "motion.bvh",
                               "--bvh-units", "m", "-o", residuals, "--force", *j)
    elif name == "train":
        command = soma_command("train", residuals, "--bind", canonical, "--epochs", 1, *train_options, "-o", model,
                               "--force")
    elif name == "infer":
        command = soma_command("infer", model, "--motion", shot / "motion.bvh", "--bvh-units", "m",
                               "-o", predictions, "--force")
    elif name == "eval":
        command = soma_command("eval", residuals, "--model", model, "--truth", subject / "truth" / "truth.zarr",
                               "-o", work / f"{tag}.eval.json", "--force", *j)
    elif name == "export":
        command = soma_command("export", predictions, "-f", "pc2", "-l", "skin", "-o", work / f"{tag}.export",
                               "--force")
    else:
        raise ValueError(name)
    run = measure(command)
    result.runs[(label, workers)] = run
    print(f"  {name} {label} -j {workers}: {run.seconds:.1f} s, peak {run.peak_tree_bytes / 2**30:.2f} GiB "
          f"(largest process {run.peak_single_bytes / 2**30:.2f} GiB)", file=sys.stderr)


# ------------------------------------------------------------------------------------------------- table

def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {memory:.0f} GiB RAM, Python {platform.python_version()}, {platform.system()}"


def gib(value: float) -> str:
    return f"{value / 2**30:.2f}"


def table(results: list[StageResult], short: str, long: str, workers: list[int]) -> tuple[str, list[str]]:
    head = ["stage", "unit"] + [f"{long}, -j {w}" for w in workers] + \
           [f"peak GiB {short}", f"peak GiB {long}", "growth", "45 min x 120 cam: hours (-j 1)",
            "45 min: peak GiB (linear)"]
    if len(workers) > 1:
        head.insert(2 + len(workers), f"speed-up -j {workers[-1]}")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    flagged = []
    for r in results:
        if not r.runs:
            continue
        cells = [r.name, r.unit]
        rates = []
        for w in workers:
            run = r.runs.get((long, w))
            if run is None:
                cells.append("-")
                rates.append(None)
                continue
            rate = r.work[long] / run.seconds
            rates.append(rate)
            cells.append(f"{rate:,.0f}" if rate >= 100 else f"{rate:.1f}")
        if len(workers) > 1:
            cells.append(f"{rates[-1] / rates[0]:.2f}x" if rates[0] and rates[-1] else "-")
        a, b = r.runs.get((short, 1)), r.runs.get((long, 1))
        cells += [gib(a.peak_tree_bytes) if a else "-", gib(b.peak_tree_bytes) if b else "-"]
        if a and b:
            growth = b.peak_tree_bytes / a.peak_tree_bytes - 1
            cells.append(f"{growth:+.0%}" + (" **!**" if growth > GROWTH_LIMIT else ""))
            if growth > GROWTH_LIMIT or b.peak_tree_bytes > MEMORY_TARGET_GB * 2**30:
                flagged.append(r.name)
        else:
            cells.append("-")
        if b and r.scale_work.get(long):
            hours = r.scale_work["target"] / (r.scale_work[long] / b.seconds) / 3600
            cells.append(f"{hours:,.1f}")
        else:
            cells.append("-")
        if a and b and r.frames.get(long) != r.frames.get(short):
            slope = (b.peak_tree_bytes - a.peak_tree_bytes) / (r.frames[long] - r.frames[short])
            at_target = b.peak_tree_bytes + slope * (r.frames.get("target", TARGET_FRAMES) - r.frames[long])
            cells.append(gib(max(at_target, b.peak_tree_bytes)))  # a falling slope is noise: not below the long
        else:
            cells.append("-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines), flagged


def runs_table(results: list[StageResult]) -> str:
    lines = ["| stage | length | -j | seconds | peak GiB (all processes) | peak GiB (largest process) |",
             "|---|---|---|---|---|---|"]
    for r in results:
        for (label, w), run in r.runs.items():
            lines.append(f"| {r.name} | {label} | {w} | {run.seconds:.1f} | {gib(run.peak_tree_bytes)} | "
                         f"{gib(run.peak_single_bytes)} |")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------------- main

def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="demo", help="synth preset of the recordings (default demo)")
    parser.add_argument("--minutes", type=float, nargs=2, default=[1.0, 10.0], metavar=("SHORT", "LONG"),
                        help="the two recording lengths (default 1 10)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts (default 1 2)")
    parser.add_argument("--detect-frames", type=int, nargs=2, default=[50, 200], metavar=("SHORT", "LONG"),
                        help="frames per camera of the two detect videos (default 50 200)")
    parser.add_argument("--detect-cameras", type=int, default=3, help="cameras of the detect videos (default 3)")
    parser.add_argument("--train-options", default="", help="extra soma train options, e.g. '--arch linear "
                        "--ablate physics' (the network's cost hides the data loading; default: the paper's U-Net)")
    parser.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {','.join(STAGES)}")
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "scale", help="work folder (default out/scale)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "scale.md",
                        help="markdown file to write (default benchmarks/results/scale.md)")
    parser.add_argument("--report-only", action="store_true", help="run nothing: the table of the runs saved in "
                        "WORK/runs.json by earlier invocations (same sizes and options)")
    parser.add_argument("--keep", action="store_true", help="keep the work folder (default: remove the stage "
                        "outputs, keep the fixtures)")
    args = parser.parse_args(argv)
    stages = [s for s in args.stages.split(",") if s]
    unknown = set(stages) - set(STAGES)
    if unknown:
        parser.error(f"unknown stages {sorted(unknown)}")
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    workers = sorted(set(args.workers))
    started = time.perf_counter()

    units = {"synth": "frames/s", "detect": "images/s", "triangulate": "points/s"}
    results = {name: StageResult(name, units.get(name, "frames/s")) for name in STAGES}

    # fixtures
    print(f"scale: recordings of {args.minutes[0]:g} and {args.minutes[1]:g} min ({args.preset})", file=sys.stderr)
    subjects = make_recordings(work, args.preset, args.minutes, results["synth"] if "synth" in stages else None)
    labels = list(subjects)
    short, long = labels[0], labels[-1]
    sizes = {label: store_sizes(subject) for label, subject in subjects.items()}
    canonical = work / "canonical.zarr"
    if not canonical.exists() and set(stages) & {"residuals", "train", "infer", "eval", "export"}:
        suit = subjects[short] / "suit"
        annotation = work / "annotation.json"
        subprocess.run(soma_command("annotate", suit / "suit_atlas.png", "--mesh", suit / "skin_bind_uv.obj",
                                    "--suit", suit / "suit.json", "-o", annotation, "--force"), check=True,
                       stdout=subprocess.DEVNULL)
        subprocess.run(soma_command("bind", subjects[short], "--annotation", annotation, "-o", canonical, "--force"),
                       check=True, stdout=subprocess.DEVNULL)
    for name, r in results.items():
        for label, s in sizes.items():
            r.frames[label] = s.frames
            r.work.setdefault(label, s.frames)
            if name == "synth":
                r.scale_work[label] = s.frames * s.cameras * s.landmarks
            elif name in ("triangulate", "filter", "residuals", "eval"):
                r.scale_work[label] = s.frames * s.landmarks
            else:
                r.scale_work[label] = s.frames * s.vertices
        r.frames["target"] = TARGET_FRAMES
        r.scale_work["target"] = {"synth": TARGET_FRAMES * TARGET_CAMERAS * TARGET_LANDMARKS}.get(
            name, TARGET_FRAMES * (TARGET_LANDMARKS if name in ("triangulate", "filter", "residuals", "eval")
                                   else TARGET_VERTICES))

    detect_inputs = {}
    if "detect" in stages:
        detect_inputs = make_detect_videos(work, args.detect_frames, args.detect_cameras)
        r = results["detect"]
        r.work = {short: args.detect_frames[0] * args.detect_cameras, long: args.detect_frames[1] * args.detect_cameras}
        r.scale_work = {**r.work, "target": TARGET_FRAMES * TARGET_CAMERAS}
        r.frames = {short: args.detect_frames[0], long: args.detect_frames[1], "target": TARGET_FRAMES}

    # stages: both lengths with 1 worker, the long one with the other counts
    if args.report_only:
        stages = []
    for name in stages:
        if name == "synth":
            continue
        r = results[name]
        counts = workers if name in PARALLEL else [1]
        plan = [(short, 1)] + [(long, w) for w in counts]
        if name == "detect":
            for label, w in plan:
                run_stage(name, r, label, w, work, subjects[long], canonical,
                          detect_inputs[list(detect_inputs)[0 if label == short else 1]])
            continue
        for label, w in plan:
            run_stage(name, r, label, w, work, subjects[label], canonical, train_options=args.train_options.split())
    # runs of stages measured by an earlier invocation on the same work folder (e.g. --stages synth first)
    saved_path = work / "runs.json"
    saved = json.loads(saved_path.read_text()) if saved_path.is_file() else {}
    for name, runs in saved.items():
        if name in results and not results[name].runs:
            for key, value in runs.items():
                label, w = key.rsplit("|", 1)
                results[name].runs[(label, int(w))] = Run(**value)
    saved.update({name: {f"{label}|{w}": run.__dict__ for (label, w), run in r.runs.items()}
                  for name, r in results.items() if r.runs and name in stages})
    saved_path.write_text(json.dumps(saved))
    # triangulate's work is the points it made, from its manifest line (runs loaded from runs.json too); the
    # extrapolation assumes the same reconstructed fraction at the studio's size
    tri = results["triangulate"]
    for (label, w), run in tri.runs.items():
        if w == 1 and run.stdout.strip():
            tri.work[label] = int(json.loads(run.stdout.strip().splitlines()[-1])["reconstructed"])
    if (long, 1) in tri.runs and (short, 1) in tri.runs:
        fraction = tri.work[long] / (sizes[long].frames * sizes[long].landmarks)
        tri.scale_work = {short: tri.work[short], long: tri.work[long],
                          "target": TARGET_FRAMES * TARGET_LANDMARKS * fraction}
    shown = [s for s in STAGES if results[s].runs]
    text, flagged = table([results[s] for s in shown], short, long, workers)
    s_short, s_long = sizes[short], sizes[long]
    report = [
        "# Scale benchmark (benchmarks/scale.py)", "",
        f"Machine: {machine()}.", "",
        f"Recordings: `soma synth --preset {args.preset} --no-render --minutes M` for M = {args.minutes[0]:g} and "
        f"{args.minutes[1]:g} ({s_short.frames} and {s_long.frames} frames at 25 Hz; {s_long.cameras} cameras, "
        f"{s_long.landmarks} landmarks, {s_long.vertices} vertices). Detect: {args.detect_cameras} rendered 1280x720 "
        f"videos of the tiny preset looped to {args.detect_frames[0]} and {args.detect_frames[1]} frames (its columns "
        f"'{short}' and '{long}' mean these). Train: one epoch{', ' + args.train_options if args.train_options else ''} "
        "(infer, eval and export use that model). Export: pc2 of the skin.", "",
        "Throughput by the wall clock of the whole command on the long recording; peak memory: the largest sum "
        "of the RSS of the command's processes (workers included) with 1 worker. Growth > 20% between the two "
        "lengths is marked **!**. The last two columns extrapolate linearly to 45 min x 25 Hz x 120 cameras, "
        "2,310 markers, 13,380 vertices (time by each stage's work; memory by frames through the two points).",
        "", text, "", "Every run:", "", runs_table([results[s] for s in shown]), "",
        f"Flagged (growth > 20% or > {MEMORY_TARGET_GB:g} GB): {', '.join(flagged) if flagged else 'none'}.",
        "" if args.report_only else f"Benchmark wall time {time.perf_counter() - started:.0f} s.", "",
    ]
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(report))
    print(f"written {args.out}", file=sys.stderr)
    if not args.keep:
        for path in work.iterdir():
            if path.name.startswith(tuple(f"{label.replace(' ', '')}." for label in labels)):
                shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink()
    return 1 if flagged else 0


if __name__ == "__main__":
    raise SystemExit(main())
