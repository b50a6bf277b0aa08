"""Writing the evaluation's tables: markdown (printed and saved), CSV and JSON.

Every writer takes plain data (summaries from evaluation.harness, rows of dicts) and an output
folder, writes ``<name>.md``, ``<name>.csv`` and, where useful, ``<name>.json``, and returns the
markdown. The paper's numbers (evaluation/paper_numbers.py) are put next to ours wherever the
set matches one of the paper's.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

from evaluation.latency import COLUMNS as LATENCY_COLUMNS
from evaluation.latency import STAGES
from evaluation.paper_numbers import (AUC_SET_TITLE, LABEL_ORDER, LATENCY_NOTE, LATENCY_TABLE,
                                      OTHER_LABELS, label, paper_auc, paper_oxford)
from graph.agc import ALPHA, BETA, THETA
from common.atomic_files import save_csv, save_text


def fmt(value, digits: int = 2) -> str:
    """Numbers for tables: '--' for missing, fixed digits for floats."""
    if value is None or value == "":
        return "--"
    if isinstance(value, float):
        if math.isnan(value):
            return "--"
        if math.isinf(value):
            return "inf"
        return f"{value:.{digits}f}"
    return str(value)


def md_table(headers: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


# Every table file is written whole or not at all (common.atomic_files): a run killed, or
# out of disk, mid-table left per_pair.csv cut inside a row and auc.md inside its table.


def write_csv(path: Path, headers: list[str], rows: list[dict]) -> None:
    save_csv(path, headers, [{k: row.get(k) for k in headers} for row in rows])


def write_json(path: Path, data) -> None:
    def plain(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None if math.isnan(v) else "inf"
        return v
    save_text(path, json.dumps(_walk(data, plain), indent=2, default=str) + "\n")


def _walk(data, leaf):
    if isinstance(data, dict):
        return {str(k): _walk(v, leaf) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_walk(v, leaf) for v in data]
    return leaf(data)


def _skipped_lines(skipped: dict) -> list[str]:
    return [f"- {label(m)} skipped: {reason}" for m, reason in skipped.items()]


# --- Table "Pose Estimation with AUC" ---------------------------------------------------------
_REUSED_NOTE = ("† features of some pairs came from the feature cache (CAR-HyNet's, shared by "
                "scn, dgims and gims, or an earlier run's): their s/pair leaves out detection "
                "and descriptors, so it is no speed figure; the latency table times each method "
                "whole.")


def auc_report(set_name: str, description: str, summaries: dict, skipped: dict, protocol,
               out_dir: Path, differences: dict | None = None, baseline: str = "ssn",
               agc_difference=None, groups: dict | None = None,
               estimator: str = "RANSAC", ransac_px: float = 3.0) -> str:
    """summaries: method -> harness.summarize(...) output; differences: method ->
    metrics.AUCDifference against ``baseline`` (harness.paired_differences); agc_difference:
    gims minus dgims on the same pairs, the paper's claim for AGC over a Delaunay graph;
    groups: subset label -> {method -> summary} of the set's scene groups (HPatches' i_ / v_);
    estimator: how H was fitted, as the heading names it (matching.ransac.ESTIMATOR_LABELS)."""
    th = [f"{t:g}" for t in protocol.thresholds]
    paper = paper_auc(set_name)
    head = ["method", "pairs", "failed", "errors"] + [f"AUC@{t}" for t in th] + \
        ["AMN (inliers)", "GT-correct", "matches", "keypoints 0/1", "s/pair"]
    rows, csv_rows = [], []
    for m, s in summaries.items():
        rows.append([label(m), s["pairs"], s["failed"], s["errors"]] +
                    [fmt(v) for v in s["auc"]] +
                    [fmt(s["amn"], 1), fmt(s["correct"], 1), fmt(s["matches"], 1),
                     f"{fmt(s['keypoints0'], 0)}/{fmt(s['keypoints1'], 0)}",
                     fmt(s["time"], 2) + ("†" if s.get("features_reused") else "")])
        p = paper.get(label(m))
        # a method that raised on every pair has no figure: not "ok"
        status = "errored" if s["errors"] and not s["pairs"] else "ok"
        csv_rows.append(dict(method=m, label=label(m), status=status, pairs=s["pairs"],
                             failed=s["failed"], errors=s["errors"], amn=s["amn"],
                             correct=s["correct"],
                             matches=s["matches"], keypoints0=s["keypoints0"],
                             keypoints1=s["keypoints1"], time_s=s["time"], cached=s["cached"],
                             features_reused=s.get("features_reused", 0),
                             precision=s["precision"], recall=s["recall"],
                             matching_score=s["matching_score"],
                             median_error=s["median_error"],
                             **{f"auc@{t}": v for t, v in zip(th, s["auc"])},
                             **{f"auc_dropped@{t}": v for t, v in zip(th, s["auc_dropped"])},
                             **_paper_cols(p)))
    for m, reason in skipped.items():
        csv_rows.append(dict(method=m, label=label(m), status="skipped", skip_reason=reason,
                             **_paper_cols(paper.get(label(m)))))
    dropped = [[label(m), s["pairs"] - s["failed"]] + [fmt(v) for v in s["auc_dropped"]]
               for m, s in summaries.items()]
    md = [f"# Pose Estimation with AUC — {set_name}", "", description + ".",
          f"Homography by {estimator} ({ransac_px:g} px); error = mean distance of the 4 corners "
          f"under the "
          f"estimated vs the true H; a pair with no H or fewer than {protocol.min_matches} matches "
          f"fails. AMN = mean RANSAC inliers per pair; GT-correct = matches with reprojection "
          f"< {protocol.correct_threshold:g} px under the true H. errors = pairs whose method "
          f"raised an exception (listed in per_pair.csv): they are left out of every column, "
          f"never counted as failures, and out of every other method's figures too.", "",
          "Failures counted as infinite error:", "", md_table(head, rows), "",
          *([_REUSED_NOTE, ""] if any(s.get("features_reused") for s in summaries.values())
            else []),
          "Reference convention (failed pairs dropped):", "",
          md_table(["method", "pairs used"] + [f"AUC@{t}" for t in th], dropped), "",
          _precision_block(summaries, protocol)]
    if differences:
        md += ["", _differences_block(differences, baseline)]
    if agc_difference is not None:
        md += ["", _agc_line(agc_difference)]
    if groups:
        md += ["", _groups_block(groups, th)]
    if skipped:
        md += [""] + _skipped_lines(skipped)
    if paper:
        md += ["", _paper_auc_block(set_name, summaries, paper, th)]
    text = "\n".join(md) + "\n"
    save_text(out_dir / "auc.md", text)
    headers = ["method", "label", "status", "pairs", "failed", "errors"] + \
        [f"auc@{t}" for t in th] + \
        [f"auc_dropped@{t}" for t in th] + \
        ["amn", "correct", "matches", "keypoints0", "keypoints1", "time_s", "cached",
         "features_reused", "precision", "recall", "matching_score", "median_error",
         "paper_auc@5", "paper_auc@10", "paper_auc@25", "paper_amn", "skip_reason"]
    write_csv(out_dir / "auc.csv", headers, csv_rows)
    write_json(out_dir / "auc.json", dict(set=set_name, description=description,
                                          protocol=asdict(protocol), methods=summaries,
                                          skipped=skipped, paper=paper,
                                          differences={m: asdict(d) for m, d in
                                                       (differences or {}).items()},
                                          baseline=baseline,
                                          gims_minus_dgims=None if agc_difference is None
                                          else asdict(agc_difference),
                                          groups=groups or {}))
    return text


def _precision_block(summaries: dict, protocol) -> str:
    """SuperGlue's per-pair precision and matching score, and the median corner error (the
    means above hide how a method's pairs spread; glue-factory reports medians)."""
    rows = [[label(m), fmt(s["precision"], 1), fmt(s["recall"], 1),
             fmt(s["matching_score"], 1), fmt(s["median_error"])] for m, s in summaries.items()]
    return "\n".join([
        f"Per pair, then averaged (%, GT-correct = < {protocol.correct_threshold:g} px): "
        f"precision = GT-correct / matches (a pair without matches scores 0); recall = share of "
        f"the image-0 keypoints with a true partner (mutual nearest neighbour under the true "
        f"H) that get a GT-correct match; matching score = GT-correct / keypoints of image 0. "
        f"Median corner error over the pairs (px, a failed pair counts as infinite). "
        f"corner_error.png plots each method's share of pairs below every error, the curve "
        f"whose area the AUC is.", "",
        md_table(["method", "precision %", "recall %", "matching score %",
                  "median corner error (px)"], rows)])


