"""The whole suite runs with a temporary directory of its own (issue 23: the suite left
``hdd-hil-rec-*`` directories and Dask's scratch space in /tmp on every run).

``TMPDIR`` points at a fresh directory for the whole session (its subprocesses inherit
it); pytest's own ``tmp_path`` directories stay where they were (``PYTEST_DEBUG_TEMPROOT``:
the system's temporary directory), so whatever appears in the session's directory was
left by the project's code.  :func:`test_nothing_left_in_the_temporary_directory` (moved
to the end of the run) asserts that it is empty; the directory is removed afterwards.
"""
from __future__ import annotations

import os
import shutil
import tempfile

import pytest

SYSTEM_TMP = tempfile.gettempdir()
os.environ.setdefault("PYTEST_DEBUG_TEMPROOT", SYSTEM_TMP)
SESSION_TMP = tempfile.mkdtemp(prefix="hdd-hil-suite-", dir=SYSTEM_TMP)
os.environ["TMPDIR"] = SESSION_TMP
tempfile.tempdir = None                 # tempfile reads TMPDIR again

LAST = "test_nothing_left_in_the_temporary_directory"


def pytest_collection_modifyitems(session, config, items):
    """The leftover check runs last (after every test that could leave something)."""
    last = [it for it in items if it.name == LAST]
    items[:] = [it for it in items if it.name != LAST] + last


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(SESSION_TMP, ignore_errors=True)


@pytest.fixture
def session_tmp() -> str:
    return SESSION_TMP
