"""Stored examples and streaming batches: TFDS round trip, padding, determinism, resume, hosts."""

import json
import pathlib
import sys

import numpy as np
import pytest

from input_pipeline import hazards, pipeline, records, shard_reader, splits, truth
from jtrav.errors import UsageError

GRID, DIM, NF = (3, 4), 8, 5


def _example(rng, sol, frame, *, n_track=None, n_seg=None, grid=GRID, dim=DIM):
    n_seg = int(rng.integers(1, 6)) if n_seg is None else n_seg
    n_track = int(rng.integers(1, 40)) if n_track is None else n_track
    n_neg = int(rng.integers(0, 30))
    return {
        "track_ref": rng.uniform(0, 1, (n_track, len(records.REF_COLUMNS))).astype(np.float32),
        "neg_ref": rng.uniform(0, 1, (n_neg, len(records.REF_COLUMNS))).astype(np.float32),
        "seg_true_slip": rng.uniform(0, 1, n_seg).astype(np.float32),
        "feats": rng.standard_normal((*grid, dim)).astype(np.float16),
        "image_hw": np.array([48, 64], np.int32), "sol_index": sol, "frame_index": frame,
        "track_uv": rng.uniform(0, 60, (n_track, 2)).astype(np.float32),
        "track_slip": rng.uniform(0, 1, n_track).astype(np.float32),
        "track_seg": rng.integers(0, n_seg, n_track).astype(np.int32),
        "seg_psd": rng.standard_normal((n_seg, NF)).astype(np.float32),
        "seg_slip": rng.uniform(0, 1, n_seg).astype(np.float32),
        "neg_uv": rng.uniform(0, 60, (n_neg, 2)).astype(np.float32),
        "mask_uv": rng.uniform(0, 60, (int(rng.integers(0, 50)), 2)).astype(np.float32),
        "dense_uv": rng.uniform(0, 60, (7, 2)).astype(np.float32),
        "dense_slip": rng.uniform(0, 1, 7).astype(np.float32),
    }


def write_tiny(out, shards_per_split, *, seed=0, empty_track=(), grid=GRID, dim=DIM):
    """shards_per_split: {split: [n examples per shard]}; frame_index = running example number."""
    rng = np.random.default_rng(seed)
    feats = records.example_features(grid=grid, dim=dim, num_freq=NF)
    split_shards, frame = {}, 0
    for split, sizes in shards_per_split.items():
        split_shards[split] = []
        for i, n in enumerate(sizes):
            exs = []
            for _ in range(n):
                exs.append(_example(rng, i, frame, n_track=0 if frame in empty_track else None, grid=grid, dim=dim))
                frame += 1
            split_shards[split].append(records.write_shard(out, feats, split, i, len(sizes), exs))
    records.write_metadata(out, features=feats, split_shards=split_shards, metadata={"encoder": "test"},
                           description="test data")
    return out


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_tiny(tmp_path_factory.mktemp("tiny"), {"train": [5, 0, 8], "test": [3]})


def _frames(loader):
    out = []
    for batch in loader:
        out += batch["frame_index"][batch["example_mask"]].tolist()
    return out


def test_fast_decode_matches_tfds(tiny):
    raw, info = records.open_split(tiny, "train")
    ref, _ = records.open_split(tiny, "train", raw=False)
    for i in (0, 7, 12):
        fast = records.decode_fast(raw[i], info.features)
        assert fast["feats"].dtype == np.float16
        for k, v in ref[i].items():
            np.testing.assert_array_equal(fast[k], np.asarray(v), err_msg=k)


def test_direct_reader_matches_tfds(tmp_path):
    # 77 kB of features per record: reads cross the 64 KiB block headers.
    d = write_tiny(tmp_path, {"train": [3, 2]}, seed=4, grid=(20, 30), dim=64)
    ref, info = records.open_split(d, "train", raw=False)
    paths, _ = records.shard_paths(d, info, "train")
    g = 0
    for path, n in zip(paths, info.splits["train"].shard_lengths):
        rd = shard_reader.ShardReader(path, n, info.features)
        for i in range(n):
            want = ref[g]
            got = rd.small(i)
            feats = np.empty(info.features["feats"].shape, np.float16)
            rd.read_into(i, "feats", feats)
            np.testing.assert_array_equal(feats, want["feats"])
            for k in got:
                np.testing.assert_array_equal(got[k], np.asarray(want[k]), err_msg=k)
            g += 1
    assert g == 5


