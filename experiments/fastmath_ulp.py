"""Worst error in ulp of the tyre's float32 atan, sin and cos (a4wd_jax.tire).

Every float32 from 2^-8 up to 5 pi / 4 (sin, cos) or 2^25 (atan; above, atan rounds
to pi / 2), every 101st below 2^-8 down to 1e-30, both signs; the error is measured
against numpy's float64 value, in units of the float32 ulp there. Run:
``python experiments/fastmath_ulp.py`` (a few minutes on 2 cores).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax import tire


def floats(lo: float, hi: float, stride: int = 1) -> np.ndarray:
    a, b = np.float32(lo).view(np.int32), np.float32(hi).view(np.int32)
    return np.arange(a, b, stride, dtype=np.int32).view(np.float32)


def worst_ulp(f, ref, x: np.ndarray) -> float:
    got = np.asarray(f(jnp.asarray(x))).astype(np.float64)
    want = ref(x.astype(np.float64))
    ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
    return float(np.max(np.abs(got - want) / ulp))


def main() -> None:
    cases = [
        ("atan_f32", tire.atan_f32, np.arctan, 2.0**25),
        ("sin_f32", tire.sin_f32, np.sin, 5 * math.pi / 4),
        ("cos_f32", tire.cos_f32, np.cos, 5 * math.pi / 4),
    ]
    for name, f, ref, top in cases:
        g = jax.jit(f)
        worst = 0.0
        for lo, hi, stride in [(1e-30, 2.0**-8, 101), (2.0**-8, top, 1)]:
            for chunk in np.array_split(floats(lo, hi, stride), 64):
                worst = max(worst, worst_ulp(g, ref, chunk), worst_ulp(g, ref, -chunk))
        print(f"{name}: worst {worst:.3f} ulp on |x| in [1e-30, {top:.4g}]")


if __name__ == "__main__":
    main()
