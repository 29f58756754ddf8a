"""Build the features dataset: sols -> labels + frozen-encoder patch tokens -> TFDS ArrayRecord shards.

One example per left image (docs/examples.md); one shard per sol, named as TFDS names shards
(`jtrav_features-{split}.array_record-{i}-of-{n}`, i = the sol's place among its split's sols in
manifest order). A sol whose shard and `_sols/<sol>.json` marker exist is not redone, so an
interrupted run resumes; settings are fingerprinted in `_settings.json` and a run with other
settings into the same folder is refused. Sols run in parallel worker processes (spawned, each
with its own encoder). At the end `dataset_info.json`, `features.json` and `metadata.json` are
written; metadata records the encoder, grid, D, F, the label settings, the sols (name, region,
split, counts) and the splits.

Splits (`assign_splits`): the manifest's split of each sol when it has one; the others by the
project's one split policy (`input_pipeline/splits.py`: whole sols, stratified by region).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import time
import types

import numpy as np

from input_pipeline import hazards, labels, masks, records, segments

SPLITS = ("train", "calib", "test")
SPLIT_ALIASES = {"calibration": "calib"}
HOLDOUT_FRACTION = 0.2


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything that changes the examples; fingerprinted for resume."""

    encoder: str = "texture"
    weights: str | None = None
    image_size: tuple[int, int] | None = None
    split_seed: int = 0
    seed: int = 0
    track_length_m: float = labels.TRACK_LENGTH_M
    until_next_image: bool = False
    wheel_width_m: float = labels.WHEEL_WIDTH_M
    range_abs_tol_m: float = labels.RANGE_ABS_TOL_M
    range_rel_tol: float = labels.RANGE_REL_TOL
    hazard_height_m: float = hazards.HEIGHT_M
    hazard_cell_m: float = hazards.CELL_M
    mask_source: str = "auto"
    mask_min_cover: float = masks.MIN_COVER
    max_track: int = 16384   # rows stored per example (seeded subsample above it)
    max_neg: int = 2048
    max_mask: int = 16384
    max_dense: int = 4096
    encode_batch: int = 4

    def fingerprint(self) -> str:
        return hashlib.sha1(json.dumps(dataclasses.asdict(self), sort_keys=True).encode()).hexdigest()[:16]


def assign_splits(sols, *, seed: int, holdout_region: str | None = None) -> dict[str, str]:
    """Sol name -> split: the project's one split policy, `input_pipeline.splits.assign_splits`."""
    from input_pipeline import splits

    return splits.assign_splits(sols, seed=seed, holdout_region=holdout_region)


# --------------------------------------------------------------------------------- one sol
def _subsample(n: int, k: int, rng) -> np.ndarray:
    return hazards.sample_rows(n, k, rng)


