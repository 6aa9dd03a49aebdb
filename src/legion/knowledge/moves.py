"""Birth, merge and delete moves of memoized VB (Hughes & Sudderth, 2013).

Every move builds a complete candidate state — responsibilities of the present data,
summaries of the absent batches, component ids, stick order — whose ELBO (eq. (10)) is
computed exactly; the candidate is adopted only if that ELBO is larger. Cheap bounds screen
out hopeless proposals before the exact evaluation. All random choices use the fit's seeded
generator, so moves are deterministic under a seed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.special import chdtri

from legion.knowledge.stick import compact_rank, elbo_alloc_optimal, sorted_rank
from legion.knowledge.suffstats import (
    NEGLIGIBLE,
    SuffStats,
    assignment_entropy,
    merge_entropy_loss,
    summarize,
)
from legion.knowledge.vb import (
    Candidate,
    Fitting,
    Globals,
    global_step,
    kmeans_pp_labels,
    local_step,
)

if TYPE_CHECKING:
    from collections.abc import Hashable

#: Laps of the small mixture fitted to the targeted points of a birth.
FRESH_LAPS = 4
#: Restricted local/global refinements of a birth proposal before its exact evaluation
#: (fewer when the proposal's ELBO settles earlier).
BIRTH_REFINE = 10
#: Laps during which components born by a birth cannot be merged, so that the sweeps can
#: separate them from their neighbours before a merge is judged.
MERGE_PROTECT_LAPS = 2
#: A component whose targeted mass leaves it, keeping < this fraction, hands its index over.
HANDOVER_FRACTION = 0.1
#: Components whose mass changed less than this fraction since a rejected birth are skipped.
REACTIVATE_CHANGE = 0.1


# ---------------------------------------------------------------------------- births
def fit_fresh(fit: Fitting, Y: np.ndarray, weight: float = 1.0) -> SuffStats | None:
    """Fit a small DP mixture (k-means++ seeding, memoized VB, merges and deletes, no births)
    to the targeted points ``Y``, each counting ``weight`` times (``Y`` is a subsample of the
    targeted set); return the summaries of its components large enough to keep, in units of
    the whole targeted set.
    """
    cfg = fit.cfg
    n = Y.shape[0]
    k = min(cfg.birth_fresh_components, max(1, n // cfg.birth_min_points))
    labels = kmeans_pp_labels(Y, k, fit.rng)
    used = np.unique(labels)
    labels = np.searchsorted(used, labels)
    R0 = np.zeros((n, len(used)))
    R0[np.arange(n), labels] = 1.0
    stats0 = summarize(Y, R0, fit.obs.second_moment)
    stats0 = SuffStats(
        N=weight * stats0.N, Sx=weight * stats0.Sx, Sxx=weight * stats0.Sxx, entropy=0.0, n_points=n
    )
    g0 = global_step(fit.obs, fit.prior, fit.alpha, stats0, sorted_rank(stats0.N))
    least = float(cfg.birth_min_points) * weight
    mini_cfg = cfg.replace(n_batches=1, birth=False, delete_max_mass=least)
    mini = Fitting(
        obs=fit.obs,
        prior=fit.prior,
        cfg=mini_cfg,
        X=Y,
        batches=[np.arange(n)],
        frozen={},
        g=g0,
        ids=np.arange(len(used)),
        next_id=len(used),
        rng=fit.rng,
        weight=weight,
    )
    mini.run(FRESH_LAPS, births=False, merges=cfg.merge, deletes=True)
    st = mini.batch_stats[0]
    assert st is not None
    counts = st.N
    keep = np.flatnonzero(counts >= least)
    if keep.size == 0:
        return None
    return st.take(keep)


def _outlier_rows(fit: Fitting, rows: np.ndarray) -> np.ndarray:
    """Poorly explained points: squared Mahalanobis distance to their own component beyond
    the configured χ²(D) quantile."""
    hard = fit.R[rows].argmax(1)
    d2 = fit.obs.mahalanobis_sq(fit.g.post, fit.X[rows], hard)
    return rows[d2 > chdtri(fit.X.shape[1], 1.0 - fit.cfg.birth_outlier_quantile)]


def _birth_targets(fit: Fitting, rows: np.ndarray) -> list[int | None]:
    """Targets in order: ``None`` (the poorly explained points) if there are many more of
    them than a Gaussian fit predicts, then component ids by decreasing present mass."""
    cfg = fit.cfg
    targets: list[int | None] = []
    outliers = _outlier_rows(fit, rows)
    expected = (1.0 - cfg.birth_outlier_quantile) * rows.size
    if outliers.size >= max(cfg.birth_min_points, 3.0 * expected):
        targets.append(None)
    hard = fit.R[rows].argmax(1)
    present = np.bincount(hard, minlength=fit.n_components)
    total_n = fit.total().N
    for k in np.argsort(-present, kind="stable"):
        if present[k] < 2 * cfg.birth_min_points:
            break
        cid = int(fit.ids[k])
        before = fit.birth_memory.get(cid)
        if before is not None and abs(total_n[k] - before) <= REACTIVATE_CHANGE * before:
            continue
        targets.append(cid)
    return targets


def try_births(fit: Fitting) -> int:
    """Birth moves: for the poorly explained points and for the largest components, fit
    fresh components to the targeted points and keep them if the whole-data ELBO improves."""
    cfg = fit.cfg
    rows_all = fit.present_rows()
    if rows_all.size < cfg.birth_min_points:
        return 0
    accepted = 0
    tried = 0
    for target in _birth_targets(fit, rows_all):
        if tried >= cfg.birth_max_targets:
            break
        if target is None:
            rows = _outlier_rows(fit, rows_all)
            index = None
        else:
            where = np.flatnonzero(fit.ids == target)
            if where.size == 0:
                continue
            index = int(where[0])
            rows = rows_all[fit.R[rows_all].argmax(1) == index]
        if rows.size < cfg.birth_min_points:
            continue
        tried += 1
        if propose_birth(fit, rows, index):
            accepted += 1
        elif target is not None:
            fit.birth_memory[target] = float(fit.total().N[index])  # type: ignore[index]
    return accepted


def propose_birth(fit: Fitting, rows: np.ndarray, target: int | None) -> bool:
    """One birth: fresh components for the points ``rows``, which are then reassigned among
    all components by local steps restricted to them (alternated with global steps); adopted
    if the exact ELBO improves.

    ``target`` is the index of the component the points came from (``None`` for the poorly
    explained points). For a target two variants are tried — the points may return to it, or
    not — and the better one is judged. If the target is left nearly empty, the largest fresh
    component takes its index, so that indices of existing components stay stable.
    """
    cfg = fit.cfg
    n = rows.size
    if n > cfg.birth_max_points:
        sub = np.sort(fit.rng.choice(rows, cfg.birth_max_points, replace=False))
    else:
        sub = rows
    scale = n / sub.size
    fresh = fit_fresh(fit, fit.X[sub], weight=scale)
    if fresh is None:
        return False
    K, F = fit.n_components, fresh.n_components
    total = fit.total().pad(K + F)
    R_full = np.zeros((fit.R.shape[0], K + F))
    R_full[:, :K] = fit.R
    # The summaries without the targeted points; the points are then reassigned among the
    # old components (as they stand without them) and the fresh ones.
    base = _without(fit, total, rows, R_full[rows])
    start = SuffStats(
        N=np.maximum(base.N, 0.0) + np.concatenate([np.zeros(K), fresh.N]),
        Sx=base.Sx + np.concatenate([np.zeros((K, *fresh.Sx.shape[1:])), fresh.Sx]),
        Sxx=base.Sxx + np.concatenate([np.zeros((K, *fresh.Sxx.shape[1:])), fresh.Sxx]),
        entropy=0.0,
        n_points=0,
    )
    g0 = fit.global_from(start, sorted_rank(start.N))
    rank0 = np.concatenate([fit.g.sticks.rank, K + np.arange(F)])
    Xr = fit.X[rows]
    X2r = None if fit.X2 is None else fit.X2[rows]
    # Variant "keep": the targeted points may return to their old component.
    value, R_new, rank = _refine(fit, g0, Xr, X2r, base, rank0, exclude=None)
    updates = [(rows, R_new)]
    if target is not None:
        # Variant "replace": the fresh components take over the target's present points,
        # and the other points' small share of the target is spread over their other
        # components (a valid, cheap reassignment), so that the target keeps only its
        # mass from absent batches and does not linger as a broad component. (Shares below
        # NEGLIGIBLE stay where they are.)
        mask = R_full[:, target] > NEGLIGIBLE
        mask[rows] = False
        others = np.flatnonzero(mask)
        R_o = R_full[others].copy()
        R_o[:, target] = 0.0
        R_o /= R_o.sum(1, keepdims=True)
        base2 = _without(fit, base, others, R_full[others])
        base2 = base2 + _summary(fit, others, R_o)
        alt = _refine(fit, g0, Xr, X2r, base2, rank0, exclude=target)
        if alt[0] > value:
            value, R_new, rank = alt
            updates = [(others, R_o), (rows, R_new)]
    if not value > fit.elbo_now + fit.margin():
        return False
    mass_before = float(total.N[target]) if target is not None else 0.0
    for r, resp in updates:
        R_full[r] = resp
    frozen: dict[Hashable, SuffStats] = {k: st.pad(K + F) for k, st in fit.frozen.items()}
    ids = np.concatenate([fit.ids, fit.next_id + np.arange(F)])
    cand = Candidate(R=R_full, frozen=frozen, ids=ids, rank=rank, kind="birth")
    if not fit.accept_if_better(cand):
        return False
    for cid in fit.ids[K:]:
        fit.born[int(cid)] = fit.lap
    fit.next_id += F
    if target is not None:
        fit.birth_memory.pop(int(fit.ids[target]), None)
        now = fit.total().N
        if now[target] < HANDOVER_FRACTION * mass_before:
            heir = K + int(np.argmax(now[K:]))
            perm = np.arange(K + F)
            perm[target], perm[heir] = heir, target
            fit.permute(perm)
    return True


def _summary(fit: Fitting, rows: np.ndarray, R: np.ndarray) -> SuffStats:
    """Summary of present points ``rows`` with responsibilities ``R`` (no point count)."""
    st = fit.summarize_rows(rows, R, entropy=fit.weight * assignment_entropy(R))
    return SuffStats(N=st.N, Sx=st.Sx, Sxx=st.Sxx, entropy=st.entropy, n_points=0)


def _without(fit: Fitting, total: SuffStats, rows: np.ndarray, R: np.ndarray) -> SuffStats:
    """``total`` minus the contribution of present points ``rows`` with responsibilities R."""
    st = _summary(fit, rows, R)
    return SuffStats(
        N=total.N - st.N,
        Sx=total.Sx - st.Sx,
        Sxx=total.Sxx - st.Sxx,
        entropy=total.entropy - st.entropy,
        n_points=total.n_points,
    )


def _refine(
    fit: Fitting,
    g: Globals,
    Xr: np.ndarray,
    X2r: np.ndarray | None,
    base: SuffStats,
    rank: np.ndarray,
    exclude: int | None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Alternate local steps restricted to the targeted points with global steps on the
    whole-data summary ``base`` + their summary; returns (ELBO, their responsibilities,
    stick order). ``exclude`` is a component the points may not be assigned to."""
    value = -np.inf
    R_new = np.zeros((Xr.shape[0], g.n_components))
    settle = fit.cfg.tol * max(1, Xr.shape[0])
    for _ in range(BIRTH_REFINE):
        if exclude is not None:
            elog_pi = g.elog_pi.copy()
            elog_pi[exclude] = -1e30
            g = Globals(post=g.post, sticks=g.sticks, elog_pi=elog_pi)
        R_new, H = local_step(fit.obs, g, Xr, X2r)
        st = summarize(Xr, R_new, fit.obs.second_moment, entropy=H)
        cand_total = base + SuffStats(
            N=st.N, Sx=st.Sx, Sxx=st.Sxx, entropy=st.entropy, n_points=0, pair_h=None
        )
        g, new_value = fit.best_global(cand_total, rank)
        rank = g.sticks.rank
        done = abs(new_value - value) < settle
        value = new_value
        if done:
            break
    return value, R_new, rank