def test_no_tensorflow_imported(tiny):
    loader = pipeline.make_loader(tiny, "test", batch_size=2, seed=0, num_epochs=1, shard_index=0, shard_count=1)
    list(loader)
    assert "tensorflow" not in sys.modules


@pytest.mark.parametrize("reader", ["direct", "arrayrecord"])
def test_batches_padded_and_masked(tiny, reader):
    sizes = {"track": 16, "seg": 3, "neg": 8, "mask": 10, "dense": 4}
    loader = pipeline.make_loader(tiny, "train", batch_size=5, seed=1, num_epochs=1, shard_index=0,
                                  shard_count=1, max_sizes=sizes, reader=reader)
    batches = list(loader)
    assert len(batches) == len(loader) == 3  # 13 examples -> 5 + 5 + 3 (padded to 5)
    raw, info = records.open_split(tiny, "train")
    for batch in batches:
        assert batch["feats"].shape == (5, *GRID, DIM) and batch["feats"].dtype == np.float16
        assert batch["track_uv"].shape == (5, 16, 2) and batch["seg_psd"].shape == (5, 3, NF)
        assert batch["dense_uv"].shape == (5, 4, 2)
        for b in range(5):
            if not batch["example_mask"][b]:
                assert not batch["track_mask"][b].any() and not batch["seg_mask"][b].any()
                continue
            ex = records.decode_fast(raw[int(batch["frame_index"][b])], info.features)
            np.testing.assert_array_equal(batch["feats"][b], ex["feats"])
            n_seg = ex["seg_slip"].shape[0]
            assert batch["seg_mask"][b].sum() == min(n_seg, 3)
            tm = batch["track_mask"][b]
            # Every valid track pixel points at a valid segment and carries a stored (uv, slip).
            assert batch["seg_mask"][b][batch["track_seg"][b][tm]].all()
            # ... and its own track_ref row (subsampled with the same rows as track_uv).
            stored = {tuple(r) for r in np.c_[ex["track_uv"], ex["track_slip"], ex["track_ref"]].tolist()}
            got = np.c_[batch["track_uv"][b][tm], batch["track_slip"][b][tm], batch["track_ref"][b][tm]].tolist()
            assert all(tuple(r) in stored for r in got)
            # Segment rows keep seg_slip and seg_true_slip together.
            sm = batch["seg_mask"][b]
            pairs = {tuple(r) for r in np.c_[ex["seg_slip"], ex["seg_true_slip"]].tolist()}
            assert all(tuple(r) in pairs for r in np.c_[batch["seg_slip"][b][sm], batch["seg_true_slip"][b][sm]].tolist())
            nm = batch["neg_mask"][b]
            negs = {tuple(r) for r in np.c_[ex["neg_uv"], ex["neg_ref"]].tolist()}
            assert all(tuple(r) in negs for r in np.c_[batch["neg_uv"][b][nm], batch["neg_ref"][b][nm]].tolist())
            if n_seg <= 3:
                assert tm.sum() == min(len(ex["track_slip"]), 16)
            for key, f in (("neg", "neg_uv"), ("mask", "mask_uv"), ("dense", "dense_uv")):
                assert batch[f"{key}_mask"][b].sum() == min(ex[f].shape[0], sizes[key])
            assert not batch["track_mask"][b][tm.sum():].any()  # valid rows first, then padding
    assert batches[-1]["example_mask"].tolist() == [True] * 3 + [False] * 2


@pytest.mark.parametrize("max_sizes", ["stored", {"track": None, "neg": None, "seg": None, "mask": None, "dense": None}])
def test_uncapped_read_returns_every_stored_row(tiny, max_sizes):
    # Training caps would subsample (track 4 < stored rows); the uncapped read must not.
    capped = pipeline.make_loader(tiny, "train", batch_size=3, seed=0, num_epochs=1, shard_index=0,
                                  shard_count=1, shuffle=False, max_sizes={"track": 4, "seg": 2})
    assert capped.max_sizes["track"] == 4
    loader = pipeline.make_loader(tiny, "train", batch_size=3, seed=0, num_epochs=1, shard_index=0,
                                  shard_count=1, shuffle=False, max_sizes=max_sizes)
    raw, info = records.open_split(tiny, "train")
    exs = [records.decode_fast(raw[i], info.features) for i in range(len(raw))]
    assert loader.max_sizes["track"] == max(len(e["track_slip"]) for e in exs) > 4
    assert loader.max_sizes["seg"] == max(len(e["seg_slip"]) for e in exs)
    assert loader.max_sizes["neg"] == max(max(len(e["neg_uv"]) for e in exs), 1)
    n = 0
    for batch in loader:
        for b in np.flatnonzero(batch["example_mask"]):
            ex = exs[int(batch["frame_index"][b])]
            for key, fields in (("track", ("track_uv", "track_slip", "track_seg", "track_ref")),
                                ("neg", ("neg_uv", "neg_ref")), ("dense", ("dense_uv", "dense_slip")),
                                ("mask", ("mask_uv",)), ("seg", ("seg_slip", "seg_true_slip", "seg_psd"))):
                m = batch[f"{key}_mask"][b]
                for f in fields:  # every row, in the stored order
                    np.testing.assert_array_equal(batch[f][b][m], ex[f], err_msg=f)
            n += 1
    assert n == len(exs)
    with pytest.raises(ValueError, match="max_sizes"):
        pipeline.make_loader(tiny, "train", batch_size=3, seed=0, shard_index=0, shard_count=1, max_sizes="all")


