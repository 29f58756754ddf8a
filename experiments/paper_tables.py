"""The paper's Table I (ablations) and Table II (baselines) on the synthetic benchmark: one config per row.

    python launch.py sweep --config experiments/paper_tables.py --workdir W [--seeds 0-4] [--parallel K] [--quick]
    python launch.py train --config experiments/paper_tables.py:ROW --workdir W/one_row   # one row by hand

Every row is experiments/default.py (the main job's decoder, data and schedule) with only the
objective changed, so differences come from the objectives; jtrav/objectives.py and
docs/baselines.md say what each row computes. `:ROW` names a row; `:ROW,quick` is its `--quick`
version (the ci world's tiny model and few steps, experiments/smoke.py). The reference predictors
of the evaluation (image row, range, brightness, contrast, terrain lookup, ceiling) are rows of
both tables too; they need no training (every run's evaluation scores them on the same pixels).

Hyper-parameter budget (the same for every objective): `CANDIDATES[row]` lists the configurations
tried, as override lists; the sweep trains each on seed 0, scores it on the calib sols only
(protocol AUROC) and runs every seed with the best. The budget here is 1 per objective, its
published hyper-parameters (the paper's for ours, each baseline's paper or public code for the
others; docs/baselines.md); `--quick` tries 2 per row to exercise the selection.
"""

from experiments.default import get_config as _default
from experiments.smoke import get_config as _smoke
from jtrav import objectives

# row -> (objective, config overrides that make the row, tables it belongs to, label)
ROWS = {
    "ours": ("ours", {}, ("I", "II"), "ours (full: L_rank + L_mask + L_MM)"),
    "ours_no_mm": ("ours", {"stage1.lambda_mm": 0.0}, ("I",), "ours, lambda_MM = 0"),
    "ours_no_rnc": ("ours", {"stage1.w_rank": 0.0}, ("I",), "ours, no Rank-N-Contrast (0.05 L_mask + L_MM)"),
    # stage 2 of V-STRONG estimates a mean (the prototype) by AdamW: a 10x step so that 200 steps
    # reach coordinates of the mean unit feature (~0.1-0.5) rather than stopping short of them
    "vstrong": ("vstrong", {"stage2.lr": 3e-2}, ("II",), "V-STRONG (Jung et al. 2024)"),
    "sterling": ("sterling", {}, ("II",), "STERLING (Karnan et al. 2023)"),
    "castro": ("castro", {}, ("II",), "Castro et al. 2023, slip regression"),
}

# row -> list of candidate override lists (the hyper-parameter budget; [] = the row as it stands)
CANDIDATES = {row: [[]] for row in ROWS}
# --quick tries 2 per row (the stage-1 learning rate) so that the selection itself is exercised
QUICK_CANDIDATES = {row: [[], ["--config.stage1.lr=3e-3"]] for row in ROWS}


def _set(c, key, value):
    node, *path = key.split(".")
    target = c[node]
    for p in path[:-1]:
        target = target[p]
    target[path[-1]] = value


def get_config(arg=None):
    row, _, mode = (arg or "ours").partition(",")
    if row not in ROWS:
        raise ValueError(f"experiments/paper_tables.py: unknown row {row!r} (rows: {', '.join(ROWS)})")
    if mode not in ("", "quick"):
        raise ValueError(f"experiments/paper_tables.py: unknown mode {mode!r} (known: quick)")
    c = _smoke() if mode == "quick" else _default()
    name, overrides, _, _ = ROWS[row]
    objectives.configure(c, name)
    if name == "ours":
        c.stage1.w_rank = 1.0 - c.stage1.w_mask  # explicit, so the ablation's override has a field
    for k, v in overrides.items():
        _set(c, k, v)
    if mode == "quick":
        c.stage1.steps, c.stage1.warmup_steps = 30, 3
        c.stage2.steps, c.stage2.warmup_steps = 10, 2
        c.eval.n_boot = 100
    c.row = row
    return c

# The paper's own results (Chiu et al., "Learning to Drive on Mars", Tables I and II: 35 held-out
# Mars 2020 sols, frozen DINOv2 ViT-L/14 features, mean +- std over 5 seeds). They go in a table of
# their own: the settings differ (real images and a foundation encoder against a synthetic world and a
# stand-in encoder), so jtrav's sweep compares orderings of the rows, never values. `means` holds the
# same numbers as floats for that comparison; "spearman" is the paper's quantile rho (q50 vs slip on
# driven pixels), reported for Table I's rows only.
PAPER = {
    "source": "Chiu et al., Learning to Drive on Mars (JPL / USC), Tables I and II",
    "columns": ["auroc", "ap", "precision", "recall", "f1", "spearman"],
    "rows": {
        "ours": ["0.874 ± 0.003", "0.878 ± 0.004", "0.835 ± 0.011", "0.695 ± 0.020", "0.758 ± 0.008", "0.721 ± 0.007"],
        "ours_no_mm": ["0.723 ± 0.022", "0.745 ± 0.016", "-", "-", "-", "0.316 ± 0.051"],
        "ours_no_rnc": ["0.778 ± 0.009", "0.765 ± 0.017", "-", "-", "-", "0.703 ± 0.007"],
        "vstrong": ["0.645 ± 0.016", "0.670 ± 0.014", "0.958 ± 0.010", "0.118 ± 0.011", "0.210 ± 0.017", "-"],
        "sterling": ["0.636 ± 0.010", "0.612 ± 0.012", "0.751 ± 0.088", "0.080 ± 0.054", "0.137 ± 0.089", "-"],
        "castro": ["0.816 ± 0.013", "0.802 ± 0.019", "0.794 ± 0.017", "0.486 ± 0.034", "0.602 ± 0.030", "-"],
    },
    "means": {
        "ours": {"auroc": 0.874, "ap": 0.878, "precision": 0.835, "recall": 0.695, "f1": 0.758, "spearman": 0.721},
        "ours_no_mm": {"auroc": 0.723, "ap": 0.745, "spearman": 0.316},
        "ours_no_rnc": {"auroc": 0.778, "ap": 0.765, "spearman": 0.703},
        "vstrong": {"auroc": 0.645, "ap": 0.670, "precision": 0.958, "recall": 0.118, "f1": 0.210},
        "sterling": {"auroc": 0.636, "ap": 0.612, "precision": 0.751, "recall": 0.080, "f1": 0.137},
        "castro": {"auroc": 0.816, "ap": 0.802, "precision": 0.794, "recall": 0.486, "f1": 0.602},
    },
    "note": ("Precision, recall and F1 are at each paper's own operating point; the paper gives no F1 for the "
             "ablations and no rank correlation for the baselines ('-')."),
}
