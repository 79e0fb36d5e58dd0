"""The quick start's scripted drive prints what its manoeuvres measured.

The figures themselves are checked against independent models in
``tests/test_dynamics.py`` (point-mass launch, power-balance top speeds, locked-wheel
braking, ramp steer); here the CLI must print exactly the library's figures, each
under its label, for every car it drives.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from a4wd_jax import cars, drive


def test_drive_prints_each_manoeuvres_figures(capsys):
    drive.main(["--car", "passive"])
    out = capsys.readouterr().out
    printed = dict(re.findall(r"^\s+(.+?\])\s+([-\d.]+)\s*$", out, flags=re.M))
    params = cars.make("passive")
    want = {
        **drive.launch(params, car="passive"),
        **drive.braking(params, car="passive"),
        **drive.ramp_steer(params, car="passive"),
    }
    numbers = {k: v for k, v in want.items() if isinstance(v, float)}
    assert numbers.keys() - {"max engine rpm"} <= printed.keys()
    for key, value in numbers.items():
        if key in printed:
            if np.isnan(value):
                assert printed[key] == "nan", key
            else:
                assert float(printed[key]) == pytest.approx(value, abs=0.005), key
    assert f"shifts at [s]                    {want['shifts at [s]']}" in out
    # The figures are the passive car's: it shifts (1-2-3-4-5 within the 12 s).
    assert "passive 4WD" in out and len(want["shifts at [s]"].split(", ")) == 4
