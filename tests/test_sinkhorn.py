"""Log-space Sinkhorn with dustbin, and mutual-argmax match extraction."""

import math

import pytest
import torch

from models.sinkhorn import (dustbin_scores, empty_log_assignment, extract_matches,
                             log_optimal_transport, sinkhorn_log)


def assert_marginals(z: torch.Tensor, atol: float) -> None:
    """exp(Z): real rows / columns sum to 1, dustbin row to M, dustbin column to N."""
    n, m = z.shape[0] - 1, z.shape[1] - 1
    p = z.exp()
    rows, cols = p.sum(dim=1), p.sum(dim=0)
    assert torch.allclose(rows[:n], torch.ones(n), atol=atol)
    assert torch.allclose(cols[:m], torch.ones(m), atol=atol)
    assert rows[n].item() == pytest.approx(m, abs=atol * m)
    assert cols[m].item() == pytest.approx(n, abs=atol * n)


@pytest.mark.parametrize("n,m", [(7, 5), (5, 9), (6, 6), (1, 3)])
def test_assignment_meets_marginals(n, m):
    torch.manual_seed(n * 10 + m)
    scores = 3 * torch.randn(n, m)
    z = log_optimal_transport(scores, torch.tensor(1.0), iterations=100)
    assert z.shape == (n + 1, m + 1)
    assert_marginals(z, atol=1e-4)


def test_few_iterations_leave_rows_unconverged_but_columns_exact():
    """Documents the update order: v is fitted last, so columns are exact after any T."""
    torch.manual_seed(0)
    z = log_optimal_transport(4 * torch.randn(8, 6), torch.tensor(0.0), iterations=1)
    p = z.exp()
    assert torch.allclose(p.sum(0)[:-1], torch.ones(6), atol=1e-5)
    assert not torch.allclose(p.sum(1)[:-1], torch.ones(8), atol=1e-3)


def test_dustbin_scores_layout():
    desc0, desc1 = torch.randn(4, 16), torch.randn(3, 16)
    bin_score = torch.tensor(0.7)
    s = dustbin_scores(desc0, desc1, bin_score)
    assert torch.allclose(s[:4, :3], desc0 @ desc1.t() / 4.0, atol=1e-6)
    assert torch.all(s[4, :] == 0.7) and torch.all(s[:, 3] == 0.7)


def test_no_grad_path_equals_autograd_path_and_gradient_reaches_inputs():
    torch.manual_seed(1)
    desc0 = torch.randn(9, 8, requires_grad=True)
    desc1 = torch.randn(7, 8)
    bin_score = torch.tensor(1.0, requires_grad=True)
    with_grad = sinkhorn_log(dustbin_scores(desc0, desc1, bin_score), 20)
    with torch.no_grad():
        without = sinkhorn_log(dustbin_scores(desc0, desc1, bin_score), 20)
    assert torch.allclose(with_grad, without, atol=1e-5)
    with_grad[:-1, -1].sum().backward()
    assert bin_score.grad is not None and bin_score.grad.abs() > 0
    assert desc0.grad is not None and torch.isfinite(desc0.grad).all()


def test_permuting_rows_and_columns_permutes_the_assignment():
    torch.manual_seed(2)
    scores = torch.randn(6, 5)
    p0, p1 = torch.randperm(6), torch.randperm(5)
    z = log_optimal_transport(scores, torch.tensor(1.0), 50)
    zp = log_optimal_transport(scores[p0][:, p1], torch.tensor(1.0), 50)
    assert torch.allclose(zp[:-1, :-1], z[:-1, :-1][p0][:, p1], atol=1e-5)
    assert torch.allclose(zp[:-1, -1], z[:-1, -1][p0], atol=1e-5)


def test_empty_log_assignment_meets_marginals():
    z = empty_log_assignment(4, 3, torch.zeros(1))
    assert_marginals(z, atol=1e-6)
    assert sinkhorn_log(torch.zeros(1, 4), 10).shape == (1, 4)
    assert torch.equal(sinkhorn_log(torch.zeros(1, 4), 10), empty_log_assignment(0, 3, z))


def assignment_from_probs(p_inner: torch.Tensor) -> torch.Tensor:
    """A log-assignment whose inner block is log(p_inner); dustbins get the leftover mass."""
    n, m = p_inner.shape
    z = torch.full((n + 1, m + 1), math.log(1e-3))
    z[:n, :m] = p_inner.clamp(min=1e-9).log()
    return z


def test_extract_matches_mutual_check_and_threshold():
    p = torch.tensor([
        [0.90, 0.05, 0.00],   # 0 <-> 0 mutual, confident
        [0.00, 0.10, 0.00],   # 1 -> 1, but column 1 prefers row 2: not mutual
        [0.00, 0.40, 0.30],   # 2 <-> 1 mutual
        [0.00, 0.00, 0.35],   # 3 <-> 2 mutual, confidence between the two thresholds
    ])
    out = extract_matches(assignment_from_probs(p), threshold=0.2)
    assert out["matches0"].tolist() == [0, -1, 1, 2]
    assert out["matches1"].tolist() == [0, 2, 3]
    assert out["conf0"][0].item() == pytest.approx(0.9, rel=1e-5)
    assert out["conf0"][1].item() == 0.0
    assert out["conf1"][1].item() == pytest.approx(0.4, rel=1e-5)
    strict = extract_matches(assignment_from_probs(p), threshold=0.38)
    assert strict["matches0"].tolist() == [0, -1, 1, -1]
    assert strict["matches1"].tolist() == [0, 2, -1]
    # mutual pairs under the threshold keep their confidence (as the reference reports it)
    assert strict["conf0"][3].item() == pytest.approx(0.35, rel=1e-5)


@pytest.mark.parametrize("n,m", [(0, 4), (3, 0), (0, 0)])
def test_extract_matches_on_empty_sides(n, m):
    out = extract_matches(empty_log_assignment(n, m, torch.zeros(1)), 0.2)
    assert out["matches0"].shape == (n,) and out["matches1"].shape == (m,)
    assert out["conf0"].shape == (n,) and out["conf1"].shape == (m,)


def test_log_optimal_transport_takes_a_number_or_a_tensor_bin_score():
    torch.manual_seed(3)
    scores = torch.randn(5, 4)
    from_number = log_optimal_transport(scores, 1.0, iterations=20)
    from_tensor = log_optimal_transport(scores, torch.tensor(1.0), iterations=20)
    assert torch.equal(from_number, from_tensor)


def test_log_optimal_transport_passes_the_bin_score_gradient():
    bin_score = torch.nn.Parameter(torch.tensor(0.5))
    log_optimal_transport(torch.randn(4, 3), bin_score, iterations=5)[:4, 3].sum().backward()
    assert bin_score.grad is not None and torch.isfinite(bin_score.grad)


@pytest.mark.parametrize("scores,bin_score,message", [
    (torch.zeros(3), 1.0, "scores must be an"),
    ([[0.0]], 1.0, "scores must be an"),
    (torch.zeros(3, 2), torch.zeros(2), "bin_score must be one number"),
])
def test_log_optimal_transport_refuses_bad_shapes(scores, bin_score, message):
    with pytest.raises(ValueError, match=message):
        log_optimal_transport(scores, bin_score, iterations=3)
