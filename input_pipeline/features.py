"""Build the features dataset: sols -> labels + frozen-encoder patch tokens -> TFDS ArrayRecord shards.

One example per left image (docs/examples.md); one shard per sol, named as TFDS names shards
(`jtrav_features-{split}.array_record-{i}-of-{n}`, i = the sol's place among its split's sols in
manifest order). A sol whose shard and `_sols/<sol>.json` marker exist is not redone, so an
interrupted run resumes (the shard and its digest are written under temporary names and renamed,
the marker last; a killed run's temporary files are removed on the rerun, its workers die with it,
and a marker that does not read is a sol to redo); settings are fingerprinted in `_settings.json`
and a run with other settings into the same folder is refused. Sols run in parallel worker processes (spawned, each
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
from input_pipeline.splits import SPLITS, assign_splits  # noqa: F401  (features.assign_splits: the one split policy)
from input_pipeline.truth import (dense_truth, interval_true_slip, merge_acc, negatives_report, pixel_truth,
                                  quality_acc, quality_rows, truth_class, truth_points, truth_range)
from jtrav.errors import DataError, UsageError, read_json
from input_pipeline import geometry
from input_pipeline import m2020
from input_pipeline import stereo
from jtrav.deploy import frames as rf
from jtrav.files import die_with_parent
from jtrav.files import remove_stale_parts
from jtrav.models.encoders import build_encoder


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything that changes the examples; fingerprinted for resume."""

    encoder: str = "texture"
    weights: str | None = None
    image_size: tuple[int, int] | None = None
    split_seed: int = 0
    holdout_region: str | None = None   # every sol of this region is test (input_pipeline.splits)
    seed: int = 0
    track_length_m: float = labels.TRACK_LENGTH_M
    until_next_image: bool = False
    wheels: str = "front"    # labels.WHEEL_SETS: "front" (the paper) or "six"
    stereo_min_range_m: float = 1.5   # input_pipeline.stereo.stereo_range
    stereo_max_range_m: float = 40.0
    stereo_lr_max_diff_px: float | None = 1.0
    stereo_block_size: int | None = None  # None: the stereo module's choice for the image width
    label_version: int = 2   # 2: stereo range, VO-interval segments, refs (1: truth range, 1 m cuts)
    wheel_width_m: float = labels.WHEEL_WIDTH_M
    range_abs_tol_m: float = labels.RANGE_ABS_TOL_M
    range_rel_tol: float = labels.RANGE_REL_TOL
    hazard_height_m: float = hazards.HEIGHT_M
    hazard_cell_m: float = hazards.CELL_M
    hazard_max_range_m: float = hazards.MAX_RANGE_M
    mask_source: str = "auto"
    mask_min_cover: float = masks.MIN_COVER
    max_track: int = 16384   # rows stored per example (seeded subsample above it)
    max_neg: int = 2048
    max_mask: int = 16384
    max_dense: int = 4096
    encode_batch: int = 4
    geometry: str | None = None   # input_pipeline.geometry.NAME: stereo geometry channels appended to the tokens
    ref_version: int = 2          # 2: track_ref / neg_ref carry the per-pixel truth columns (records.REF_COLUMNS)

    def fingerprint(self) -> str:
        return hashlib.sha1(json.dumps(dataclasses.asdict(self), sort_keys=True).encode()).hexdigest()[:16]


def stored_encoder(enc, settings: Settings):
    """Name, grid and dim of the tokens as stored: the encoder's, with the geometry channels appended."""
    if not settings.geometry or enc.name.endswith("+" + settings.geometry):
        return enc
    return types.SimpleNamespace(name=geometry.encoder_name(enc.name, settings.geometry), grid=tuple(enc.grid),
                                 dim=int(enc.dim) + geometry.DIM)


# --------------------------------------------------------------------------------- one sol
def _subsample(n: int, k: int, rng) -> np.ndarray:
    return hazards.sample_rows(n, k, rng)