def dense_truth(truth, model, range_HxW, pose, *, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Up to n visible terrain pixels (valid range) and the truth expected slip at their SITE x, y."""
    ys, xs = np.nonzero(np.isfinite(range_HxW) & (range_HxW > 0))
    if len(xs) == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    pick = _subsample(len(xs), n, rng)
    uv = np.stack([xs[pick], ys[pick]], axis=1).astype(np.float64)
    origin, direction = model.unproject(uv)
    P = origin + range_HxW[ys[pick], xs[pick]].astype(np.float64)[:, None] * direction
    site = pose.apply(P)
    slip = truth_slip_at(truth, site[:, 0], site[:, 1])
    ok = np.isfinite(slip)
    return uv[ok].astype(np.float32), np.clip(slip[ok], 0, 1).astype(np.float32)


def truth_slip_at(truth, x, y) -> np.ndarray:
    """Truth expected slip at SITE (x, y): nearest grid cell, NaN off the grid (`m2020.Truth.lookup`)."""
    from input_pipeline import m2020

    return m2020.truth_lookup(truth, "expected_slip", x, y)


def frame_labels(sol, k: int, segs: segments.Segments, settings: Settings, sol_index: int) -> dict | None:
    """Labels of frame k of a sol (everything but the features), or None if no track pixel is visible."""
    from jtrav.deploy import frames as rf

    fr = sol.frames[k]
    image = fr.load_left()
    hw = image.shape[:2]
    range_img = fr.load_range() if getattr(fr, "range", None) is not None else None
    pose = rf.Pose(fr.position, fr.quaternion)
    model = fr.left_model
    t_stop = sol.frames[k + 1].time if settings.until_next_image and k + 1 < len(sol.frames) else None
    track, win = labels.project_track(
        sol.telemetry, segs, pose, model, hw, range_img, t_image=fr.time, t_stop=t_stop,
        length_m=settings.track_length_m, width_m=settings.wheel_width_m,
        abs_tol=settings.range_abs_tol_m, rel_tol=settings.range_rel_tol)
    stats = {"track_px": int(len(track.uv_Nx2)), "visible_px": int(track.visible_N.sum()),
             "unverified": range_img is None}
    # Segments of the drive window that have samples -> local ids 0..S-1.
    win_seg = np.unique(segs.seg_T[win])
    win_seg = win_seg[segs.count_S[win_seg] > 0]
    local = np.full(segs.num + 1, -1, np.int64)
    local[win_seg] = np.arange(len(win_seg))
    vis = track.visible_N & np.isin(track.seg_N, win_seg)
    if not vis.any():
        return {"stats": stats, "skip": True}
    rng = np.random.default_rng((settings.seed, sol_index, k))
    t_uv, t_seg = track.uv_Nx2[vis], local[track.seg_N[vis]]
    keep = _subsample(len(t_uv), settings.max_track, rng)
    ex = {
        "image_hw": np.array(hw, np.int32), "sol_index": sol_index, "frame_index": k,
        "track_uv": t_uv[keep].astype(np.float32), "track_seg": t_seg[keep].astype(np.int32),
        "track_slip": segs.slip_S[win_seg][t_seg[keep]].astype(np.float32),
        "seg_psd": segs.psd_SxF[win_seg], "seg_slip": segs.slip_S[win_seg].astype(np.float32),
    }
    if range_img is not None:
        neg = hazards.hazard_pixels(model, range_img, exclude_uv=track.uv_Nx2, cell_m=settings.hazard_cell_m,
                                    height_m=settings.hazard_height_m)
        ex["neg_uv"] = neg[_subsample(len(neg), settings.max_neg, rng)].astype(np.float32)
    else:
        ex["neg_uv"] = np.zeros((0, 2), np.float32)
    mask_uv, used = masks.expand(image, t_uv, source=settings.mask_source,
                                 mask_path=masks.default_mask_path(fr.left), min_cover=settings.mask_min_cover)
    ex["mask_uv"] = mask_uv[_subsample(len(mask_uv), settings.max_mask, rng)].astype(np.float32)
    if sol.truth is not None and range_img is not None:
        ex["dense_uv"], ex["dense_slip"] = dense_truth(sol.truth, model, range_img, pose, n=settings.max_dense, rng=rng)
    else:
        ex["dense_uv"], ex["dense_slip"] = np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    stats.update(negatives=int(len(ex["neg_uv"])), mask_px=int(len(mask_uv)), mask_source=used,
                 dense=int(len(ex["dense_uv"])), segments=int(len(win_seg)))
    return {"stats": stats, "skip": False, "example": ex, "image": image}


def sol_examples(sol, sol_index: int, encoder, settings: Settings, stats: dict, *, progress=None):
    """Yield the examples of one sol (features included), counting into `stats` as it goes."""
    segs = segments.build_segments(sol.telemetry, name=f"sol {sol.name} telemetry")
    stats.update({"frames": len(sol.frames), "examples": 0, "skipped_no_track": 0, "unverified": 0, "track_px": 0,
                  "visible_px": 0, "negatives": 0, "mask_px": 0, "dense": 0, "mask_sources": {}})
    pending = []

    def flush():
        imgs = [p["image"] for p in pending]
        shapes = {im.shape for im in imgs}
        if len(shapes) != 1:
            raise ValueError(f"sol {sol.name}: left images of different sizes {sorted(shapes)} in one batch")
        batch = np.stack(imgs + [imgs[-1]] * (settings.encode_batch - len(imgs)))  # one shape: one compile
        f = np.asarray(encoder(batch), np.float32)[: len(imgs)]
        out = []
        for p, fe in zip(pending, f):
            p["example"]["feats"] = fe.astype(np.float16)
            out.append(p["example"])
        pending.clear()
        return out

    for k in range(len(sol.frames)):
        lab = frame_labels(sol, k, segs, settings, sol_index)
        st = lab["stats"]
        stats["unverified"] += int(st["unverified"])
        for key in ("track_px", "visible_px", "negatives", "mask_px", "dense"):
            stats[key] += st.get(key, 0)
        if lab["skip"]:
            stats["skipped_no_track"] += 1
        else:
            stats["mask_sources"][st["mask_source"]] = stats["mask_sources"].get(st["mask_source"], 0) + 1
            pending.append(lab)
            if len(pending) >= settings.encode_batch:
                yield from flush()
        if progress is not None:
            progress(1)
    if pending:
        yield from flush()
    stats["examples"] = stats["frames"] - stats["skipped_no_track"]


def write_sol(out: pathlib.Path, sol, sol_index: int, split: str, shard: int, n_shards: int, encoder, features,
              settings: Settings, *, progress=None) -> dict:
    """Write one sol's shard and its marker; returns the marker."""
    t0, stats = time.time(), {}
    exs = sol_examples(sol, sol_index, encoder, settings, stats, progress=progress)
    name = records.shard_name(split, shard, n_shards)
    ser = records.Serializer(features)
    n, nbytes = records.write_records(out / name, (ser(ex) for ex in exs))
    marker = {"sol": sol.name, "index": sol_index, "region": sol.region, "split": split, "shard": name,
              "num_examples": n, "num_bytes": nbytes, "seconds": round(time.time() - t0, 2),
              "settings": settings.fingerprint(),
              "encoder": {"name": encoder.name, "grid": list(encoder.grid), "dim": int(encoder.dim)}, **stats}
    _write_json(out / "_sols" / f"{sol.name}.json", marker)
    return marker


def _write_json(path: pathlib.Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))
    os.replace(tmp, path)


