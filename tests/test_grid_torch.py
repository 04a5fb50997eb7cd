"""The torch side of the grids (learner.grids): compact form on a device, bit-exact, and motor-space reads."""

import numpy as np
import pytest
import torch

from jsonwalker.bodies import grid_sparse as npgrid
from jsonwalker.bodies.walker import JSONWalker
from jsonwalker.learner import grids

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _batch(seed=0, shape=(6, 20, 24, 24)):
    rng = np.random.default_rng(seed)
    g = np.zeros(shape, np.float32)
    flat = g.reshape(shape[0], -1)
    for b in range(2, shape[0]):  # grids 0 and 1 stay empty
        idx = rng.choice(flat.shape[1], rng.integers(1, min(150, flat.shape[1] - 3)), replace=False)
        flat[b, idx] = rng.normal(size=idx.size)
    flat[2, [0, 1, 2]] = [-0.0, 0.0, 2.0]  # negative zero, exact zero, a value
    flat[3, -1] = np.nan
    return g


def _bits(t):
    t = t.detach().cpu().contiguous()
    return t.view({2: torch.int16, 4: torch.int32, 8: torch.int64}[t.element_size()])


@pytest.mark.parametrize("device", DEVICES)
def test_torch_round_trip_is_bit_exact_and_matches_numpy(device):
    g = _batch()
    t = torch.from_numpy(g).to(device)
    s = grids.to_sparse(t)
    assert s.index.dtype == torch.int16 and s.index.device.type == device and s.shape == (20, 24, 24)
    ref = npgrid.to_sparse(g)
    for a, b in zip(s[:3], ref[:3]):
        np.testing.assert_array_equal(a.cpu().numpy(), b)
    back = grids.densify(s)
    assert back.device.type == device and back.shape == t.shape
    assert torch.equal(_bits(back), _bits(t))
    # numpy sparse (a fragment's) straight onto the device, padded to a fixed width, with leading T x N dims
    wide = npgrid.to_sparse(g.reshape(2, 3, 20, 24, 24), width=300)
    dense = grids.densify(wide, device=device)
    assert dense.device.type == device and dense.shape == (2, 3, 20, 24, 24)
    assert torch.equal(_bits(dense), _bits(torch.from_numpy(g).reshape(2, 3, 20, 24, 24)))
    # and the other way: torch's compact form densified by numpy
    s300 = grids.to_sparse(t, width=300)
    as_numpy = npgrid.SparseGrids(*(a.cpu().numpy() for a in s300[:3]), s300.shape)
    np.testing.assert_array_equal(npgrid.densify(as_numpy).view(np.uint32), g.view(np.uint32))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16, torch.bfloat16])
def test_torch_round_trip_other_dtypes(dtype):
    t = torch.from_numpy(_batch(1, (4, 2, 5, 7))).to(dtype)
    s = grids.to_sparse(t)
    assert s.values.dtype == dtype
    assert torch.equal(_bits(grids.densify(s)), _bits(t))
    empty = grids.to_sparse(torch.zeros(4, 2, 3, 3))
    assert empty.index.shape == (4, 0) and not grids.densify(empty).any()
    with pytest.raises(ValueError, match="width"):
        grids.to_sparse(t, width=1)


def test_motor_reads_match_the_env_motor_cells():
    env = JSONWalker(body="dog", obs_mode="grid", pad_action=10)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    batch = [obs] + [env.step(rng.uniform(-1, 1, 10).astype(np.float32))[0] for _ in range(4)]
    cells = torch.as_tensor(np.stack([o["motor_cells"] for o in batch]))
    mask = torch.as_tensor(np.stack([o["motor_mask"] for o in batch]))
    q, h, w = env.grid_spec.motor_shape
    out = torch.randn(len(batch), q, h, w)
    got = grids.gather_motors(out, cells)
    expect = torch.stack([out[b][tuple(cells[b].T.long())] for b in range(len(batch))])
    assert got.shape == (5, 10) and torch.equal(got, expect)
    value = grids.motor_value(out, cells, mask)
    m = mask.bool()
    assert torch.allclose(value, torch.stack([expect[b][m[b]].mean() for b in range(len(batch))]))
    assert torch.equal(grids.motor_index(cells, (q, h, w)), (cells[..., 0] * h + cells[..., 1]) * w + cells[..., 2])
    assert torch.allclose(grids.motor_value(out, cells), expect.mean(-1))