# ---------------------------------------------------------------------------- merges
def merge_scores(fit: Fitting, total: SuffStats) -> np.ndarray:
    """Change of the data term of eq. (10) if components i and j merged, for all pairs
    (K, K): A(λ̂*_ij) − A(λ̂*_i) − A(λ̂*_j) + A(λ) at the global optimum."""
    best = fit.obs.posterior(fit.prior, total.N, total.Sx, total.Sxx)
    a = fit.obs.cumulant(best)
    pair = fit.obs.merge_cumulants(fit.prior, total.N, total.Sx, total.Sxx)
    score = pair - a[:, None] - a[None, :] + fit.prior_cumulant
    np.fill_diagonal(score, -np.inf)
    return score


def _merged_rank(rank: np.ndarray, i: int, j: int) -> np.ndarray:
    r = rank.astype(float).copy()
    r[i] = min(r[i], r[j])
    return compact_rank(np.delete(r, j))


def try_merges(fit: Fitting) -> int:
    """Merge moves: pairs ranked by how much merging changes the ELBO; a merge is adopted if
    the exact ELBO (including the entropy lost by the merged responsibilities) improves.
    The surviving component is the one with the smaller index (the older one)."""
    cfg = fit.cfg
    accepted = 0
    rejected: set[tuple[int, int]] = set()
    rows = fit.present_rows()
    while fit.n_components >= 2:
        total = fit.total()
        score = merge_scores(fit, total)
        K = fit.n_components
        iu, ju = np.triu_indices(K, 1)
        s = score[iu, ju]
        n_pair = total.N[iu] + total.N[ju]
        # An upper bound of what the allocation term can gain by one component fewer.
        bound = s + n_pair * np.log(2.0) + 2.0 * np.log(n_pair + 2.0) + abs(np.log(fit.alpha)) + 1.0
        order = np.argsort(-s, kind="stable")
        merged = False
        tried = 0
        for p in order:
            if tried >= cfg.merge_max_pairs:
                break
            if bound[p] <= 0:
                continue
            i, j = int(iu[p]), int(ju[p])
            pair_id = (int(fit.ids[i]), int(fit.ids[j]))
            if pair_id in rejected or any(
                fit.lap - fit.born.get(c, -MERGE_PROTECT_LAPS) < MERGE_PROTECT_LAPS for c in pair_id
            ):
                continue
            tried += 1
            # The state is at the global optimum, so the merged ELBO is the current one plus
            # the pair's data-term score, the allocation change and minus the entropy loss.
            merged_n = np.delete(total.N, j)
            merged_n[i if i < j else i - 1] += total.N[j]
            rank = _merged_rank(fit.g.sticks.rank, i, j)
            alt = sorted_rank(merged_n)
            d_alloc = max(
                elbo_alloc_optimal(merged_n, fit.alpha, rank),
                elbo_alloc_optimal(merged_n, fit.alpha, alt),
            ) - elbo_alloc_optimal(total.N, fit.alpha, fit.g.sticks.rank)
            v_upper = fit.elbo_now + float(score[i, j]) + d_alloc
            if not v_upper > fit.elbo_now + fit.margin():
                rejected.add(pair_id)
                continue
            h = 0.0
            if rows.size:
                h = fit.weight * merge_entropy_loss(fit.R[rows, i], fit.R[rows, j])
            for st in fit.frozen.values():
                if st.pair_h is not None:
                    h += float(st.pair_h[i, j])
            if not v_upper - h > fit.elbo_now + fit.margin():
                rejected.add(pair_id)
                continue
            R = fit.R.copy()
            R[:, i] += R[:, j]
            R = np.delete(R, j, axis=1)
            frozen = {k: st.merge(i, j) for k, st in fit.frozen.items()}
            cand = Candidate(R=R, frozen=frozen, ids=np.delete(fit.ids, j), rank=rank, kind="merge")
            if fit.accept_if_better(cand):
                fit.birth_memory.pop(pair_id[0], None)
                accepted += 1
                merged = True
                break
            rejected.add(pair_id)
        if not merged:
            break
    return accepted


