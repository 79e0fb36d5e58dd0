"""17-ray in-plane lidar against the road edges (SPEC §4.3; TORCS's track sensors).

Each ray starts at the car's CG and returns the distance to the first road edge
(track_pos = +-1) that it crosses: from on the road, where it leaves the road; from
off the road, where it enters it. Rays point from -90 deg to +90 deg relative to the
car's yaw, every 11.25 deg (index 0 is -90 deg, to the right; index 8 straight ahead),
and are capped at 300 m. The edges are the polylines through the edge points of the
track's samples (centre line offset along the normal by ``width_left`` and
``-width_right``), so the result is exact on those polylines.

How it is made fast (the scan runs once per agent step for thousands of cars):

1. The two edge polylines are cut into chunks of ``chunk`` consecutive segments. Each
   chunk gets a tight box in its own frame (along its chord and across it). This
   depends only on the track, so under `jax.vmap` it is computed once per call.
2. A ray only meets edge segments within ``window`` samples of arc of the car's
   sample (the one that holds ``s_hint``): the ``ceil(window / chunk)`` chunks to
   either side of the car's chunk are gathered, and inside them every segment beyond
   the window is masked off, so the set is exactly the segments ``j`` with
   ``|j - i| <= window`` (periodic) wherever the car sits in its chunk. The default,
   448 (14 chunks of 32; metres at the loaders' 1 m spacing), is sized by the ray: a
   ray that starts on the road leaves it through the road strip itself, at most 300
   m along the ray, and meanwhile covers at most 300 m / (1 - curvature * d) of arc,
   more than 300 m only on the inside of a bend; 448 leaves 148 m (49 %) for that,
   and holds every segment that the earlier whole-chunk window did (416 to 447 to
   either side, depending on where the car sat in its chunk).
   Being local is what lets a figure-eight work (TORCS's wheel-2, see
   `track.crossings`): at the crossing, a bridge that the planar model flattens, the
   other pass's edges lie a whole lobe of arc away and never block the ray. This
   holds for every pose from which a ray can reach the crossing (300 m) when both
   lobes are longer than about ``window`` + 300 m + the crossing's own extent (wheel-2:
   2565 m and 3640 m; a shorter lobe would put the other pass inside the window). A
   ray that starts off the road and would enter a part of the track more than
   ``window`` of arc away is not seen (it reads where it enters the nearby road, or
   300 m); such a car is at most 1.3 m off the road before the off-track rule
   (|track_pos| > 1.2) ends its episode. A larger ``window``, up to half the track,
   removes the assumption at a proportional cost (and gives up the figure-eight).
3. Every ray is tested against the boxes (a slab test), and the ``candidates`` boxes
   that it enters first (4: with 3, about 1 ray in 6,000 of cars on brondehach's road
   was left uncertified, some reading 300 m where the edge was 70 m away; with 4, none
   in the tests' grids) are tested exactly, segment by segment. A crossing in any other
   chunk lies beyond where the ray entered that chunk's box, so the answer is exact
   whenever the nearest exact crossing comes before the next box entry;
   `scan_checked` reports that condition per ray, and the tests assert it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax.track import Track, edges

N_RAYS = 17
RAY_ANGLES = np.linspace(-math.pi / 2.0, math.pi / 2.0, N_RAYS)  # [rad] from yaw
MAX_RANGE = 300.0  # [m] cap of every ray
WINDOW = 448  # [-] half width in samples of the edges a ray can meet (module doc, 2.)
_BOX_MARGIN = 1e-3  # [m] box inflation against float32 rounding
_FAR = 1e30  # [m] stands for 'no entry' (finite, so that index bits survive)


def _edge_chunks(track: Track, chunk: int):
    """Chunked edge vertices and their boxes (depends on the track only).

    Returns:
        vx, vy: [2, n_chunks, chunk + 1] vertices of (left, right) edge chunks [m];
        box: [2, n_chunks, 8] chord start (2), chord direction (2), u-range (2) and
            v-range (2) of each chunk's box [m].
    """
    n = track.n
    n_chunks = -(-n // chunk)
    # Static vertex indices; segments past the end are zero-length at vertex 0.
    j = np.arange(n_chunks * chunk + 1)
    j = np.where(j < n, j, 0)
    idx = np.stack([j[c * chunk : c * chunk + chunk + 1] for c in range(n_chunks)])
    xl, yl, xr, yr = edges(track)
    vx = jnp.stack([xl[idx], xr[idx]])
    vy = jnp.stack([yl[idx], yr[idx]])
    ax, ay = vx[..., :1], vy[..., :1]
    cx, cy = vx[..., -1:] - ax, vy[..., -1:] - ay
    norm = jnp.sqrt(cx * cx + cy * cy)
    ok = norm > 1e-6
    safe = jnp.where(ok, norm, 1.0)
    ex = jnp.where(ok, cx / safe, 1.0)
    ey = jnp.where(ok, cy / safe, 0.0)
    du, dv = vx - ax, vy - ay
    u = du * ex + dv * ey
    v = dv * ex - du * ey
    m = _BOX_MARGIN
    box = jnp.concatenate(
        [
            ax,
            ay,
            ex,
            ey,
            u.min(-1, keepdims=True) - m,
            u.max(-1, keepdims=True) + m,
            v.min(-1, keepdims=True) - m,
            v.max(-1, keepdims=True) + m,
        ],
        axis=-1,
    )
    return vx, vy, box


def _ray_segments(px, py, rx, ry, ax, ay, bx, by):
    """Distance along rays to segments a -> b (inf where they do not cross).

    Shapes broadcast; rays are p + t r with unit r, segments a + lam (b - a).
    """
    ex, ey = bx - ax, by - ay
    wx, wy = ax - px, ay - py
    den = rx * ey - ry * ex
    num_t = wx * ey - wy * ex
    num_l = wx * ry - wy * rx
    sgn = jnp.where(den < 0.0, -1.0, 1.0)
    den_a, num_t, num_l = den * sgn, num_t * sgn, num_l * sgn
    hit = (den_a > 1e-12) & (num_t >= 0.0) & (num_l >= 0.0) & (num_l <= den_a)
    return jnp.where(hit, num_t / jnp.where(hit, den_a, 1.0), jnp.inf)


def scan_checked(
    track: Track,
    x,
    y,
    yaw,
    s_hint,
    window: int = WINDOW,
    chunk: int = 32,
    candidates: int = 4,
):
    """`scan` plus, per ray, whether the answer is certified exact (see module doc).

    Args:
        track: the track.
        x, y: [m] the CG's position (scalars).
        yaw: [rad] the car's heading.
        s_hint: [m] the car's arc length (e.g. from `track.project`).
        window: [-] static half width, in samples of arc around the car's (metres
            at the loaders' default 1 m spacing), of the edges a ray can meet.
        chunk: [-] static number of edge segments per box.
        candidates: [-] static number of boxes tested exactly per ray.

    Returns:
        (dist, exact): [17] float32 distances [m], capped at 300, and [17] bools.
    """
    vx, vy, box = _edge_chunks(track, chunk)
    n_chunks = vx.shape[1]
    # The chunks that hold the segments within `window` of the car's sample i0, the
    # same for both edges (all of them on a track shorter than the window).
    n = track.n
    i0 = jnp.floor(jnp.mod(s_hint, track.length) / track.spacing).astype(jnp.int32)
    i0 = i0 % n
    half = int(math.ceil(window / chunk))
    if 2 * half + 1 >= n_chunks:
        ids = jnp.arange(n_chunks, dtype=jnp.int32)
    else:
        c0 = i0 // chunk
        ids = (c0 + jnp.arange(-half, half + 1, dtype=jnp.int32)) % n_chunks  # [W]
    wb = box[:, ids]  # [2, W, 8]
    wb = wb.reshape(-1, 8)  # [2W, 8]
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    ang = yaw + jnp.asarray(RAY_ANGLES, jnp.float32)
    rx, ry = jnp.cos(ang)[:, None], jnp.sin(ang)[:, None]  # [17, 1]

    ax, ay, ex, ey = wb[:, 0], wb[:, 1], wb[:, 2], wb[:, 3]
    qx, qy = x - ax, y - ay
    pu = qx * ex + qy * ey  # [2W] the car in each box's frame
    pv = qy * ex - qx * ey
    ru = rx * ex + ry * ey  # [17, 2W]
    rv = ry * ex - rx * ey

    def slab(p, r, lo, hi):
        inv = 1.0 / jnp.where(jnp.abs(r) < 1e-12, 1e-12, r)
        t0, t1 = (lo - p) * inv, (hi - p) * inv
        return jnp.minimum(t0, t1), jnp.maximum(t0, t1)

    u0, u1 = slab(pu, ru, wb[:, 4], wb[:, 5])
    v0, v1 = slab(pv, rv, wb[:, 6], wb[:, 7])
    t_in = jnp.maximum(jnp.maximum(u0, v0), 0.0)
    t_out = jnp.minimum(jnp.minimum(u1, v1), MAX_RANGE)
    key = jnp.where(t_in <= t_out, t_in, jnp.inf)  # [17, 2W]

    # The candidates with the nearest box entries, by repeated minimum over keys that
    # carry their box's index in the 7 low mantissa bits (XLA's CPU backend reduces
    # floats much faster than it runs argmin, top_k or integer reductions). The
    # truncation lowers a key by less than 2e-5 of its value, which keeps the
    # exactness check below conservative.
    n_box = key.shape[1]
    if n_box > 128:
        raise ValueError(f"{n_box} boxes in the window; raise chunk or lower window")
    k = min(candidates, n_box)
    lane = jnp.arange(n_box, dtype=jnp.int32)
    # (+1 keeps the keys normal floats: the CPU flushes denormals to zero.)
    bits = jax.lax.bitcast_convert_type(jnp.minimum(key + 1.0, _FAR), jnp.int32)
    rest = jax.lax.bitcast_convert_type((bits & ~127) | lane, jnp.float32)
    picks = []
    for _ in range(k):
        low = rest.min(axis=1, keepdims=True)
        code = jax.lax.bitcast_convert_type(low[:, 0], jnp.int32)
        picks.append(code & 127)
        rest = jnp.where(rest == low, _FAR, rest)
    best = jnp.stack(picks, axis=1)  # [17, K]
    next_entry = rest.min(axis=1) - 1.0
    w = ids.shape[0]
    edge = best // w
    cid = ids[best % w]
    sx, sy = vx[edge, cid], vy[edge, cid]  # [17, K, chunk + 1]
    t = _ray_segments(
        x,
        y,
        rx[:, :, None],
        ry[:, :, None],
        sx[..., :-1],
        sy[..., :-1],
        sx[..., 1:],
        sy[..., 1:],
    )
    # Only the segments within the window (the chunks at its ends hold some beyond).
    j = cid[..., None] * chunk + jnp.arange(chunk, dtype=jnp.int32)  # [17, K, chunk]
    lag = (j - i0) % n
    t = jnp.where((lag <= window) | (lag >= n - window), t, jnp.inf)
    t = t.min(axis=(1, 2))
    dist = jnp.minimum(t, MAX_RANGE)
    exact = (dist <= next_entry) | (next_entry >= MAX_RANGE)
    return dist, exact


def scan(
    track: Track,
    x,
    y,
    yaw,
    s_hint,
    window: int = WINDOW,
    chunk: int = 32,
    candidates: int = 4,
):
    """Distances from the CG to the first road edge along the 17 lidar rays.

    For one car; `jax.vmap` it over cars (the track-only work is shared). Rays from
    -90 deg (right) to +90 deg (left) relative to ``yaw`` every 11.25 deg.

    Args:
        track: the track.
        x, y: [m] the CG's position (scalars).
        yaw: [rad] the car's heading, CCW from +x.
        s_hint: [m] the car's arc length, e.g. from `track.project`.
        window: [-] static half width, in samples of arc around the car's (metres
            at the loaders' default 1 m spacing), of the edges a ray can meet.
        chunk: [-] static number of edge segments per box.
        candidates: [-] static number of boxes tested exactly per ray.

    Returns:
        [17] float32 distances [m], capped at 300.
    """
    return scan_checked(track, x, y, yaw, s_hint, window, chunk, candidates)[0]
