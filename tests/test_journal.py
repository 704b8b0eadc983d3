"""The journal of an analysis in progress (ductjax.store.journal): units committed whole, read back
bitwise, and discarded when the key changes."""

from __future__ import annotations

import numpy as np

from ductjax.store.journal import Journal


def test_units_round_trip_bitwise_and_survive_a_reopen(tmp_path):
    out = tmp_path / "s.h5"
    j = Journal(out, "margin", {"fingerprint": "abc", "limit": 0.05})
    assert j.open() == 0
    x = np.array([0.1, np.nextafter(0.2, 1.0), -0.0])
    j.save("step_0001", {"x": x, "attrs": {"alpha": 0.5}, "sub": {"n": np.int64(3)}})
    again = Journal(out, "margin", {"limit": 0.05, "fingerprint": "abc"})
    assert again.open() == 1
    unit = again.load("step_0001")
    assert unit["x"].tobytes() == x.tobytes()
    assert unit["attrs"]["alpha"] == 0.5 and int(unit["sub"]["n"]) == 3
    assert again.load("step_0002") is None


def test_another_key_discards_the_units(tmp_path):
    out = tmp_path / "s.h5"
    j = Journal(out, "tune", {"fingerprint": "abc"})
    j.open()
    j.save("step_0000", {"g": np.zeros(3)})
    other = Journal(out, "tune", {"fingerprint": "xyz"})
    assert other.open() == 0
    assert other.units() == []


def test_a_stale_temporary_is_removed_and_remove_drops_the_folder(tmp_path):
    j = Journal(tmp_path / "s.h5", "gsa", {"k": 1})
    j.open()
    (j.dir / "block_0003.h5.tmp-99999").write_bytes(b"half")
    j.open()
    assert not list(j.dir.glob("*.tmp-*")) and j.units() == []
    j.remove()
    assert not j.dir.exists()
