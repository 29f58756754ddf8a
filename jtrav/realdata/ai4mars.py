"""AI4Mars terrain labels (Swan et al., CVPR Workshops 2021): read the download as distributed and
score a trained run's hazard against its four terrain classes (docs/real_images.md).

Layout read (`ai4mars-dataset-merged-0.1/`, mission `msl`; release 0.6 has the same folders one
level deeper, under `msl/ncam/`; `locate` finds the folder holding `images/edr` and `labels/`
and says which release's layout it is):

    msl/images/edr/<S>.JPG                     Curiosity NavCam image, stem S (e.g. NLA_..EDR_F..M1)
    msl/images/mxy/<S with EDR -> MXY>.png     rover mask: non-zero = rover pixel
    msl/images/rng-30m/<S with EDR -> RNG>.png range mask: non-zero = farther than 30 m
    msl/labels/train/<S>.png                   crowd labels (merged)
    msl/labels/test/masked-gold-min{1,2,3}-100agree/<S>_merged.png   expert-checked test labels

Label file -> image: drop `.png`, then a trailing `_merged`; the rest is the image stem S (the
first `EDR` in S becomes `MXY` / `RNG` for the masks). Label values 0 soil, 1 bedrock, 2 sand,
3 big rock, 255 unlabelled. A pixel is scored only if it is labelled, not rover and not beyond
30 m. A label whose image or masks are missing, or whose image is not the mission's nominal
NavCam size, is skipped and counted with its reason (never scored on a guessed geometry).

Each image is resampled to the run's trained angular resolution (`geometry`), cut into windows
of the trained frame size (padded by reflection where the image is smaller) so that the encoder
resizes each window exactly as it resized a training frame, and the hazard is stitched back.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from jtrav.errors import DataError
from jtrav.realdata import geometry
from input_pipeline.features import image_stats
from jtrav import evaluate as je
from jtrav import metrics as jm

CLASSES = ("soil", "bedrock", "sand", "big_rock")
SOIL, BEDROCK, SAND, BIG_ROCK = range(4)
UNLABELLED = 255
LABEL_SETS = {
    "train": ("labels", "train"),
    "test-min1": ("labels", "test", "masked-gold-min1-100agree"),
    "test-min2": ("labels", "test", "masked-gold-min2-100agree"),
    "test-min3": ("labels", "test", "masked-gold-min3-100agree"),
}
IMAGE_DIR, ROVER_DIR, RANGE_DIR = ("images", "edr"), ("images", "mxy"), ("images", "rng-30m")
# Missions whose layout this reader knows. MER's part of the download is laid out differently (its
# test labels are matched to images through a CSV, its images sit in images/eff), so it is refused.
READ_MISSIONS = ("msl",)
# hazardous vs benign terrain: the positives and negatives of each scored set
SETS = {
    "hazard": ((SAND, BIG_ROCK), (SOIL, BEDROCK)),
    "sand": ((SAND,), (SOIL, BEDROCK)),
    "big_rock": ((BIG_ROCK,), (SOIL, BEDROCK)),
}
PREDICTORS = ("model", "row", "brightness", "contrast")


class LayoutError(DataError):
    """The folder is not an AI4Mars download as distributed; the message names the missing path."""


@dataclasses.dataclass(frozen=True)
class Sample:
    name: str                 # image stem
    image: pathlib.Path
    label: pathlib.Path
    rover: pathlib.Path
    range: pathlib.Path


def image_stem(label_name: str) -> str:
    """The image stem a label file belongs to: `X_merged.png` and `X.png` both give `X`."""
    stem = label_name[:-4] if label_name.lower().endswith(".png") else label_name
    return stem[: -len("_merged")] if stem.endswith("_merged") else stem


def mask_names(stem: str) -> tuple[str, str]:
    """(rover mask, range mask) file names of an image stem."""
    return stem.replace("EDR", "MXY", 1) + ".png", stem.replace("EDR", "RNG", 1) + ".png"


def _require_dir(path: pathlib.Path, what: str) -> pathlib.Path:
    if not path.is_dir():
        raise LayoutError(f"{path}: missing folder ({what}); expected the AI4Mars layout "
                          "MISSION/images/{edr,mxy,rng-30m} and MISSION/labels/{train,test/masked-gold-minK-100agree} "
                          "(releases up to 0.5) or the same under MISSION/ncam/ (release 0.6)")
    return path


# The layouts of the releases, newest first: where, under the download, the folder holding
# images/edr and labels/ sits (release 0.6 nests MSL NavCam one level deeper, under ncam/).
LAYOUTS = (("0.6", ("{mission}", "ncam")), ("0.1", ("{mission}",)))


def _holds_layout(folder: pathlib.Path) -> bool:
    return folder.joinpath(*IMAGE_DIR).is_dir() and (folder / "labels").is_dir()


def locate(root, mission: str) -> tuple[pathlib.Path, str]:
    """(folder, release layout) of a mission's part of the download under `root`: the folder that
    holds images/edr and labels/ (`LAYOUTS`, looked for in `root` and in each folder directly in
    it, e.g. the zip's ai4mars-dataset-merged-0.6/). None holds both: LayoutError naming the first
    missing folder of the layout the download comes closest to."""
    if mission not in READ_MISSIONS:
        geometry.nominal(mission)  # an unknown mission: refused for its geometry first
        raise LayoutError(f"mission {mission!r}: its part of the AI4Mars download is not read here "
                          f"(readable: {READ_MISSIONS}); see docs/real_images.md")
    root = pathlib.Path(root)
    if not root.is_dir():
        raise LayoutError(f"{root}: missing folder (the AI4Mars download, e.g. ai4mars-dataset-merged-0.6)")
    if mission in root.parts[-2:] and _holds_layout(root):  # the mission's folder itself was given
        return root, "0.6" if root.name == "ncam" else "0.1"
    bases = [root, *sorted(p for p in root.iterdir() if p.is_dir() and p.name != mission)]
    for base in bases:
        for name, parts in LAYOUTS:
            folder = base.joinpath(*(x.format(mission=mission) for x in parts))
            if _holds_layout(folder):
                return folder, name
    m = _require_dir(root / mission, f"the {mission} part of the download")
    nested = m / "ncam"
    return (nested, "0.6") if nested.is_dir() else (m, "0.1")


def mission_root(root, mission: str) -> pathlib.Path:
    """The folder of a mission's part of the download that holds images/ and labels/ (`locate`)."""
    return locate(root, mission)[0]


def find_samples(root, *, mission: str = "msl", labels: str = "test-min3",
                 limit: int | None = None) -> tuple[list[Sample], dict]:
    """The labelled images of one label set, sorted by label file name, and {reason: [label names]} skipped."""
    if labels not in LABEL_SETS:
        raise ValueError(f"labels {labels!r}: expected one of {tuple(LABEL_SETS)}")
    m = mission_root(root, mission)
    dirs = {k: _require_dir(m.joinpath(*p), w) for k, p, w in (
        ("image", IMAGE_DIR, "NavCam images"), ("rover", ROVER_DIR, "rover masks"),
        ("range", RANGE_DIR, "30 m range masks"), ("label", LABEL_SETS[labels], f"labels {labels}"))}
    images = {p.stem: p for p in dirs["image"].iterdir() if p.suffix.lower() in (".jpg", ".jpeg")}
    samples, skipped = [], {}
    for lab in sorted(p for p in dirs["label"].iterdir() if p.suffix.lower() == ".png"):
        stem = image_stem(lab.name)
        rover, rng = (dirs[k] / n for k, n in zip(("rover", "range"), mask_names(stem)))
        why = ("no image" if stem not in images else "no rover mask" if not rover.is_file()
               else "no range mask" if not rng.is_file() else None)
        if why:
            skipped.setdefault(why, []).append(lab.name)
            continue
        samples.append(Sample(stem, images[stem], lab, rover, rng))
        if limit is not None and len(samples) >= limit:
            break
    return samples, skipped


def _read(path: pathlib.Path, what: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
            a = np.asarray(im.convert("L") if what == "image" and im.mode not in ("L", "I;16") else im)
    except (OSError, ValueError, SyntaxError) as e:
        raise DataError(f"{path}: unreadable {what} ({e})") from None
    if a.ndim == 3 and np.all(a == a[..., :1]):
        a = a[..., 0]  # a grey PNG stored with three equal channels
    if a.ndim != 2:
        raise DataError(f"{path}: {what} must be a single-channel image, got shape {a.shape}")
    return a


def load_sample(s: Sample) -> dict:
    """image (uint8 H x W), label (uint8), rover and beyond (bool): checked against each other."""
    image = _read(s.image, "image")
    if image.dtype != np.uint8:
        raise DataError(f"{s.image}: expected an 8-bit image, got {image.dtype}")
    label = _read(s.label, "label")
    bad = np.setdiff1d(np.unique(label), [SOIL, BEDROCK, SAND, BIG_ROCK, UNLABELLED])
    if bad.size:
        raise DataError(f"{s.label}: label values {bad[:5].tolist()} are none of 0-3 (terrain) or 255 (unlabelled)")
    out = {"image": image, "label": label.astype(np.uint8)}
    for key, path in (("rover", s.rover), ("beyond", s.range)):
        m = _read(path, "mask")
        out[key] = m != 0
    for key, path in (("label", s.label), ("rover", s.rover), ("beyond", s.range)):
        if out[key].shape != image.shape:
            raise DataError(f"{path}: shape {out[key].shape} differs from its image {s.image.name} {image.shape}")
    return out


def scored_mask(label, rover, beyond) -> np.ndarray:
    """Pixels that count: labelled, not rover, not beyond 30 m."""
    return (np.asarray(label) != UNLABELLED) & ~np.asarray(rover, bool) & ~np.asarray(beyond, bool)


def excluded_counts(label, rover, beyond) -> dict:
    """Pixels each rule removes, in order (a pixel is counted by the first rule that removes it)."""
    unl = np.asarray(label) == UNLABELLED
    rov = np.asarray(rover, bool) & ~unl
    far = np.asarray(beyond, bool) & ~unl & ~rov
    return {"unlabelled": int(unl.sum()), "rover": int(rov.sum()), "beyond_30m": int(far.sum())}


# ---------------------------------------------------------------------------------------- hazard
def window_origins(n: int, w: int) -> list[int]:
    """Starts of windows of length w covering 0..n (n >= w): every w, the last flush with the end."""
    starts = list(range(0, n - w + 1, w))
    if starts[-1] + w < n:
        starts.append(n - w)
    return starts


def predict_tiled(predict, image_HxW, window_hw, *, batch: int = 8) -> np.ndarray:
    """Hazard of an image of any size from a predictor of trained-size windows (mean where they overlap)."""
    img = np.asarray(image_HxW)
    H, W = img.shape
    wh, ww = (int(v) for v in window_hw)
    ph, pw = max(0, wh - H), max(0, ww - W)
    if ph or pw:
        # reflection keeps the texture statistics of the border instead of a flat band
        img = np.pad(img, ((0, ph), (0, pw)), mode="reflect" if min(H, W) > 1 else "edge")
    Hp, Wp = img.shape
    origins = [(y, x) for y in window_origins(Hp, wh) for x in window_origins(Wp, ww)]
    acc, cnt = np.zeros((Hp, Wp), np.float64), np.zeros((Hp, Wp), np.float64)
    for i in range(0, len(origins), batch):
        chunk = origins[i:i + batch]
        tiles = np.stack([img[y:y + wh, x:x + ww] for y, x in chunk])
        haz = np.asarray(predict(tiles), np.float64)
        for (y, x), h in zip(chunk, haz):
            acc[y:y + wh, x:x + ww] += h
            cnt[y:y + wh, x:x + ww] += 1
    return (acc / cnt)[:H, :W].astype(np.float32)


def score_image(arrays: dict, *, predict, factor: float, window_hw, max_pixels: int | None, rng) -> dict:
    """Per scored pixel of one image (at the trained resolution): label, model hazard, references."""
    img = geometry.resample_to(arrays["image"], factor=factor)
    lab = geometry.resample_to(arrays["label"], factor=factor, nearest=True)
    rov = geometry.resample_to(arrays["rover"].astype(np.uint8), factor=factor, nearest=True) > 0
    far = geometry.resample_to(arrays["beyond"].astype(np.uint8), factor=factor, nearest=True) > 0
    ok = scored_mask(lab, rov, far)
    hazard = predict_tiled(predict, img, window_hw)
    bright, contrast = image_stats(img, 8)
    ys, xs = np.nonzero(ok)
    n_scored = ys.size
    if max_pixels is not None and ys.size > max_pixels:
        keep = np.sort(rng.choice(ys.size, size=int(max_pixels), replace=False))
        ys, xs = ys[keep], xs[keep]
    return {"label": lab[ys, xs].astype(np.int64), "model": hazard[ys, xs].astype(np.float64),
            "row": ys / float(img.shape[0]), "brightness": bright[ys, xs].astype(np.float64),
            "contrast": contrast[ys, xs].astype(np.float64), "n_scored": int(n_scored),
            "resampled_hw": img.shape, "hazard_HxW": hazard, "label_HxW": lab, "ok_HxW": ok, "image_HxW": img}


# ---------------------------------------------------------------------------------------- metrics
def reference_signs(workdir) -> dict:
    """{reference: (sign, where from)}: the direction the run's own evaluation chose on its calib
    sols (WORKDIR/metrics.json, protocol rows), else +1. Never chosen on the AI4Mars labels."""
    out = {name: (1, "default (+1: no metrics.json of the run)") for name in PREDICTORS[1:]}
    path = pathlib.Path(workdir) / "metrics.json"
    if path.is_file():
        try:
            rows = json.loads(path.read_text()).get("rows") or []
        except (OSError, json.JSONDecodeError):
            rows = []
        for r in rows:
            if r.get("set") == "protocol" and r.get("predictor") in out:
                out[r["predictor"]] = (int(r.get("sign", 1)), f"the run's evaluation ({path.name}, protocol set)")
    return out


def binned_bootstrap(score_N, unsafe_N, group_N, counts_BxG, *, bins: int = 2048) -> np.ndarray:
    """B x 2 (AUROC, AP) of a score under each resample of whole groups (images).

    `jtrav.metrics.Ranked.many` is exact but costs O(groups x pixels) time and memory, too much for
    hundreds of images x thousands of pixels. Here the scores are put into at most `bins` quantile
    bins (ties stay together; with no more distinct scores than bins, every score is its own bin and
    the result is exact), per-image histograms of hazardous and benign pixels are summed under each
    resample's image counts, and AUROC (trapezoid, ties one half) and step-wise AP are read from the
    cumulative counts, as `Ranked` does. Binning moves AUROC by at most the share of pixel pairs
    that share a bin (~1 / bins)."""
    s = np.asarray(score_N, np.float64)
    y = np.asarray(unsafe_N, bool)
    g = np.asarray(group_N, np.int64)
    C = np.asarray(counts_BxG, np.float64)
    B, G = C.shape
    uniq = np.unique(s)
    if uniq.size <= bins:
        k = np.searchsorted(uniq, s)
    else:
        edges = np.unique(np.quantile(s, np.linspace(0, 1, bins + 1)[1:-1]))
        k = np.searchsorted(edges, s, side="right")
    K = int(k.max()) + 1 if k.size else 1
    k = K - 1 - k  # descending: bin 0 holds the highest scores
    pos_GxK = np.bincount(g[y] * K + k[y], minlength=G * K).reshape(G, K).astype(np.float64)
    neg_GxK = np.bincount(g[~y] * K + k[~y], minlength=G * K).reshape(G, K).astype(np.float64)
    out = np.full((B, 2), np.nan)
    step = max(1, int(4e6 // K))
    for lo in range(0, B, step):
        c = C[lo:lo + step]
        tp, fp = np.cumsum(c @ pos_GxK, axis=1), np.cumsum(c @ neg_GxK, axis=1)
        P, N = tp[:, -1], fp[:, -1]
        tp0 = np.concatenate([np.zeros((len(c), 1)), tp[:, :-1]], axis=1)
        fp0 = np.concatenate([np.zeros((len(c), 1)), fp[:, :-1]], axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            auc = np.sum((fp - fp0) * (tp + tp0), axis=1) / (2 * P * N)
            prec = np.where(tp + fp > 0, tp / np.where(tp + fp > 0, tp + fp, 1), 0.0)
            ap = np.sum((tp - tp0) * prec, axis=1) / P
        out[lo:lo + step, 0] = np.where((P > 0) & (N > 0), auc, np.nan)
        out[lo:lo + step, 1] = np.where(P > 0, ap, np.nan)
    return out


def label_metrics(pix: dict, *, signs: dict | None = None, n_boot: int = 1000, seed: int = 0) -> dict:
    """AUROC / AP of each set in SETS and mean score per class, each with a 95% bootstrap interval
    over images, for the model and the references. `pix`: label_N, image_N and one score_N per predictor."""
    signs = signs or {}
    label, image = np.asarray(pix["label"]).astype(np.int64), np.asarray(pix["image"])
    boot = jm.SolBootstrap(image, n_boot=n_boot, seed=seed)
    keys = [jm.RANKED_KEYS.index(k) for k in ("auroc", "ap")]  # point values: exact (scikit-learn's)
    rows, unavailable, paired = [], {}, []
    for set_name, (pos, neg) in SETS.items():
        sel = np.isin(label, pos + neg)
        unsafe = np.isin(label[sel], pos)
        if not unsafe.any() or unsafe.all():
            missing = "hazard" if not unsafe.any() else "benign"
            unavailable[set_name] = (f"no {missing} pixel ({'/'.join(CLASSES[c] for c in (pos if not unsafe.any() else neg))}) "
                                     "among the scored pixels")
            continue
        boots, group_sel = {}, np.searchsorted(boot.sols, image[sel])
        for name in PREDICTORS:
            sign = signs.get(name, 1) if name != "model" else 1
            score = sign * np.asarray(pix[name], np.float64)[sel]
            st = jm.Ranked(score, unsafe).stats()[keys]
            b = binned_bootstrap(score, unsafe, group_sel, boot.counts_BxG)
            boots[name] = b
            rows.append({"set": set_name, "predictor": name, "sign": int(sign), "n": int(sel.sum()),
                         "n_hazard": int(unsafe.sum()), "auroc": float(st[0]), "ci_auroc": list(jm.interval(b[:, 0])),
                         "ap": float(st[1]), "ci_ap": list(jm.interval(b[:, 1])),
                         "ap_chance": float(unsafe.mean())})
        for name in PREDICTORS[1:]:
            d = boots["model"][:, 0] - boots[name][:, 0]
            point = next(r["auroc"] for r in rows if r["set"] == set_name and r["predictor"] == "model") - \
                next(r["auroc"] for r in rows if r["set"] == set_name and r["predictor"] == name)
            paired.append({"set": set_name, "reference": name, "auroc_model_minus_reference": float(point),
                           "ci": list(jm.interval(d))})
    # mean score per class: per-image sums, so each resample is a matrix product (exact)
    g = np.searchsorted(boot.sols, image)
    G, C = boot.sols.size, len(CLASSES)
    gc = g * C + label
    cnt_GxC = np.bincount(gc, minlength=G * C).reshape(G, C).astype(np.float64)
    counts_BxG = boot.counts_BxG.astype(np.float64)
    per_class = []
    for name in PREDICTORS:
        s = np.asarray(pix[name], np.float64)
        sum_GxC = np.bincount(gc, weights=s, minlength=G * C).reshape(G, C)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean_C = sum_GxC.sum(0) / cnt_GxC.sum(0)
            boot_BxC = (counts_BxG @ sum_GxC) / (counts_BxG @ cnt_GxC)
        for c, cname in enumerate(CLASSES):
            per_class.append({"predictor": name, "class": cname, "n": int(cnt_GxC[:, c].sum()),
                              "images": int(np.count_nonzero(cnt_GxC[:, c])),
                              "mean": float(mean_C[c]), "ci": list(jm.interval(boot_BxC[:, c]))})
    return {"rows": rows, "paired": paired, "per_class": per_class, "unavailable": unavailable,
            "bootstrap": {"n_boot": boot.n_boot, "seed": boot.seed, "level": 0.95, "over": "images",
                          "images": int(G), "distinct": boot.n_distinct}}


def _f(v, ci=None):
    if v is None or not np.isfinite(v):
        return "  -  "
    s = f"{v:.3f}"
    if ci is None or any(c is None or not np.isfinite(c) for c in ci):
        return s
    return f"{s} [{ci[0]:.3f}, {ci[1]:.3f}]"


def format_table(m: dict) -> str:
    geo = m["geometry"]
    lines = [f"AI4Mars {m['mission']} {m['labels']}: {m['images']} images, {m['pixels_sampled']} pixels scored "
             f"(of {m['pixels_scored']} eligible); resampled by {geo['factor']:.4f} "
             f"({geo['source_mrad_per_px']:.3f} -> {geo['trained_mrad_per_px']:.3f} mrad/px)",
             "set       | predictor  | AUROC [95% CI]        | AP [95% CI]           | AP of chance"]
    for r in m["rows"]:
        lines.append(f"{r['set']:9s} | {r['predictor']:10s} | {_f(r['auroc'], r['ci_auroc']):21s} | "
                     f"{_f(r['ap'], r['ci_ap']):21s} | {r['ap_chance']:.3f}")
    for k, v in m["unavailable"].items():
        lines.append(f"{k:9s} | not scored: {v}")
    for set_name in SETS:
        cells = [f"{p['reference']} {_f(p['auroc_model_minus_reference'], p['ci'])}"
                 for p in m["paired"] if p["set"] == set_name]
        if cells:
            lines.append(f"model AUROC minus reference, {set_name}: " + "; ".join(cells))
    lines.append("mean score per class [95% CI over images] (n pixels)")
    for name in PREDICTORS:
        cells = [f"{r['class']} {_f(r['mean'], r['ci'])} ({r['n']})" for r in m["per_class"] if r["predictor"] == name]
        lines.append(f"  {name:10s}: " + "; ".join(cells))
    if m["skipped"]:
        lines.append("skipped labels: " + ", ".join(f"{k} {len(v)}" for k, v in m["skipped"].items()))
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- figure
LABEL_COLOURS = np.array([[0.55, 0.45, 0.35], [0.35, 0.35, 0.40], [0.95, 0.80, 0.45], [0.80, 0.20, 0.15]])


def figure(path, shown: list[dict], *, title: str) -> None:
    """Rows of (image, labels with excluded pixels grey, hazard over the scored pixels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(shown)
    fig, axes = plt.subplots(n, 3, figsize=(9, 3 * n), squeeze=False)
    haz_all = np.concatenate([s["hazard_HxW"][s["ok_HxW"]] for s in shown if s["ok_HxW"].any()] or [np.zeros(1)])
    lo, hi = np.percentile(haz_all, [2, 98])
    for ax, s in zip(axes, shown):
        ax[0].imshow(s["image_HxW"], cmap="gray")
        ax[0].set_title(s["name"][:28], fontsize=7)
        rgb = np.full(s["label_HxW"].shape + (3,), 0.85)
        lab = s["label_HxW"]
        for c in range(len(CLASSES)):
            rgb[(lab == c) & s["ok_HxW"]] = LABEL_COLOURS[c]
        ax[1].imshow(rgb)
        ax[1].set_title("labels (grey: not scored)", fontsize=7)
        haz = np.ma.masked_where(~s["ok_HxW"], s["hazard_HxW"])
        ax[2].imshow(s["image_HxW"], cmap="gray")
        im = ax[2].imshow(haz, cmap="magma", vmin=lo, vmax=hi if hi > lo else lo + 1e-6, alpha=0.8)
        ax[2].set_title("model hazard (scored pixels)", fontsize=7)
        for a in ax:
            a.set_axis_off()
    fig.colorbar(im, ax=axes[:, 2].tolist(), fraction=0.04)
    handles = [plt.Rectangle((0, 0), 1, 1, color=LABEL_COLOURS[c]) for c in range(len(CLASSES))]
    fig.legend(handles, CLASSES, loc="lower center", ncol=4, fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------------------------- evaluation
def evaluate_ai4mars(workdir, data, predictor, *, mission: str = "msl", labels: str = "test-min3",
                     limit: int | None = None, out=None, max_pixels_per_image: int | None = 5000, n_boot: int = 1000,
                     seed: int = 0, num_figures: int = 4, progress: bool = True, print_table: bool = True) -> dict:
    """Score `predictor` (`jtrav.inference.Predictor.from_workdir(workdir)`, built by the caller) on one
    AI4Mars label set; writes metrics.json and ai4mars_examples.png into `out` (default
    WORKDIR/eval_ai4mars_<mission>_<labels>)."""
    from tqdm import tqdm


    folder, release = locate(data, mission)
    if print_table:
        print(f"ai4mars: reading {folder} (the AI4Mars {release} layout)")
    samples, skipped = find_samples(data, mission=mission, labels=labels, limit=limit)
    if not samples:
        raise LayoutError(f"{mission_root(data, mission).joinpath(*LABEL_SETS[labels])}: no label has its image "
                          f"and both masks (skipped: { {k: len(v) for k, v in skipped.items()} })")
    geo = geometry.nominal(mission)
    src_model = geo.model()
    src_rad = geometry.rad_per_pixel(src_model)
    trained_rad = geometry.trained_rad_per_pixel(workdir)
    factor = src_rad / trained_rad
    window = predictor.image_hw_trained
    if window is None:
        raise FileNotFoundError(f"{workdir}: the run's training frames are not at hand, so the window the "
                                "encoder was trained on is unknown")
    rng = np.random.default_rng(seed)
    parts, shown, excl = [], [], {"unlabelled": 0, "rover": 0, "beyond_30m": 0}
    n_total = n_scored = 0
    size_skipped = []
    for i, s in enumerate(tqdm(samples, desc="ai4mars", unit="img", disable=not progress)):
        arrays = load_sample(s)
        if arrays["image"].shape != (geo.height, geo.width):
            size_skipped.append(s.label.name)
            continue
        for k, v in excluded_counts(arrays["label"], arrays["rover"], arrays["beyond"]).items():
            excl[k] += v
        n_total += arrays["label"].size
        r = score_image(arrays, predict=predictor, factor=factor, window_hw=window,
                        max_pixels=max_pixels_per_image, rng=rng)
        n_scored += r["n_scored"]
        if r["label"].size:
            parts.append({**{k: r[k] for k in ("label", *PREDICTORS)}, "image": np.full(r["label"].size, i)})
        if len(shown) < num_figures:
            shown.append({"name": s.name, **{k: r[k] for k in ("hazard_HxW", "label_HxW", "ok_HxW", "image_HxW")}})
        resampled_hw = r["resampled_hw"]
    if size_skipped:
        skipped[f"image size is not the {mission} NavCam's {geo.height} x {geo.width}"] = size_skipped
    if not parts:
        raise DataError(f"{data}: no scored pixel in {len(samples)} labelled images of {mission} {labels} "
                        f"(skipped: { {k: len(v) for k, v in skipped.items()} })")
    pix = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    signs = reference_signs(workdir)
    m = label_metrics(pix, signs={k: v[0] for k, v in signs.items()}, n_boot=n_boot, seed=seed)
    m.update({
        "data": str(data), "mission": mission, "labels": labels, "workdir": str(workdir),
        "layout": {"release": release, "folder": str(folder)},
        "images": len({int(v) for v in pix["image"]}), "images_listed": len(samples),
        "skipped": skipped, "pixels_total": int(n_total), "excluded": excl,
        "pixels_scored": int(n_scored), "pixels_sampled": int(pix["label"].size),
        "max_pixels_per_image": max_pixels_per_image,
        "pixels_per_class": {c: int(np.sum(pix["label"] == k)) for k, c in enumerate(CLASSES)},
        "reference_directions": {k: {"sign": v[0], "from": v[1]} for k, v in signs.items()},
        "geometry": {"mission": mission, "rover": geo.rover, "source": geo.source,
                     "source_mrad_per_px": src_rad * 1e3, "trained_mrad_per_px": trained_rad * 1e3,
                     "factor": factor, "image_hw": [geo.height, geo.width], "resampled_hw": list(resampled_hw),
                     "window_hw": list(window),
                     # share of each encoder window that is image (the rest is its reflection)
                     "window_fill": float(min(1.0, resampled_hw[0] / window[0]) * min(1.0, resampled_hw[1] / window[1]))},
        "predictor": predictor.describe() if hasattr(predictor, "describe") else {},
        "note": "crowd-sourced terrain classes, not measured slip: see docs/real_images.md",
    })
    m = je.json_safe(m)
    out = pathlib.Path(out) if out else pathlib.Path(workdir) / f"eval_ai4mars_{mission}_{labels}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(m, indent=2) + "\n")
    if shown:
        figure(out / "ai4mars_examples.png", shown,
               title=f"AI4Mars {mission} {labels}: resampled x{factor:.3f} to the trained {trained_rad * 1e3:.2f} mrad/px")
    if print_table:
        print(format_table(m))
        print(f"wrote {out / 'metrics.json'}")
    return m
