"""HyNet's hybrid similarity triplet loss (Tian et al., NeurIPS 2020), for CAR-HyNet.

For unit descriptors x, y with inner product s = x.y and L2 distance d = sqrt(2 - 2s), the
hybrid similarity is h = alpha * s - d. With a batch of P positive pairs (a_i, p_i), the hardest
in-batch negative of each pair is the closest non-matching descriptor to a_i or p_i (by L2),
and the loss is

    mean_i max(0, margin + h(hardest negative) - h(a_i, p_i))
        + norm_weight * mean_i (|raw a_i| - |raw p_i|)^2

(margin 1.2, alpha 2, norm weight 0.1 in HyNet's defaults); the second term asks the raw,
unnormalised outputs of a positive pair to have equal norms.

Two forms (``form``):

* ``"reference"`` (the default): the loss as HyNet's code computes it, which the GIMS
  reference copies: its triplet term max(0, m + (d_p + alpha d_p^2 / 2) - (d_n + alpha d_n^2 / 2))
  is the one above, since d^2 / 2 = 1 - s. Negatives closer than DIST_TH (8e-3, L2) are taken
  for false negatives and passed over, as there. (HyNet's code sums over the batch where this
  takes the mean: the same gradients up to the batch size, which Adam's step does not see.)
* ``"normalised"``: h divided by alpha + 2, so that it lies in [-1, 1], without the
  false-negative rule. The margin then stands for four times as much (alpha 2): a margin of
  1.2 here is 4.8 in the reference's units, and every triplet stays active. This project's
  CAR-HyNet runs used it until session 47; the shipped ``weights/car_hynet.pt`` is 400 steps in
  the reference form from them (docs/DEVIATIONS.md F10).

``shift_loss`` is this project's addition (off by default; ``train.py --shift_negatives``):
with a third patch per pair, cut a few pixels off the true projection (``datasets.
online_patches``), it asks s_H(a_i, p_i) to exceed s_H(a_i, shifted_i) by a small margin, so
that the descriptor tells a precise partner from a near-duplicate 2-5 px off.

``matching_loss`` is another addition (off by default; ``train.py --match_weight``): the
assignment NLL of one whole image pair under the matcher's untrained start, log-Sinkhorn over
(s^2 / 8) cos with a dustbin (models/matcher_init.py), taken as a loss of the descriptor.
Its negatives are every other keypoint of the same pair, the candidates that scn's ratio test
and dgims's Sinkhorn actually have to reject, where HyNet's are the hardest of a batch of
random pairs.
"""
from __future__ import annotations

import torch


HYNET_FORMS = ("reference", "normalised")
DIST_TH = 8e-3        # HyNet's (from HardNet): negatives this close (L2) are false negatives


def hybrid_similarity(s: torch.Tensor, alpha: float, form: str) -> torch.Tensor:
    """alpha * s - d for inner products s of unit vectors; divided by alpha + 2 (into
    [-1, 1]) in the "normalised" form."""
    d = torch.sqrt((2.0 - 2.0 * s).clamp_min(1e-8))
    h = alpha * s - d
    return h if form == "reference" else h / (alpha + 2.0)


