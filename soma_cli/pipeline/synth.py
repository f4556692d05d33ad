"""The synth stage: a synthetic marker-suit subject folder whose truth is known (what `soma synth` writes).

The subject is built in a hidden partial folder beside OUT and renamed into place when complete, so a
failed or killed run never leaves a half-written subject under OUT's name.
"""

from __future__ import annotations

import errno
import shutil
import time
from pathlib import Path

from soma_cli.errors import InputError
from soma_cli.runtime import log

DEFAULT_PRESET = "demo"
DEFAULT_SEED = 0
DEFAULT_CALIBRATION_FRAMES = 250  # synthetic.calibration_shot.DEFAULT_FRAMES, kept here so that the command needs no numpy


def synth(out: Path, *, preset: str = DEFAULT_PRESET, seed: int = DEFAULT_SEED, workers: int | None = None,
          no_render: bool = False, preview: bool = False, vertices: int | None = None, shots: str | None = None,
          duration: float | None = None, minutes: float | None = None, force: bool = False,
          calibration: bool = False, calibration_frames: int = DEFAULT_CALIBRATION_FRAMES, resume: bool = False,
          scheduler: str | None = None, task_frames: int | None = None) -> dict:
    """Build the synthetic subject folder `out` (see `soma synth --help` for what it holds) -> the manifest
    record {"kind": "subject", "path", "preset", "seed", "shots", and the subject's counts}.

    preset: tiny, demo or paper (studio: its former name). workers: rendering processes (None: the CPUs this process may use).
    no_render: no videos (each shot gets a detections store made from the truth instead). shots: "all" or
    comma-separated shot and exercise names, instead of the preset's. duration: seconds per shot. minutes:
    one recording-sized shot of that many minutes instead (implies no_render). force: replace a non-empty
    `out`. Bad options or an unwritable folder: InputError, and nothing is left behind.
    calibration: also film the calibration shot (synthetic.calibration_shot, `calibration_frames` frames); when
    `out` is already a subject folder (and not force), only that shot is added to it.
    resume: keep the partial folder of a run with the same options that was interrupted, killed or failed
    while running with resume, and skip its finished shot truths and videos (the subject is the same as an
    uninterrupted run's); with other options the run starts afresh. scheduler: a Dask scheduler address for
    the shots' truth and render tasks (runtime.parallel.scheduler_address), instead of `workers` processes.
    task_frames: frames of one camera per render task (None: a camera's whole shot); the videos do not change.
    """
    from soma_cli.runtime.parallel import default_workers, scheduler_address
    from soma_cli.synthetic.subject import TASK_RECORDS, build_subject, presets

    out = Path(out)
    if calibration and not force and (out / "subject.json").is_file():
        from soma_cli.synthetic.calibration_shot import add_calibration_shot

        return add_calibration_shot(out, n_frames=calibration_frames, workers=workers or default_workers())

    table = presets()
    if preset not in table:
        raise InputError(f"unknown preset {preset!r}; choose one of {', '.join(table)}")
    chosen = table[preset]
    if minutes is not None and duration is not None:
        raise InputError("--minutes and --duration both set the length: give one of them")
    if minutes is not None:
        import math

        from soma_cli.synthetic.motions import recording_plan

        if not math.isfinite(minutes):
            raise InputError(f"--minutes {minutes}: give a number of minutes, e.g. 2")
        recording_plan(minutes * 60.0, seed=seed)  # refuses a recording too short, before any work
    from dataclasses import replace

    if duration is not None:
        chosen = replace(chosen, duration_s=float(duration))
    if vertices is not None:
        from soma_cli.synthetic.subject import MIN_SUBJECT_VERTICES

        if vertices < MIN_SUBJECT_VERTICES:
            raise InputError(f"--vertices {vertices}: the individual muscles need a body of at least "
                             f"{MIN_SUBJECT_VERTICES} vertices; ask for more")
        chosen = replace(chosen, n_vertices=int(vertices))
    if shots is not None:
        if minutes is not None:
            raise InputError("--shots chooses protocol shots and --minutes makes one recording instead: give one of them")
        from soma_cli.synthetic.motions import protocol_shots

        chosen = replace(chosen, shots=protocol_shots(shots))
    if out.exists() and any(out.iterdir()):
        if not force:
            raise InputError(f"{out}: exists and is not empty; pass --force to replace it, or choose another folder")
    from soma_cli.formats.store import check_output_parent

    check_output_parent(out)
    if resume and (minutes is not None or chosen.chunked):
        raise InputError(f"--resume: {'a --minutes recording' if minutes is not None else f'the {preset} preset'} "
                         "is written in time chunks, which synth cannot resume; run without --resume")
    partial = out.parent / f".{out.name}.partial"
    render = False if no_render or minutes is not None else None
    fingerprint = _fingerprint(chosen, seed=seed, render=render, preview=preview, calibration=calibration,
                               calibration_frames=calibration_frames)
    record = partial / TASK_RECORDS / "fingerprint"
    if partial.exists() and not (resume and record.is_file() and record.read_text() == fingerprint):
        shutil.rmtree(partial)
    if resume:
        record.parent.mkdir(parents=True, exist_ok=True)
        record.write_text(fingerprint)
    started = time.perf_counter()
    try:
        meta = build_subject(partial, chosen, seed=seed, workers=workers or default_workers(), render=render,
                             preview=preview, minutes=minutes, resume=resume,
                             scheduler=scheduler_address(scheduler), task_frames=task_frames)
        if calibration:
            from soma_cli.synthetic.calibration_shot import add_calibration_shot

            add_calibration_shot(partial, n_frames=calibration_frames, workers=workers or default_workers())
    except BaseException as error:
        if not resume:  # with --resume the finished tasks stay for the next run
            shutil.rmtree(partial, ignore_errors=True)
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES,
                                                          errno.EPERM):
            # the file system's refusal (full, read-only, not ours) is the user's to fix: one line naming it
            what_to_do = "free space" if error.errno in (errno.ENOSPC, errno.EDQUOT) else \
                "choose a folder where this user may write"
            left = "the finished shots were kept for --resume" if resume else "nothing was left behind"
            raise InputError(f"{out}: cannot write the subject: {error.strerror or error}; {left}; "
                             f"{what_to_do}") from None
        raise
    # subject.json names the folder it is written for, set before the rename: a kill between the two would
    # leave a finished subject named after the partial folder
    from soma_cli.formats.subject import load_subject, write_subject_json

    shutil.rmtree(partial / TASK_RECORDS, ignore_errors=True)
    fixed = load_subject(partial).meta
    fixed["name"] = out.name
    write_subject_json(partial, {k: v for k, v in fixed.items() if k not in ("format", "version")})
    if out.exists():
        aside = out.parent / f".{out.name}.old"
        shutil.rmtree(aside, ignore_errors=True)
        out.rename(aside)
        partial.rename(out)
        shutil.rmtree(aside, ignore_errors=True)
    else:
        partial.rename(out)
    log.info(f"synth: {out} done in {time.perf_counter() - started:.0f} s")
    return {"kind": "subject", "path": str(out), "preset": preset, "seed": seed, "shots": len(meta["shots"]),
            **meta["counts"]}


def _fingerprint(preset, **options) -> str:
    """What a resumed run must share with the run it continues: the preset as chosen (shots, duration,
    vertices...) and the options that change what is written (not the workers or the scheduler)."""
    from dataclasses import asdict

    from soma_cli.formats.store import resume_fingerprint

    return resume_fingerprint({"preset": asdict(preset), **options})
