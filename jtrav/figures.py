"""Evaluation figures (matplotlib, PNG): hazard overlays on held-out frames, ROC and PR curves.

The overlay follows the layout of the paper's Fig. 4: the NavCam image, the wheel tracks coloured
by measured slip (rock negatives marked), and the predicted hazard (traversability) heat map; a
fourth panel shows the image-row prior, its alarm boundary and how much of the image it alarms on. The ROC / PR figure draws the model beside
every reference predictor of `jtrav.references` on the same pixels.
"""


import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from sklearn.metrics import precision_recall_curve, roc_curve  # noqa: E402
from jtrav.rundir import FeaturesDir
from input_pipeline import m2020


def roc_pr(path, curves, *, title=""):
    """ROC and PR curves of the model beside the reference predictors, each operating point (its
    calib threshold) marked. `curves`: {name: (score_N, unsafe_N, threshold or None)}, high = unsafe."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.6))
    chance = None
    for i, (name, (score_N, unsafe_N, threshold)) in enumerate(curves.items()):
        unsafe_N = np.asarray(unsafe_N, bool)
        if not 0 < unsafe_N.sum() < unsafe_N.size:
            continue
        chance = unsafe_N.mean()
        fpr, tpr, _ = roc_curve(unsafe_N, score_N)
        prec, rec, _ = precision_recall_curve(unsafe_N, score_N)
        auc = np.trapezoid(tpr, fpr)
        style = dict(lw=2.2, c="k", zorder=5) if name == "model" else dict(lw=1.1, c=f"C{i}", ls="--" if i % 2 else "-")
        a.plot(fpr, tpr, label=f"{name} (AUROC {auc:.3f})", **style)
        b.plot(rec, prec, label=name, **style)
        if threshold is not None:
            alarm = score_N >= threshold
            tp, fp = np.sum(alarm & unsafe_N), np.sum(alarm & ~unsafe_N)
            a.plot([fp / (~unsafe_N).sum()], [tp / unsafe_N.sum()], "o", c=style["c"], ms=4)
            if tp + fp:
                b.plot([tp / unsafe_N.sum()], [tp / (tp + fp)], "o", c=style["c"], ms=4)
    if chance is not None:
        b.axhline(chance, ls=":", c="grey", label="chance")
    a.plot([0, 1], [0, 1], ls=":", c="grey")
    a.set(xlabel="false positive rate", ylabel="true positive rate", title=f"ROC {title}")
    b.set(xlabel="recall", ylabel="precision", title="precision-recall (dots: calib thresholds)", ylim=(0, 1.02))
    if chance is not None:
        a.legend(loc="lower right", fontsize=7)
        b.legend(loc="upper right", fontsize=7)
    else:
        a.text(0.5, 0.5, "one class only: no curve", ha="center", transform=a.transAxes)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _raw_image(source, ex):
    """The example's left NavCam image from the sols the features were made from, or None."""
    try:
        ds = m2020.open_dataset(FeaturesDir(str(source.dir)).raw_sols())
        sol = ds.sols[int(ex["sol_index"])]
        return sol.name, sol.frames[int(ex["frame_index"])].load_left()
    except Exception:  # figures must not fail an evaluation; the panel says the image is missing
        return None, None


def hazard_overlays(path, model, examples, source, *, width, slip_threshold, alarm_threshold, row_prior=None,
                    model_auroc=None):
    """One row per example: image | tracks by slip + rocks | hazard heat map over the image
    (colour scale 0 .. twice the alarm threshold, so alarmed pixels are the upper half; the alarm
    contour drawn) | the image-row prior with its own alarm region (`row_prior`: the protocol row of
    the `row` reference: sign, threshold, auroc), so one sees whether the model beats it."""
    if not examples:
        return
    hazard = jax.jit(lambda f, hw: model.hazard_image(f, hw)[0], static_argnums=1)
    ncol = 4 if row_prior and row_prior.get("threshold") is not None else 3
    fig, axes = plt.subplots(len(examples), ncol, figsize=(4.4 * ncol, 3.4 * len(examples)), squeeze=False)
    for row, ex in zip(axes, examples):
        h, w = (int(v) for v in ex["image_hw"])
        out_hw = (max(1, round(h * width / w)), width)
        haz = np.asarray(hazard(ex["feats"][None], out_hw))[0]
        name, img = _raw_image(source, ex)
        extent = (-0.5, w - 0.5, h - 0.5, -0.5)  # pixel centres at integers
        label = f"{name or 'sol ' + str(int(ex['sol_index']))} frame {int(ex['frame_index'])}"
        for ax in row:
            if img is not None:
                ax.imshow(img, cmap="gray", extent=extent)
            else:
                ax.imshow(np.full((h, w), 0.5), cmap="gray", vmin=0, vmax=1, extent=extent)
            ax.set_xticks([])
            ax.set_yticks([])
        row[0].set_title(label if img is not None else f"{label} (image not found)", fontsize=9)
        t = ex["track_mask"]
        sc = row[1].scatter(ex["track_uv"][t, 0], ex["track_uv"][t, 1], c=ex["track_slip"][t], s=2,
                            cmap="viridis", vmin=0, vmax=max(slip_threshold * 1.5, 1e-3))
        n = ex["neg_mask"]
        row[1].scatter(ex["neg_uv"][n, 0], ex["neg_uv"][n, 1], c="red", s=2, marker="x", label="rocks")
        row[1].set_title("tracks by slip (red: rock negatives)", fontsize=9)
        fig.colorbar(sc, ax=row[1], fraction=0.035, label="slip")
        hm = row[2].imshow(haz, cmap="inferno", alpha=0.6, extent=extent, vmin=0,
                           vmax=max(2 * alarm_threshold, 1e-3))
        ys = (np.arange(out_hw[0]) + 0.5) * h / out_hw[0] - 0.5
        xs = (np.arange(out_hw[1]) + 0.5) * w / out_hw[1] - 0.5
        if haz.min() < alarm_threshold <= haz.max():
            row[2].contour(xs, ys, haz, levels=[alarm_threshold], colors="cyan", linewidths=0.8)
        auc = "" if model_auroc is None else f", AUROC {model_auroc:.3f}"
        row[2].set_title(f"model hazard max(q90 - q10, q50){auc}; cyan: alarm >= {alarm_threshold:.3f}", fontsize=8)
        fig.colorbar(hm, ax=row[2], fraction=0.035)
        if ncol == 4:
            # the row prior at each pixel: its row / image height, in the direction chosen on calib
            prior = row_prior["sign"] * np.repeat((ys / h)[:, None], out_hw[1], 1)
            thr = row_prior["threshold"]
            # its score as a heat map (it only orders rows), the alarm boundary in cyan, and the share of
            # the image it alarms on: a calib threshold below every row alarms everywhere, and says so
            row[3].imshow(prior, cmap="inferno", alpha=0.6, extent=extent)
            if prior.min() < thr <= prior.max():
                row[3].contour(xs, ys, prior, levels=[thr], colors="cyan", linewidths=0.8)
            ra = row_prior.get("auroc")
            row[3].set_title(f"image-row prior (AUROC {'n/a' if ra is None else f'{ra:.3f}'}); "
                             f"alarms on {np.mean(prior >= thr):.0%} of the image", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