# --------------------------------------------------------------------------------- the job
_WORKER = {}


def _open(data):
    from input_pipeline import m2020

    return m2020.open_dataset(data)


def _make_encoder(settings: Settings):
    if _WORKER.get("given") is not None:
        return _WORKER["given"]
    from jtrav.models.encoders import build_encoder

    kw = {} if settings.image_size is None else {"image_size": tuple(settings.image_size)}
    return build_encoder(settings.encoder, weights=settings.weights, **kw)


def _features_spec(encoder):
    return records.example_features(grid=tuple(encoder.grid), dim=int(encoder.dim), num_freq=segments.F)


def _worker_init(data, settings):
    _WORKER["ds"] = _open(data)
    _WORKER["enc"] = _make_encoder(settings)
    _WORKER["spec"] = _features_spec(_WORKER["enc"])


def _worker_sol(out, job, settings):
    sol = _WORKER["ds"].sols[job["index"]]
    return write_sol(pathlib.Path(out), sol, job["index"], job["split"], job["shard"], job["n_shards"],
                     _WORKER["enc"], _WORKER["spec"], settings)


def _done(out: pathlib.Path, job: dict, settings: Settings) -> dict | None:
    """The marker of a sol already written with these settings into this shard, else None."""
    mk = out / "_sols" / f"{job['sol']}.json"
    if not mk.is_file():
        return None
    marker = json.loads(mk.read_text())
    shard = out / marker.get("shard", "")
    if (marker.get("settings") != settings.fingerprint() or marker.get("split") != job["split"]
            or marker.get("shard") != records.shard_name(job["split"], job["shard"], job["n_shards"])
            or not shard.is_file()):
        return None
    return marker


def build_features(data, out, *, encoder: str = "texture", weights=None, image_size=None, workers: int = 1,
                   split_seed: int = 0, seed: int = 0, progress: bool = True, log=print, **label_settings) -> dict:
    """Write the features dataset of the sols under `data` into `out` (module docstring); returns a summary.

    `encoder` is a name for `jtrav.models.encoders.build_encoder` or an encoder object (`name`, `dim`,
    `grid`, `__call__`; in-process only). `label_settings` override fields of `Settings`
    (track_length_m, until_next_image, mask_source, ...).
    """
    from tqdm import tqdm

    _WORKER.clear()
    if not isinstance(encoder, str):
        if workers > 1:
            raise ValueError("an encoder object runs in this process only: use workers=1 or an encoder name")
        _WORKER["given"], encoder = encoder, encoder.name

    settings = Settings(encoder=encoder, weights=None if weights is None else str(weights),
                        image_size=None if image_size is None else tuple(int(v) for v in image_size),
                        split_seed=split_seed, seed=seed, **label_settings)
    if settings.mask_source not in masks.SOURCES:
        raise ValueError(f"mask_source must be one of {masks.SOURCES}, got {settings.mask_source!r}")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = _open(data)
    if not ds.sols:
        raise ValueError(f"{data}: the dataset has no sols")
    split_of = assign_splits(ds.sols, seed=split_seed)
    cfg_file = out / "_settings.json"
    if cfg_file.is_file():
        old = json.loads(cfg_file.read_text())
        if old.get("fingerprint") != settings.fingerprint():
            raise ValueError(f"{out} holds features made with other settings ({cfg_file}); "
                             "use another --out or delete it")
    _write_json(cfg_file, {"fingerprint": settings.fingerprint(), "settings": dataclasses.asdict(settings),
                           "data": str(data)})
    jobs, by_split = [], {s: [] for s in SPLITS}
    for i, sol in enumerate(ds.sols):
        by_split[split_of[sol.name]].append(i)
    for split, idx in by_split.items():
        for shard, i in enumerate(idx):
            jobs.append({"sol": ds.sols[i].name, "index": i, "split": split, "shard": shard, "n_shards": len(idx),
                         "frames": len(ds.sols[i].frames)})
    markers = {j["sol"]: m for j in jobs if (m := _done(out, j, settings)) is not None}
    todo = [j for j in jobs if j["sol"] not in markers]
    if markers:
        log(f"features: {len(markers)} of {len(jobs)} sols already written in {out}, resuming")
    total = sum(j["frames"] for j in todo)
    bar = tqdm(total=total, unit="img", desc="features", disable=not progress or not todo)
    t0 = time.time()
    if todo and workers <= 1:
        _worker_init(data, settings)
        for j in todo:
            bar.set_postfix_str(j["sol"])
            sol = _WORKER["ds"].sols[j["index"]]
            markers[j["sol"]] = write_sol(out, sol, j["index"], j["split"], j["shard"], j["n_shards"],
                                          _WORKER["enc"], _WORKER["spec"], settings, progress=bar.update)
    elif todo:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                                    initializer=_worker_init, initargs=(str(data), settings)) as pool:
            futs = {pool.submit(_worker_sol, str(out), j, settings): j for j in todo}
            for fut in cf.as_completed(futs):
                j = futs[fut]
                try:
                    markers[j["sol"]] = fut.result()
                except Exception as e:
                    raise RuntimeError(f"features: sol {j['sol']} failed: {e}") from e
                bar.update(j["frames"])
    bar.close()
    return _finalize(out, ds, jobs, markers, settings, log=log, seconds=time.time() - t0)