def hynet_loss(raw_a: torch.Tensor, raw_p: torch.Tensor, margin: float = 1.2, alpha: float = 2.0,
               norm_weight: float = 0.1, form: str = "reference") -> tuple[torch.Tensor, dict]:
    """raw_a, raw_p: (P,128) raw descriptors of P positive pairs (row i matches row i);
    ``form`` one of HYNET_FORMS (module docstring)."""
    if form not in HYNET_FORMS:
        raise ValueError(f"unknown HyNet loss form {form!r}; choose one of {', '.join(HYNET_FORMS)}")
    a, p = _unit(raw_a), _unit(raw_p)
    sim = a @ p.t()                                          # (P,P); diagonal = positives
    eye = torch.eye(len(a), dtype=torch.bool, device=a.device)
    pos = sim.diagonal()
    blocked = torch.finfo(sim.dtype).min
    candidates = [sim, a @ a.t(), p @ p.t()]                 # negatives inside each side too
    if form == "reference":
        # d <= DIST_TH  <=>  s >= 1 - DIST_TH^2 / 2 (the same descriptor seen twice)
        too_close = 1.0 - DIST_TH ** 2 / 2
        candidates = [c.masked_fill(c.detach() >= too_close, blocked) for c in candidates]
    off, aa, pp = (c.masked_fill(eye, blocked) for c in candidates)
    hardest = torch.stack([off.max(1).values, off.max(0).values,
                           aa.max(1).values, pp.max(1).values], 1).max(1).values
    triplet = (margin + hybrid_similarity(hardest, alpha, form)
               - hybrid_similarity(pos, alpha, form)).clamp_min(0)
    norm_term = (raw_a.norm(dim=1) - raw_p.norm(dim=1)).pow(2).mean()
    loss = triplet.mean() + norm_weight * norm_term
    return loss, {"triplet": float(triplet.mean()), "pos_sim": float(pos.mean()),
                  "neg_sim": float(hardest.mean()),
                  "active": float((triplet.detach() > 0).float().mean())}


def _unit(raw: torch.Tensor) -> torch.Tensor:
    return raw / raw.norm(dim=1, keepdim=True).clamp_min(1e-8)


def shift_loss(raw_a: torch.Tensor, raw_p: torch.Tensor, raw_s: torch.Tensor, margin: float = 0.1,
               alpha: float = 2.0) -> tuple[torch.Tensor, dict]:
    """mean_i max(0, margin + s_H(a_i, s_i) - s_H(a_i, p_i)), s_H the normalised hybrid
    similarity (h / (alpha + 2), whatever hynet_loss's form: its margin 0.1 was set in it).

    raw_a, raw_p, raw_s: (P,128) raw descriptors of anchors, their partners and the partners'
    shifted patches (row i belongs together)."""
    a, p, sh = _unit(raw_a), _unit(raw_p), _unit(raw_s)
    pos, off = (a * p).sum(1), (a * sh).sum(1)
    term = (margin + hybrid_similarity(off, alpha, "normalised")
            - hybrid_similarity(pos, alpha, "normalised")).clamp_min(0)
    return term.mean(), {"shift": float(term.mean()), "shift_sim": float(off.mean()),
                         "shift_violations": float((off >= pos).float().mean())}


def matching_loss(raw0: torch.Tensor, raw1: torch.Tensor, gt0: torch.Tensor, gt1: torch.Tensor,
                  score_factor: float, bin_score: float, iterations: int
                  ) -> tuple[torch.Tensor, dict]:
    """Assignment NLL of one pair under log-Sinkhorn over score_factor x cos + dustbin.

    raw0: (N,128), raw1: (M,128) raw descriptors of every keypoint of image 0 and image 1;
    gt0: (N,), gt1: (M,) int64 partner index or -1 (models.losses labels); score_factor,
    bin_score: the matcher start's factor on cos (models.matcher_init.init_score_factor) and
    dustbin score; iterations: Sinkhorn iterations.
    Returns (NLL over the true pairs and the unmatched keypoints, as the matcher's loss, with
    its two terms weighted equally), scalars."""
    from models.losses import assignment_nll
    from models.sinkhorn import log_optimal_transport
    # float32 even under --bf16 autocast: 8 bits of mantissa would blur cos by ~0.004, and the
    # scores multiply it by 12.5 before the exponentials of the Sinkhorn
    with torch.autocast(device_type=raw0.device.type, enabled=False):
        scores = score_factor * (_unit(raw0.float()) @ _unit(raw1.float()).t())
        z = log_optimal_transport(scores, bin_score, iterations)
        nll = assignment_nll(z, gt0, gt1, pos_weight=1.0, neg_weight=1.0)
    return nll["total"], {"match_pos": float(nll["pos"]), "match_neg": float(nll["neg"])}
