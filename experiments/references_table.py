"""The references' table (issue 12) in experiments/RESULTS.md.

    python experiments/references_table.py [--write]

For each car (active, fixed split, passive) on brondehach: the QSS standing-start and
flying laps on the race line (a4wd_jax.qss on the shipped envelopes), the
classical controller's standing-start lap (``python -m a4wd_jax.evaluate
--controller classical --car CAR``, telemetry and summary kept in
``experiments/results/classical/CAR``), its ratio to the QSS lap, top speed, peak
combined g, and the envelope's second validation on that lap (quasi-steady samples
more than 3 % outside). Prints the Markdown; ``--write`` also puts it into
experiments/RESULTS.md between the ``references`` markers.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np

from a4wd_jax import analysis, cars, envelopes, evaluate, qss, raceline, track

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "experiments" / "results" / "classical"
RESULTS = ROOT / "experiments" / "RESULTS.md"
BEGIN, END = "<!-- references:begin -->", "<!-- references:end -->"
CARS = ("active", "fixed_split", "passive")


def car_row(car: str, line) -> dict:
    laps = qss.qss_lap(car, line)
    summary = evaluate.evaluate_controller(car, out=OUT / car)
    lap = summary["laps"][0]
    tel, _ = analysis.load_telemetry(OUT / car / lap["file"])
    check = qss.lap_outside_envelope(envelopes.envelope(car), tel)
    qss_time = laps["standing"]["lap_time"]
    return {
        "car": car,
        "qss_standing": qss_time,
        "qss_flying": laps["flying"]["lap_time"],
        "qss_top": float(np.max(laps["standing"]["v"])),
        "lap": lap,
        "ratio": lap["lap_time"] / qss_time if lap["finished"] else float("nan"),
        "check": check,
    }


def markdown(rows: list[dict]) -> str:
    out = [
        BEGIN,
        "",
        "## 2. References: QSS laps and the classical controller (issue 12)",
        "",
        "Made by `python experiments/references_table.py --write` "
        f"({time.strftime('%Y-%m-%d')}); brondehach, standing start over the "
        "episode's 3900 m of centre line (3875.2 m of race line), flying lap over "
        "the race line's 3894.6 m. Controller laps: "
        "`experiments/results/classical/CAR/lap_0.npz`.",
        "",
    ]
    for r in rows:
        lap, c = r["lap"], r["check"]
        when = f"{lap['lap_time']:.2f} s" if lap["finished"] else "not finished"
        out += [
            f"### {cars.kind(r['car']).label}",
            "",
            "| what | value |",
            "| --- | ---: |",
            f"| QSS standing-start lap | {r['qss_standing']:.2f} s |",
            f"| QSS flying lap | {r['qss_flying']:.2f} s |",
            f"| QSS top speed (standing lap) | {r['qss_top'] * 3.6:.1f} km/h |",
            f"| classical controller, standing-start lap | {when} |",
            f"| controller / QSS | {r['ratio']:.3f} |",
            f"| controller top speed | {lap['top_speed'] * 3.6:.1f} km/h |",
            f"| controller peak combined g | {lap['peak_combined_g']:.2f} g |",
            f"| controller lap: quasi-steady samples > 3 % outside the envelope | "
            f"{c['outside']} of {c['checked']} (largest scale {c['max_scale']:.3f} "
            f"at {c['speed']:.1f} m/s) |",
            "",
        ]
    a, f, p = (next(r for r in rows if r["car"] == k) for k in CARS)
    for key, name in (("qss_standing", "standing start"), ("qss_flying", "flying")):
        out.append(
            f"QSS {name}: the active car is {f[key] - a[key]:.2f} s "
            f"({100 * (f[key] / a[key] - 1):.1f} %) faster than the fixed split and "
            f"{p[key] - a[key]:.2f} s ({100 * (p[key] / a[key] - 1):.1f} %) faster "
            "than the passive car."
        )
        out.append("")
    out += [
        "Envelope figure: `docs/envelopes.png` "
        "(`python experiments/envelope_figure.py`).",
        "",
        END,
    ]
    return "\n".join(out)


def write(md: str) -> None:
    text = RESULTS.read_text()
    if BEGIN in text:
        head, rest = text.split(BEGIN, 1)
        tail = rest.split(END, 1)[1]
        text = head + md + tail
    else:
        text = text.rstrip("\n") + "\n\n" + md + "\n"
    tmp = RESULTS.with_suffix(".md.tmp")
    tmp.write_text(text)
    tmp.replace(RESULTS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="update RESULTS.md")
    args = parser.parse_args()
    line = raceline.min_curvature(track.load("brondehach"))
    rows = [car_row(car, line) for car in CARS]
    md = markdown(rows)
    print(md)
    if args.write:
        write(md)
        print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
