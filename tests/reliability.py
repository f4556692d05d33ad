"""The reliability tally shared by the tests/test_reliability_*.py files.

Every injected fault, fuzz case, bad input and safety probe is classified by the test that made it, with
`record(area, what, outcome)`, as one of

    clean_error  refused with one clear line (InputError in-process; exit 2 and one stderr line on the CLI;
                 or, for a fault, a clear failure that left no store behind)
    correct      accepted, and the result checked: a file that parses, a store equal to an uninterrupted
                 run's, a request served as specified
    unclean      anything else: a traceback or another exception, a hang, a crash, a store that opens as
                 complete but is not, a result that differs from the uninterrupted one, an output lost

A test asserts that its cases ended with no unclean outcome (`assert_clean`), so the table printed at the
end of the session (tests/conftest_reliability.py) counts what really ran. SOMA_FUZZ_SCALE (default 1)
multiplies the number of fuzz cases, e.g. SOMA_FUZZ_SCALE=20 for a long run.
"""

from __future__ import annotations

import os
from collections import defaultdict

OUTCOMES = ("clean_error", "correct", "unclean")
AREAS = ("fault injection", "fuzzing", "bad data", "safe loading and serving")

# (area, what) -> outcome -> count; insertion order is the table's row order within an area
_counts: dict[tuple[str, str], dict[str, int]] = {}
_examples: dict[tuple[str, str], list[str]] = defaultdict(list)  # the first unclean cases, for the failure message


def fuzz_scale() -> float:
    """SOMA_FUZZ_SCALE as a positive number (1 when unset or unreadable)."""
    try:
        value = float(os.environ.get("SOMA_FUZZ_SCALE", "1"))
    except ValueError:
        return 1.0
    return value if value > 0 else 1.0


def fuzz_examples(base: int) -> int:
    """How many hypothesis examples a fuzz test runs: `base` times SOMA_FUZZ_SCALE."""
    return max(1, int(round(base * fuzz_scale())))


def record(area: str, what: str, outcome: str, detail: str = "") -> str:
    """Count one case; returns `outcome` so a test can assert on it."""
    if area not in AREAS:
        raise ValueError(f"unknown area {area!r}")
    if outcome not in OUTCOMES:
        raise ValueError(f"unknown outcome {outcome!r}")
    row = _counts.setdefault((area, what), dict.fromkeys(OUTCOMES, 0))
    row[outcome] += 1
    if outcome == "unclean" and len(_examples[(area, what)]) < 5:
        _examples[(area, what)].append(detail[:500])
    return outcome


def unclean(area: str, what: str) -> int:
    return _counts.get((area, what), {}).get("unclean", 0)


def assert_clean(area: str, what: str, at_least: int = 1) -> None:
    """Fail unless row (area, what) has at least `at_least` cases and none unclean."""
    row = _counts.get((area, what), dict.fromkeys(OUTCOMES, 0))
    total = sum(row.values())
    assert row["unclean"] == 0, f"{area} / {what}: {row['unclean']} unclean of {total}: {_examples[(area, what)]}"
    assert total >= at_least, f"{area} / {what}: only {total} cases ran, expected at least {at_least}"


def rows() -> list[tuple[str, str, dict[str, int]]]:
    """(area, what, counts) in area order, then in the order the rows were first recorded."""
    ordered = sorted(_counts.items(), key=lambda item: AREAS.index(item[0][0]))
    return [(area, what, dict(counts)) for (area, what), counts in ordered]


def table() -> str:
    """The reliability table as Markdown (empty string when nothing was recorded)."""
    data = rows()
    if not data:
        return ""
    lines = ["| area | cases | tried | clean error | correct result | unclean |",
             "|---|---|---:|---:|---:|---:|"]
    totals: dict[str, dict[str, int]] = {}
    for area, what, counts in data:
        tried = sum(counts.values())
        lines.append(f"| {area} | {what} | {tried} | {counts['clean_error']} | {counts['correct']} | "
                     f"{counts['unclean']} |")
        total = totals.setdefault(area, dict.fromkeys(OUTCOMES, 0))
        for key in OUTCOMES:
            total[key] += counts[key]
    for area, counts in totals.items():
        lines.append(f"| **{area}** | **all** | **{sum(counts.values())}** | **{counts['clean_error']}** | "
                     f"**{counts['correct']}** | **{counts['unclean']}** |")
    return "\n".join(lines)