def test_epochs_are_permutations_and_deterministic(tiny):
    kw = dict(batch_size=4, num_epochs=3, shard_index=0, shard_count=1)
    a = _frames(pipeline.make_loader(tiny, "train", seed=5, **kw))
    b = _frames(pipeline.make_loader(tiny, "train", seed=5, **kw))
    c = _frames(pipeline.make_loader(tiny, "train", seed=6, **kw))
    assert a == b and a != c
    assert sorted(a[:13]) == sorted(a[13:26]) == sorted(a[26:]) == list(range(13))
    assert a[:13] != a[13:26]  # reshuffled each epoch


def test_resume_state_gives_the_same_batches(tiny):
    kw = dict(batch_size=3, seed=2, num_epochs=None, shard_index=0, shard_count=1)
    ref = pipeline.make_loader(tiny, "train", **kw)
    want = [next(ref) for _ in range(12)]
    run = pipeline.make_loader(tiny, "train", **kw)
    for _ in range(7):
        next(run)
    state = json.loads(json.dumps(run.get_state()))  # survives a checkpoint as JSON
    resumed = pipeline.make_loader(tiny, "train", **kw)
    resumed.set_state(state)
    for i in range(7, 12):
        got = next(resumed)
        for k in want[i]:
            np.testing.assert_array_equal(got[k], want[i][k], err_msg=f"batch {i} key {k}")
    other = pipeline.make_loader(tiny, "train", **{**kw, "seed": 3})
    with pytest.raises(ValueError, match="seed"):
        other.set_state(state)


@pytest.mark.parametrize("count", [2, 3])
def test_hosts_disjoint_and_covering(tiny, count):
    per_host = [_frames(pipeline.make_loader(tiny, "train", batch_size=2, seed=9, num_epochs=1,
                                             shard_index=h, shard_count=count)) for h in range(count)]
    n_batches = [len(pipeline.make_loader(tiny, "train", batch_size=2, seed=9, num_epochs=1,
                                          shard_index=h, shard_count=count)) for h in range(count)]
    assert len(set(n_batches)) == 1  # hosts stay in step
    flat = [f for p in per_host for f in p]
    assert sorted(flat) == list(range(13))


def test_empty_track_example_is_skipped_and_counted(tmp_path):
    d = write_tiny(tmp_path, {"train": [4]}, empty_track={2})
    loader = pipeline.make_loader(d, "train", batch_size=4, seed=0, num_epochs=1, shard_index=0, shard_count=1)
    frames = _frames(loader)
    assert sorted(frames) == [0, 1, 3] and loader.skipped == 1


@pytest.mark.parametrize("reader", ["direct", "arrayrecord"])
def test_corrupt_shard_names_its_file(tmp_path, reader):
    d = write_tiny(tmp_path, {"train": [3, 3]})
    bad = pathlib.Path(d) / records.shard_name("train", 1, 2)
    data = bytearray(bad.read_bytes())
    data[100:-200] = bytes(len(data) - 300)  # keep the footer, wipe the records
    bad.write_bytes(bytes(data))
    loader = pipeline.make_loader(d, "train", batch_size=6, seed=0, num_epochs=1, shard_index=0,
                                  shard_count=1, shuffle=False, reader=reader)
    with pytest.raises((OSError, ValueError), match=str(bad)):
        list(loader)


# --------------------------------------------------------------------------- features end to end
class _BlockMean:
    """A tiny stand-in encoder (block means) for checking the job without the model code."""

    name, dim, grid = "block-mean", 3, (3, 4)

    def __call__(self, images_BxHxW):
        x = np.asarray(images_BxHxW, np.float32) / 255.0
        B, H, W = x.shape
        hp, wp = H // 3, W // 4
        m = x[:, : hp * 3, : wp * 4].reshape(B, 3, hp, 4, wp).mean(axis=(2, 4))
        return np.stack([m, m * m, np.full_like(m, 0.5)], axis=-1)