# ---------------------------------------------------------------------------- deletes
def try_deletes(fit: Fitting) -> int:
    """Delete moves: a small component (N_k below ``delete_max_mass``, empty ones included)
    is removed, its present points are reassigned by a local step over the other components
    and its mass in absent batches is merged into the closest component; adopted if the ELBO
    does not decrease (removing an empty component leaves it unchanged)."""
    cfg = fit.cfg
    accepted = 0
    tried: set[int] = set()
    while fit.n_components >= 2:
        total = fit.total()
        small = [
            int(k)
            for k in np.argsort(total.N, kind="stable")
            if total.N[k] < cfg.delete_max_mass and int(fit.ids[k]) not in tried
        ]
        if not small:
            break
        j = small[0]
        tried.add(int(fit.ids[j]))
        K = fit.n_components
        others = np.delete(np.arange(K), j)
        if any(st.N[j] > 0 for st in fit.frozen.values()):
            score = merge_scores(fit, total)[j].copy()
            score[j] = -np.inf
            partner = int(np.argmax(score))
            frozen = {k: st.merge(partner, j) for k, st in fit.frozen.items()}
        else:
            frozen = {k: st.take(others) for k, st in fit.frozen.items()}
        rank = compact_rank(np.delete(fit.g.sticks.rank, j))
        g = fit.global_from(total.take(others), rank)
        R = np.zeros((fit.R.shape[0], K - 1))
        for b, brows in enumerate(fit.batches):
            if fit.visited[b]:
                X2 = None if fit.X2 is None else fit.X2[brows]
                R[brows], _ = local_step(fit.obs, g, fit.X[brows], X2)
        cand = Candidate(R=R, frozen=frozen, ids=fit.ids[others], rank=rank, kind="delete")
        if fit.accept_if_better(cand, allow_equal=True):
            accepted += 1
    return accepted
