"""Regenerate the shipped brondehach table from TORCS's track XML.

Usage: ``python experiments/make_track_table.py [PATH/TO/brondehach.xml]``; the default
source is ``../shared/data/torcs/brondehach.xml`` beside the repository. Writes
``a4wd_jax/data/brondehach.npz`` (sampled arrays) and ``brondehach.json`` (metadata,
source and licences).
"""

import math
import sys
from pathlib import Path

from a4wd_jax import track, track_torcs

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> None:
    src = (
        Path(argv[1])
        if len(argv) > 1
        else REPO.parent / "shared/data/torcs/brondehach.xml"
    )
    build = track_torcs.read_torcs(src)
    trk = track_torcs.load_torcs(src, spacing=1.0)
    meta = {
        "name": "brondehach",
        "description": "TORCS's Brands Hatch (Grand Prix layout), planar centre line "
        "sampled every length/N m, built by a4wd_jax.track_torcs.read_torcs",
        "source": "torcs-data 1.3.7 (Debian 1.3.7+dfsg-5), tracks/road/brondehach/"
        "brondehach.xml and data/tracks/surfaces.xml",
        "authors": "A. Sumner, Milestone, Eckhard M. Jaeger (track); C. Alexopoulos "
        "(TORCS track editor); Bernhard Wymann (2012 fixes)",
        "licence": "GPL-2.0-or-later (track XML and surfaces.xml); track art under the "
        "Free Art License",
        "length_m": build.length,
        "samples": trk.n,
        "xml_segments": build.n_segments,
        "sub_segments": len(build.pieces),
        "closure_distance_m": build.closure_distance,
        "closure_heading_deg": math.degrees(build.closure_heading),
        "total_turn_deg": math.degrees(build.total_turn),
        "generator": "experiments/make_track_table.py",
    }
    track.save_table(trk, track.DATA_DIR / "brondehach", meta)
    print(
        f"wrote {track.DATA_DIR / 'brondehach.npz'}: {trk.n} samples, "
        f"{build.length:.3f} m"
    )


if __name__ == "__main__":
    main(sys.argv)
