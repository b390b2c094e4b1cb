"""Atomic writes: a new file gets the umask's mode, a replaced one keeps its own, a folder in
the way is named."""

from __future__ import annotations

import os
import stat

import pytest

from crowd.errors import CrowdError
from crowd.exchange.io_util import atomic_write_bytes


def test_a_replaced_file_keeps_its_mode(tmp_path):
    out = tmp_path / "private.csv"
    out.write_bytes(b"old")
    os.chmod(out, 0o600)
    atomic_write_bytes(out, b"new")
    assert out.read_bytes() == b"new"
    assert stat.S_IMODE(out.stat().st_mode) == 0o600


def test_a_new_file_gets_the_umask_mode(tmp_path):
    umask = os.umask(0o022)
    try:
        out = atomic_write_bytes(tmp_path / "new.csv", b"x")
    finally:
        os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["new.csv"]   # no temporary file left


def test_a_file_in_the_way_of_the_folder_is_named(tmp_path):
    (tmp_path / "a").write_text("a file")
    with pytest.raises(CrowdError, match="is a file, not a folder"):
        atomic_write_bytes(tmp_path / "a" / "b" / "c.csv", b"x")
