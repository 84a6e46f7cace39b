"""A small ray caster for synthetic BEHAVIOR episodes: a floor plane, axis-aligned boxes and
spheres, Lambert shading, optionally a fine texture fixed on the surfaces. Writes linear depth
(distance along the optical axis, what ``depth_linear`` holds), rgb and the instance id of every
pixel of a pinhole camera."""

from typing import Optional, Sequence

import warp as wp

from ..kernels.sampling import mix32

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

FAR = wp.constant(1.0e9)
# the texture's cell key: the cell's coordinates by three primes (then the sampling draws' mix32)
P1 = wp.constant(wp.uint32(73856093))
P2 = wp.constant(wp.uint32(19349663))
P3 = wp.constant(wp.uint32(83492791))
# the lattice's offset, in cells: the scene's faces lie on a 5-mm grid, so an unshifted lattice
# would put them on cell boundaries, where float error flips a face's cell from pixel to pixel
CELL_SHIFT = wp.constant(0.37)


@wp.func
def hit_box(o: wp.vec3, d: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> wp.vec4:
    # slab test; returns (t, nx, ny, nz), t = FAR when missed
    t0 = wp.float32(-FAR)
    t1 = wp.float32(FAR)
    n = wp.vec3(0.0)
    for a in range(3):
        if wp.abs(d[a]) < wp.float32(1.0e-12):
            if o[a] < lo[a] or o[a] > hi[a]:
                t0 = wp.float32(FAR)
        else:
            ta = (lo[a] - o[a]) / d[a]
            tb = (hi[a] - o[a]) / d[a]
            s = wp.float32(-1.0)
            if ta > tb:
                tmp = ta
                ta = tb
                tb = tmp
                s = wp.float32(1.0)
            if ta > t0:
                t0 = ta
                n = wp.vec3(0.0)
                n[a] = s
            t1 = wp.min(t1, tb)
    if t0 > t1 or t1 <= wp.float32(1.0e-6) or t0 <= wp.float32(1.0e-6):
        return wp.vec4(FAR, 0.0, 0.0, 0.0)
    return wp.vec4(t0, n[0], n[1], n[2])


@wp.func
def hit_sphere(o: wp.vec3, d: wp.vec3, c: wp.vec3, r: wp.float32) -> wp.vec4:
    oc = o - c
    a = wp.dot(d, d)
    b = wp.dot(oc, d)
    cc = wp.dot(oc, oc) - r * r
    disc = b * b - a * cc
    if disc < wp.float32(0.0):
        return wp.vec4(FAR, 0.0, 0.0, 0.0)
    t = (-b - wp.sqrt(disc)) / a
    if t <= wp.float32(1.0e-6):
        return wp.vec4(FAR, 0.0, 0.0, 0.0)
    n = wp.normalize(o + t * d - c)
    return wp.vec4(t, n[0], n[1], n[2])


@wp.func
def cell_value(p: wp.vec3, scale: wp.float32) -> wp.float32:
    # a value in [-0.5, 0.5) for p's cell of a lattice of 1 / scale metres (a hash of the cell)
    x = wp.uint32(int(wp.floor(p[0] * scale + CELL_SHIFT))) * P1
    x = x ^ (wp.uint32(int(wp.floor(p[1] * scale + CELL_SHIFT))) * P2)
    x = mix32(x ^ (wp.uint32(int(wp.floor(p[2] * scale + CELL_SHIFT))) * P3))
    return wp.float32(x >> wp.uint32(8)) / wp.float32(16777216.0) - wp.float32(0.5)


@wp.func
def texture(p: wp.vec3) -> wp.float32:
    # 2-cm and 5-mm cells fixed on the surfaces, as a rendered scene's textures are: a moving
    # camera's rgb frames then carry residuals to decode, where flat colours leave almost none
    return cell_value(p, wp.float32(50.0)) + wp.float32(0.5) * cell_value(p, wp.float32(200.0))


@wp.kernel
def render_kernel(
    # inputs
    rot: wp.array(dtype=wp.mat33),  # per frame: base-from-optical rotation times inv(K)
    pos: wp.array(dtype=wp.vec3),
    box_lo: wp.array(dtype=wp.vec3),
    box_hi: wp.array(dtype=wp.vec3),
    box_color: wp.array(dtype=wp.vec3),
    box_id: wp.array(dtype=wp.int32),
    sph_center: wp.array(dtype=wp.vec3),
    sph_radius: wp.array(dtype=wp.float32),
    sph_color: wp.array(dtype=wp.vec3),
    sph_id: wp.array(dtype=wp.int32),
    floor_id: int,
    far_depth: wp.float32,
    detail: wp.float32,  # the texture's amplitude (0: flat colours)
    # outputs
    depth: wp.array3d(dtype=wp.float32),
    rgb: wp.array4d(dtype=wp.uint8),
    ids: wp.array3d(dtype=wp.int32),
):
    f, v, u = wp.tid()
    o = pos[f]
    # the ray's optical-axis component is 1, so the hit parameter t is the linear depth
    d = rot[f] @ wp.vec3(wp.float32(u), wp.float32(v), wp.float32(1.0))
    best = wp.vec4(FAR, 0.0, 0.0, 0.0)
    color = wp.vec3(0.0)
    hit_id = int(0)
    # floor z = 0 with a checker texture
    if d[2] < wp.float32(0.0) and o[2] > wp.float32(0.0):
        t = -o[2] / d[2]
        if t < best[0]:
            p = o + t * d
            best = wp.vec4(t, 0.0, 0.0, 1.0)
            check = (int(wp.floor(p[0] * wp.float32(4.0))) + int(wp.floor(p[1] * wp.float32(4.0)))) % 2
            color = wp.where(check == 0, wp.vec3(0.55, 0.5, 0.45), wp.vec3(0.35, 0.32, 0.3))
            hit_id = floor_id
    for k in range(box_lo.shape[0]):
        h = hit_box(o, d, box_lo[k], box_hi[k])
        if h[0] < best[0]:
            best = h
            color = box_color[k]
            hit_id = box_id[k]
    for k in range(sph_center.shape[0]):
        h = hit_sphere(o, d, sph_center[k], sph_radius[k])
        if h[0] < best[0]:
            best = h
            color = sph_color[k]
            hit_id = sph_id[k]
    if best[0] >= FAR:
        depth[f, v, u] = far_depth
        ids[f, v, u] = 0
        for c in range(3):
            rgb[f, v, u, c] = wp.uint8(200)
        return
    n = wp.vec3(best[1], best[2], best[3])
    light = wp.normalize(wp.vec3(0.3, 0.2, 1.0))
    shade = wp.float32(0.35) + wp.float32(0.65) * wp.abs(wp.dot(n, light))
    if detail > wp.float32(0.0):
        shade = shade * (wp.float32(1.0) + detail * texture(o + best[0] * d))
    depth[f, v, u] = best[0]
    ids[f, v, u] = hit_id
    for c in range(3):
        rgb[f, v, u, c] = wp.uint8(wp.clamp(int(color[c] * shade * wp.float32(255.0)), 0, 255))


def launch_render(rot: wp.array, pos: wp.array, boxes: Sequence[wp.array], spheres: Sequence[wp.array], floor_id: int,
                  far_depth: float, depth: wp.array, rgb: wp.array, ids: wp.array, device: wp.DeviceLike,
                  stream: Optional[wp.Stream] = None, detail: float = 0.0) -> None:
    """rot (F,) mat33 = R_base_optical @ inv(K), pos (F,) vec3; boxes = (lo, hi, color, id) and
    spheres = (center, radius, color, id) arrays; outputs depth (F, H, W) float32, rgb
    (F, H, W, 3) uint8, ids (F, H, W) int32. ``detail``: the surfaces' texture amplitude (0:
    flat colours; the shading is scaled by 1 + detail * t, t in [-0.75, 0.75))."""
    wp.launch(render_kernel, dim=depth.shape,
              inputs=[rot, pos, *boxes, *spheres, int(floor_id), float(far_depth), float(detail)],
              outputs=[depth, rgb, ids],
              device=device, stream=stream, block_dim=BLOCK_DIM)
