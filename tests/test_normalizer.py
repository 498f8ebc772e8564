import numpy as np
import pytest
import torch

from workers.algos.normalizer import RunningMeanStd


@pytest.mark.parametrize("chunks", [[100], [1, 99], [30, 30, 40], [7] * 14 + [2]])
def test_batched_updates_equal_statistics_of_everything(chunks: list[int]) -> None:
    data = np.random.default_rng(0).normal(loc=[3.0, -2.0, 0.0], scale=[1.0, 5.0, 0.1], size=(100, 3))
    rms = RunningMeanStd(3, epsilon=0.0)
    start = 0
    for size in chunks:
        rms.update(data[start : start + size])
        start += size
    np.testing.assert_allclose(rms.mean, data.mean(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rms.var, data.var(axis=0), rtol=1e-10)
    assert rms.count == 100
    assert rms.mean.dtype == rms.var.dtype == np.float64


def test_default_prior_is_negligible() -> None:
    data = np.random.default_rng(1).normal(size=(50, 2))
    rms = RunningMeanStd(2)
    rms.update(data)
    np.testing.assert_allclose(rms.mean, data.mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(rms.var, data.var(axis=0), atol=1e-5)


def test_normalize_standardises_and_clips_at_5() -> None:
    rms = RunningMeanStd(1, epsilon=0.0)
    rms.update(np.array([[-1.0], [3.0]]))  # mean 1, var 4
    obs = np.array([[1.0], [3.0], [-2.0], [100.0], [-100.0]])
    expected = np.array([[0.0], [1.0], [-1.5], [5.0], [-5.0]])
    np.testing.assert_allclose(rms.normalize(obs), expected, rtol=1e-8)
    out = np.empty_like(obs)
    assert rms.normalize(obs, out=out) is out
    np.testing.assert_allclose(out, expected, rtol=1e-8)
    np.testing.assert_allclose(rms.normalize(obs, clip=1.0)[:, 0], [0.0, 1.0, -1.0, 1.0, -1.0], rtol=1e-8)


def test_constant_feature_does_not_divide_by_zero() -> None:
    rms = RunningMeanStd(1, epsilon=0.0)
    rms.update(np.ones((10, 1)))
    assert np.isfinite(rms.normalize(np.array([[1.0], [2.0]]))).all()


def test_tensor_roundtrip_is_exact() -> None:
    rms = RunningMeanStd(4)
    rms.update(np.random.default_rng(2).normal(size=(33, 4)))
    tensors = rms.state_tensors()
    assert all(t.dtype == torch.float64 for t in tensors.values())
    restored = RunningMeanStd.from_tensors(tensors)
    assert np.array_equal(restored.mean, rms.mean)
    assert np.array_equal(restored.var, rms.var)
    assert restored.count == rms.count
    tensors["mean"].add_(1.0)  # the snapshot's tensors do not alias the live statistics
    assert np.array_equal(RunningMeanStd.from_tensors(rms.state_tensors()).mean, rms.mean)