def image_bits(sol, image) -> int:
    """Bit depth of a sol's images: sol.json `image_bits`, else 8 for uint8 and 12 for uint16."""
    bits = None
    try:
        bits = sol.info.get("image_bits")
    except ValueError:  # no sol.json (a minimal conversion): go by the image
        pass
    if bits is None:
        bits = 8 if image.dtype == np.uint8 else 12
    if int(bits) not in (8, 10, 12, 14, 16):
        raise DataError(f"{sol.path / 'sol.json'}: field 'image_bits' is {bits!r}, expected 8, 10, 12, 14 or 16")
    return int(bits)


def stereo_range(fr, left_HxW, settings: "Settings", bits: int) -> np.ndarray:
    """The range every label reads: stereo from the frame's left/right pair (input_pipeline/stereo.py)."""
    opts = {} if settings.stereo_block_size is None else {"block_size": int(settings.stereo_block_size)}
    return stereo.stereo_range(left_HxW, fr.load_right(), fr.left_model, fr.right_model, bits=bits,
                               min_range_m=settings.stereo_min_range_m, max_range_m=settings.stereo_max_range_m,
                               lr_max_diff_px=settings.stereo_lr_max_diff_px, **opts)


def image_stats(image, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """(brightness_HxW: 5 x 5 mean of the image in [0, 1], contrast_HxW: 9 x 9 local standard deviation)."""
    from scipy import ndimage

    x = image.astype(np.float64) / float(2 ** bits - 1)
    bright = ndimage.uniform_filter(x, 5, mode="reflect")
    m, m2 = ndimage.uniform_filter(x, 9, mode="reflect"), ndimage.uniform_filter(x * x, 9, mode="reflect")
    return bright.astype(np.float32), np.sqrt(np.maximum(m2 - m * m, 0.0)).astype(np.float32)


def ref_rows(uv_Nx2, stereo_HxW, bright_HxW, contrast_HxW, cls_N, pixel_N2=None) -> np.ndarray:
    """N x 6 rows of `records.REF_COLUMNS` for pixels uv; `pixel_N2`: their `pixel_truth` (NaN when None)."""
    uv = np.asarray(uv_Nx2, np.int64).reshape(-1, 2)
    y, x = uv[:, 1], uv[:, 0]
    px = np.full((len(uv), 2), np.nan) if pixel_N2 is None else np.asarray(pixel_N2).reshape(-1, 2)
    return np.concatenate([np.stack([stereo_HxW[y, x], bright_HxW[y, x], contrast_HxW[y, x],
                                     np.asarray(cls_N, np.float32)], axis=1), px], axis=1
                          ).astype(np.float32).reshape(-1, len(records.REF_COLUMNS))


def frame_labels(sol, k: int, segs: segments.Segments, settings: Settings, sol_index: int, *,
                 true_slip_S=None) -> dict:
    """Labels of frame k of a sol (everything but the features); `skip` when no track pixel is visible.

    Every label reads the stereo range of the frame's own left/right pair; a synthetic sol's truth
    (ray-cast range, terrain) is read only for the evaluation fields (truth_class of the refs,
    dense truth, seg_true_slip) and the reports in `stats`. `true_slip_S`: the sol's
    `interval_true_slip`, read once per sol by the caller (read here when None)."""
    segs_true_slip = interval_true_slip(sol.truth, segs.num) if true_slip_S is None else true_slip_S

    fr = sol.frames[k]
    image = fr.load_left()
    hw = image.shape[:2]
    bits = image_bits(sol, image)
    range_img = stereo_range(fr, image, settings, bits)
    truth_img = truth_range(sol, fr)
    pose = rf.Pose(fr.position, fr.quaternion)
    model = fr.left_model
    t_stop = sol.frames[k + 1].time if settings.until_next_image and k + 1 < len(sol.frames) else None
    track, win = labels.project_track(
        sol.telemetry, segs, pose, model, hw, range_img, t_image=fr.time, t_stop=t_stop,
        length_m=settings.track_length_m, width_m=settings.wheel_width_m,
        abs_tol=settings.range_abs_tol_m, rel_tol=settings.range_rel_tol, wheels_xy=labels.WHEEL_SETS[settings.wheels])
    stats = {"track_px": int(len(track.uv_Nx2)), "visible_px": int(track.visible_N.sum()),
             "stereo_valid_px": int(np.isfinite(range_img).sum()), "image_px": int(hw[0] * hw[1])}
    if truth_img is not None:
        stats["stereo_quality"] = quality_acc(range_img, truth_img)
    # Segments of the drive window that have samples -> local ids 0..S-1.
    win_seg = np.unique(segs.seg_T[win])
    win_seg = win_seg[win_seg >= 0]
    win_seg = win_seg[segs.count_S[win_seg] > 0]
    local = np.full(segs.num + 1, -1, np.int64)  # index -1 (no interval) stays -1
    local[win_seg] = np.arange(len(win_seg))
    vis = track.visible_N & np.isin(track.seg_N, win_seg)
    if not vis.any():
        return {"stats": stats, "skip": True}
    rng = np.random.default_rng((settings.seed, sol_index, k))
    t_uv, t_seg = track.uv_Nx2[vis], local[track.seg_N[vis]]
    keep = _subsample(len(t_uv), settings.max_track, rng)
    bright, contrast = image_stats(image, bits)
    ex = {
        "image_hw": np.array(hw, np.int32), "sol_index": sol_index, "frame_index": k,
        "track_uv": t_uv[keep].astype(np.float32), "track_seg": t_seg[keep].astype(np.int32),
        "track_slip": segs.slip_S[win_seg][t_seg[keep]].astype(np.float32),
        "seg_psd": segs.psd_SxF[win_seg], "seg_slip": segs.slip_S[win_seg].astype(np.float32),
        "seg_true_slip": segs_true_slip[win_seg].astype(np.float32),
    }
    has_truth = sol.truth is not None and truth_img is not None
    t_site = truth_points(model, truth_img, t_uv[keep], pose) if has_truth else None
    ex["track_ref"] = ref_rows(t_uv[keep], range_img, bright, contrast,
                               truth_class(sol.truth, model, truth_img, t_uv[keep], pose, site_Nx3=t_site),
                               pixel_truth(sol.truth, t_site, pose) if has_truth else None)
    neg_all = hazards.hazard_pixels(model, range_img, exclude_uv=track.uv_Nx2, cell_m=settings.hazard_cell_m,
                                    height_m=settings.hazard_height_m, max_range_m=settings.hazard_max_range_m)
    pick = _subsample(len(neg_all), settings.max_neg, rng)
    site_all = truth_points(model, truth_img, neg_all, pose) if has_truth else None  # once per frame
    cls_all = truth_class(sol.truth, model, truth_img, neg_all, pose, site_Nx3=site_all)
    ex["neg_uv"] = neg_all[pick].astype(np.float32)
    ex["neg_ref"] = ref_rows(neg_all[pick], range_img, bright, contrast, cls_all[pick])
    if has_truth:
        stats["negatives_truth"] = negatives_report(sol.truth, model, truth_img, pose, neg_all, cls_all, site_all, hw,
                                                    max_range_m=settings.hazard_max_range_m)
    mask_uv, used = masks.expand(image, t_uv, source=settings.mask_source,
                                 mask_path=masks.default_mask_path(fr.left), min_cover=settings.mask_min_cover)
    ex["mask_uv"] = mask_uv[_subsample(len(mask_uv), settings.max_mask, rng)].astype(np.float32)
    if has_truth:
        ex["dense_uv"], ex["dense_slip"] = dense_truth(sol.truth, model, truth_img, pose, n=settings.max_dense, rng=rng)
    else:
        ex["dense_uv"], ex["dense_slip"] = np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    stats.update(negatives=int(len(ex["neg_uv"])), mask_px=int(len(mask_uv)), mask_source=used,
                 dense=int(len(ex["dense_uv"])), segments=int(len(win_seg)),
                 interval_track_px=np.bincount(win_seg[t_seg[keep]], minlength=segs.num))
    geo = (range_img, model, fr.quaternion) if settings.geometry else None  # channels made with the encoder's grid
    return {"stats": stats, "skip": False, "example": ex, "image": image, "geometry": geo}


def sol_examples(sol, sol_index: int, encoder, settings: Settings, stats: dict, *, progress=None):
    """Yield the examples of one sol (features included), counting into `stats` as it goes."""
    segs = segments.build_segments(sol.telemetry, name=str(sol.path / "telemetry.npz"))
    true_slip_S = interval_true_slip(sol.truth, segs.num)
    stats.update({"frames": len(sol.frames), "examples": 0, "skipped_no_track": 0, "track_px": 0,
                  "visible_px": 0, "negatives": 0, "mask_px": 0, "dense": 0, "mask_sources": {},
                  "stereo_valid_px": 0, "image_px": 0})
    quality, neg_truth = None, None
    interval_px = np.zeros(segs.num, np.int64)
    pending = []

    def flush():
        imgs = [p["image"] for p in pending]
        shapes = {im.shape for im in imgs}
        if len(shapes) != 1:
            raise DataError(f"sol {sol.name}: left images of different sizes {sorted(shapes)} in one batch")
        batch = np.stack(imgs + [imgs[-1]] * (settings.encode_batch - len(imgs)))  # one shape: one compile
        f = np.asarray(encoder(batch), np.float32)[: len(imgs)]
        if settings.geometry:
            g = np.stack([geometry.frame_tokens(*p["geometry"], grid=tuple(encoder.grid)) for p in pending])
            f = np.concatenate([f, g], axis=-1)
        out = []
        for p, fe in zip(pending, f):
            p["example"]["feats"] = fe.astype(np.float16)
            out.append(p["example"])
        pending.clear()
        return out

    for k in range(len(sol.frames)):
        lab = frame_labels(sol, k, segs, settings, sol_index, true_slip_S=true_slip_S)
        st = lab["stats"]
        for key in ("track_px", "visible_px", "negatives", "mask_px", "dense", "stereo_valid_px", "image_px"):
            stats[key] += st.get(key, 0)
        quality = merge_acc(quality, st.get("stereo_quality"))
        if "negatives_truth" in st:
            neg_truth = {k: (neg_truth or {}).get(k, 0) + v for k, v in st["negatives_truth"].items()}
        if "interval_track_px" in st:
            interval_px += st["interval_track_px"]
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
    # Reports (JSON-able): stereo quality and rock negatives against truth (synthetic sols), and the
    # slip of every labelled interval with its stored track pixels, for the summary's counts.
    stats["stereo_quality"] = None if quality is None else {k: np.asarray(v).tolist() for k, v in quality.items()}
    stats["negatives_truth"] = neg_truth
    used = interval_px > 0
    stats["interval_slip"] = [float(v) for v in segs.slip_S[used]]
    stats["interval_track_px"] = [int(v) for v in interval_px[used]]


def write_sol(out: pathlib.Path, sol, sol_index: int, split: str, shard: int, n_shards: int, encoder, features,
              settings: Settings, *, progress=None) -> dict:
    """Write one sol's shard and its marker; returns the marker."""
    t0, stats = time.time(), {}
    stored = stored_encoder(encoder, settings)
    exs = sol_examples(sol, sol_index, encoder, settings, stats, progress=progress)
    name = records.shard_name(split, shard, n_shards)
    ser = records.Serializer(features)
    n, nbytes = records.write_records(out / name, (ser(ex) for ex in exs))
    marker = {"sol": sol.name, "index": sol_index, "region": sol.region, "split": split, "shard": name,
              "num_examples": n, "num_bytes": nbytes, "seconds": round(time.time() - t0, 2),
              "settings": settings.fingerprint(),
              "encoder": {"name": stored.name, "grid": list(stored.grid), "dim": int(stored.dim)}, **stats}
    _write_json(out / "_sols" / f"{sol.name}.json", marker)
    return marker


def _write_json(path: pathlib.Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))
    os.replace(tmp, path)


