"""Running observation normalisation (``torchrl_vlearn.modules.observation_norm``)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings, strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl_vlearn.modules import NormalizedObservation, RunningObservationNorm


@settings(max_examples=50, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 40), min_size=1, max_size=6),
    seed=st.integers(0, 2**16),
    offset=st.floats(-1e3, 1e3),
)
def test_merged_batches_give_the_statistics_of_their_concatenation(sizes, seed, offset):
    gen = torch.Generator().manual_seed(seed)
    batches = [
        offset + torch.randn(n, 3, generator=gen, dtype=torch.float64) * (i + 1)
        for i, n in enumerate(sizes)
    ]
    norm = RunningObservationNorm(3)
    for batch in batches:
        norm.update(batch)
    every = torch.cat(batches)
    assert norm.count == every.shape[0]
    torch.testing.assert_close(norm.loc, every.mean(0))
    torch.testing.assert_close(norm.var, every.var(0, unbiased=False))


def test_identity_before_the_first_update():
    x = torch.tensor([[0.5, -2.0]])
    torch.testing.assert_close(RunningObservationNorm(2)(x), x)


def test_normalised_batch_has_zero_mean_unit_variance_and_keeps_dtype():
    x = 5.0 + 3.0 * torch.randn(1000, 4)
    norm = RunningObservationNorm(4)
    norm.update(x)
    y = norm(x)
    assert y.dtype == torch.float32
    torch.testing.assert_close(y.mean(0), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        y.std(0, unbiased=False), torch.ones(4), atol=1e-4, rtol=0
    )


def test_constant_feature_maps_to_zero_not_nan():
    norm = RunningObservationNorm(2)
    norm.update(torch.tensor([[1.0, 7.0], [2.0, 7.0]]))
    y = norm(torch.tensor([[1.5, 7.0]]))
    assert torch.isfinite(y).all() and y[0, 1] == 0


def test_outliers_are_clipped():
    norm = RunningObservationNorm(1, clip=5.0)
    norm.update(torch.tensor([[0.0], [1.0]]))
    assert norm(torch.tensor([[1e6]])).item() == 5.0


def test_update_rejects_a_wrong_feature_shape():
    with pytest.raises(ValueError, match=r"feature shape \(3,\)"):
        RunningObservationNorm(3).update(torch.zeros(4, 5))


def test_update_rejects_non_finite_observations():
    with pytest.raises(ValueError, match="NaN or inf"):
        RunningObservationNorm(1).update(torch.tensor([[float("nan")]]))


def test_statistics_travel_in_the_state_dict():
    norm = RunningObservationNorm(2)
    norm.update(torch.randn(10, 2))
    copy = RunningObservationNorm(2)
    copy.load_state_dict(norm.state_dict())
    x = torch.randn(3, 2)
    torch.testing.assert_close(copy(x), norm(x))


def test_wrapped_module_sees_normalised_inputs_caller_keeps_raw_ones():
    norm = RunningObservationNorm(2)
    norm.update(torch.tensor([[0.0, 10.0], [2.0, 30.0]]))
    seen = {}

    def record(obs):
        seen["obs"] = obs
        return obs.sum(-1, keepdim=True)

    module = NormalizedObservation(
        TensorDictModule(record, ["observation"], ["out"]), norm
    )
    raw = torch.tensor([[2.0, 30.0]])
    td = module(TensorDict(observation=raw.clone(), batch_size=[1]))
    torch.testing.assert_close(seen["obs"], torch.tensor([[1.0, 1.0]]))
    torch.testing.assert_close(td["observation"], raw)
    torch.testing.assert_close(td["out"], torch.tensor([[2.0]]))
