import atexit
import functools
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def default_sigint() -> None:
    """preexec_fn for a child the test stops with SIGINT (Ctrl-C): a suite started in the background by a
    non-interactive shell inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
DATA = Path(__file__).resolve().parent / "data"

pytest_plugins = ["conftest_reliability"]  # prints the reliability table (tests/reliability.py)

os.environ.setdefault("SOMA_NO_PROGRESS", "1")
SESSION_ENV = dict(os.environ)
"""The environment at the session's start, before in-process stages change it (runtime.parallel.limit_threads
sets OPENBLAS_NUM_THREADS=1 and the like): the main job's runs that are compared bit for bit (the CLI's
pipeline_run and test_api's Python run) both start from it, because BLAS on one thread or two rounds the
closed-form fit's last bits differently (measured: 2e-7 m in the linear weights)."""


def run_soma(*args, input=None, cwd=None, env=None, timeout=600):
    """Run the real CLI in a subprocess; returns CompletedProcess with text stdout/stderr."""
    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "soma_cli", *map(str, args)], input=input, cwd=cwd,
                          env=full_env, capture_output=True, text=True, timeout=timeout)


# what a fresh interpreter shows of warnings (python -c 'import warnings; print(warnings.filters)'), so that a
# command run in-process prints on stderr the warnings a real `soma` process would
_FRESH_INTERPRETER_FILTERS = (("ignore", ResourceWarning, ""), ("ignore", ImportWarning, ""),
                              ("ignore", PendingDeprecationWarning, ""), ("ignore", DeprecationWarning, ""),
                              ("default", DeprecationWarning, "__main__"))


def run_soma_in_process(*args, input=None, cwd=None, env=None):
    """`soma ARGS` through soma_cli.app.main in this process, answered as run_soma answers (a CompletedProcess
    with exit code, stdout and stderr) without a process start (the torch and OpenCV imports: 1.5-3 s each).
    stderr also gets what a real process would print there beside the command's own lines: the warnings a fresh
    interpreter shows and library log records of WARNING and above (pytest would otherwise capture both). For
    tests of what a command prints or refuses; keep a real-process test (run_soma) of each command."""
    import logging
    import warnings

    from reliability import run_cli_inprocess

    saved_cwd, saved_env = os.getcwd(), dict(os.environ)
    root = logging.getLogger()
    saved_handlers = root.handlers[:]
    try:
        os.environ.update({k: str(v) for k, v in (env or {}).items()})
        if cwd is not None:
            os.chdir(cwd)
        root.handlers = []  # records then reach logging.lastResort, which writes to the (redirected) sys.stderr
        with warnings.catch_warnings(record=True) as shown:
            warnings.resetwarnings()
            for action, category, module in _FRESH_INTERPRETER_FILTERS:
                warnings.filterwarnings(action, category=category, module=module)
            code, out, err = run_cli_inprocess(args, stdin=input or "")
    finally:
        root.handlers = saved_handlers
        os.chdir(saved_cwd)
        os.environ.clear()
        os.environ.update(saved_env)
    err += "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno, w.line) for w in shown)
    return subprocess.CompletedProcess([sys.executable, "-m", "soma_cli", *map(str, args)], code, out, err)


@pytest.fixture
def soma():
    return run_soma


@pytest.fixture
def data_dir():
    return DATA


@functools.lru_cache(maxsize=1)
def tiny_subject_folder() -> tuple[Path, str]:
    """The tiny synthetic subject, built once per test session by the real CLI (`soma synth --preset tiny
    --seed 0 --preview`, about 1.5 min) -> (its folder, the manifest line soma synth printed). Shared by the
    tiny_subject fixture and by tests that need the subject outside a fixture (test_bind_cmd)."""
    reuse = os.environ.get("SOMA_TEST_TINY_SUBJECT")  # developers: reuse a subject built earlier
    if reuse:
        return Path(reuse), json.dumps({"kind": "subject", "path": str(Path(reuse).resolve())})
    root = Path(tempfile.mkdtemp(prefix="soma-tiny-subject-"))
    atexit.register(shutil.rmtree, root, True)
    out = root / "tiny"
    r = run_soma("synth", "-o", out, "--preset", "tiny", "--seed", "0", "--preview", timeout=1800)
    assert r.returncode == 0, r.stderr[-3000:]
    return out, r.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="session")
