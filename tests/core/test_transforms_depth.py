import numpy as np
import pytest
import torch

import warp_obs as wo
from helpers import random_quats
import oracle


def test_quat2mat_batched(rng):
    q = random_quats(rng, 24).reshape(2, 3, 4, 4)
    got = wo.quat2mat(torch.tensor(q, dtype=torch.float64))
    assert got.shape == (2, 3, 4, 3, 3)
    np.testing.assert_allclose(got.numpy(), oracle.quat2mat(q), atol=1e-12)
    R = got.numpy().reshape(-1, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_euler2mat_matches_oracle_and_seed_flip(rng):
    e = rng.uniform(-np.pi, np.pi, size=(5, 3))
    np.testing.assert_allclose(wo.euler2mat(torch.tensor(e)).numpy(), oracle.euler2mat(e), atol=1e-12)
    flip = wo.euler2mat(torch.tensor([np.pi, 0.0, 0.0], dtype=torch.float64)).numpy()
    np.testing.assert_allclose(flip, np.diag([1.0, -1.0, -1.0]), atol=1e-12)


@pytest.mark.parametrize("bits,min_depth", [(14, 0.0), (16, 0.01)])
def test_quantize_torch_matches_oracle(device, rng, bits, min_depth):
    d = rng.uniform(-0.5, 11.0, size=(3, 31, 17))
    d.reshape(-1)[:7] = [np.nan, np.inf, -np.inf, 0.0, 10.0, -3.5, -4.0]
    got = wo.quantize_depth(torch.tensor(d, device=device), min_depth=min_depth, bits=bits)
    assert got.shape == d.shape and got.device.type == device.type
    want, raw = oracle.quantize(d, min_depth, 10.0, 3.5, bits)
    got = got.cpu().to(torch.int64).numpy() if got.dtype != getattr(torch, "uint16", None) else \
        got.cpu().numpy().astype(np.int64)
    tie = np.abs(raw - np.floor(raw) - 0.5) < 1e-6
    np.testing.assert_array_equal(got[~tie], want[~tie])
    assert got.max() == 2**bits - 1 and len(np.unique(got)) > 100


def test_quantize_numpy_is_seed_formula(rng):
    d = rng.uniform(0.0, 10.0, size=(4, 50)).astype(np.float32)
    got = wo.quantize_depth(d)
    assert got.dtype == np.uint16
    want, _ = oracle.quantize(d, 0.0, 10.0, 3.5, 14)
    assert np.abs(got.astype(np.int64) - want).max() <= 1


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64, torch.int16])
def test_dequantize_torch_matches_oracle(device, rng, dtype):
    codes = rng.integers(-5, 16390, size=(2, 40, 40))
    got = wo.dequantize_depth(torch.tensor(codes, device=device).to(dtype))
    assert got.dtype == torch.float32 and got.shape == codes.shape
    want = oracle.dequantize(codes, 0.0, 10.0, 3.5, 14)
    np.testing.assert_allclose(got.cpu().numpy(), want, rtol=2e-7, atol=1e-7)
    np.testing.assert_allclose(wo.dequantize_depth(codes), want, rtol=1e-12)


def test_roundtrip_error_bound(device, rng):
    d = rng.uniform(0.0, 10.0, size=10000)
    back = wo.dequantize_depth(wo.quantize_depth(torch.tensor(d, dtype=torch.float32, device=device)))
    err = np.abs(back.cpu().numpy() - d)
    # half a code step of the log scale at 10 m: (13.5) * ln(13.5/3.5) / 16383 / 2
    assert err.max() < 13.5 * np.log(13.5 / 3.5) / 16383 / 2 * 1.01


def test_depth_bad_args():
    with pytest.raises(ValueError, match="bits"):
        wo.quantize_depth(np.ones(3), bits=17)
    with pytest.raises(TypeError, match="quantized_depth"):
        wo.dequantize_depth(torch.ones(3))
    with pytest.raises(TypeError, match="depth"):
        wo.quantize_depth(torch.ones(3, dtype=torch.int32))
