"""Ctrl-C or SIGTERM during an atomic write leaves no temporary file: the signal waits until
the file is renamed, then its exception is raised (workbench.io.signals_deferred)."""

import os
import signal
import threading

import pytest

from workbench import io


def test_sigint_inside_the_block_is_raised_after_it():
    reached_end = False
    with pytest.raises(KeyboardInterrupt):
        with io.signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            reached_end = True   # held back: the block runs to its end
    assert reached_end


def test_sigint_mid_write_commits_the_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.json"

    def write(fh):
        fh.write(b'{"a": ')
        os.kill(os.getpid(), signal.SIGINT)   # as a Ctrl-C between two chunks
        fh.write(b"1}")

    with pytest.raises(KeyboardInterrupt):
        io.atomic_write(target, write)
    assert target.read_bytes() == b'{"a": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_held_back_while_other_threads_run(tmp_path):
    """The kernel may hand the signal to any thread; it is still held until the rename."""
    stop = threading.Event()
    worker = threading.Thread(target=stop.wait, daemon=True)
    worker.start()
    try:
        test_sigint_mid_write_commits_the_file_and_leaves_no_temporary(tmp_path)
    finally:
        stop.set()
        worker.join()


def test_the_handlers_are_restored(tmp_path):
    before = [signal.getsignal(s) for s in io.DEFERRED_SIGNALS]
    io.atomic_write(tmp_path / "x", lambda fh: fh.write(b"x"))
    assert [signal.getsignal(s) for s in io.DEFERRED_SIGNALS] == before
