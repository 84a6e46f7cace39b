"""Independent float64 numpy oracles, written from the semantics in SPEC.md and the seed's
documentation (not from warp-obs code)."""

import numpy as np


def quat2mat(q):
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(n > 1e-15, q / np.where(n > 0, n, 1.0), np.array([0.0, 0.0, 0.0, 1.0]))
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def euler2mat(e):
    e = np.asarray(e, dtype=np.float64)
    r, p, y = np.moveaxis(e, -1, 0)
    one, zero = np.ones_like(r), np.zeros_like(r)

    def m(rows):
        return np.stack([np.stack(row, -1) for row in rows], -2)

    Rx = m([[one, zero, zero], [zero, np.cos(r), -np.sin(r)], [zero, np.sin(r), np.cos(r)]])
    Ry = m([[np.cos(p), zero, np.sin(p)], [zero, one, zero], [-np.sin(p), zero, np.cos(p)]])
    Rz = m([[np.cos(y), -np.sin(y), zero], [np.sin(y), np.cos(y), zero], [zero, zero, one]])
    return Rz @ Ry @ Rx


def depth_to_pcd(depth, pose, K):
    """depth (..., H, W), pose (..., 7), K (3, 3) -> (..., H, W, 3) float64."""
    depth = np.asarray(depth, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    H, W = depth.shape[-2:]
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)  # (H, W, 3)
    rays = pix @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    with np.errstate(invalid="ignore"):
        cam = depth[..., None] * rays  # (..., H, W, 3)
        R = quat2mat(pose[..., 3:]) @ np.diag([1.0, -1.0, -1.0])  # (..., 3, 3)
        pts = np.einsum("...ij,...hwj->...hwi", R, cam) + pose[..., None, None, :3]
    return pts


def crop(points, rgb01, bounds):
    """points (..., N, 3), rgb01 (..., N, 3) -> (..., N, 6) with out-of-box rows zeroed."""
    lo = np.array(bounds[0::2])
    hi = np.array(bounds[1::2])
    with np.errstate(invalid="ignore"):
        inside = np.all((points >= lo) & (points <= hi), axis=-1)
    out = np.concatenate([rgb01, points], -1)
    out[~inside] = 0.0
    return out, inside


def near_bounds(points, bounds, tol):
    """True where a point is within tol of a crop plane (float32 may decide it either way)."""
    lo = np.array(bounds[0::2])
    hi = np.array(bounds[1::2])
    with np.errstate(invalid="ignore"):
        d = np.minimum(np.abs(points - lo), np.abs(points - hi))
    return np.any(d < tol, axis=-1)


def fused_cloud(cams, poses, bounds):
    """cams: list of (depth (F,H,W), rgb (F,H,W,C), K) or ('pcd', (F,M,6)); poses (F, 7*n)."""
    parts = []
    for i, cam in enumerate(cams):
        if isinstance(cam[0], str):
            pcd = np.asarray(cam[1], dtype=np.float64)
            parts.append((pcd[..., 3:6], pcd[..., 0:3] / 255.0))
        else:
            depth, rgb, K = cam
            pts = depth_to_pcd(depth, poses[..., 7 * i: 7 * i + 7], K)
            F = pts.shape[0]
            parts.append((pts.reshape(F, -1, 3), np.asarray(rgb, np.float64)[..., :3].reshape(F, -1, 3) / 255.0))
    points = np.concatenate([p for p, _ in parts], -2)
    colors = np.concatenate([c for _, c in parts], -2)
    out, inside = crop(points, colors, bounds)
    return out, points


def quantize(depth, min_depth, max_depth, shift, bits):
    qmax = 2**bits - 1
    with np.errstate(invalid="ignore", divide="ignore"):
        x = (np.log(np.asarray(depth, np.float64) + shift) - np.log(min_depth + shift)) / (
            np.log(max_depth + shift) - np.log(min_depth + shift)) * qmax
    x = np.nan_to_num(x, nan=0.0, posinf=qmax, neginf=0.0)
    return np.clip(np.round(x), 0, qmax), x


def dequantize(codes, min_depth, max_depth, shift, bits):
    qmax = 2**bits - 1
    lmin, lmax = np.log(min_depth + shift), np.log(max_depth + shift)
    d = np.exp(np.asarray(codes, np.float64) / qmax * (lmax - lmin) + lmin) - shift
    return np.clip(d, min_depth, max_depth)


# ---- segmentation -----------------------------------------------------------------------

def md5_class_id(name):
    import hashlib

    return int(hashlib.md5(name.encode()).hexdigest(), 16) % 2**31


def yuv_palette(n):
    """The seed's nested loops, literally as documented."""
    k = int(np.ceil(n ** (1 / 3)))
    out = []
    for y in np.linspace(16, 235, k):
        for u in np.linspace(16, 240, k):
            for v in np.linspace(16, 240, k):
                out.append([y, u, v])
                if len(out) >= n:
                    return np.array(out, dtype=np.uint8)
    return np.array(out[:n], dtype=np.uint8)


def instance_seg(obs, mapping, unique):
    """Merged instance ids, objects numbered 2.. in sorted object-name order."""
    unique = set(unique)
    names = {k: v.split("/")[3] for k, v in mapping.items() if k in unique and k not in (0, 1)}
    order = sorted(set(names.values()))
    number = {n: i + 2 for i, n in enumerate(order)}
    out = np.full(obs.shape, -1, dtype=np.int64)
    for i in unique:
        out[obs == i] = 0 if i == 0 else 1 if i == 1 else number[names[i]]
    return out, {0: "background", 1: "unlabelled", **{v: k for k, v in number.items()}}


