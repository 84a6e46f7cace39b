"""quantize_depth / dequantize_depth: numpy in, numpy out (as the seed); torch in, torch out
through a Warp kernel on the tensor's device."""

from __future__ import annotations

from typing import Union

import numpy as np
import torch

from . import _torch as tb
from .constants import DEPTH_BITS, DEPTH_SHIFT, MAX_DEPTH, MIN_DEPTH
from .kernels import depth as kdepth

ArrayLike = Union[np.ndarray, torch.Tensor]  # numpy in, numpy out; torch in, torch out

_DEPTH_IN = (torch.float32, torch.float64, torch.float16)


def _params(min_depth, max_depth, shift, bits):
    if int(bits) != bits or not 1 <= int(bits) <= 16:
        raise ValueError(f"bits: expected an integer in [1, 16], got {bits}")
    if not max_depth > min_depth:
        raise ValueError(f"max_depth: expected > min_depth ({min_depth}), got {max_depth}")
    if not min_depth + shift > 0:
        raise ValueError(f"shift: expected min_depth + shift > 0, got {min_depth} + {shift}")
    qmax = (1 << int(bits)) - 1
    return qmax, float(np.log(min_depth + shift)), float(np.log(max_depth + shift))


def _np_log_bounds(min_depth, max_depth, shift):
    return np.log(min_depth + shift), np.log(max_depth + shift)


def quantize_depth(depth: ArrayLike, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH,
                   shift: float = DEPTH_SHIFT, bits: int = DEPTH_BITS) -> ArrayLike:
    """Log-quantize metric depth to ``bits``-bit codes (0 .. 2**bits - 1).

    Parameters
    ----------
    depth : np.ndarray or torch.Tensor, any shape, floating
        Depth in metres.
    min_depth, max_depth, shift : float
        Range quantized and the shift that keeps the log finite at 0.
    bits : int
        14 for the 2025 challenge data (the seed), 16 for later OmniGibson releases.

    Returns
    -------
    np.ndarray uint16 for numpy input (the seed's expression with its numpy-scalar bounds, so
    float32 depth is computed in float64 under NumPy 2, as the seed does); torch.Tensor for
    tensor input, same shape and device, uint16 when this torch has it (else int32), computed
    in float64 by a Warp kernel. Depth below ``min_depth`` and
    NaN give code 0; depth above ``max_depth`` and +inf give the top code.
    """
    qmax, log_min, log_max = _params(min_depth, max_depth, shift, bits)
    if not isinstance(depth, torch.Tensor):
        depth = np.asarray(depth)
        # the seed's bounds are numpy scalars (np.log of a float: float64), which under NumPy 2
        # promote float32 depth to float64 arithmetic; Python floats would keep it float32
        log_min, log_max = _np_log_bounds(min_depth, max_depth, shift)
        log_depth = np.log(depth + shift)
        log_norm = (log_depth - log_min) / (log_max - log_min)
        return np.clip(np.nan_to_num((log_norm * qmax).round(), nan=0.0), 0, qmax).astype(np.uint16)

    tb.check_tensor("depth", depth, dtypes=_DEPTH_IN)
    flat = depth.reshape(-1)
    out_dtype = torch.uint16 if hasattr(torch, "uint16") else torch.int32
    codes = torch.empty(flat.shape, dtype=out_dtype, device=depth.device)
    if flat.numel():
        kdepth.launch_quantize(
            tb.as_warp(flat, name="depth"), log_min, log_max, shift, qmax, tb.as_warp(codes, name="codes"),
            tb.wp_device(depth.device), tb.wp_stream(depth.device),
        )
    return codes.reshape(depth.shape)


def dequantize_depth(quantized_depth: ArrayLike, min_depth: float = MIN_DEPTH, max_depth: float = MAX_DEPTH,
                     shift: float = DEPTH_SHIFT, bits: int = DEPTH_BITS) -> ArrayLike:
    """Metric depth from ``bits``-bit log codes, clipped to [min_depth, max_depth].

    Parameters
    ----------
    quantized_depth : np.ndarray or torch.Tensor, any shape, integer
    min_depth, max_depth, shift, bits : as in ``quantize_depth``

    Returns
    -------
    np.ndarray float64 for numpy input (as the seed); torch.Tensor float32 for tensor input,
    computed in float64 by a Warp kernel, same shape and device.
    """
    qmax, log_min, log_max = _params(min_depth, max_depth, shift, bits)
    if not isinstance(quantized_depth, torch.Tensor):
        log_min, log_max = _np_log_bounds(min_depth, max_depth, shift)
        log_norm = np.asarray(quantized_depth) / qmax
        return np.clip(np.exp(log_norm * (log_max - log_min) + log_min) - shift, min_depth, max_depth)

    q = quantized_depth
    tb.check_tensor("quantized_depth", q, integer=True)
    if q.dtype not in tb._TORCH_TO_WARP or tb.warp_dtype(q) not in kdepth.CODE_IN_DTYPES:
        q = q.to(torch.int32)
    flat = q.reshape(-1)
    depth = torch.empty(flat.shape, dtype=torch.float32, device=q.device)
    if flat.numel():
        kdepth.launch_dequantize(
            tb.as_warp(flat, name="quantized_depth"), log_min, log_max, shift, qmax, min_depth, max_depth,
            tb.as_warp(depth, name="depth"), tb.wp_device(q.device), tb.wp_stream(q.device),
        )
    return depth.reshape(q.shape)
