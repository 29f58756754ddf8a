"""Predictions of a run on a split: the eval loader (every stored pixel) and the batched forward
pass that keeps, per pixel, the quantiles and the label columns the scoring reads."""

import functools

import jax
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from jtrav.models.decoder import sample_features
from input_pipeline import pipeline

ROWS = ("track", "neg", "dense")  # the row axes of an example: track pixels, rock negatives, dense truth


@functools.lru_cache(maxsize=8)
def _predict_fn(graphdef):
    """One compiled forward per model structure, shared by every split."""
    @jax.jit
    def predict(params, batch):
        model = nnx.merge(graphdef, params)
        fmap = model.decoder(batch["feats"])
        # (q10, q50, q90), or (h, h, h) for single-valued readouts (their hazard h >= 0, so
        # traversability(q) = h): every objective is scored by its own hazard
        return {k: model.readout_at(sample_features(fmap, batch[f"{k}_uv"], batch["image_hw"]))[1]
                for k in ROWS}
    return predict


def eval_loader(source, split, *, uncapped=True, max_sizes=None):
    """(loader, uncapped?) over one split, unshuffled: every stored row when the pipeline can."""
    if source.kind == "fake":
        return source.loader(split, seed=0, num_epochs=1, shuffle=False), True

    # uncapped: every row axis at its largest stored size (None), masks not scored
    sizes = {"track": None, "seg": None, "neg": None, "dense": None, "mask": 1} if uncapped else dict(max_sizes or {})
    loader = pipeline.make_loader(source.dir, split, batch_size=source.host_batch, seed=0, num_epochs=1,
                                  shuffle=False, max_sizes=sizes, num_threads=source.cfg.num_threads,
                                  prefetch=source.cfg.prefetch)
    return loader, bool(uncapped)


def predict_split(model, source, split, *, max_batches=None, keep_examples=0, progress=True,
                  uncapped=True, max_sizes=None):
    """Quantiles and the reference columns at every valid track / negative / dense pixel of a split,
    plus a few examples (every n-th batch's first row) kept whole for figures."""
    graphdef, params = nnx.split(model)
    predict = _predict_fn(graphdef)
    loader, res_uncapped = eval_loader(source, split, uncapped=uncapped, max_sizes=max_sizes)
    total = len(loader) if hasattr(loader, "__len__") else None
    keys = ("q_track", "slip", "track_sol", "track_frame", "track_seg", "track_row", "track_ref",
            "track_true_slip", "q_neg", "neg_sol", "neg_row", "neg_ref", "q_dense", "dense_slip")
    out = {k: [] for k in keys}
    kept = []
    for i, batch in enumerate(tqdm(loader, total=total, desc=f"evaluate {split}", disable=not progress)):
        if max_batches is not None and i >= max_batches:
            break
        q = jax.device_get(predict(params, batch))
        ex = batch["example_mask"]
        height_B = np.maximum(batch["image_hw"][:, 0].astype(np.float64), 1)
        for kind in ("track", "neg"):
            m = batch[f"{kind}_mask"] & ex[:, None]
            b_idx = np.nonzero(m)[0]
            out["q_track" if kind == "track" else "q_neg"].append(q[kind][m])
            out[f"{kind}_sol"].append(batch["sol_index"][b_idx])
            out[f"{kind}_row"].append(batch[f"{kind}_uv"][m][:, 1] / height_B[b_idx])
            if f"{kind}_ref" in batch:
                out[f"{kind}_ref"].append(batch[f"{kind}_ref"][m])
            if kind == "track":
                seg = batch["track_seg"][m]
                out["slip"].append(batch["track_slip"][m])
                out["track_frame"].append(batch["frame_index"][b_idx])
                out["track_seg"].append(seg)
                if "seg_true_slip" in batch:
                    out["track_true_slip"].append(batch["seg_true_slip"][b_idx, seg])
        d = batch["dense_mask"] & ex[:, None]
        out["q_dense"].append(q["dense"][d])
        out["dense_slip"].append(batch["dense_slip"][d])
        if keep_examples and ex[0]:
            kept.append({k: v[0] for k, v in batch.items()})
    res = {}
    for k, v in out.items():
        if v:
            res[k] = np.concatenate(v)
        elif k in ("track_ref", "neg_ref", "track_true_slip"):
            res[k] = None  # the dataset lacks the field
        else:
            res[k] = np.zeros((0, 3) if k.startswith("q_") else 0)
    res["uncapped"] = res_uncapped
    if keep_examples and kept:
        pick = np.unique(np.linspace(0, len(kept) - 1, keep_examples).round().astype(int))
        res["examples"] = [kept[j] for j in pick]
    return res
