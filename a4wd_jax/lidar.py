"""17-ray in-plane lidar against the road edges (SPEC §4.3; TORCS's track sensors).

Each ray starts at the car's CG and returns the distance to the first road edge
(track_pos = +-1) that it crosses, capped at 300 m; rays from -90 deg (index 0, to the
right) to +90 deg every 11.25 deg. Main names: `scan` (batched under `jax.vmap` as
`scan_batch`), `scan_checked`, `tables`, :data:`WINDOW`. The method, in four steps:

1. the two edge polylines are cut into chunks of ``chunk`` segments, each with a box;
2. a ray meets only the segments within ``window`` samples of arc of the car's (448);
3. the box method: a slab test of every box, then the first ``candidates`` exactly;
4. the fast pass of `scan_batch`: the ``near`` chunks only, certified by a bound on
   the rest of the window; the rays it cannot certify are redone by 3., then by a
   brute force over the window.

Details: docs/tracks_and_lidar.md, "The lidar's method".
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from a4wd_jax.track import Track, edges

N_RAYS = 17
RAY_ANGLES = np.linspace(-math.pi / 2.0, math.pi / 2.0, N_RAYS)  # [rad] from yaw
MAX_RANGE = 300.0  # [m] cap of every ray
WINDOW = 448  # [-] half width in samples of the edges a ray can meet (module doc, 2.)
NEAR = 2  # [-] chunks to either side of the car's in the fast pass (module doc, 4.)
_GROUP = 8  # [-] samples per reference point of the far table (`_far_bound`)
_BOX_MARGIN = 1e-3  # [m] box inflation against float32 rounding
_FAR = 1e30  # [m] stands for 'no entry' (finite, so that index bits survive)


@dataclasses.dataclass(frozen=True)
class Tables:
    """What a scan needs of the track alone (module doc, 1. and 4.): the edge
    polylines, their chunks with their boxes, and the table of `_far_bound`.

    Built once per scan call (`scan_batch`, `scan_checked`) and read by every
    pass and every round of the patch loops. (Built once per track outside the
    program instead, they differ from these in the last bit of some coordinates:
    XLA's CPU backend contracts products and sums into fused multiply-adds
    depending on the program around them, and the committed laps were driven with
    tables built inside the program.)
    """

    xl: jax.Array  # [m] left edge x at the samples, [N] (`track.edges`)
    yl: jax.Array
    xr: jax.Array  # [m] right edge x, [N]
    yr: jax.Array
    vx: jax.Array  # [m] chunk vertices x, [2, n_chunks, chunk + 1] (`_edge_chunks`)
    vy: jax.Array
    box: jax.Array  # [2, n_chunks, 8] chunk boxes (`_edge_chunks`)
    far_x: jax.Array  # [m] reference points of `_far_table`, [groups]
    far_y: jax.Array
    far_dist: jax.Array  # [m] their distance to the nearest far box, [groups]
    window: int = dataclasses.field(default=WINDOW, metadata=dict(static=True))
    chunk: int = dataclasses.field(default=32, metadata=dict(static=True))
    near: int = dataclasses.field(default=NEAR, metadata=dict(static=True))


_TABLE_ARRAYS = [f.name for f in dataclasses.fields(Tables)][:10]
jax.tree_util.register_dataclass(
    Tables, data_fields=_TABLE_ARRAYS, meta_fields=["window", "chunk", "near"]
)


def tables(track: Track, window: int = WINDOW, chunk: int = 32, near: int = NEAR):
    """The `Tables` of ``track`` for a scan with these static parameters."""
    vx, vy, box = _edge_chunks(track, chunk)
    far_x, far_y, far_dist = _far_table(track, box, window, chunk, near, _GROUP)
    return Tables(
        *edges(track), vx, vy, box, far_x, far_y, far_dist, window, chunk, near
    )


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
    # (Built from iotas, not numpy constants: `scan`'s custom_vmap body must hold no
    # constants, or a vmapped lax.cond with a batched predicate cannot batch it.)
    shape = (n_chunks, chunk + 1)
    idx = jax.lax.broadcasted_iota(jnp.int32, shape, 0) * chunk
    idx = idx + jax.lax.broadcasted_iota(jnp.int32, shape, 1)
    idx = jnp.where(idx < n, idx, 0)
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


def _directions(yaw, angles):
    """Unit directions (x, y) of rays at ``angles`` [17] from headings ``yaw`` [...],
    as [..., 17] each: the rays' fixed directions rotated by the yaw.

    Two sines and cosines per car, not per ray: XLA computes cos and sin with scalar
    calls and counts them as cheap, so it recomputes them in every consumer (each box
    and each segment a ray is tested against) unless a division (which it keeps as
    one array) follows them; here the division is by their norm (1 within an ulp).
    """
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    norm = jnp.sqrt(cy * cy + sy * sy)
    cy, sy = (cy / norm)[..., None], (sy / norm)[..., None]
    ca, sa = jnp.cos(angles), jnp.sin(angles)
    return cy * ca - sy * sa, sy * ca + cy * sa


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


def _half_window(window: int, chunk: int, n: int) -> int:
    """Chunks to either side of the car's that hold every segment within ``window``.

    The last chunk is padded (``_edge_chunks``): a window that crosses the start line
    reaches ``pad`` segments farther in chunk positions than in segments, so the
    count is ``ceil((window + pad) / chunk)`` (floor(a + b) <= floor(a) + ceil(b)).
    """
    pad = -(-n // chunk) * chunk - n
    return int(math.ceil((window + pad) / chunk))


def _window_chunks(i0, window: int, chunk: int, n: int):
    """Chunk ids [W] that hold the segments within ``window`` of sample ``i0``."""
    n_chunks = -(-n // chunk)
    half = _half_window(window, chunk, n)
    if 2 * half + 1 >= n_chunks:
        return jnp.arange(n_chunks, dtype=jnp.int32)
    c0 = i0 // chunk
    return (c0 + jnp.arange(-half, half + 1, dtype=jnp.int32)) % n_chunks


def _split_window(i0, window: int, chunk: int, near: int, n: int):
    """The fast pass's chunks: the ``near`` ones to either side of the car's, and the
    rest of the window's (``far``, possibly empty), as ids [Wn] and [Wf]."""
    n_chunks = -(-n // chunk)
    half = _half_window(window, chunk, n)
    c0 = i0 // chunk
    if 2 * near + 1 >= n_chunks or near >= half:
        return _window_chunks(i0, window, chunk, n), None
    near_off = jnp.arange(-near, near + 1, dtype=jnp.int32)
    if 2 * half + 1 >= n_chunks:
        far_off = jnp.arange(near + 1, n_chunks - near, dtype=jnp.int32)
    else:
        far_off = jnp.concatenate(
            [
                jnp.arange(-half, -near, dtype=jnp.int32),
                jnp.arange(near + 1, half + 1, dtype=jnp.int32),
            ]
        )
    return (c0 + near_off) % n_chunks, (c0 + far_off) % n_chunks


def _sample_index(track: Track, s_hint):
    """The car's sample i0, the one whose segment holds ``s_hint`` (int32)."""
    i0 = jnp.floor(jnp.mod(s_hint, track.length) / track.spacing).astype(jnp.int32)
    return i0 % track.n


def _in_window(j, i0, n: int, window: int):
    """Whether edge segment ``j`` is within ``window`` samples of ``i0`` (periodic),
    for ``0 <= i0 < n`` and ``0 <= j < 2 n`` (chunk positions; the last chunk is
    padded). The lag is wrapped by selects: an integer remainder does not vectorise."""
    lag = j - i0
    lag = jnp.where(lag < 0, lag + n, lag)
    lag = jnp.where(lag >= n, lag - n, lag)
    return (lag <= window) | (lag >= n - window)


def _box_entries(box, x, y, rx, ry):
    """Distance along each ray [R, 1] to where it enters each box [B, 8] (inf: never
    within range): the slab test in the boxes' frames. Returns [R, B]."""
    ax, ay, ex, ey = box[:, 0], box[:, 1], box[:, 2], box[:, 3]
    qx, qy = x - ax, y - ay
    pu = qx * ex + qy * ey  # [B] the car in each box's frame
    pv = qy * ex - qx * ey
    ru = rx * ex + ry * ey  # [R, B]
    rv = ry * ex - rx * ey

    def slab(p, r, lo, hi):
        inv = 1.0 / jnp.where(jnp.abs(r) < 1e-12, 1e-12, r)
        t0, t1 = (lo - p) * inv, (hi - p) * inv
        return jnp.minimum(t0, t1), jnp.maximum(t0, t1)

    u0, u1 = slab(pu, ru, box[:, 4], box[:, 5])
    v0, v1 = slab(pv, rv, box[:, 6], box[:, 7])
    t_in = jnp.maximum(jnp.maximum(u0, v0), 0.0)
    t_out = jnp.minimum(jnp.minimum(u1, v1), MAX_RANGE)
    return jnp.where(t_in <= t_out, t_in, jnp.inf)


def _box_distance_sq(box, x, y):
    """Squared Euclidean distance [m^2] from points (x, y) to boxes [..., 8], each
    broadcast against the boxes' leading axes."""
    qx, qy = x - box[..., 0], y - box[..., 1]
    pu = qx * box[..., 2] + qy * box[..., 3]
    pv = qy * box[..., 2] - qx * box[..., 3]
    du = jnp.maximum(jnp.maximum(box[..., 4] - pu, pu - box[..., 5]), 0.0)
    dv = jnp.maximum(jnp.maximum(box[..., 6] - pv, pv - box[..., 7]), 0.0)
    return du * du + dv * dv


def _tag(key):
    """Keys [R, B] with their box's index in the 7 low mantissa bits, so that a float
    minimum also says which box (XLA's CPU backend reduces floats much faster than it
    runs argmin, top_k or integer reductions). The bits above them are rounded down
    and lowered by one step of 128 ulp before the index goes in, so a decoded key is
    below the true one by less than 256 ulp (3e-5 of its value) and never above it,
    which keeps the exactness checks conservative; +1 keeps the keys normal floats
    (the CPU flushes denormals to zero). Decode with `_untag`."""
    n_box = key.shape[-1]
    _check_box_count(n_box)
    return _tag_lane(key, jnp.arange(n_box, dtype=jnp.int32))


def _check_box_count(n_box: int):
    """The tags hold a box index in 7 bits."""
    if n_box > 128:
        raise ValueError(f"{n_box} boxes in the window; raise chunk or lower window")


def _tag_lane(key, lane):
    """`_tag` with the box index ``lane`` given (broadcast against ``key``)."""
    bits = jax.lax.bitcast_convert_type(jnp.minimum(key + 1.0, _FAR), jnp.int32)
    return jax.lax.bitcast_convert_type(((bits & ~127) - 128) | lane, jnp.float32)


def _window_boxes(box, ids):
    """The boxes [2 W, 8] of chunk ids [W], in (chunk, edge) order: one gathered row
    holds both edges of a chunk (XLA's gathers cost per row). `_box_owner` decodes."""
    return box.transpose(1, 0, 2)[ids].reshape(-1, 8)


def _box_owner(lane, ids):
    """(edge, chunk id) of lanes of `_window_boxes`."""
    return lane % 2, ids[lane // 2]


def _two_nearest_entries(box, x, y, rx, ry):
    """Tagged keys (`_tag`) of the nearest and the second nearest box entry of each
    ray [R, 1] among the boxes [B, 8], as [R] each.

    A loop over the boxes whose carry is the pair as one complex64 array: XLA fuses
    cheap producers into each consumer and computes a fusion's inputs per output
    element, so written as one expression (or with two carries) it computed the slab
    tests once for each consumer of the two keys (three times, then twice); packed
    into one array they are computed once per box and ray.
    """
    n_box = box.shape[0]
    _check_box_count(n_box)

    def body(b, pair):
        first, second = jnp.real(pair), jnp.imag(pair)
        one = jax.lax.dynamic_slice_in_dim(box, b, 1)
        key = _tag_lane(_box_entries(one, x, y, rx, ry)[:, 0], b)
        first, key = jnp.minimum(first, key), jnp.maximum(first, key)
        return jax.lax.complex(first, jnp.minimum(second, key))

    far = jnp.full(rx.shape[:1], _FAR, jnp.float32)
    pair = jax.lax.fori_loop(0, n_box, body, jax.lax.complex(far, far))
    return jnp.real(pair), jnp.imag(pair)


def _untag(tagged):
    """(box index, key - 1 rounded down) of tagged keys (see `_tag`)."""
    return jax.lax.bitcast_convert_type(tagged, jnp.int32) & 127, tagged - 1.0


def _chunk_hits(track, vx, vy, x, y, rx, ry, edge, cid, i0, window, chunk, mask=True):
    """Nearest crossing of each ray with the segments of its chunks (inf: none).

    rx, ry: [R, 1]; edge, cid: [R, K] the (edge, chunk) pairs to test per ray.
    mask: drop the segments beyond ``window`` (False where every chunk tested lies
    within it).
    """
    sx, sy = vx[edge, cid], vy[edge, cid]  # [R, K, chunk + 1]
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
    j = cid[..., None] * chunk + jnp.arange(chunk, dtype=jnp.int32)  # [R, K, chunk]
    if mask:
        t = jnp.where(_in_window(j, i0, track.n, window), t, jnp.inf)
    return t.min(axis=(1, 2))


def _box_rays(track, tab, x, y, c, s, s_hint, window, chunk, candidates):
    """The box method (module doc, 3.) for rays [R] of directions (c, s) from a point:
    (distance capped at 300, whether certified exact), each [R]. ``tab``: the
    track's `Tables`."""
    vx, vy, box = tab.vx, tab.vy, tab.box
    i0 = _sample_index(track, s_hint)
    ids = _window_chunks(i0, window, chunk, track.n)
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    rx, ry = c[:, None], s[:, None]  # [R, 1]
    rest = _tag(_box_entries(_window_boxes(box, ids), x, y, rx, ry))  # [R, 2W]
    # The candidates with the nearest box entries, by repeated minimum.
    picks = []
    for _ in range(min(candidates, rest.shape[1])):
        low = rest.min(axis=1, keepdims=True)
        picks.append(_untag(low[:, 0])[0])
        rest = jnp.where(rest == low, _FAR, rest)
    best = jnp.stack(picks, axis=1)  # [R, K]
    next_entry = _untag(rest.min(axis=1))[1]
    edge, cid = _box_owner(best, ids)
    t = _chunk_hits(track, vx, vy, x, y, rx, ry, edge, cid, i0, window, chunk)
    dist = jnp.minimum(t, MAX_RANGE)
    return dist, (dist <= next_entry) | (next_entry >= MAX_RANGE)


def _fast_rays(track, tab, x, y, c, s, s_hint, window, chunk, near):
    """The fast pass (module doc, 4.) for rays [R] of directions (c, s) [R] from one
    point (`_directions`): (distance capped at 300, whether certified equal to the
    box method's window answer), each [R]. ``tab``: the track's `Tables`."""
    vx, vy, box = tab.vx, tab.vy, tab.box
    i0 = _sample_index(track, s_hint)
    ids, far = _split_window(i0, window, chunk, near, track.n)
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    rx, ry = c[:, None], s[:, None]  # [R, 1]
    first, second = _two_nearest_entries(_window_boxes(box, ids), x, y, rx, ry)
    best = _untag(first)[0][:, None]  # [R, 1]
    edge, cid = _box_owner(best, ids)
    # The near chunks lie within the window (their farthest segment is (near + 1)
    # chunk - 1 samples from the car's) unless they are the whole window.
    inside = far is not None and (near + 1) * chunk - 1 <= window
    t = _chunk_hits(
        track, vx, vy, x, y, rx, ry, edge, cid, i0, window, chunk, not inside
    )
    dist = jnp.minimum(t, MAX_RANGE)
    bound = _untag(second)[1]
    if far is not None:  # nothing in the rest of the window is nearer than its boxes
        bound = jnp.minimum(bound, _far_bound(tab, x, y, i0))
    return dist, (dist <= bound) | (bound >= MAX_RANGE)


def _far_bound(tab, x, y, i0):
    """A lower bound on the distance from the point to the boxes of the window's
    chunks beyond the ``near`` ones: the table of `_far_table` (in ``tab``) at the
    car's group of `_GROUP` samples, less the car's distance from that group's
    reference point (the triangle inequality, so it holds wherever the car is)."""
    rx, ry, dist = tab.far_x, tab.far_y, tab.far_dist
    g = i0 // _GROUP
    return dist[g] - jnp.sqrt((x - rx[g]) ** 2 + (y - ry[g]) ** 2)


def _far_table(track, box, window, chunk, near, group):
    """Per group of ``group`` samples (all in one chunk, so with the same far
    chunks): the reference point (its middle sample's centre-line point) and its
    distance to the nearest far box. Depends on the track only (computed once per
    call under `jax.vmap`)."""
    if chunk % group:
        raise ValueError(f"chunk {chunk} is not a multiple of group {group}")
    n = track.n
    n_groups = -(-n // group)
    start = jax.lax.iota(jnp.int32, n_groups) * group
    ref = jnp.minimum(start + group // 2, n - 1)
    rx, ry = track.x[ref], track.y[ref]
    # Every box's distance from every reference point, [groups, 2, chunks] (no
    # gather of each group's far boxes: XLA's gathers cost more than the products),
    # then the minimum over the group's far chunks (`_split_window`'s, by lag).
    n_chunks = box.shape[1]
    half = _half_window(window, chunk, n)
    d2 = _box_distance_sq(box, rx[:, None, None], ry[:, None, None])
    lag = jax.lax.iota(jnp.int32, n_chunks)[None, :] - (start // chunk)[:, None]
    lag = jnp.where(lag < 0, lag + n_chunks, lag)  # [groups, chunks] in [0, n_chunks)
    far = (lag > near) & (lag < n_chunks - near)
    if 2 * half + 1 < n_chunks:  # the window is not the whole track
        far = far & ((lag <= half) | (lag >= n_chunks - half))
    d2 = jnp.where(far[:, None, :], d2, jnp.inf)
    return rx, ry, jnp.sqrt(d2.min(axis=(1, 2)))


def _brute_rays(track, x, y, c, s, s_hint, window, edge=None):
    """Nearest crossing with every edge segment within ``window`` of the car's sample
    (the scan's definition, no shortcut), capped at 300: [R]. ``edge``: the track's
    (xl, yl, xr, yr) where already computed (default `track.edges`)."""
    n = track.n
    xl, yl, xr, yr = edges(track) if edge is None else edge
    if 2 * window + 1 >= n:
        j = jnp.arange(n, dtype=jnp.int32)
    else:
        j = (_sample_index(track, s_hint) + jnp.arange(-window, window + 1)) % n
    k = (j + 1) % n
    ax, ay = jnp.concatenate([xl[j], xr[j]]), jnp.concatenate([yl[j], yr[j]])
    bx, by = jnp.concatenate([xl[k], xr[k]]), jnp.concatenate([yl[k], yr[k]])
    rx, ry = c[:, None], s[:, None]
    x = jnp.asarray(x, jnp.float32)
    y = jnp.asarray(y, jnp.float32)
    t = _ray_segments(x, y, rx, ry, ax, ay, bx, by)
    return jnp.minimum(t.min(axis=1), MAX_RANGE)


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
    """The box method alone, plus per ray whether its answer is certified exact
    (module doc, 3.); `scan` uses it where its fast pass is not certified.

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
    c, s = _directions(yaw, jnp.asarray(RAY_ANGLES, jnp.float32))
    tab = tables(track, window, chunk, NEAR)
    return _box_rays(track, tab, x, y, c, s, s_hint, window, chunk, candidates)


def _prefix_count(v, block: int = 32):
    """Inclusive prefix sums of ``v`` [n] (small non-negative integers as float32,
    exact below 2**24) by matrix products with a triangular matrix of ones, block by
    block and then over the blocks' totals (XLA's CPU cumsum is several times
    slower)."""
    n = v.shape[0]
    x = jnp.pad(v, (0, -n % block)).reshape(-1, block)
    ones = jnp.triu(jnp.ones((block, block), jnp.float32))
    within = jnp.dot(x, ones, precision=jax.lax.Precision.HIGHEST)
    if x.shape[0] > 1:
        total = within[:, -1]
        within = within + (_prefix_count(total, block) - total)[:, None]
    return within.reshape(-1)[:n]


def _first_true(mask, size: int):
    """Indices [size] of the first ``size`` True entries of ``mask`` [n], in order,
    then n: ``jnp.nonzero(mask, size=size, fill_value=n)[0]``, at a quarter of its
    cost on XLA's CPU backend (a prefix count and a binary search)."""
    n = mask.shape[0]
    if n >= 2**24:
        raise ValueError(f"{n} entries: the float32 prefix count is exact below 2**24")
    count = _prefix_count(mask.astype(jnp.float32))
    rank = jnp.arange(1, size + 1, dtype=jnp.float32)
    return jnp.searchsorted(count, rank, side="left", method="scan").astype(jnp.int32)


def _patch(values, todo, fn, inputs, capacity: int):
    """Recompute ``values`` [R] where ``todo`` [R] with ``fn``, ``capacity`` at a time.

    The rays to redo are gathered into a static batch (`_first_true`), so
    the cost follows how many there are, and a while loop takes further batches while
    any are left. ``fn`` maps per-ray inputs to (value, certified). Returns the new
    values and, per ray, whether ``fn`` left it uncertified (False where not redone).
    """
    r = values.shape[0]

    def body(carry):
        vals, unsure, left = carry
        idx = _first_true(left, capacity)
        v, ok = jax.vmap(fn)(*(a[jnp.minimum(idx, r - 1)] for a in inputs))
        vals = vals.at[idx].set(v, mode="drop")
        unsure = unsure.at[idx].set(~ok, mode="drop")
        return vals, unsure, left.at[idx].set(False, mode="drop")

    carry = (values, jnp.zeros(r, bool), todo)
    values, unsure, _ = jax.lax.while_loop(lambda c: c[2].any(), body, carry)
    return values, unsure


def scan_batch(
    track: Track,
    x,
    y,
    yaw,
    s_hint,
    window: int = WINDOW,
    chunk: int = 32,
    near: int = NEAR,
    capacity: tuple[int, int] | None = None,
    candidates: int = 4,
    angles=None,
):
    """`scan` for a batch of cars, with the pass that answered each ray.

    Args:
        track: the track.
        x, y, yaw, s_hint: [N] poses and arc lengths (as `scan`).
        window, chunk: as `scan`.
        near: [-] static number of chunks to either side of the car's that the fast
            pass tests (module doc, 4.).
        capacity: rays redone per batch by the box method and by the brute force
            (static; default N * 17 / 16 and N * 17 / 512, at least 64 and 8).
        candidates: boxes the box method tests exactly per ray (as `scan_checked`).
        angles: [17] the rays' angles from the yaw [rad]; default `RAY_ANGLES`.

    Returns:
        (dist, level): [N, 17] float32 distances [m], capped at 300, and [N, 17]
        int32: 0 where the fast pass answered, 1 the box method, 2 the brute force.
    """
    n_cars = x.shape[0]
    r = n_cars * N_RAYS
    if capacity is None:
        capacity = (max(64, r // 16), max(8, r // 512))
    cap_box, cap_brute = (min(max(int(c), 1), r) for c in capacity)
    if angles is None:
        angles = jnp.asarray(RAY_ANGLES, jnp.float32)
    c, s = _directions(yaw, angles)  # [N, 17] each
    tab = tables(track, window, chunk, near)  # once for every pass and round
    fast = jax.vmap(_fast_rays, in_axes=(None, None, 0, 0, 0, 0, 0, None, None, None))
    dist, ok = fast(track, tab, x, y, c, s, s_hint, window, chunk, near)
    # Per ray, for the passes that redo rays.
    per_ray = [jnp.repeat(a, N_RAYS) for a in (x, y)]
    per_ray += [c.reshape(-1), s.reshape(-1), jnp.repeat(s_hint, N_RAYS)]

    def box_fn(px, py, pc, ps, sh):
        d, k = _box_rays(
            track, tab, px, py, pc[None], ps[None], sh, window, chunk, candidates
        )
        return d[0], k[0]

    def brute_fn(px, py, pc, ps, sh):
        edge = (tab.xl, tab.yl, tab.xr, tab.yr)
        d = _brute_rays(track, px, py, pc[None], ps[None], sh, window, edge)
        return d[0], jnp.bool_(True)

    flat = dist.reshape(-1)
    flat, unsure = _patch(flat, ~ok.reshape(-1), box_fn, per_ray, cap_box)
    flat, _ = _patch(flat, unsure, brute_fn, per_ray, cap_brute)
    level = jnp.where(ok.reshape(-1), 0, jnp.where(unsure, 2, 1))
    return flat.reshape(n_cars, N_RAYS), level.reshape(n_cars, N_RAYS).astype(jnp.int32)


@functools.cache
def _scan_op(window: int, chunk: int, near: int):
    """`scan` for one static configuration: the batched fast path under `jax.vmap`
    (custom_vmap) and derivatives from the brute force (custom_jvp)."""

    # The angles come in as an argument: the body must hold no constants (a vmapped
    # lax.cond with a batched predicate batches them, and custom_vmap refuses that).
    # Traced once per batch size and track shape: JAX's trace cache hands the
    # traced scan to every later call (an env's reset and step, the trainer's
    # initial state, iteration and evaluation) and `inline` splices its equations
    # into the caller's, so the program, and what it computes, is the one that
    # tracing it anew would give.
    @functools.partial(jax.jit, inline=True)
    def batched(track, x, y, yaw, s_hint, angles):
        return scan_batch(track, x, y, yaw, s_hint, window, chunk, near, angles=angles)

    @jax.custom_jvp
    @jax.custom_batching.custom_vmap
    def op(track, x, y, yaw, s_hint, angles):
        one = [jnp.reshape(a, (1,)) for a in (x, y, yaw, s_hint)]
        return batched(track, *one, angles)[0][0]

    @op.def_vmap
    def op_batched(axis_size, in_batched, track, x, y, yaw, s_hint, angles):
        if in_batched[5]:  # copies of the same constant (a cond batched them)
            angles = angles[0]
        kw = dict(angles=angles)
        if any(jax.tree.leaves(in_batched[0])):  # a batch of tracks: per car
            fn = jax.vmap(lambda *a: scan_batch(*a, window, chunk, near, **kw)[0][0])
            args = [
                a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))
                for a, b in zip((x, y, yaw, s_hint), in_batched[1:5], strict=True)
            ]
            tracks = jax.tree.map(
                lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape),
                track,
                in_batched[0],
            )
            one = [a[:, None] for a in args]
            return fn(tracks, *one), True
        args = [
            a if b else jnp.broadcast_to(a, (axis_size,))
            for a, b in zip((x, y, yaw, s_hint), in_batched[1:5], strict=True)
        ]
        return batched(track, *args, angles)[0], True

    @op.defjvp
    def op_jvp(primals, tangents):
        def brute(track, x, y, yaw, s_hint, angles):
            return _brute_rays(track, x, y, *_directions(yaw, angles), s_hint, window)

        return op(*primals), jax.jvp(brute, primals, tangents)[1]

    return op


def scan(
    track: Track,
    x,
    y,
    yaw,
    s_hint,
    window: int = WINDOW,
    chunk: int = 32,
    near: int = NEAR,
):
    """Distances from the CG to the first road edge along the 17 lidar rays.

    For one car; `jax.vmap` it over cars: under vmap it runs as one batched scan
    (`scan_batch`: the fast pass, then the box method and the brute force for the
    rays the fast pass cannot certify), so every ray reads the first crossing with
    the edge segments within ``window`` of the car (module doc). Rays from -90 deg
    (right) to +90 deg (left) relative to ``yaw`` every 11.25 deg. Differentiable:
    derivatives come from a brute-force scan of the window (far dearer than the scan
    itself; nothing in training differentiates the lidar).

    Args:
        track: the track.
        x, y: [m] the CG's position (scalars).
        yaw: [rad] the car's heading, CCW from +x.
        s_hint: [m] the car's arc length, e.g. from `track.project`.
        window: [-] static half width, in samples of arc around the car's (metres
            at the loaders' default 1 m spacing), of the edges a ray can meet.
        chunk: [-] static number of edge segments per box.
        near: [-] static number of chunks to either side of the car's in the fast
            pass.

    Returns:
        [17] float32 distances [m], capped at 300.
    """
    angles = jnp.asarray(RAY_ANGLES, jnp.float32)
    op = _scan_op(int(window), int(chunk), int(near))
    return op(track, x, y, yaw, s_hint, angles)
