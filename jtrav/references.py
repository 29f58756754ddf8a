"""Reference predictors, scored beside the model on the same pixels with the same threshold rule.

A hazard score that beats these says the model learned something an image statistic does not give:

- trivial (need nothing but the image and stereo): `row` (the pixel's image row / image height:
  far ground is high in the image), `range` (stereo range, m), `brightness` (5x5 mean of the
  [0, 1] image), `contrast` (9x9 local standard deviation). Their direction (is high or low
  hazardous?) and their alarm threshold are chosen on the calib sols, like the model's threshold.
- truth-informed (synthetic sols only): `terrain_lookup` (the mean training-split slip of the
  pixel's truth terrain class; a reference, not a bound: slip also depends on slope and heading)
  `pixel_oracle` (the noise-free slip the rover would feel standing on the pixel's own ground point,
  heading from its position at the image: class and slope there, the dense truth's function; the best
  a per-pixel predictor could do, driven pixels only) and `ceiling` (the noise-free expected slip of
  the pixel's interval, from the simulator's truth: the best any slip predictor could rank measured
  slip; driven pixels only). The gap between the pixel oracle and the ceiling is what no per-pixel
  model can know: the heading the rover will take and which wheels touch what.

Range, brightness, contrast and the truth class come from the dataset's `track_ref` / `neg_ref`
columns (`input_pipeline.records.REF_COLUMNS`), the ceiling from `seg_true_slip`; a dataset made
without them has those references marked unavailable, with the reason.
"""

from __future__ import annotations

import numpy as np
from jtrav.metrics import Ranked

TRIVIAL = ("row", "range", "brightness", "contrast")
TRUTH = ("terrain_lookup", "pixel_oracle", "ceiling")
SLIP_ONLY = ("pixel_oracle", "ceiling")   # slips, undefined on rock pixels: not scored where rocks are in the set
# columns of the examples' track_ref / neg_ref rows (input_pipeline.records.REF_COLUMNS)
_COLUMN = {"range": 0, "brightness": 1, "contrast": 2}
ORIENTED = TRIVIAL  # references whose direction is chosen on calib; the truth ones are slip already

NO_REF = "the dataset has no track_ref / neg_ref columns (features made before they existed)"
NO_TRUE = "the dataset has no seg_true_slip (real data, or features made before it existed)"
NO_PIXEL = "the dataset's track_ref has no pixel_slip column (features made before it existed)"
PIXEL_SLIP = 4  # column of track_ref (input_pipeline.records.REF_COLUMNS)


def class_slip_table(class_N, slip_N) -> dict:
    """Mean slip of each truth class over training pixels, and the overall mean for unseen classes."""
    class_N, slip_N = np.asarray(class_N), np.asarray(slip_N, np.float64)
    ok = np.isfinite(class_N) & (class_N >= 0) & np.isfinite(slip_N)
    if not ok.any():
        return {}
    c = class_N[ok].astype(np.int64)
    sums, counts = np.bincount(c, weights=slip_N[ok]), np.bincount(c)
    return {"mean_slip": [float(s / n) if n else None for s, n in zip(sums, counts)],
            "pixels": [int(n) for n in counts], "default": float(slip_N[ok].mean())}


def lookup(table: dict, class_N) -> np.ndarray:
    """Training slip of each pixel's class; the overall training mean for unknown or unseen classes."""
    class_N = np.asarray(class_N)
    per = np.array([table["default"] if v is None else v for v in table["mean_slip"]], np.float64)
    idx = np.where(np.isfinite(class_N), class_N, -1).astype(np.int64)
    known = (idx >= 0) & (idx < per.size)
    return np.where(known, per[np.clip(idx, 0, per.size - 1)], table["default"])


def raw_scores(pix: dict, *, class_table: dict | None) -> tuple[dict, dict]:
    """({name: score_N with NaN where undefined}, {name: why it is unavailable}) for `pix`
    (the evaluation's pixel table: `row`, optional `ref` N x 4 and `true_slip`)."""
    scores, missing = {"row": np.asarray(pix["row"], np.float64)}, {}
    ref = pix.get("ref")
    for name, col in _COLUMN.items():
        if ref is None:
            missing[name] = NO_REF
        else:
            scores[name] = ref[:, col].astype(np.float64)
    if ref is None:
        missing["terrain_lookup"] = NO_REF
    elif not class_table:
        missing["terrain_lookup"] = "no training pixel has a truth class (real data)"
    elif not np.any(ref[:, 3] >= 0):
        missing["terrain_lookup"] = "no evaluated pixel has a truth class (real data)"
    else:
        scores["terrain_lookup"] = lookup(class_table, ref[:, 3])
    if ref is None:
        missing["pixel_oracle"] = NO_REF
    elif ref.shape[1] <= PIXEL_SLIP:
        missing["pixel_oracle"] = NO_PIXEL
    elif not np.any(np.isfinite(ref[:, PIXEL_SLIP])):
        missing["pixel_oracle"] = "no evaluated pixel has a truth ground point (real data)"
    else:
        scores["pixel_oracle"] = ref[:, PIXEL_SLIP].astype(np.float64)
    true = pix.get("true_slip")
    if true is None:
        missing["ceiling"] = NO_TRUE
    elif not np.any(np.isfinite(true)):
        missing["ceiling"] = "no interval has a truth expected slip (real data)"
    else:
        scores["ceiling"] = np.asarray(true, np.float64)
    return scores, missing


def fill_value(score_N) -> float:
    """What a reference says where it is undefined (no stereo range): its median, so a missing value
    is neither hazardous nor safe; 0 if it is never defined."""
    v = np.asarray(score_N, np.float64)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else 0.0


def filled(score_N, value: float) -> tuple[np.ndarray, int]:
    s = np.asarray(score_N, np.float64)
    bad = ~np.isfinite(s)
    return np.where(bad, value, s), int(bad.sum())


def orientation(score_N, unsafe_N) -> int:
    """+1 if high scores mean unsafe on these (calib) pixels, else -1: the side with AUROC >= 0.5."""
    auroc = Ranked(score_N, unsafe_N).stats()[0]
    return -1 if np.isfinite(auroc) and auroc < 0.5 else 1