def _signed(value: float) -> str:
    return "--" if math.isnan(value) else f"{value:+.2f}"


def _differences_block(differences: dict, baseline: str) -> str:
    """How sure each AUC difference against the baseline is, as a markdown paragraph + table."""
    first = next(iter(differences.values()))
    # the resample count of a method with pairs (one that shares none with the baseline has 0)
    samples = max(d.samples for d in differences.values())
    t = f"{first.threshold:g}"
    rows = [[label(m), _signed(d.difference), f"[{_signed(d.low)}, {_signed(d.high)}]",
             d.n_pairs] for m, d in differences.items()]
    return "\n".join([
        f"AUC@{t} of each method minus {label(baseline)}'s on the same pairs, with a 95 % "
        f"paired-bootstrap interval ({samples:,} resamples of the pairs): an interval "
        f"that holds 0 means the difference is within chance on this many pairs.", "",
        md_table(["method", f"AUC@{t} − {label(baseline)}", "95 % interval", "pairs"], rows)])


def _groups_block(groups: dict, th: list[str]) -> str:
    """The AUC table again for each subset of the set (failures as infinite error)."""
    rows = [[subset, label(m), s["pairs"], s["failed"]] + [fmt(v) for v in s["auc"]] +
            [fmt(s["correct"], 1)]
            for subset, by_method in groups.items() for m, s in by_method.items() if s["pairs"]]
    return "\n".join(["By subset (failures as infinite error):", "",
                      md_table(["subset", "method", "pairs", "failed"] +
                               [f"AUC@{t}" for t in th] + ["GT-correct"], rows)])