# --------------------------------------------------------------------------------- the job
def _open(data):
    return m2020.open_dataset(data)


def _make_encoder(settings: Settings):
    kw = {} if settings.image_size is None else {"image_size": tuple(settings.image_size)}
    return build_encoder(settings.encoder, weights=settings.weights, **kw)


def _features_spec(encoder):
    return records.example_features(grid=tuple(encoder.grid), dim=int(encoder.dim), num_freq=segments.F)


@dataclasses.dataclass
class SolWriter:
    """What a process needs to write sols: the dataset, the encoder and the example spec. The build
    makes one in-process (workers=1), or each pool process makes its own (`_worker_init`)."""

    ds: object
    encoder: object
    spec: object

    @classmethod
    def make(cls, data, settings: Settings, encoder=None) -> "SolWriter":
        enc = encoder if encoder is not None else _make_encoder(settings)
        return cls(_open(data), enc, _features_spec(stored_encoder(enc, settings)))

    def write(self, out, job: dict, settings: Settings, *, progress=None) -> dict:
        sol = self.ds.sols[job["index"]]
        return write_sol(pathlib.Path(out), sol, job["index"], job["split"], job["shard"], job["n_shards"],
                         self.encoder, self.spec, settings, progress=progress)


_PROCESS_WRITER: SolWriter | None = None  # a pool process's own, made by its initializer


