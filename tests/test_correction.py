"""The steering conventions and the 4-case correction on hand-built inputs."""

import math

import pytest
import torch

from caril_policy.correction import correct_steering
from caril_policy.steering import (
    bin_centers,
    bin_edges,
    choose_steering_scale,
    mirror_bin,
    saturated_share,
    steering_labels,
    steering_scale_from_quantiles,
    steering_to_bin,
    to_action_units,
    to_model_units,
)

N = 11
EDGES = bin_edges(N)
WIDTH = 2 / N


def one_hot_like(k: int, peak: float) -> torch.Tensor:
    """Probability vector with ``peak`` on class k and the rest spread evenly."""
    probs = torch.full((N,), (1 - peak) / (N - 1))
    probs[k] = peak
    return probs


def test_bin_edges_are_the_papers_11_equal_bins():
    assert EDGES.shape == (12,)
    assert EDGES[0] == -1 and EDGES[-1] == 1
    assert torch.allclose(EDGES[1:] - EDGES[:-1], torch.full((11,), WIDTH))
    assert torch.allclose(EDGES[5:7], torch.tensor([-WIDTH / 2, WIDTH / 2]))  # middle bin +-0.091


def test_bins_are_right_closed_with_edge_ties_to_the_lower_bin_and_clipping():
    values = torch.tensor([-1.0, EDGES[1].item(), EDGES[1].item() + 1e-4, 0.0, 1.0, -3.0, 2.5])
    assert steering_to_bin(values, EDGES).tolist() == [0, 0, 1, 5, 10, 0, 10]


def test_every_bin_centre_maps_to_its_own_bin():
    assert steering_to_bin(bin_centers(EDGES), EDGES).tolist() == list(range(N))


def test_flip_mirrors_the_class_away_from_edges():
    values = torch.linspace(-1.2, 1.2, 2001)
    on_edge = torch.isclose(values.abs().unsqueeze(1), EDGES[1:-1].abs(), atol=1e-6).any(dim=1)
    values = values[~on_edge]
    assert torch.equal(steering_to_bin(-values, EDGES), mirror_bin(steering_to_bin(values, EDGES), N))


def test_scale_clips_to_model_units_and_back():
    action = torch.tensor([-0.5, -0.1, 0.0, 0.2, 0.3])
    model = to_model_units(action, 4.0)
    assert torch.allclose(model, torch.tensor([-1.0, -0.4, 0.0, 0.8, 1.0]))
    assert torch.allclose(to_action_units(model, 4.0)[1:4], action[1:4])
    assert steering_labels(action, 4.0, EDGES).tolist() == steering_to_bin(model, EDGES).tolist()


def test_scale_choice_limits_saturation():
    labels = torch.linspace(-0.5, 0.5, 1001)  # |label| uniform on [0, 0.5]
    assert saturated_share(labels, 4.0) == pytest.approx(0.5, abs=0.01)
    scale = choose_steering_scale(labels, max_saturated=0.02)
    assert scale == 2.0  # 3 and 2.5 saturate a third and a fifth of these labels
    assert saturated_share(labels, scale) <= 0.02
    assert choose_steering_scale(torch.tensor([1.0, -1.0]), max_saturated=0.0) == 1.0
    with pytest.raises(ValueError, match="empty"):
        choose_steering_scale(torch.tensor([]))


def test_scale_from_quantiles_keeps_them_inside_the_range():
    assert steering_scale_from_quantiles(-0.2, 0.24) == 4.0  # the paper's scale when it fits
    assert steering_scale_from_quantiles(-0.49, 0.3) == 2.0
    assert steering_scale_from_quantiles(-0.9, 0.95) == 1.0
    assert steering_scale_from_quantiles(-20.0, 25.0) == pytest.approx(0.04)  # actions in other units
    with pytest.raises(ValueError, match="quantiles"):
        steering_scale_from_quantiles(0.0, 0.0)


def test_case1_confident_and_aligned_keeps_regression():
    regression = torch.tensor([bin_centers(EDGES)[4].item(), bin_centers(EDGES)[5].item()])  # bins 4 and 5
    probs = torch.stack([one_hot_like(5, 0.95), one_hot_like(5, 0.95)])
    result = correct_steering(regression, probs, EDGES)
    assert result.case.tolist() == [1, 1]
    assert torch.equal(result.steering, regression)
    assert result.class_bin.tolist() == [5, 5] and result.regression_bin.tolist() == [4, 5]


@pytest.mark.parametrize("mode", ["sampled", "expected"])
def test_case2_confident_but_misaligned_moves_into_the_class_bin(mode):
    regression = torch.tensor([0.0, -0.9])  # bins 5 and 0
    probs = torch.stack([one_hot_like(10, 0.92), one_hot_like(3, 0.99)])
    result = correct_steering(regression, probs, EDGES, mode=mode, generator=torch.Generator().manual_seed(1))
    assert result.case.tolist() == [2, 2]
    assert result.class_bin.tolist() == [10, 3]
    for value, k in zip(result.steering.tolist(), [10, 3], strict=True):
        assert EDGES[k] <= value <= EDGES[k + 1]
    if mode == "expected":
        assert torch.allclose(result.steering, bin_centers(EDGES)[[10, 3]])
    else:
        assert not torch.allclose(result.steering, bin_centers(EDGES)[[10, 3]])