def semantic_seg(obs, mapping, unique, is_instance_id=True):
    unique = set(unique)
    out = np.full(obs.shape, -1, dtype=np.int64)
    for k, v in mapping.items():
        if k not in unique or k in (0, 1):
            continue
        name = v.split("/")[3] if is_instance_id else v
        # category_model_id -> category (drop the last two "_" fields)
        parts = name.split("_")
        cls = "agent" if "robot" in name else "_".join(parts[:max(1, len(parts) - 2)])
        out[obs == k] = md5_class_id(cls)
    return out


def bboxes(obs, mapping, unique):
    unique = set(unique)
    res = []
    for frame in obs:
        boxes = []
        for k in mapping:
            if k not in unique:
                continue
            ys, xs = np.nonzero(frame == k)
            if len(ys):
                boxes.append((xs.min(), ys.min(), xs.max(), ys.max(), k))
        res.append(boxes)
    return res


def nearest_palette(rgb, palette, ids):
    d = ((rgb[..., None, :3].astype(np.int64) - palette.astype(np.int64)) ** 2).sum(-1)
    return np.asarray(ids)[d.argmin(-1)]


# ---- farthest point sampling --------------------------------------------------------------

def fps_check(xyz, idx, rtol=1e-6):
    """Walk the plain greedy FPS in float64 along ``idx``: every pick must be (to rtol) a point
    of largest distance to those chosen before it, never an already chosen one while unchosen
    remain. Returns (number of steps where idx took exactly the float64 argmax (lowest index on
    ties), the chosen points' min-distance sequence)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    N = len(xyz)
    d = np.full(N, np.inf)
    chosen = np.zeros(N, dtype=bool)
    exact = 0
    seq = []
    for step, j in enumerate(np.asarray(idx)):
        cand = np.where(chosen, -1.0, d)
        best = cand.max()
        if step > 0:
            assert not chosen[j] or best < 0, f"step {step}: index {j} chosen twice"
            assert cand[j] >= best * (1 - rtol) - 1e-12, f"step {step}: pick {j} at {cand[j]} < max {best}"
        exact += int(j == int(np.argmax(cand)))
        seq.append(cand[j])
        chosen[j] = True
        d = np.minimum(d, ((xyz - xyz[j]) ** 2).sum(-1))
    return exact, np.array(seq)


# ---- seeded sampling without replacement (kernels/sampling.py's hash, written again) -----

_MASK = np.uint64(0xFFFFFFFF)


def _mix32(x):
    # lowbias32 on uint64 arrays holding 32-bit values
    x = x ^ (x >> np.uint64(16))
    x = (x * np.uint64(0x7FEB352D)) & _MASK
    x = x ^ (x >> np.uint64(15))
    x = (x * np.uint64(0x846CA68B)) & _MASK
    return x ^ (x >> np.uint64(16))


def sample_keys(B, N, seed):
    """(B, N) uint64: r_j of every point j of cloud b, the 31-bit hash of (seed, stream 3,
    cloud b, counter j)."""
    j = np.arange(N, dtype=np.uint64)
    out = np.empty((B, N), dtype=np.uint64)
    for b in range(B):
        cloud = _mix32(np.uint64(seed) ^ _mix32((np.uint64(3) + np.uint64(0x9E3779B9) * np.uint64(b + 1)) & _MASK))
        out[b] = _mix32((cloud + j * np.uint64(0x85EBCA6B)) & _MASK) >> np.uint64(1)
    return out


def sample_without_replacement(B, N, k, seed):
    """(B, k): per cloud b, the indices j of the k smallest keys (r_j, j), in key order."""
    j = np.arange(N)
    return np.stack([np.lexsort((j, r))[:k] for r in sample_keys(B, N, seed)]).reshape(B, k).astype(np.int64)


def pad_indices(B, N, k, seed):
    """(B, k) for N <= k: 0..N-1, then for slot i >= N the draw floor(h * N / 2**32), h the
    32-bit hash of (seed, stream 2, cloud b, counter i)."""
    out = np.empty((B, k), dtype=np.int64)
    i = np.arange(k, dtype=np.uint64)
    for b in range(B):
        cloud = _mix32(np.uint64(seed) ^ _mix32((np.uint64(2) + np.uint64(0x9E3779B9) * np.uint64(b + 1)) & _MASK))
        h = _mix32((cloud + i * np.uint64(0x85EBCA6B)) & _MASK)
        out[b] = np.where(i < N, i, (h * np.uint64(N)) >> np.uint64(32)).astype(np.int64)
    return out


def texture(p):
    """The synthetic scene's surface texture at points p (..., 3) float64 metres: a hashed
    2-cm lattice plus half a 5-mm one, each cell's value in [-0.5, 0.5) (demo/render_kernels.py)."""
    def cell(scale):
        c = (np.floor(p * scale + 0.37).astype(np.int64) & 0xFFFFFFFF).astype(np.uint64)
        x = (c[..., 0] * np.uint64(73856093)) & _MASK
        x = x ^ ((c[..., 1] * np.uint64(19349663)) & _MASK)
        x = x ^ ((c[..., 2] * np.uint64(83492791)) & _MASK)
        return (_mix32(x) >> np.uint64(8)).astype(np.float64) / 16777216.0 - 0.5

    return cell(50.0) + 0.5 * cell(200.0)