def _worker_init(data, settings, parent_pid):
    """Pool initializer: the worker dies with the job's process and makes its SolWriter once."""
    global _PROCESS_WRITER
    die_with_parent(parent_pid)
    _PROCESS_WRITER = SolWriter.make(data, settings)


def _worker_sol(out, job, settings):
    return _PROCESS_WRITER.write(out, job, settings)


def _done(out: pathlib.Path, job: dict, settings: Settings) -> dict | None:
    """The marker of a sol already written with these settings into this shard, else None."""
    mk = out / "_sols" / f"{job['sol']}.json"
    if not mk.is_file():
        return None
    try:
        marker = json.loads(mk.read_text())
        if not isinstance(marker, dict) or not isinstance(marker.get("shard", ""), str):
            raise ValueError("not a marker object")
    except (OSError, UnicodeDecodeError, ValueError) as e:
        print(f"features: {mk}: unreadable ({e}); making sol {job['sol']} again")
        return None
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

    given = None
    if not isinstance(encoder, str):
        if workers > 1:
            raise ValueError("an encoder object runs in this process only: use workers=1 or an encoder name")
        given, encoder = encoder, encoder.name

    settings = Settings(encoder=encoder, weights=None if weights is None else str(weights),
                        image_size=None if image_size is None else tuple(int(v) for v in image_size),
                        split_seed=split_seed, seed=seed, **label_settings)

    settings = dataclasses.replace(settings, geometry=geometry.check_name(settings.geometry))
    if settings.wheels not in labels.WHEEL_SETS:
        raise UsageError(f"wheels must be one of {tuple(labels.WHEEL_SETS)}, got {settings.wheels!r}")
    if settings.mask_source not in masks.SOURCES:
        raise UsageError(f"mask_source must be one of {masks.SOURCES}, got {settings.mask_source!r}")
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = _open(data)
    if not ds.sols:
        raise DataError(f"{data}: the dataset has no sols")
    try:
        split_of = assign_splits(ds.sols, seed=split_seed, holdout_region=settings.holdout_region)
    except ValueError as e:
        raise DataError(f"{data}: {e}") from None
    cfg_file = out / "_settings.json"

    remove_stale_parts(out, (".tmp",))  # what a killed run was writing (never a finished file)
    remove_stale_parts(out / "_sols", (".tmp",))
    if cfg_file.is_file():
        old = read_json(cfg_file, "features settings")  # damaged: a DataError naming it
        if not isinstance(old, dict) or old.get("fingerprint") != settings.fingerprint():
            raise UsageError(f"{out} holds features made with other settings ({cfg_file}); "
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
    writer = None
    if todo and workers <= 1:
        writer = SolWriter.make(data, settings, given)
        for j in todo:
            bar.set_postfix_str(j["sol"])
            markers[j["sol"]] = writer.write(out, j, settings, progress=bar.update)
    elif todo:
        import concurrent.futures as cf
        import multiprocessing as mp

        with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                                    initializer=_worker_init, initargs=(str(data), settings, os.getpid())) as pool:
            futs = {pool.submit(_worker_sol, str(out), j, settings): j for j in todo}
            for fut in cf.as_completed(futs):
                j = futs[fut]
                try:
                    markers[j["sol"]] = fut.result()
                except Exception as e:
                    raise RuntimeError(f"features: sol {j['sol']} failed: {e}") from e
                bar.update(j["frames"])
    bar.close()
    encoder = writer.encoder if writer is not None else given
    return _finalize(out, ds, jobs, markers, settings, encoder=encoder, log=log, seconds=time.time() - t0)


