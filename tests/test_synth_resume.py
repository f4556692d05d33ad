"""soma synth --resume: an interrupted synth keeps the shots it finished, and resumed it writes the subject an
uninterrupted run writes; with other options it starts afresh."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from conftest import run_soma
from resume_checks import EXIT_INTERRUPTED, assert_same_store, manifest, resumed_tasks

from soma_cli.formats.store import INTERRUPT_AFTER_ENV, open_store

# the tiny preset's two shots (bicep_curls_1 and _2), no videos: the two tasks are the shots' truths
TINY = ("synth", "--preset", "tiny", "--no-render", "-j", "1")


def partial_folder(out):
    return out.parent / f".{out.name}.partial"


def interrupted(args, out, tasks=1):
    result = run_soma(*args, "-o", out, "--resume", env={INTERRUPT_AFTER_ENV: str(tasks)})
    assert result.returncode == EXIT_INTERRUPTED, result.stderr
    assert not out.exists() and partial_folder(out).is_dir(), result.stderr
    return result


def assert_same_subject(a, b) -> None:
    """subject.json (but its name), the truth store, each shot's motion.bvh and detections store."""
    one, other = (json.loads((folder / "subject.json").read_text()) for folder in (a, b))
    assert {k: v for k, v in one.items() if k != "name"} == {k: v for k, v in other.items() if k != "name"}
    assert_same_store(a / "truth/truth.zarr", b / "truth/truth.zarr", "truth")
    shots = [shot["name"] for shot in one["shots"]]
    assert len(shots) == 2
    for name in shots:
        assert (a / "shots" / name / "motion.bvh").read_bytes() == (b / "shots" / name / "motion.bvh").read_bytes()
        assert (a / "truth/motions" / f"{name}.bvh").read_bytes() == (b / "truth/motions" / f"{name}.bvh").read_bytes()
        detections = [folder / "shots" / name / "detections.zarr" for folder in (a, b)]
        # (its inputs name the cameras.json of the folder it was made in: the same file name)
        assert_same_store(*detections, "detections", ignored=("created_by", "inputs"))
        inputs = [open_store(path, "detections").attrs["inputs"] for path in detections]
        assert [Path(p).name for p in inputs[0]] == [Path(p).name for p in inputs[1]] == ["cameras.json"]
    assert not (b / ".soma_tasks").exists()


def test_synth_resume_equals_uninterrupted(tmp_path):
    reference = tmp_path / "reference"
    expected = manifest(run_soma(*TINY, "-o", reference))
    out = tmp_path / "resumed"
    interrupted(TINY, out)
    # the first shot's truth is on record: a run with another seed does not take it over
    other = tmp_path / "other"
    shutil.copytree(partial_folder(out), partial_folder(other))
    result = run_soma(*TINY, "--seed", "1", "-o", other, "--resume", env={INTERRUPT_AFTER_ENV: "1"})
    assert result.returncode == EXIT_INTERRUPTED and "resuming, " not in result.stderr, result.stderr

    result = run_soma(*TINY, "-o", out, "--resume")
    assert resumed_tasks(result) == 1, result.stderr
    record = manifest(result)
    assert {k: v for k, v in record.items() if k != "path"} == {k: v for k, v in expected.items() if k != "path"}
    assert not partial_folder(out).exists()
    assert_same_subject(reference, out)


def test_synth_resume_refuses_chunked_recordings(tmp_path):
    result = run_soma("synth", "--preset", "tiny", "--minutes", "0.2", "--resume", "-o", tmp_path / "rec")
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "--resume" in lines[0] and "--minutes" in lines[0], result.stderr
    assert not (tmp_path / "rec").exists() and not partial_folder(tmp_path / "rec").exists()


def test_synth_scheduler_and_resumed_videos(tiny_subject, tmp_path):
    """The tiny subject's first shot alone, its truth and first two videos made on a Dask cluster (videos
    rendered in tasks of 50 frames: 50, 50 and 25 of the 125) before the run is stopped, the other four videos
    by a resumed local run (a task per video): the same motion and videos (byte for byte) as the session's
    tiny subject, whose first shot is made from the same seed."""
    from dask.distributed import LocalCluster

    args = ("synth", "--preset", "tiny", "--shots", "bicep_curls_1")
    out = tmp_path / "one-shot"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result = run_soma(*args, "--scheduler", cluster.scheduler_address, "--task-frames", "50", "-o", out,
                          "--resume",
                          env={INTERRUPT_AFTER_ENV: "3"})
    assert result.returncode == EXIT_INTERRUPTED, result.stderr
    assert len(list((partial_folder(out) / ".soma_tasks").glob("video-*"))) == 2
    result = run_soma(*args, "-j", "1", "-o", out, "--resume")
    assert resumed_tasks(result) == 3, result.stderr
    assert "of 7 tasks" in result.stderr
    shot, reference = out / "shots/bicep_curls_1", tiny_subject / "shots/bicep_curls_1"
    assert shot.joinpath("motion.bvh").read_bytes() == reference.joinpath("motion.bvh").read_bytes()
    videos = sorted(path.name for path in (reference / "videos").glob("*.avi"))
    assert len(videos) == 6 and sorted(path.name for path in (shot / "videos").iterdir()) == videos
    for name in videos:
        assert (shot / "videos" / name).read_bytes() == (reference / "videos" / name).read_bytes(), name