# --- classifying one case -------------------------------------------------------------------------------


def one_line(message: str) -> bool:
    return bool(message.strip()) and "\n" not in message.strip() and "Traceback" not in message


def classify_call(area: str, what: str, call, check=None, names: str | None = None) -> str:
    """Run `call()` in-process: an InputError of one line (naming `names` when given) is a clean error; a
    result for which `check(result)` holds (returns None or True) is correct; anything else is unclean."""
    import traceback

    from soma_cli.errors import InputError

    try:
        result = call()
    except InputError as error:
        message = str(error)
        if not one_line(message):
            return record(area, what, "unclean", f"InputError of several lines: {message!r}")
        if names is not None and names not in message:
            return record(area, what, "unclean", f"InputError does not name {names}: {message!r}")
        return record(area, what, "clean_error")
    except Exception as error:  # noqa: BLE001 - the point: anything else is a finding
        summary = "".join(traceback.format_exception_only(type(error), error)).strip()
        where = traceback.extract_tb(error.__traceback__)[-1]
        return record(area, what, "unclean", f"{summary} at {where.filename}:{where.lineno}")
    if check is not None:
        try:
            verdict = check(result)
        except Exception as error:  # noqa: BLE001
            return record(area, what, "unclean", f"accepted, but its result fails the check: {error!r}")
        if verdict is False:
            return record(area, what, "unclean", "accepted, but its result fails the check")
    return record(area, what, "correct")