def _encoder_from_markers(markers: dict):
    """Name, grid and dim of the encoder the sols were written with (same settings fingerprint), so that
    a run whose sols were all resumed or written by workers need not load the encoder again."""
    recorded = [m.get("encoder") for m in markers.values()]
    if not recorded or any(r is None for r in recorded):
        return None  # markers of an older version: build the encoder
    r = recorded[0]
    return types.SimpleNamespace(name=r["name"], grid=tuple(r["grid"]), dim=int(r["dim"]))


def label_report(markers: dict, sols: list[dict]) -> dict:
    """Summary of the sols' reports: stereo quality by band and rock negatives against truth
    (synthetic sols), and per split the slip intervals and stored track pixels at or above the
    train split's 90th percentile, computed both per interval and per track pixel."""
    quality, neg = None, None
    for x in sols:
        m = markers[x["name"]]
        quality = merge_acc(quality, m.get("stereo_quality"))
        if m.get("negatives_truth"):
            neg = {k: (neg or {}).get(k, 0) + v for k, v in m["negatives_truth"].items()}
    per = {}
    for split in SPLITS:
        sl, px = [], []
        for x in sols:
            if x["split"] == split:
                sl += markers[x["name"]].get("interval_slip", [])
                px += markers[x["name"]].get("interval_track_px", [])
        per[split] = (np.asarray(sl, np.float64), np.asarray(px, np.int64))
    sl, px = per["train"]
    p90_int = float(np.quantile(sl, 0.9)) if sl.size else float("nan")
    # Pixel-weighted: every stored track pixel carries its interval's slip (as jtrav.train.slip_quantile).
    p90_px = float(np.quantile(np.repeat(sl, px), 0.9)) if px.sum() else float("nan")
    counts = {}
    for split, (s, n) in per.items():
        counts[split] = {"intervals": int(s.size), "track_px": int(n.sum()),
                         "intervals_ge_p90_interval": int(np.sum(s >= p90_int)),
                         "track_px_ge_p90_interval": int(n[s >= p90_int].sum()),
                         "intervals_ge_p90_pixel": int(np.sum(s >= p90_px)),
                         "track_px_ge_p90_pixel": int(n[s >= p90_px].sum()),
                         "max_interval_slip": float(s.max()) if s.size else float("nan")}
    out = {"stereo_quality": quality_rows(quality), "train_p90_interval_slip": p90_int,
           "train_p90_pixel_slip": p90_px, "splits": counts}
    if neg:
        out["negatives"] = {**neg,
                            "fraction_on_rock": neg["neg_px_on_rock"] / neg["neg_px_with_truth"] if neg["neg_px_with_truth"] else float("nan"),
                            "hazard_rock_recall": neg["hazard_rocks_found"] / neg["hazard_rocks_in_view"] if neg["hazard_rocks_in_view"] else float("nan")}
    return out


