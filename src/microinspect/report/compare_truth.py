"""Change detection against the simulator's truth: how right ``compare``'s new / gone / persisting were.

Both run folders keep ``truth.json`` (:mod:`microinspect.sim.days`): the day's micro-targets by name, with their
positions in W, and the true pose of the navigation camera at the run's partition. Each run's findings (metric
positions in its partition frame N) are put into W with that pose and each is matched to the nearest of the
day's targets within ``max(MATCH_MIN_MM, MATCH_SIZE_SHARE x the target's size)`` across the navigation
ray (and ``MATCH_RANGE_MM`` along it: the range is the window plane's). A target's name is its
identity across days, so the true change of a target is: in both days -> persisting, in A's only -> gone, in B's
only -> new.

* A *change claim* is a finding ``compare`` called gone (A's) or new (B's). It is right when its finding is a
  target whose true change is that (a false detection called gone or new is a wrong claim).
* The *true changes* are the gone targets on A's swept surface and the new targets on B's.
* ``precision`` = right claims / claims; ``recall`` = true changes with a right claim / true changes.

Persisting pairs are scored apart (``persisting_right``: both findings are the same target).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from microinspect.errors import InputError

MATCH_MIN_MM = 5.0
MATCH_SIZE_SHARE = 0.75
#: Along the navigation ray a finding's position is the window plane's range, which misses a curved bark by
#: centimetres; the match is made across the ray, within this much along it.
MATCH_RANGE_MM = 200.0


#: The simulator's truth of a run folder (written by :func:`microinspect.sim.days.write_truth`).
TRUTH_FILE = "truth.json"


def read_truth(run_dir) -> dict | None:
    """A run folder's ``truth.json`` (None when it has none: a replay, a flight, an older run)."""
    p = Path(run_dir) / TRUTH_FILE
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{p}: not valid JSON ({e}); rerun the inspection") from None


def simulated_surface(run_dir) -> tuple[str, int] | None:
    """(scene, scene seed) of a simulated run folder, from its ``truth.json``: two runs are of one surface when
    these agree (None: not simulated, or an older run)."""
    truth = read_truth(run_dir)
    return None if truth is None else (truth.get("scene"), int(truth.get("scene_seed", 0)))


def _targets_of(truth: dict) -> tuple[list[str], np.ndarray, np.ndarray, set[str]]:
    ts = truth.get("micro_targets") or []
    names = [t["name"] for t in ts]
    P = np.array([t["position_W"] for t in ts], float).reshape(-1, 3)
    size = np.array([t["size_mm"] for t in ts], float)
    swept = {t["name"] for t in ts if t.get("on_swept_surface")}
    return names, P, size, swept


def findings_to_targets(findings: list[dict], truth: dict) -> dict[str, str]:
    """Finding id -> the target name it is (findings that are no target are left out)."""
    poses = truth.get("partitions_W_T_N") or []
    if not poses or not findings:
        return {}
    T = np.asarray(poses[0], float)
    names, P, size, _ = _targets_of(truth)
    if not names:
        return {}
    F = np.array([f["p_N_m"] for f in findings], float).reshape(-1, 3)
    FW = F @ T[:3, :3].T + T[:3, 3]
    reach = np.maximum(MATCH_MIN_MM, MATCH_SIZE_SHARE * size)
    cand = []
    for i in range(len(findings)):
        ray = (FW[i] - T[:3, 3]) / np.linalg.norm(FW[i] - T[:3, 3])
        e = 1000.0 * (FW[i] - P)
        along = e @ ray
        across = np.linalg.norm(e - along[:, None] * ray, axis=1)
        for k in np.nonzero((across <= reach) & (np.abs(along) <= MATCH_RANGE_MM))[0]:
            cand.append((float(across[k]), i, int(k)))
    out = {}
    for _, i, k in sorted(cand):  # nearest first; two findings of one target (a long caterpillar) are both it
        out.setdefault(findings[i]["id"], names[k])
    return out


def score_changes(doc_a: dict, doc_b: dict, truth_a: dict, truth_b: dict, persisting, gone, new) -> dict:
    """Precision and recall of the change claims (module docstring), with the counts behind them.

    Raises:
        InputError: the two truths are of different scenes (not the same surface).
    """
    if (truth_a.get("scene"), truth_a.get("scene_seed")) != (truth_b.get("scene"), truth_b.get("scene_seed")):
        raise InputError(f"the simulator truths are of different surfaces: {truth_a.get('scene')} seed "
                         f"{truth_a.get('scene_seed')} and {truth_b.get('scene')} seed {truth_b.get('scene_seed')}")
    ma = findings_to_targets(doc_a["findings"], truth_a)
    mb = findings_to_targets(doc_b["findings"], truth_b)
    names_a, _, _, swept_a = _targets_of(truth_a)
    names_b, _, _, swept_b = _targets_of(truth_b)
    in_a, in_b = set(names_a), set(names_b)
    true_gone = {n for n in in_a - in_b if n in swept_a}
    true_new = {n for n in in_b - in_a if n in swept_b}
    right_gone = {ma[f] for f in gone if f in ma and ma[f] in in_a - in_b}
    right_new = {mb[f] for f in new if f in mb and mb[f] in in_b - in_a}
    n_right_claims = sum(1 for f in gone if f in ma and ma[f] in in_a - in_b) + \
        sum(1 for f in new if f in mb and mb[f] in in_b - in_a)
    claims = len(gone) + len(new)
    caught = len(right_gone & true_gone) + len(right_new & true_new)
    changes = len(true_gone) + len(true_new)
    pers_right = sum(1 for a, b, *_ in persisting if a in ma and b in mb and ma[a] == mb[b])
    return {
        "precision": round(n_right_claims / claims, 4) if claims else None,
        "recall": round(caught / changes, 4) if changes else None,
        "claims": claims, "claims_right": n_right_claims, "true_changes": changes, "changes_caught": caught,
        "true_gone": len(true_gone), "true_new": len(true_new),
        "true_persisting": len((in_a & in_b) & (swept_a | swept_b)),
        "persisting_pairs": len(persisting), "persisting_right": pers_right,
        "findings_a_targets": len(ma), "findings_b_targets": len(mb),
        "day_a": truth_a.get("day"), "day_b": truth_b.get("day"),
    }
