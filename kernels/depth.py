"""Log quantization of metric depth to integer codes and back (BEHAVIOR depth videos).

q = rint(clip((log(d + shift) - log(min + shift)) / (log(max + shift) - log(min + shift)), 0, 1) * qmax)
Both directions compute in float64, so a code is off from the float64 formula only where
the scaled value sits within float64 rounding of a half-integer.
"""

from typing import Any

from typing import Optional

import warp as wp

from . import replay

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

@wp.kernel
def quantize_kernel(
    # inputs
    depth: wp.array(dtype=Any),
    log_min: wp.float64,
    log_range: wp.float64,
    shift: wp.float64,
    qmax: wp.float64,
    # outputs
    codes: wp.array(dtype=Any),
):
    i = wp.tid()
    x = (wp.log(wp.float64(depth[i]) + shift) - log_min) / log_range * qmax
    # clip before rounding; NaN (depth < -shift or NaN) goes to code 0, never to garbage
    q = wp.float64(0.0)
    if x >= qmax:
        q = qmax
    elif x > wp.float64(0.0):
        q = wp.rint(x)
    codes[i] = codes.dtype(q)


@wp.kernel
def dequantize_kernel(
    # inputs
    codes: wp.array(dtype=Any),
    log_min: wp.float64,
    log_range: wp.float64,
    shift: wp.float64,
    qmax: wp.float64,
    min_depth: wp.float64,
    max_depth: wp.float64,
    # outputs
    depth: wp.array(dtype=wp.float32),
):
    i = wp.tid()
    d = wp.exp(wp.float64(codes[i]) / qmax * log_range + log_min) - shift
    depth[i] = wp.float32(wp.clamp(d, min_depth, max_depth))


@wp.kernel
def lookup_kernel(
    # inputs
    codes: wp.array(dtype=Any),
    table: wp.array(dtype=wp.float32),
    # outputs
    values: wp.array(dtype=wp.float32),
):
    i = wp.tid()
    c = wp.clamp(int(codes[i]), 0, table.shape[0] - 1)
    values[i] = table[c]


DEPTH_DTYPES = (wp.float32, wp.float64, wp.float16)
CODE_OUT_DTYPES = (wp.uint16, wp.int32)
CODE_IN_DTYPES = (wp.uint8, wp.int16, wp.uint16, wp.int32, wp.int64)
# the overloads, declared up front and launched as such (a generic launch infers its types)
QUANTIZE = {(d, c): wp.overload(quantize_kernel, {"depth": wp.array(dtype=d), "codes": wp.array(dtype=c)})
            for d in DEPTH_DTYPES for c in CODE_OUT_DTYPES}
DEQUANTIZE = {c: wp.overload(dequantize_kernel, {"codes": wp.array(dtype=c)}) for c in CODE_IN_DTYPES}
LOOKUP = {c: wp.overload(lookup_kernel, {"codes": wp.array(dtype=c)}) for c in CODE_IN_DTYPES}


def _f64(*values):
    return [wp.float64(float(v)) for v in values]


def launch_quantize(depth: wp.array, log_min: float, log_max: float, shift: float, qmax: int, codes: wp.array,
                    device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """depth (N,) float -> codes (N,) integer."""
    replay.launch(
        QUANTIZE[depth.dtype, codes.dtype], dim=depth.shape[0],
        inputs=[depth, *_f64(log_min, float(log_max) - float(log_min), shift, qmax)],
        outputs=[codes], device=device, stream=stream, block_dim=BLOCK_DIM,
    )


def launch_dequantize(codes: wp.array, log_min: float, log_max: float, shift: float, qmax: int, min_depth: float,
                      max_depth: float, depth: wp.array, device: wp.DeviceLike,
                      stream: Optional[wp.Stream] = None) -> None:
    """codes (N,) integer -> depth (N,) float32, clipped to [min_depth, max_depth]."""
    replay.launch(
        DEQUANTIZE[codes.dtype], dim=codes.shape[0],
        inputs=[codes, *_f64(log_min, float(log_max) - float(log_min), shift, qmax, min_depth, max_depth)],
        outputs=[depth], device=device, stream=stream, block_dim=BLOCK_DIM,
    )


def launch_lookup(codes: wp.array, table: wp.array, values: wp.array, device: wp.DeviceLike,
                  stream: Optional[wp.Stream] = None) -> None:
    """values[i] = table[clamp(codes[i])]: decodes video codes with a per-code table."""
    replay.launch(
        LOOKUP[codes.dtype], dim=codes.shape[0], inputs=[codes, table], outputs=[values],
        device=device, stream=stream, block_dim=BLOCK_DIM,
    )