def _agc_line(d) -> str:
    """The paper's AGC claim (GIMS above D-GIMS), paired over the pairs both methods ran."""
    return (f"{label('gims')} minus {label('dgims')} (the paper's claim for AGC over a "
            f"Delaunay graph), on the same pairs: AUC@{d.threshold:g} {_signed(d.difference)} "
            f"[{_signed(d.low)}, {_signed(d.high)}], {d.n_pairs} pairs.")


def _paper_cols(p) -> dict:
    if not p:
        return {}
    return {"paper_auc@5": p[0], "paper_auc@10": p[1], "paper_auc@25": p[2], "paper_amn": p[3]}


def _paper_auc_block(set_name, summaries, paper, th) -> str:
    head = ["method", "ours AUC (fail=inf)", "ours AUC (dropped)", "paper AUC @5/@10/@25",
            "ours AMN", "paper AMN"]
    rows, shown = [], set()
    for m, s in summaries.items():
        p = paper.get(label(m))
        rows.append([label(m), " / ".join(fmt(v) for v in s["auc"]),
                     " / ".join(fmt(v) for v in s["auc_dropped"]),
                     " / ".join(fmt(v) for v in p[:3]) if p else "--", fmt(s["amn"], 0),
                     fmt(p[3], 0) if p else "--"])
        shown.add(label(m))
    for lab in LABEL_ORDER:
        if lab not in shown and lab in paper:
            p = paper[lab]
            note = " (not run)" if lab not in OTHER_LABELS else " (not implemented here)"
            rows.append([lab + note, "--", "--", " / ".join(fmt(v) for v in p[:3]), "--",
                         fmt(p[3], 0)])
    return (f"Side by side with the paper (Table \"Pose Estimation with AUC\", "
            f"{AUC_SET_TITLE[set_name]}; the paper drops failed pairs; ours @{'/@'.join(th)}):"
            f"\n\n" + md_table(head, rows))


