"""The track map and the turn detector."""

import numpy as np

from a4wd_jax import plots
from a4wd_jax import track as tk


def test_turns_of_a_stadium_and_brondehach():
    turns = plots.detect_turns(tk.stadium(300.0, 50.0))
    assert len(turns) == 2
    # The bends start at s = 300 and 300 + 300 + 50 pi, give or take the smoothing.
    assert abs(turns[0][0] - 300.0) < 20.0
    assert abs(turns[1][0] - (600.0 + 50.0 * np.pi)) < 20.0
    bh = plots.detect_turns(tk.load("brondehach"))
    assert 9 <= len(bh) <= 14
    # T1 (Paddock Hill) apex in 180-300 m, T2 (Druids) near 520-600 m (SPEC §6).
    assert 180.0 <= bh[0][1] <= 300.0
    assert 480.0 <= bh[1][1] <= 620.0


def test_track_map_writes_a_png(tmp_path):
    trk = tk.load("brondehach")
    speed = 20.0 + 10.0 * np.cos(np.asarray(trk.s) / 200.0)
    out = tmp_path / "sub" / "map.png"
    fig = plots.track_map(trk, out, values=speed, label="speed [m/s]")
    assert out.stat().st_size > 20_000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(fig.axes) == 2  # the map and its colour bar
    labels = [t.get_text() for t in fig.axes[0].texts]
    assert "T1" in labels and "  start" in labels