def test_features_job_end_to_end(ci_world, tmp_path):
    world = ci_world
    from input_pipeline import features, m2020
    from jtrav.deploy import frames

    lines = []
    out = tmp_path / "feat"
    meta = features.build_features(world, out, encoder=_BlockMean(), progress=False, log=lines.append)
    ds = m2020.open_dataset(world)
    assert [s["name"] for s in meta["sols"]] == [s.name for s in ds.sols]
    assert meta["encoder"]["name"] == "block-mean" and meta["grid"] == [3, 4] and meta["F"] == 297
    manifest = {s.name: splits.ALIASES.get(s.split, s.split) for s in ds.sols}
    assert {s["name"]: s["split"] for s in meta["sols"]} == manifest
    skipped = sum(s["skipped_no_track"] for s in meta["sols"])
    assert skipped >= len(ds.sols)  # at least each sol's last image: no drive follows it
    assert any("skipped" in ln for ln in lines)
    for split in {s["split"] for s in meta["sols"]}:
        loader = pipeline.make_loader(out, split, batch_size=4, seed=0, num_epochs=1, shard_index=0, shard_count=1)
        n = 0
        for batch in loader:
            for b in np.flatnonzero(batch["example_mask"]):
                H, W = batch["image_hw"][b]
                uv = batch["track_uv"][b][batch["track_mask"][b]]
                assert len(uv) and (uv >= 0).all() and (uv[:, 0] < W).all() and (uv[:, 1] < H).all()
                seg = batch["track_seg"][b][batch["track_mask"][b]]
                np.testing.assert_array_equal(batch["track_slip"][b][batch["track_mask"][b]], batch["seg_slip"][b][seg])
                assert batch["dense_mask"][b].any() and batch["seg_mask"][b].any()
                n += 1
        assert n == meta["examples"][split]
    # Rock negatives from stereo depth are enriched on the world's true rocks: the truth class at their
    # ground point (neg_ref) is 'rock' far more often than for the ground they are taken from.
    on = total = base_on = base_total = 0
    for split in {s["split"] for s in meta["sols"]}:
        src, info = records.open_split(out, split, raw=False)
        for i in range(len(src)):
            ex = src[i]
            sol = ds.sols[int(ex["sol_index"])]
            fr = sol.frames[int(ex["frame_index"])]
            rock = list(sol.truth.class_names).index("rock")
            cls = ex["neg_ref"][:, records.REF_COLUMNS.index("truth_class")]
            on, total = on + int(np.sum(cls == rock)), total + int(np.sum(cls >= 0))
            t = fr.load_range()
            ys, xs = np.nonzero(t <= hazards.MAX_RANGE_M)
            base = truth.truth_class(sol.truth, fr.left_model, t, np.c_[xs, ys], frames.Pose(fr.position, fr.quaternion))
            base_on, base_total = base_on + int(np.sum(base == rock)), base_total + int(np.sum(base >= 0))
    assert total > 50 and on / total > 5 * base_on / base_total
    # Resume: nothing is redone; other settings into the same folder are refused.
    stamp = {p.name: p.stat().st_mtime_ns for p in out.glob("jtrav_features-*")}
    lines.clear()
    again = features.build_features(world, out, encoder=_BlockMean(), progress=False, log=lines.append)
    assert again["examples"] == meta["examples"] and any("resuming" in ln for ln in lines)
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("jtrav_features-*")} == stamp
    with pytest.raises(UsageError, match="other settings"):  # launch.py: one line, exit 2
        features.build_features(world, out, encoder=_BlockMean(), progress=False, log=lines.append, track_length_m=3.0)


def test_row_subsample_distinct_valid_and_uniform():
    rng = np.random.default_rng(0)
    n_R = np.array([5, 9, 30])
    counts = np.zeros((3, 30))
    for _ in range(2000):
        sel = pipeline._subsample_rows(n_R, 4, rng)
        assert sel.shape == (3, 4)
        for r, n in enumerate(n_R):
            assert len(set(sel[r].tolist())) == 4 and sel[r].max() < n
            counts[r, sel[r]] += 1
    for r, n in enumerate(n_R):  # each row is picked with probability k / n
        np.testing.assert_allclose(counts[r, :n] / 2000, 4 / n, atol=0.05)