def cli_outcome(returncode: int, stdout: str, stderr: str, *, success_ok: bool = True) -> tuple[str, str]:
    """(outcome, detail) of a soma run: exit 2 with exactly one 'soma: error:' line on stderr (warnings aside)
    and nothing on stdout is a clean error; exit 0 with one manifest line (when success is acceptable) is
    correct; anything else (a traceback, exit 1, several lines, a signal) is unclean."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    others = [line for line in lines if not line.startswith("soma: warning:")]
    if "Traceback" in stderr:
        return "unclean", f"traceback: {stderr[-600:]}"
    if returncode == 2:
        if len(others) == 1 and others[0].startswith("soma: error: ") and stdout == "":
            return "clean_error", ""
        return "unclean", f"exit 2 but stderr {others[:3]!r}, stdout {stdout[:100]!r}"
    if returncode == 0 and success_ok:
        return "correct", ""
    return "unclean", f"exit {returncode}: {stderr[-600:]!r}"


def classify_cli(area: str, what: str, returncode: int, stdout: str, stderr: str, *, success_ok: bool = True,
                 check=None) -> str:
    outcome, detail = cli_outcome(returncode, stdout, stderr, success_ok=success_ok)
    if outcome == "correct" and check is not None:
        try:
            if check(stdout) is False:
                outcome, detail = "unclean", f"exit 0 but the output fails the check: {stdout[:200]!r}"
        except Exception as error:  # noqa: BLE001
            outcome, detail = "unclean", f"exit 0 but the output fails the check: {error!r}"
    return record(area, what, outcome, detail)


def run_cli_inprocess(args, stdin: str = "") -> tuple[int, str, str]:
    """soma_cli.app.main(args) in this process with stdin text -> (exit code, stdout, stderr): the CLI's own
    error handling and exit codes without a process start (~0.5 s each)."""
    import contextlib
    import io
    import sys

    from soma_cli.app import main
    from soma_cli.formats import manifest
    from soma_cli.runtime import log

    out, err = io.StringIO(), io.StringIO()
    manifest._stdin_cache = None
    saved_stdin, saved_settings = sys.stdin, (log.settings.quiet, log.settings.verbose, log.settings.debug)
    sys.stdin = io.StringIO(stdin)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main([str(a) for a in args])
                code = 0
            except SystemExit as done:
                code = done.code if isinstance(done.code, int) else 1
    finally:
        sys.stdin = saved_stdin
        manifest._stdin_cache = None
        log.settings.quiet, log.settings.verbose, log.settings.debug = saved_settings
    return code, out.getvalue(), err.getvalue()


# --- parsers run in a separate, memory-capped process ---------------------------------------------------
# OpenCV's FileStorage (C++) and trimesh's PLY reader are run in a worker: a crash there must not take the
# test session with it, and an allocation beyond WORKER_MEMORY_BYTES fails there as a MemoryError (a finding)
# instead of exhausting the machine.

WORKER_MEMORY_BYTES = 4 << 30
WORKER_PARSERS = {"cameras": ("soma_cli.formats.cameras", "load_cameras"),
                  "mesh": ("soma_cli.formats.mesh", "read_mesh")}


def worker_main() -> None:
    """The worker: one JSON request per stdin line {"parser", "data" (base64), "suffix"} -> one JSON answer
    line {"outcome": "parsed" | "input_error" | "exception", "message"}."""
    import base64
    import importlib
    import json
    import resource
    import sys
    import tempfile
    import traceback
    from pathlib import Path

    from soma_cli.errors import InputError

    resource.setrlimit(resource.RLIMIT_AS, (WORKER_MEMORY_BYTES, WORKER_MEMORY_BYTES))
    folder = Path(tempfile.mkdtemp(prefix="soma-fuzz-worker-"))
    parsers = {name: getattr(importlib.import_module(module), function)
               for name, (module, function) in WORKER_PARSERS.items()}
    for line in sys.stdin:
        request = json.loads(line)
        path = folder / f"case{request['suffix']}"
        path.write_bytes(base64.b64decode(request["data"]))
        try:
            parsers[request["parser"]](path)
            answer = {"outcome": "parsed", "message": ""}
        except InputError as error:
            answer = {"outcome": "input_error", "message": str(error)}
        except BaseException as error:  # noqa: BLE001 - reported to the test, which counts it as unclean
            where = traceback.extract_tb(error.__traceback__)[-1]
            answer = {"outcome": "exception",
                      "message": f"{type(error).__name__}: {error} at {where.filename}:{where.lineno}"}
        sys.stdout.write(json.dumps(answer) + "\n")
        sys.stdout.flush()


class IsolatedParsers:
    """The worker process, restarted after a crash or a case that does not finish in `timeout` seconds."""

    def __init__(self, timeout: float = 20.0):
        self.timeout = timeout
        self.process = None

    def _start(self):
        import subprocess
        import sys
        from pathlib import Path

        tests = Path(__file__).resolve().parent
        self.process = subprocess.Popen(
            [sys.executable, "-c", "import reliability; reliability.worker_main()"], cwd=tests,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            env={**os.environ, "PYTHONPATH": os.pathsep.join([str(tests), str(tests.parent)])})

    def parse(self, parser: str, data: bytes, suffix: str) -> tuple[str, str]:
        """-> (outcome, message); outcome "crash" or "hang" when the worker died or did not answer."""
        import base64
        import json
        import select

        if self.process is None or self.process.poll() is not None:
            self._start()
        request = {"parser": parser, "data": base64.b64encode(data).decode(), "suffix": suffix}
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        ready, _, _ = select.select([self.process.stdout], [], [], self.timeout)
        line = self.process.stdout.readline() if ready else ""
        if line:
            answer = json.loads(line)
            return answer["outcome"], answer["message"]
        self.close()
        return ("hang" if not ready else "crash"), f"no answer for {data[:200]!r}"

    def close(self) -> None:
        if self.process is not None:
            if self.process.poll() is None:
                self.process.kill()
            self.process.wait()
            self.process = None


# --- small inputs shared by the fault and bad-data tests ------------------------------------------------

_captures: dict[str, dict] = {}


def small_capture(subject, folder) -> dict:
    """A small capture cut from the tiny subject (once per session): CAMERAS cameras x FRAMES frames of its
    first shot as MJPG videos beside a copy of its cameras.json, and what the pipeline makes of them (run
    in-process): detections, tracks, filtered tracks, the canonical store, residuals. -> paths."""
    from pathlib import Path

    key = str(subject)
    if key in _captures:
        return _captures[key]
    import json

    import cv2
    import numpy as np

    from soma_cli.formats.store import open_store
    from soma_cli.formats.video import write_video

    subject, root = Path(subject), Path(folder)
    meta = json.loads((subject / "subject.json").read_text())
    shot = meta["shots"][0]
    videos = root / "videos"
    videos.mkdir(parents=True)
    every = sorted((subject / shot["videos"]).iterdir())
    cameras = [every[i] for i in CAPTURE_CAMERAS]
    for video in cameras:
        capture = cv2.VideoCapture(str(video))
        frames = []
        while len(frames) < CAPTURE_FRAMES:
            ok, image = capture.read()
            if not ok:
                break
            frames.append(image)
        capture.release()
        write_video(videos / f"{video.stem}.avi", frames, float(meta["fps"]))
    (root / "cameras.json").write_bytes((subject / "cameras.json").read_bytes())
    paths = {"subject": subject, "root": root, "videos": videos, "suit": subject / "suit" / "suit.json",
             "motion": subject / shot["motion"], "cameras": root / "cameras.json"}
    steps = [("detections", ["detect", videos, "--suit", paths["suit"], "--workers", "1", "--task-frames", "8"]),
             ("tracks", ["triangulate", root / "detections.zarr", "--workers", "1", "--chunk-frames", "8"]),
             ("filtered", ["filter", root / "tracks.zarr", "--chunk-frames", "8"]),
             ("canonical", ["bind", subject]),
             ("residuals", ["residuals", root / "filtered.zarr", "--bind", root / "canonical.zarr", "--motion",
                            paths["motion"], "--bvh-units", "m", "--chunk-frames", "8"])]
    for name, args in steps:
        out = root / f"{name}.zarr"
        code, stdout, stderr = run_cli_inprocess([*args, "-o", out])
        assert code == 0, (args, stderr)
        paths[name] = out
    tracks = open_store(paths["filtered"], "tracks").read("points")
    assert np.isfinite(tracks).all(axis=2).mean() > 0.02, "the small capture reconstructs (almost) nothing"
    _captures[key] = paths
    return paths


# three of the tiny subject's six cameras that share markers (a few percent of the landmarks reconstructed), the
# first second of its first shot
CAPTURE_CAMERAS, CAPTURE_FRAMES = (0, 3, 5), 24


def store_arrays(path) -> dict:
    """Every array of a store (name -> numpy array) and its attributes but created_by (the command line)."""
    from soma_cli.formats.store import open_store

    store = open_store(path)
    arrays = {name: array[...] for name, array in store.group.arrays()}
    attrs = {k: v for k, v in store.attrs.items() if k != "created_by"}
    return {"arrays": arrays, "attrs": attrs}


def same_store(a: dict, b: dict) -> str:
    """'' when two store_arrays() are identical (NaN = NaN), else what differs."""
    import numpy as np

    if sorted(a["arrays"]) != sorted(b["arrays"]):
        return f"arrays {sorted(a['arrays'])} != {sorted(b['arrays'])}"
    for name in a["arrays"]:
        x, y = a["arrays"][name], b["arrays"][name]
        if x.shape != y.shape or x.dtype != y.dtype:
            return f"{name}: {x.shape} {x.dtype} != {y.shape} {y.dtype}"
        if not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            return f"{name}: values differ"
    if a["attrs"] != b["attrs"]:
        keys = sorted(k for k in set(a["attrs"]) | set(b["attrs"]) if a["attrs"].get(k) != b["attrs"].get(k))
        return f"attributes differ: {keys}"
    return ""
