"""Ctrl-C or SIGTERM during an atomic write leaves no temporary file: the signal waits until
the file is renamed, then its exception is raised (workbench.io.signals_deferred)."""

import os
import signal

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


def test_the_signal_mask_is_restored(tmp_path):
    before = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    io.atomic_write(tmp_path / "x", lambda fh: fh.write(b"x"))
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == before
