"""pytest plugin (loaded by tests/conftest.py): prints the reliability table (tests/reliability.py) at the end
of a session that ran any of the tests/test_reliability_*.py tests, and writes it to the file named by
SOMA_RELIABILITY_TABLE when that is set."""

from __future__ import annotations

import os

import reliability


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    text = reliability.table()
    if not text:
        return
    terminalreporter.write_sep("=", "reliability")
    terminalreporter.write_line("unclean = a traceback or other exception, a crash, a hang, a store that opens as "
                                "complete but is not, a result unlike the uninterrupted run's, an output lost")
    for line in text.splitlines():
        terminalreporter.write_line(line)
    target = os.environ.get("SOMA_RELIABILITY_TABLE")
    if target:
        with open(target, "w", encoding="utf-8") as stream:
            stream.write(text + "\n")