def per_pair_csv(records: dict, path: Path) -> None:
    headers = ["method", "pair", "scene", "k", "keypoints0", "keypoints1", "kept0", "kept1",
               "matches", "inliers", "correct", "gt_pairs", "recalled", "corner_error", "failed",
               "time_s", "cached", "error"]
    rows = [dict(vars(r), time_s=r.time_total) for recs in records.values() for r in recs]
    write_csv(path, headers, rows)


# --- Table "Valid Matching in Oxford-Affine" --------------------------------------------------
def oxford_report(records: dict, skipped: dict, out_dir: Path,
                  correct_threshold: float = 3.0) -> str:
    """records: method -> PairRecords of an Oxford-style set (scene, k)."""
    scenes = list(dict.fromkeys(r.scene for recs in records.values() for r in recs))
    md = ["# Valid Matching in Oxford-Affine", "",
          "Image 1 of each scene against images 2..6 at native resolution. Cells: RANSAC inliers "
          f"(the paper's match number) / GT-correct matches (< {correct_threshold:g} px under the "
          "dataset's H); '(paper)' rows are the paper's match numbers.", ""]
    csv_rows = []
    for scene in scenes:
        ks = sorted({r.k for recs in records.values() for r in recs if r.scene == scene})
        rows = []
        for m, recs in records.items():
            by_k = {r.k: r for r in recs if r.scene == scene}
            rows.append([label(m)] + [f"{by_k[k].inliers} / {by_k[k].correct}" if k in by_k
                                       else "--" for k in ks])
            rows.append([f"{label(m)} (paper)"] + [fmt(paper_oxford(scene, label(m), k))
                                                    for k in ks])
            for k, r in by_k.items():
                csv_rows.append(dict(scene=scene, k=k, method=m, label=label(m),
                                     inliers=r.inliers, correct=r.correct, matches=r.matches,
                                     keypoints0=r.keypoints0, keypoints1=r.keypoints1,
                                     corner_error=r.corner_error, error=r.error,
                                     paper=paper_oxford(scene, label(m), k)))
        md += [f"## {scene}", "", md_table(["method"] + [f"1→{k}" for k in ks], rows), ""]
    if skipped:
        md += _skipped_lines(skipped)
    text = "\n".join(md) + "\n"
    save_text(out_dir / "oxford.md", text)
    headers = ["scene", "k", "method", "label", "inliers", "correct", "matches", "keypoints0",
               "keypoints1", "corner_error", "paper", "error"]
    write_csv(out_dir / "oxford.csv", headers, csv_rows)
    write_json(out_dir / "oxford.json", dict(rows=csv_rows, skipped=skipped))
    return text


# --- Table "Latency" --------------------------------------------------------------------------
SCOPE_TEXT = {"own process": "each method's own process",
              "calling process": "the evaluating process (shared, not per method)"}
LATENCY_HEAD = ["KD1", "PG1", "DG1", "GC1", "KD2", "PG2", "DG2", "GC2", "Matching", "RANSAC",
                "Total", "KP1", "KP2"]


