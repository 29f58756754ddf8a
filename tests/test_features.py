"""The features job's labels on the CI world: VO-interval slip, stereo range only, no truth needed."""

import json
import shutil

import numpy as np
import pytest

from input_pipeline import features, m2020, records, stereo


class _BlockMean:
    """A tiny stand-in encoder (block means), so the test checks labels, not the model."""

    name, dim, grid = "block-mean", 2, (3, 4)

    def __call__(self, images_BxHxW):
        x = np.asarray(images_BxHxW, np.float32) / 255.0
        B, H, W = x.shape
        m = x[:, : H // 3 * 3, : W // 4 * 4].reshape(B, 3, H // 3, 4, W // 4).mean(axis=(2, 4))
        return np.stack([m, m * m], axis=-1)


def _examples(out, meta):
    exs = []
    for split in sorted({s["split"] for s in meta["sols"]}):
        src, _ = records.open_split(out, split, raw=False)
        exs += [{k: np.asarray(v) for k, v in src[i].items()} for i in range(len(src))]
    return sorted(exs, key=lambda e: (int(e["sol_index"]), int(e["frame_index"])))


@pytest.fixture(scope="module")
def built(ci_world, tmp_path_factory):
    """The CI world's features as simulated, and those of its first sol copied without truth/."""
    root = tmp_path_factory.mktemp("feat")
    bare = root / "world_no_truth"
    first = m2020.open_dataset(ci_world).sols[0].name
    shutil.copytree(ci_world / first, bare / first, ignore=shutil.ignore_patterns("truth"))
    manifest = json.loads((ci_world / "manifest.json").read_text())
    manifest["sols"] = manifest["sols"][:1]
    (bare / "manifest.json").write_text(json.dumps(manifest))
    # frames.json still names truth/range/*.npy: files that are now missing, as a conversion might.
    runs = {}
    for name, world in (("truth", ci_world), ("bare", bare)):
        lines = []
        meta = features.build_features(world, root / name, encoder=_BlockMean(), progress=False, log=lines.append)
        runs[name] = {"world": world, "meta": meta, "lines": lines, "examples": _examples(root / name, meta)}
    return runs


def test_every_segment_slip_is_the_simulators_interval_slip(built):
    run = built["truth"]
    ds = m2020.open_dataset(run["world"])
    n_seg = 0
    for ex in run["examples"]:
        sol = ds.sols[int(ex["sol_index"])]
        k = int(ex["frame_index"])
        tel, iv = sol.telemetry, sol.truth.intervals
        assert iv is not None, "the CI world should carry truth/intervals.npz"
        # The drive after image k starts at the capture of frame k = the start of VO interval k; the
        # example's segments are intervals k, k+1, ... in order.
        S = len(ex["seg_slip"])
        np.testing.assert_allclose(tel["segment_start_time"][k], sol.frames[k].time)
        np.testing.assert_allclose(ex["seg_slip"], np.clip(tel["segment_slip"][k:k + S], 0, 1), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(ex["seg_true_slip"], iv["expected_slip"][k:k + S], rtol=1e-6)
        # Every track pixel carries its own segment's slip: one measurement per pixel.
        np.testing.assert_array_equal(ex["track_slip"], ex["seg_slip"][ex["track_seg"]])
        n_seg += S
    assert n_seg > 20


def test_labels_do_not_read_truth(built):
    a, b = built["truth"], built["bare"]
    first = [e for e in a["examples"] if int(e["sol_index"]) == 0]
    assert not (b["world"] / b["meta"]["sols"][0]["name"] / "truth").exists()
    assert len(first) == len(b["examples"]) > 3
    ci = records.REF_COLUMNS.index("truth_class")
    for ea, eb in zip(first, b["examples"]):
        for key in ("track_uv", "track_slip", "track_seg", "seg_slip", "seg_psd", "neg_uv", "mask_uv", "feats"):
            np.testing.assert_array_equal(ea[key], eb[key], err_msg=key)
        # The reference columns match too, except the truth ones (class -1, pixel slip and pitch NaN without truth).
        truth_cols = [records.REF_COLUMNS.index(c) for c in ("truth_class", "pixel_slip", "pixel_pitch_deg")]
        np.testing.assert_array_equal(np.delete(ea["track_ref"], truth_cols, axis=1),
                                      np.delete(eb["track_ref"], truth_cols, axis=1))
        assert (eb["track_ref"][:, ci] == -1).all() and (eb["neg_ref"][:, ci] == -1).all()
        assert np.isnan(eb["track_ref"][:, truth_cols[1:]]).all() and np.isnan(ea["neg_ref"][:, truth_cols[1:]]).all()
        assert np.isnan(eb["seg_true_slip"]).all() and len(eb["dense_uv"]) == 0
    assert np.mean(np.concatenate([e["track_ref"][:, ci] for e in first]) >= 0) > 0.9
    px = np.concatenate([e["track_ref"][:, truth_cols[1]] for e in first])
    assert np.mean(np.isfinite(px)) > 0.9 and np.nanmax(px) <= 1 and np.nanmin(px) >= 0
    assert not any("stereo range vs truth" in ln for ln in b["lines"])
    assert any("stereo range vs truth" in ln for ln in a["lines"])


def test_ref_columns_are_stereo_range_and_image_statistics(built):
    run = built["truth"]
    ds = m2020.open_dataset(run["world"])
    ex = run["examples"][len(run["examples"]) // 2]
    sol = ds.sols[int(ex["sol_index"])]
    fr = sol.frames[int(ex["frame_index"])]
    left = fr.load_left()
    rng = stereo.stereo_range(left, fr.load_right(), fr.left_model, fr.right_model, bits=8)
    uv = ex["track_uv"].astype(int)
    np.testing.assert_array_equal(ex["track_ref"][:, 0], rng[uv[:, 1], uv[:, 0]])
    assert np.isfinite(ex["track_ref"][:, 0]).all()  # visible track pixels passed the stereo range test
    img = left.astype(np.float64) / 255.0
    for x, y, b in zip(uv[:5, 0], uv[:5, 1], ex["track_ref"][:5, 1]):
        if 2 <= x < left.shape[1] - 2 and 2 <= y < left.shape[0] - 2:
            assert b == pytest.approx(img[y - 2:y + 3, x - 2:x + 3].mean(), abs=1e-5)
    assert ((ex["track_ref"][:, 2] >= 0) & (ex["track_ref"][:, 2] <= 0.5)).all()


def test_pixel_truth_columns_are_the_dense_truth_function(built):
    """pixel_slip / pixel_pitch_deg: the rover standing on the track pixel's truth ground point, heading
    from its position at the image (vehicle_slip_toward with its pose's pitch), clipped to [0, 1]."""
    from jtrav.deploy import frames as rf
    from jtrav.sim.slip import vehicle_slip_toward
    from input_pipeline.truth import truth_points

    run = built["truth"]
    ds = m2020.open_dataset(run["world"])
    ex = run["examples"][len(run["examples"]) // 2]
    sol = ds.sols[int(ex["sol_index"])]
    fr = sol.frames[int(ex["frame_index"])]
    pose = rf.Pose(fr.position, fr.quaternion)
    uv = ex["track_uv"][:200]
    site = truth_points(fr.left_model, fr.load_range(), uv, pose)
    ok = np.all(np.isfinite(site), axis=1)
    assert ok.mean() > 0.9
    slip, pitch = vehicle_slip_toward(sol.truth, site[ok, :2], np.asarray(fr.position)[:2], with_pitch=True)
    i, j = records.REF_COLUMNS.index("pixel_slip"), records.REF_COLUMNS.index("pixel_pitch_deg")
    np.testing.assert_allclose(ex["track_ref"][:200][ok, i], np.clip(slip, 0, 1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ex["track_ref"][:200][ok, j], pitch, rtol=1e-5, atol=1e-4)
    assert np.isnan(ex["neg_ref"][:, i]).all()


def test_summary_reports_counts_above_the_train_p90(built):
    run = built["truth"]
    rep = run["meta"]["label_report"]
    train = [e for e in run["examples"] if run["meta"]["sols"][int(e["sol_index"])]["split"] == "train"]
    px = np.concatenate([e["track_slip"] for e in train])
    assert rep["train_p90_pixel_slip"] == pytest.approx(float(np.quantile(px, 0.9)), rel=1e-6)
    for split, c in rep["splits"].items():
        slips = np.concatenate([e["track_slip"] for e in run["examples"]
                                if run["meta"]["sols"][int(e["sol_index"])]["split"] == split])
        assert c["track_px"] == len(slips)
        assert c["track_px_ge_p90_pixel"] == int(np.sum(slips >= rep["train_p90_pixel_slip"]))
    band = rep["stereo_quality"][0]
    assert band["band"] == "0-3 m" and band["valid_fraction"] > 0.5 and band["median_abs_error_m"] < 0.2
    assert rep["negatives"]["neg_px"] > 0 and 0 < rep["negatives"]["fraction_on_rock"] <= 1
    assert any(ln.strip().startswith("train |") for ln in run["lines"])


def test_new_settings_change_the_fingerprint():
    base = features.Settings().fingerprint()
    for kw in ({"stereo_max_range_m": 30.0}, {"wheels": "six"}, {"hazard_max_range_m": 8.0}, {"stereo_block_size": 7}):
        assert features.Settings(**kw).fingerprint() != base


def test_holdout_region_makes_every_sol_of_the_region_test(ci_world, tmp_path):
    sols = m2020.open_dataset(ci_world).sols
    region = next(s.region for s in sols if s.split != "test")   # the manifest does not make it test
    meta = features.build_features(ci_world, tmp_path / "held", encoder=_BlockMean(), holdout_region=region,
                                   progress=False, log=lambda *_: None)
    split_of = {s["name"]: s["split"] for s in meta["sols"]}
    assert {n for n, sp in split_of.items() if sp == "test"} == {s.name for s in sols if s.region == region}
    with pytest.raises(ValueError, match="no sol has that region"):
        features.build_features(ci_world, tmp_path / "bad", encoder=_BlockMean(), holdout_region="dune_sea",
                                progress=False, log=lambda *_: None)
