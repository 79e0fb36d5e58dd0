"""The quick start's scripted drive runs and reports sensible figures."""

from __future__ import annotations

import re

from a4wd_jax import drive


def test_drive_prints_each_manoeuvre(capsys):
    drive.main(["--car", "passive"])
    out = capsys.readouterr().out
    figures = dict(re.findall(r"^\s+(.+?\])\s+([-\d.]+)\s*$", out, flags=re.M))
    # Launch: 0-100 km/h in 2-4 s, braking from 200 km/h in 50-100 m, about 2 g of
    # lateral grip at 30 m/s (TORCS's tyres: mu 1.6 on a 1.1-friction road).
    assert 2.0 < float(figures["0-100 km/h [s]"]) < 4.0
    assert 50.0 < float(figures["200-0 km/h distance [m]"]) < 100.0
    assert 1.5 < float(figures["peak ay at 30 m/s [g]"]) < 2.5
    assert "shifts at [s]" in out