def latency_report(rows: list[dict], pair_name: str, device: str, skipped: dict,
                   out_dir: Path, correct_threshold: float = 3.0) -> str:
    head = ["method"] + LATENCY_HEAD + ["matches", "inliers", "GT-correct", "peak RSS MiB",
                                        "match ΔRSS MiB", "peak CUDA GiB"]
    table = []
    for r in rows:
        if r.get("error"):
            table.append([label(r["method"]), f"failed: {r['error']}"] + [""] * (len(head) - 2))
            continue
        table.append([label(r["method"])] + [fmt(r.get(k), 3) for k in STAGES] +
                     [r["kp1"], r["kp2"], r["matches"], r["inliers"], r["correct"],
                      fmt(r["peak_rss_mib"], 0), fmt(r["match_rss_mib"], 0),
                      fmt(r.get("peak_cuda_gib"), 2)])
    paper_rows = [[lab] + [fmt(v.get(k), 3) for k in STAGES] + [v["kp1"], v["kp2"], v["correct"],
                                                                 f"{v['peak_memory_gb']:.2f} GB"]
                  for lab, v in LATENCY_TABLE.items()]
    scopes = {r.get("memory_scope") for r in rows if not r.get("error")}
    whose = " and ".join(SCOPE_TEXT[s] for s in sorted(scopes) if s in SCOPE_TEXT) or \
        SCOPE_TEXT["own process"]
    md = [f"# Latency — pair {pair_name}, device {device}", "",
          "Seconds per stage (KD keypoint detection, PG patch generation, DG descriptor "
          "generation, GC graph construction; 1/2 = image 0/1), keypoints, matches, RANSAC "
          f"inliers, GT-correct matches (< {correct_threshold:g} px). Memory: peak resident set "
          "size (getrusage "
          f"ru_maxrss, including Python, torch and the weights) of {whose}; ΔRSS = its rise "
          "during the match; CUDA = torch.cuda.max_memory_allocated (GPU runs only).", "",
          md_table(head, table), ""]
    if skipped:
        md += _skipped_lines(skipped) + [""]
    md += [f"Paper ({LATENCY_NOTE}):", "",
           md_table(["method"] + LATENCY_HEAD + ["correct", "peak memory"], paper_rows)]
    text = "\n".join(md) + "\n"
    save_text(out_dir / "latency.md", text)
    write_csv(out_dir / "latency.csv", ["method"] + list(LATENCY_COLUMNS) +
              ["memory_scope", "device", "torch_threads", "error"], rows)
    write_json(out_dir / "latency.json", dict(pair=pair_name, device=device, rows=rows,
                                              skipped=skipped, paper=LATENCY_TABLE))
    return text


# --- parameter analysis and graph comparison --------------------------------------------------
PARAM_COLUMNS = ["beta", "alpha", "theta", "inliers", "correct", "matches", "kept0", "kept1",
                 "keypoints0", "keypoints1", "graph_s", "matching_s", "time_s", "cached",
                 "features_cached", "error"]


def params_report(rows: list[dict], pair_name: str, out_dir: Path,
                  defaults=(BETA, ALPHA, THETA)) -> str:
    write_csv(out_dir / "params.csv", PARAM_COLUMNS, rows)
    ok = [r for r in rows if not r.get("error")]
    best = sorted(ok, key=lambda r: (-r["inliers"], r["time_s"]))[:10]
    default = [r for r in ok if (r["beta"], r["alpha"], r["theta"]) == tuple(defaults)]
    head = ["β", "α", "θ", "inliers", "GT-correct", "matches", "kept 0/1", "time s"]
    row = lambda r: [fmt(r["beta"], 0), fmt(r["alpha"], 0), r["theta"], r["inliers"],  # noqa: E731
                     r["correct"], r["matches"], f"{r['kept0']}/{r['kept1']}", fmt(r["time_s"], 3)]
    md = [f"# Parameter analysis (GIMS, pair {pair_name}, {len(rows)} settings)", "",
          "Matches = RANSAC inliers; time = graph construction + matching + RANSAC (keypoints and "
          f"descriptors are computed once and reused). Paper default (β, α, θ) = ({BETA:g}, "
          f"{ALPHA:g}, {THETA}).", ""]
    if default:
        md += ["Default:", "", md_table(head, [row(default[0])]), ""]
    md += ["Best 10 by inliers:", "", md_table(head, [row(r) for r in best])]
    text = "\n".join(md) + "\n"
    save_text(out_dir / "params.md", text)
    return text


def cgm_report(panels: list[dict], image_name: str, descriptor_note: str, out_dir: Path) -> str:
    cols = ["letter", "builder", "title", "vertices", "removed", "edges", "isolated",
            "components", "largest_component", "mean_degree", "seconds"]
    write_csv(out_dir / "cgm.csv", cols, panels)
    rows = [[f"({p['letter']})", p["title"], p["vertices"], p["removed"], p["edges"],
             p["isolated"], p["components"], p["largest_component"], fmt(p["mean_degree"], 2),
             fmt(p["seconds"], 3)] for p in panels]
    text = "\n".join([f"# Comparison of graph construction methods — {image_name}", "",
                      descriptor_note, "",
                      md_table(["panel", "construction", "vertices", "removed", "edges",
                                "isolated", "components", "largest", "mean degree", "s"], rows)])
    save_text(out_dir / "cgm.md", text + "\n")
    return text + "\n"