def tiny_subject():
    """The tiny synthetic subject's folder (tiny_subject_folder)."""
    return tiny_subject_folder()[0]


def _uses_the_pipeline_run(item) -> bool:
    return "pipeline_run" in getattr(item, "fixturenames", ())


def pytest_collection_modifyitems(session, config, items):
    """The modules with a test that uses the pipeline run go last, each in its own order, so that
    examples/pipeline.sh (minutes, started by the session's first test: _pipeline_in_background) runs beside
    the other tests instead of holding the session up where its first user comes."""
    late = {item.path for item in items if _uses_the_pipeline_run(item)}
    items[:] = [item for item in items if item.path not in late] + [item for item in items if item.path in late]


_background: dict = {}  # the pipeline run started by _pipeline_in_background: process, work folder, logs


@pytest.fixture(scope="session", autouse=True)
def _pipeline_in_background(request, tmp_path_factory):
    """Start examples/pipeline.sh on the tiny subject when a test of the session will use the pipeline run
    (pipeline_run waits for it); stopped at the end of the session if it is still running."""
    if os.environ.get("SOMA_TEST_PIPELINE_WORK") or not any(map(_uses_the_pipeline_run, request.session.items)):
        yield
        return
    try:
        tiny_subject = request.getfixturevalue("tiny_subject")
    except Exception:  # noqa: BLE001 - reported by the tests that use the subject, not by every test
        yield
        return
    env = {**SESSION_ENV, "SOMA_SUBJECT": str(tiny_subject),
           "PATH": f"{Path(sys.executable).parent}:{SESSION_ENV['PATH']}"}
    work = tmp_path_factory.mktemp("pipeline") / "work"
    logs = [work.parent / f"pipeline.{name}" for name in ("stdout", "stderr")]
    with open(logs[0], "w") as stdout, open(logs[1], "w") as stderr:
        process = subprocess.Popen(["bash", str(REPO / "examples/pipeline.sh"), "tiny", str(work)], env=env,
                                   stdout=stdout, stderr=stderr, start_new_session=True)
    _background.update(process=process, work=work, logs=logs)
    yield
    if process.poll() is None:
        import signal

        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


@pytest.fixture(scope="session")
def pipeline_run(tiny_subject, tmp_path_factory):
    """examples/pipeline.sh on the tiny subject, once per test session (test_pipeline, test_api and the tests
    reusing its stores): (work folder, the CompletedProcess). Its stdout and stderr are kept beside the work
    folder (pipeline.stdout, .stderr)."""
    reuse = os.environ.get("SOMA_TEST_PIPELINE_WORK")  # developers: a work folder of an earlier session's run
    if reuse:
        work = Path(reuse)
        logs = [(work.parent / f"pipeline.{name}").read_text() for name in ("stdout", "stderr")]
        return work, subprocess.CompletedProcess(["bash", "examples/pipeline.sh", "tiny", str(work)], 0, *logs)
    if not _background:  # not started beside the tests (requested through getfixturevalue): run it now
        env = {**SESSION_ENV, "SOMA_SUBJECT": str(tiny_subject),
               "PATH": f"{Path(sys.executable).parent}:{SESSION_ENV['PATH']}"}
        work = tmp_path_factory.mktemp("pipeline") / "work"
        r = subprocess.run(["bash", str(REPO / "examples/pipeline.sh"), "tiny", str(work)], env=env,
                           capture_output=True, text=True, timeout=1800)
        assert r.returncode == 0, r.stderr[-3000:]
        for name in ("stdout", "stderr"):
            (work.parent / f"pipeline.{name}").write_text(getattr(r, name))
        return work, r
    process, work = _background["process"], _background["work"]
    code = process.wait(timeout=1800)
    r = subprocess.CompletedProcess(process.args, code, *(log.read_text() for log in _background["logs"]))
    assert r.returncode == 0, r.stderr[-3000:]
    return work, r
