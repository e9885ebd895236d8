"""The synthetic ``far_frac`` option: a deterministic share of rooms from the ``far`` profile."""

from __future__ import annotations

import numpy as np
import pytest

from u2rle.data import open_spec
from u2rle.data.synthetic import open_synthetic


def test_far_frac_mixes_the_plain_profiles_rooms_per_index():
    n = 120
    mixed = open_synthetic(n=n, seed=3, far_frac=0.4)
    plain, far = open_synthetic(n=n, seed=3), open_synthetic(n=n, seed=3, profile="far")
    profiles = [mixed.room_profile(i) for i in range(n)]
    share = profiles.count("far") / n
    assert 0.3 < share < 0.5  # 120 draws at p = 0.4 (deterministic: the same every run)
    for i in range(0, n, 7):
        ref = far if profiles[i] == "far" else plain
        assert mixed.room(i)[1]["profile"] == profiles[i]
        assert np.array_equal(mixed.room(i)[0].polygon, ref.room(i)[0].polygon), i
    # per index: a different n, or another process, gives the same choice
    assert [open_synthetic(n=10, seed=3, far_frac=0.4).room_profile(i) for i in range(10)] == profiles[:10]
    # far rooms are on average much larger
    far_area = np.mean([abs(_area(mixed.room(i)[0].polygon)) for i in range(n) if profiles[i] == "far"])
    near_area = np.mean([abs(_area(mixed.room(i)[0].polygon)) for i in range(n) if profiles[i] != "far"])
    assert far_area > 2 * near_area


def _area(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def test_far_frac_bounds_and_spec():
    assert {open_synthetic(n=20, far_frac=1.0).room_profile(i) for i in range(20)} == {"far"}
    assert {open_synthetic(n=20, far_frac=0.0).room_profile(i) for i in range(20)} == {"default"}
    ds = open_spec("synthetic:n=30,seed=0,far_frac=0.5", split="val")
    assert ds.far_frac == 0.5 and len(ds) == 4
    for bad in (-0.1, 1.5, "x"):
        with pytest.raises(ValueError, match="far_frac"):
            open_synthetic(n=4, far_frac=bad)
    # the sample's render key names the room's own profile (render cache entries stay distinct)
    mixed = open_synthetic(n=40, seed=0, far_frac=0.5)
    i = next(i for i in range(40) if mixed.room_profile(i) == "far")
    assert '"profile": "far"' in mixed[i].render.key