def format_report(rep: dict) -> str:
    """The `label_report` as the text the job prints."""
    f = lambda v, p=3: "-" if v is None or not np.isfinite(v) else f"{v:.{p}f}"  # noqa: E731
    lines = []
    if rep["stereo_quality"]:
        lines.append("stereo range vs truth (evaluation only): band | truth px | valid fraction | median abs err m | median rel err")
        for r in rep["stereo_quality"]:
            lines.append(f"  {r['band']:>9} | {r['n_truth']:9d} | {f(r['valid_fraction'])} | "
                         f"{f(r['median_abs_error_m'])} | {f(r['median_rel_error'])}")
    if "negatives" in rep:
        n = rep["negatives"]
        lines.append(f"rock negatives vs truth: {n['neg_px']} px, {f(n['fraction_on_rock'])} on true rocks; "
                     f"wheel-hazard rocks in view found {n['hazard_rocks_found']} / {n['hazard_rocks_in_view']} "
                     f"({f(n['hazard_rock_recall'])})")
    lines.append(f"train p90 slip: {f(rep['train_p90_interval_slip'], 4)} over intervals, "
                 f"{f(rep['train_p90_pixel_slip'], 4)} over track pixels (as jtrav.train.slip_quantile)")
    lines.append("split | intervals (>= p90 by interval / by pixel) | track px (>= p90 by interval / by pixel) | max interval slip")
    for split, c in rep["splits"].items():
        lines.append(f"  {split:5s} | {c['intervals']:5d} ({c['intervals_ge_p90_interval']} / {c['intervals_ge_p90_pixel']}) | "
                     f"{c['track_px']:8d} ({c['track_px_ge_p90_interval']} / {c['track_px_ge_p90_pixel']}) | "
                     f"{f(c['max_interval_slip'], 4)}")
    return "\n".join(lines)