def _encoder_from_markers(markers: dict):
    """Name, grid and dim of the encoder the sols were written with (same settings fingerprint), so that
    a run whose sols were all resumed or written by workers need not load the encoder again."""
    recorded = [m.get("encoder") for m in markers.values()]
    if not recorded or any(r is None for r in recorded):
        return None  # markers of an older version: build the encoder
    r = recorded[0]
    return types.SimpleNamespace(name=r["name"], grid=tuple(r["grid"]), dim=int(r["dim"]))


def _finalize(out, ds, jobs, markers, settings, *, log, seconds) -> dict:
    enc = _WORKER.get("enc") or _encoder_from_markers(markers) or _make_encoder(settings)
    spec = _features_spec(enc)
    split_shards = {s: [] for s in SPLITS}
    for j in sorted(jobs, key=lambda j: (j["split"], j["shard"])):
        m = markers[j["sol"]]
        split_shards[j["split"]].append((m["shard"], m["num_examples"], m["num_bytes"]))
    sols = [{"name": s.name, "region": s.region, "split": markers[s.name]["split"], "index": i,
             "frames": markers[s.name]["frames"], "examples": markers[s.name]["num_examples"],
             "skipped_no_track": markers[s.name]["skipped_no_track"]} for i, s in enumerate(ds.sols)]
    splits = {s: [x["name"] for x in sols if x["split"] == s] for s in SPLITS}
    counts = {s: sum(x["examples"] for x in sols if x["split"] == s) for s in SPLITS}
    tot = {k: sum(markers[s["name"]][k] for s in sols)
           for k in ("frames", "skipped_no_track", "unverified", "track_px", "visible_px", "negatives", "mask_px", "dense")}
    meta = {
        "encoder": {"name": enc.name, "weights": settings.weights, "image_size": settings.image_size,
                    "grid": list(enc.grid), "dim": int(enc.dim)},
        "grid": list(enc.grid), "dim": int(enc.dim), "F": segments.F, "psd_channels": list(segments.CHANNELS),
        "psd_nfft": segments.NFFT, "sols": sols, "splits": splits, "examples": counts, "totals": tot,
        "settings": dataclasses.asdict(settings), "settings_fingerprint": settings.fingerprint(),
    }
    records.write_metadata(out, features=spec, split_shards=split_shards, metadata=meta,
                           description=f"jtrav training examples ({enc.name} features), one per left NavCam image")
    log(f"features: {len(sols)} sols -> {out}  encoder {enc.name}, grid {tuple(enc.grid)}, D {enc.dim}, F {segments.F}")
    for s in SPLITS:
        ns = [x for x in sols if x["split"] == s]
        log(f"  {s:5s}: {len(ns):3d} sols, {counts[s]:5d} examples, "
            f"{sum(x['skipped_no_track'] for x in ns)} skipped (no visible track pixel)")
    log(f"  images {tot['frames']}, track pixels {tot['track_px']} projected / {tot['visible_px']} visible, "
        f"negatives {tot['negatives']}, mask pixels {tot['mask_px']}, dense truth {tot['dense']}, "
        f"frames without range image {tot['unverified']}; {seconds:.1f} s")
    return meta
