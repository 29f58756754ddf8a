"""The one split policy of the project: whole sols, stratified by region, or a region held out.

`assign_splits(sols, *, seed, holdout_region=None)` -> {sol name: "train" | "calib" | "test"}.
The simulator writes its result into the manifest (as "calibration", the format's word), and
`input_pipeline.features` calls it for sols whose manifest split is null. NumPy only.

Rules:
- A sol's manifest split is kept when it has one ("calibration" and "calib" are the same split);
  an unknown split name is an error naming the sol.
- Sols without one are split by whole sol, stratified by region: each region gives its own share
  to each split, so every split sees every region that has enough sols. Totals: test and calib
  each get round(fraction * n) sols (default 20% each; at least one each when n >= 3), spread
  over the regions by largest remainder of fraction * n_region (ties broken by the seed); within a
  region a seeded permutation picks which sols.
- `holdout_region=R` (domain-shift evaluation): every sol of R is test, whatever the manifest
  says; no other sol is test; the other sols are split into train and calib as above (calib
  keeps its fraction of all sols). R must be one of the sols' regions.
"""

from __future__ import annotations


import numpy as np

SPLITS = ("train", "calib", "test")
ALIASES = {"calibration": "calib"}
MANIFEST_NAME = {"train": "train", "calib": "calibration", "test": "test"}   # the manifest's words
FRACTIONS = {"calib": 0.2, "test": 0.2}
_SALT = 7919


def _get(sol, key):
    return sol.get(key) if isinstance(sol, dict) else getattr(sol, key, None)


def canonical(split, *, where: str) -> str:
    """'calibration' -> 'calib'; ValueError naming `where` for a name outside SPLITS."""
    s = ALIASES.get(split, split)
    if s not in SPLITS:
        raise ValueError(f"{where}: manifest field 'split' is {split!r}, expected one of {SPLITS} (or 'calibration')")
    return s


def _largest_remainder(want_R, total, cap_R, rng):
    """Integers near want_R, summing to `total`, each <= cap_R (random tie-break)."""
    n = np.minimum(np.floor(want_R).astype(int), cap_R)
    rem = want_R - np.floor(want_R)
    tie = rng.random(len(want_R))
    for r in sorted(range(len(want_R)), key=lambda r: (-rem[r], tie[r])):
        if n.sum() >= total:
            break
        if n[r] < cap_R[r]:
            n[r] += 1
    while n.sum() < total and (n < cap_R).any():          # rounding left some over: any region with room
        r = int(np.flatnonzero(n < cap_R)[np.argmax(tie[n < cap_R])])
        n[r] += 1
    return n


def _stratified(todo, *, rng, fractions, n_total, splits):
    """Assign `splits` (in order) to the sols of `todo` by region; the rest are train."""
    regions = sorted({_get(s, "region") or "" for s in todo})
    members = {r: [s for s in todo if (_get(s, "region") or "") == r] for r in regions}
    order = {r: rng.permutation(len(members[r])) for r in regions}
    size = np.array([len(members[r]) for r in regions])
    taken = np.zeros(len(regions), int)
    out = {}
    for split in splits:
        f = float(fractions[split])
        total = max(1, int(round(f * n_total))) if n_total >= 3 and f > 0 else 0
        total = min(total, int((size - taken).sum()))
        got = _largest_remainder(f * size, total, size - taken, rng)
        for r_i, r in enumerate(regions):
            for k in order[r][taken[r_i]: taken[r_i] + got[r_i]]:
                out[_get(members[r][k], "name")] = split
        taken += got
    for s in todo:
        out.setdefault(_get(s, "name"), "train")
    return out


def assign_splits(sols, *, seed: int, holdout_region: str | None = None, fractions: dict | None = None) -> dict[str, str]:
    """Sol name -> split (module docstring). `sols`: objects or dicts with name, region, split."""
    sols = list(sols)
    fr = dict(FRACTIONS)
    if fractions:
        fr.update({ALIASES.get(k, k): float(v) for k, v in fractions.items() if ALIASES.get(k, k) in FRACTIONS})
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _SALT]))
    if holdout_region is not None:
        regions = sorted({_get(s, "region") for s in sols if _get(s, "region") is not None})
        if holdout_region not in regions:
            raise ValueError(f"--holdout-region {holdout_region!r}: no sol has that region; regions are {regions}")
        rest = [s for s in sols if _get(s, "region") != holdout_region]
        out = {_get(s, "name"): "test" for s in sols if _get(s, "region") == holdout_region}
        out.update(_stratified(rest, rng=rng, fractions=fr, n_total=len(sols), splits=("calib",)))
        return out
    out = {}
    for s in sols:
        if _get(s, "split") is not None:
            out[_get(s, "name")] = canonical(_get(s, "split"), where=f"sol {_get(s, 'name')}")
    todo = [s for s in sols if _get(s, "split") is None]
    if todo:
        out.update(_stratified(todo, rng=rng, fractions=fr, n_total=len(todo), splits=("test", "calib")))
    return out