def _json_safe(obj):
    """NaN -> None, NumPy scalars -> Python, recursively (metadata.json is strict JSON)."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return None if not np.isfinite(obj) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _finalize(out, ds, jobs, markers, settings, *, encoder=None, log, seconds) -> dict:
    enc = stored_encoder(encoder or _encoder_from_markers(markers) or _make_encoder(settings), settings)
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
           for k in ("frames", "skipped_no_track", "track_px", "visible_px", "negatives", "mask_px", "dense",
                     "stereo_valid_px", "image_px")}
    report = label_report(markers, sols)
    meta = {
        "encoder": {"name": enc.name, "weights": settings.weights, "image_size": settings.image_size,
                    "base": settings.encoder, "geometry": settings.geometry,
                    "geometry_channels": list(geometry.CHANNELS) if settings.geometry else [],
                    "grid": list(enc.grid), "dim": int(enc.dim)},
        "grid": list(enc.grid), "dim": int(enc.dim), "F": segments.F, "psd_channels": list(segments.CHANNELS),
        "psd_nfft": segments.NFFT, "sols": sols, "splits": splits, "examples": counts, "totals": tot,
        "ref_columns": list(records.REF_COLUMNS), "label_report": _json_safe(report),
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
        f"stereo range on {tot['stereo_valid_px'] / max(tot['image_px'], 1):.1%} of the pixels; {seconds:.1f} s")
    for line in format_report(report).splitlines():
        log("  " + line)
    return meta
