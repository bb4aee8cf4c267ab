"""Atomic writes (runtime.files): the file holds the data, parents are made, no temporary file is left behind,
and a failed write leaves the old file as it was."""

import pytest

from omega_jax.runtime.files import write_atomic


def test_write_atomic_replaces_the_file_and_leaves_nothing_else(tmp_path):
    path = write_atomic(tmp_path / "a" / "b.bin", b"one")
    assert path.read_bytes() == b"one"
    write_atomic(path, b"two")
    assert path.read_bytes() == b"two" and [p.name for p in path.parent.iterdir()] == ["b.bin"]
    with pytest.raises(TypeError):
        write_atomic(path, "not bytes")
    assert path.read_bytes() == b"two" and [p.name for p in path.parent.iterdir()] == ["b.bin"]
