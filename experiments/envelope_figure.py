"""g-g-v envelopes of the three cars (issue 12) and their QSS laps on brondehach.

    python experiments/envelope_figure.py     # docs/envelopes.png + the numbers

Trims each car's envelope from its own model (a4wd_jax.envelopes; cached under
$A4WD_CACHE or ~/.cache/a4wd_jax by the car's parameters), ships the tables with the
package (a4wd_jax/data/envelope-CAR-HASH.npz, read before the cache; at the tyre skid
factors 0 and 0.3, the campaign's two, SPEC §3), plots the g-g
diagrams at a few speeds with the three cars overlaid, and prints the checks (lateral
limit at 30 m/s, top speeds) and the QSS standing-start and flying laps on the race
line.
"""

import pathlib
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from a4wd_jax import cars, envelopes, qss, raceline, track  # noqa: E402

G = 9.80665
CARS = {"active": "C0", "fixed_split": "C2", "passive": "C1"}
SHOW = (5.0, 20.0, 40.0, 60.0, 80.0)
SKID_FACTORS = (0.0, 0.3)  # SPEC §3: "pro" (the default) and "semi-pro"


def ship(name: str, skid_factors=SKID_FACTORS) -> dict:
    """Trim (or read) car ``name``'s envelope at each skid factor and ship the tables
    with the package, so that a fresh clone need not trim them; older tables of the
    car are removed. Returns {skid factor: envelope}."""
    envs, files = {}, set()
    for skid in skid_factors:
        params = cars.make(name, skid_factor=skid)
        t0 = time.time()
        envs[skid] = envelopes.envelope(name, params=params)
        print(f"{name} (skid factor {skid}): envelope in {time.time() - t0:.0f} s")
        shipped = envelopes.shipped_path(name, params)
        envelopes.save_envelope(envs[skid], shipped)
        files.add(shipped)
    for old in envelopes.SHIPPED_DIR.glob(f"envelope-{name}-*.npz"):
        if old not in files:
            old.unlink()
    return envs


def main():
    envs = {name: ship(name)[0.0] for name in CARS}
    fig, axes = plt.subplots(1, len(SHOW), figsize=(4 * len(SHOW), 4.4), sharey=True)
    for ax, v in zip(axes, SHOW, strict=True):
        for name, colour in CARS.items():
            env = envs[name]
            i = int(np.argmin(np.abs(env.v - v)))
            ay = np.concatenate([-env.a_y[i][::-1], env.a_y[i]]) / G
            hi = np.concatenate([env.a_x_max[i][::-1], env.a_x_max[i]]) / G
            lo = np.concatenate([env.a_x_min[i][::-1], env.a_x_min[i]]) / G
            ax.plot(
                np.concatenate([ay, ay[::-1], ay[:1]]),
                np.concatenate([hi, lo[::-1], hi[:1]]),
                colour,
                label=name,
            )
        ax.set_title(f"{v:.0f} m/s")
        ax.set_xlabel("a_y [g]")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("a_x [g]")
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(
        "g-g-v envelopes trimmed from each car's own model (a4wd_jax.envelopes)"
    )
    fig.tight_layout()
    out = pathlib.Path(__file__).resolve().parents[1] / "docs" / "envelopes.png"
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")

    line = raceline.min_curvature(track.load("brondehach"))
    for name in CARS:
        env = envs[name]
        print(
            f"{name}: a_y,max(30 m/s) = {env.lateral_limit(30.0):.2f} m/s^2 "
            f"({env.lateral_limit(30.0) / G:.2f} g), top speed "
            f"{envelopes.top_speed(name) * 3.6:.1f} km/h"
        )
        laps = qss.qss_lap(name, line, env=env)
        st, fl = laps["standing"], laps["flying"]
        print(
            f"{name}: QSS standing start {st['lap_time']:.2f} s over "
            f"{st['s'][-1]:.1f} m (max {st['v'].max() * 3.6:.1f} km/h), "
            f"flying lap {fl['lap_time']:.2f} s over {line.length:.1f} m"
        )


if __name__ == "__main__":
    main()