def test_case3_uncertain_high_entropy_keeps_regression():
    probs = torch.full((1, N), 1 / N)  # uniform: confidence 0.09, entropy ln 11 = 2.40
    result = correct_steering(torch.tensor([0.7]), probs, EDGES)
    assert result.case.tolist() == [3]
    assert result.steering.item() == pytest.approx(0.7)
    assert result.entropy.item() == pytest.approx(math.log(N), abs=1e-5)


def test_case4_low_entropy_below_tau_jitters_around_regression():
    probs = torch.zeros(1, N)
    probs[0, 2], probs[0, 3] = 0.6, 0.4  # confidence 0.6, entropy 0.67
    regression = torch.tensor([0.5])
    sampled = correct_steering(regression, probs, EDGES, generator=torch.Generator().manual_seed(0))
    expected = correct_steering(regression, probs, EDGES, mode="expected")
    assert sampled.case.tolist() == expected.case.tolist() == [4]
    assert expected.steering.item() == pytest.approx(0.5)
    sigma = probs.var(correction=0).sqrt().item()
    assert 0 < abs(sampled.steering.item() - 0.5) < 5 * sigma / math.sqrt(10)


def test_case4_sample_mean_has_the_reference_codes_spread():
    probs = one_hot_like(7, 0.7).expand(20000, N)
    result = correct_steering(torch.zeros(20000), probs, EDGES, generator=torch.Generator().manual_seed(0))
    assert (result.case == 4).all()
    sigma = probs[0].var(correction=0).sqrt().item()
    assert result.steering.std().item() == pytest.approx(sigma / math.sqrt(10), rel=0.05)


def test_low_confidence_with_low_entropy_is_case4_not_case3():
    probs = torch.zeros(1, N)
    probs[0, :3] = torch.tensor([0.45, 0.35, 0.20])  # confidence < 0.5 but entropy 1.04 <= 1.5
    assert correct_steering(torch.tensor([0.0]), probs, EDGES).case.tolist() == [4]


def test_threshold_boundaries():
    probs = one_hot_like(5, 0.9)
    assert correct_steering(torch.tensor([0.8]), probs.unsqueeze(0), EDGES, tau=0.9).case.tolist() == [2]
    assert correct_steering(torch.tensor([0.8]), probs.unsqueeze(0), EDGES, tau=0.91).case.tolist() == [4]


def test_probability_ties_go_to_the_lowest_class():
    probs = torch.zeros(1, N)
    probs[0, 8], probs[0, 2] = 0.5, 0.5
    result = correct_steering(torch.tensor([0.0]), probs, EDGES, tau=0.5)
    assert result.class_bin.tolist() == [2]
    assert result.confidence.item() == 0.5


def test_seeded_generator_reproduces_and_different_seeds_differ():
    probs = torch.softmax(torch.randn(64, N, generator=torch.Generator().manual_seed(3)) * 4, dim=1)
    regression = torch.rand(64, generator=torch.Generator().manual_seed(4)) * 2 - 1

    def run(seed):
        return correct_steering(regression, probs, EDGES, tau=0.5, generator=torch.Generator().manual_seed(seed))

    first, again, other = run(7), run(7), run(8)
    assert set(first.case.tolist()) >= {2, 4}
    assert torch.equal(first.steering, again.steering)
    assert not torch.equal(first.steering, other.steering)
    kept = (first.case == 1) | (first.case == 3)
    assert torch.equal(first.steering[kept], regression[kept])


def test_batched_result_matches_one_by_one_in_expected_mode():
    probs = torch.softmax(torch.randn(32, N, generator=torch.Generator().manual_seed(5)) * 5, dim=1)
    regression = torch.rand(32, generator=torch.Generator().manual_seed(6)) * 2.4 - 1.2
    batched = correct_steering(regression, probs, EDGES, tau=0.6, mode="expected")
    single = [
        correct_steering(regression[i : i + 1], probs[i : i + 1], EDGES, tau=0.6, mode="expected") for i in range(32)
    ]
    assert torch.equal(batched.steering, torch.cat([s.steering for s in single]))
    assert torch.equal(batched.case, torch.cat([s.case for s in single]))


def test_bad_inputs_are_rejected():
    probs = torch.full((2, N), 1 / N)
    with pytest.raises(ValueError, match="expected regression"):
        correct_steering(torch.zeros(3), probs, EDGES)
    with pytest.raises(ValueError, match="edges of shape"):
        correct_steering(torch.zeros(2), probs, bin_edges(5))
    with pytest.raises(ValueError, match="unknown correction mode"):
        correct_steering(torch.zeros(2), probs, EDGES, mode="mean")
    with pytest.raises(ValueError, match="n_samples"):
        correct_steering(torch.zeros(2), probs, EDGES, n_samples=0)
    with pytest.raises(ValueError, match="at least 2"):
        bin_edges(1)
