"""AI4Mars reader and scoring, on a small dataset written in the download's own layout by these tests.

The images are frames of the tiny synthetic (ci) world enlarged to a Curiosity NavCam's angular
resolution and cropped to its 1024 x 1024, so that the evaluator's resampling to the trained
resolution brings them back to (nearly) the training frames' scale. Their labels are the world's
truth terrain classes mapped to AI4Mars's four; the rover mask covers the bottom rows and the
range mask the far part of each frame (by truth range: the tests check the rule, not the 30 m).
"""

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from jtrav.realdata import ai4mars as ai
from jtrav.realdata import geometry as g

# synthetic world class -> AI4Mars label (0 soil, 1 bedrock, 2 sand, 3 big rock)
SIM_TO_AI4MARS = {"bedrock": 1, "layered_bedrock": 1, "regolith": 0, "gravel": 0, "sand": 2, "ripples": 2,
                  "dune": 2, "rock": 3}
N_IMAGES = 4


def _class_image(sol, frame):
    """Truth class index per pixel of the left image (-1: no ground), and the truth range: the
    features job's own truth_class over every pixel."""
    from input_pipeline.truth import truth_class
    from jtrav.deploy import frames as rf

    rng = frame.load_range()
    h, w = rng.shape
    uv = np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=-1).reshape(-1, 2)
    cls = truth_class(sol.truth, frame.left_model, rng, uv, rf.Pose(frame.position, frame.quaternion))
    return cls.reshape(h, w).astype(np.int64), rng


def _as_msl(a, model, *, nearest):
    """A frame enlarged to the MSL NavCam's 0.82 mrad/px and centre-cropped to 1024 x 1024 (edge-padded)."""
    k = g.rad_per_pixel(model) / g.rad_per_pixel(g.nominal_model("msl"))
    big = g.resample_to(a, factor=k, nearest=nearest)
    n = 1024
    ph, pw = max(0, n - big.shape[0]), max(0, n - big.shape[1])
    big = np.pad(big, ((ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2)), mode="edge")
    y0, x0 = (big.shape[0] - n) // 2, (big.shape[1] - n) // 2
    return big[y0:y0 + n, x0:x0 + n]


def write_layout(root, world, *, n_images=N_IMAGES, labels="test-min3"):
    """ROOT/msl/images/{edr,mxy,rng-30m} and ROOT/msl/labels/... with AI4Mars's file names."""
    from input_pipeline.m2020 import open_dataset
    from jtrav.sim.classes import CLASSES

    table = np.array([SIM_TO_AI4MARS[c] for c in CLASSES] + [ai.UNLABELLED], np.uint8)  # -1 -> 255
    m = root / "msl"
    lab_dir = m.joinpath(*ai.LABEL_SETS[labels])
    for d in (m / "images" / "edr", m / "images" / "mxy", m / "images" / "rng-30m", lab_dir):
        d.mkdir(parents=True, exist_ok=True)
    ds = open_dataset(world)
    # frames from every sol in turn (the ci world has three sols)
    picks = [(s, s.frames[k * len(s.frames) // 3]) for k in (1, 2) for s in ds.sols][:n_images]
    assert len(picks) == n_images
    written = []
    for i, (sol, fr) in enumerate(picks):
        img = fr.load_left()
        img8 = (img.astype(np.float64) * 255 / (4095 if img.dtype == np.uint16 else 255)).round().astype(np.uint8)
        cls, rng = _class_image(sol, fr)
        model = fr.left_model
        img8, label = _as_msl(img8, model, nearest=False), _as_msl(table[cls], model, nearest=True)
        rng = _as_msl(rng, model, nearest=True)
        n = label.shape[0]
        label[:, : n // 10] = ai.UNLABELLED                       # a stripe of ground nobody labelled
        rover = np.zeros(label.shape, np.uint8)
        rover[int(n * 0.85):, :] = 1                              # the rover deck at the bottom
        beyond = (np.isfinite(rng) & (rng > np.nanquantile(rng, 0.7))).astype(np.uint8)
        stem = f"NLA_{400000000 + i}EDR_F{i:07d}NCAM00{i:03d}M1"
        suffix = "_merged" if labels.startswith("test") else ""
        Image.fromarray(img8).save(m / "images" / "edr" / f"{stem}.JPG", quality=95)
        Image.fromarray(label).save(lab_dir / f"{stem}{suffix}.png")
        rover_name, range_name = ai.mask_names(stem)
        Image.fromarray(rover).save(m / "images" / "mxy" / rover_name)
        Image.fromarray(beyond).save(m / "images" / "rng-30m" / range_name)
        written.append(stem)
    return written


@pytest.fixture(scope="module")
def layout(ci_world, tmp_path_factory):
    root = tmp_path_factory.mktemp("ai4mars") / "ai4mars-dataset-merged-0.1"
    stems = write_layout(root, ci_world)
    return root, stems


def test_label_file_names_map_to_image_and_mask_names():
    assert ai.image_stem("NLA_602664178EDR_F0732958NCAM00271M1_merged.png") == "NLA_602664178EDR_F0732958NCAM00271M1"
    assert ai.image_stem("NLA_397681455EDR_F0020000AUT_04096M1.png") == "NLA_397681455EDR_F0020000AUT_04096M1"
    assert ai.mask_names("NLA_397681455EDR_F0020000AUT_04096M1") == (
        "NLA_397681455MXY_F0020000AUT_04096M1.png", "NLA_397681455RNG_F0020000AUT_04096M1.png")


def test_reader_pairs_every_label_and_skips_incomplete_ones(layout, tmp_path):
    root, stems = layout
    samples, skipped = ai.find_samples(root, labels="test-min3")
    assert [s.name for s in samples] == sorted(stems) and skipped == {}
    s = samples[0]
    assert s.image.name == f"{s.name}.JPG" and s.label.name == f"{s.name}_merged.png"
    assert ai.find_samples(root, labels="test-min3", limit=2)[0] == samples[:2]
    # an image without its rover mask, one without its range mask, a label without its image: skipped, counted
    bad = tmp_path / "d"
    shutil.copytree(root, bad)
    m = bad / "msl" / "images"
    (m / "mxy" / ai.mask_names(stems[0])[0]).unlink()
    (m / "rng-30m" / ai.mask_names(stems[1])[1]).unlink()
    (m / "edr" / f"{stems[2]}.JPG").unlink()
    got, skipped = ai.find_samples(bad, labels="test-min3")
    assert [x.name for x in got] == [stems[3]]
    assert skipped == {"no rover mask": [f"{stems[0]}_merged.png"], "no range mask": [f"{stems[1]}_merged.png"],
                       "no image": [f"{stems[2]}_merged.png"]}


def test_train_labels_share_the_image_name(ci_world, tmp_path):
    root = tmp_path / "dl"
    stems = write_layout(root, ci_world, n_images=1, labels="train")
    samples, skipped = ai.find_samples(root, labels="train")
    assert [(x.name, x.label.name) for x in samples] == [(stems[0], f"{stems[0]}.png")] and not skipped
    with pytest.raises(ai.LayoutError, match="masked-gold-min1-100agree: missing folder"):
        ai.find_samples(root, labels="test-min1")


def test_each_masking_rule_removes_its_pixels():
    label = np.array([[0, 1, 2, 3], [255, 255, 2, 3], [0, 0, 1, 2]], np.uint8)
    rover = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0]], bool)
    beyond = np.array([[1, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]], bool)
    ok = ai.scored_mask(label, rover, beyond)
    want = np.array([[0, 1, 1, 1], [0, 0, 1, 1], [0, 0, 1, 1]], bool)
    np.testing.assert_array_equal(ok, want)
    # a pixel is counted by the first rule that removes it: unlabelled, then rover, then beyond 30 m
    assert ai.excluded_counts(label, rover, beyond) == {"unlabelled": 2, "rover": 2, "beyond_30m": 1}
    # each rule alone removes exactly its own pixels
    none = np.zeros_like(rover)
    assert (~ai.scored_mask(label, none, none)).sum() == 2
    assert (~ai.scored_mask(np.zeros_like(label), rover, none)).sum() == rover.sum()
    assert (~ai.scored_mask(np.zeros_like(label), none, beyond)).sum() == beyond.sum()


def test_loaded_sample_masks_and_values_are_checked(layout, tmp_path):
    root, _ = layout
    s = ai.find_samples(root)[0][0]
    a = ai.load_sample(s)
    assert a["image"].shape == (1024, 1024) and a["image"].dtype == np.uint8
    assert set(np.unique(a["label"])) <= {0, 1, 2, 3, 255}
    assert a["rover"][-1].all() and not a["rover"][0].any()
    assert a["beyond"].any() and not a["beyond"].all()
    bad = tmp_path / "bad_label.png"
    lab = np.array(Image.open(s.label))
    lab[0, 0] = 7
    Image.fromarray(lab).save(bad)
    with pytest.raises(ai.DataError, match=r"bad_label.png: label values \[7\]"):
        ai.load_sample(ai.Sample(s.name, s.image, bad, s.rover, s.range))
    small = tmp_path / "small.png"
    Image.fromarray(lab[:10, :10]).save(small)
    with pytest.raises(ai.DataError, match="small.png: shape"):
        ai.load_sample(ai.Sample(s.name, s.image, s.label, small, s.range))


@pytest.mark.parametrize("missing", ["msl", "msl/images/edr", "msl/images/mxy", "msl/images/rng-30m",
                                     "msl/labels/test/masked-gold-min3-100agree"])
def test_wrong_layout_names_the_missing_folder(layout, tmp_path, missing):
    root, _ = layout
    bad = tmp_path / "dl"
    shutil.copytree(root, bad)
    shutil.rmtree(bad / missing)
    with pytest.raises(ai.LayoutError, match=f"{bad / missing}: missing folder"):
        ai.find_samples(bad, labels="test-min3")


def test_missions_without_a_reader_or_a_geometry_are_refused(layout):
    root, _ = layout
    with pytest.raises(ai.LayoutError, match="'mer'.*not read here"):
        ai.find_samples(root, mission="mer")
    with pytest.raises(ValueError, match="no documented NavCam geometry"):
        ai.find_samples(root, mission="pathfinder")


def test_tiled_prediction_covers_every_pixel_at_window_size():
    seen = []

    def predict(tiles):
        seen.append(tiles.shape)
        return tiles.astype(np.float32) * 2  # a pixel-wise "hazard": the stitching must put it back in place

    img = np.arange(50 * 70, dtype=np.float32).reshape(50, 70) / 5000
    for window in ((20, 30), (64, 96), (50, 70)):
        seen.clear()
        out = ai.predict_tiled(predict, img, window)
        np.testing.assert_allclose(out, img * 2, rtol=1e-6)
        assert {s[1:] for s in seen} == {window}
    assert ai.window_origins(50, 20) == [0, 20, 30] and ai.window_origins(40, 20) == [0, 20]


def test_label_metrics_match_scikit_learn_and_numpy():
    from sklearn.metrics import average_precision_score, roc_auc_score

    rng = np.random.default_rng(0)
    n = 4000
    label = rng.integers(0, 4, n)
    image = rng.integers(0, 6, n)
    model = label * 0.3 + rng.normal(0, 0.5, n)            # sand and big rock score higher
    pix = {"label": label, "image": image, "model": model, "row": rng.random(n),
           "brightness": -model, "contrast": rng.random(n)}
    m = ai.label_metrics(pix, signs={"brightness": -1}, n_boot=200, seed=0)
    rows = {(r["set"], r["predictor"]): r for r in m["rows"]}
    for set_name, (pos, neg) in ai.SETS.items():
        sel = np.isin(label, pos + neg)
        y = np.isin(label[sel], pos)
        r = rows[(set_name, "model")]
        assert r["auroc"] == pytest.approx(roc_auc_score(y, model[sel]), abs=1e-12)
        assert r["ap"] == pytest.approx(average_precision_score(y, model[sel]), abs=1e-12)
        assert r["n"] == sel.sum() and r["n_hazard"] == y.sum()
        assert r["ci_auroc"][0] <= r["auroc"] <= r["ci_auroc"][1]
        # the run's direction is applied: brightness = -model with sign -1 ranks exactly as the model
        assert rows[(set_name, "brightness")]["auroc"] == pytest.approx(r["auroc"], abs=1e-12)
    # sand alone leaves big rock out entirely
    assert rows[("sand", "model")]["n"] == np.isin(label, (0, 1, 2)).sum()
    for r in m["per_class"]:
        c = ai.CLASSES.index(r["class"])
        assert r["mean"] == pytest.approx(pix[r["predictor"]][label == c].mean(), rel=1e-12)
        assert r["ci"][0] <= r["mean"] <= r["ci"][1] and r["n"] == (label == c).sum()
    assert m["bootstrap"]["images"] == 6
    # with no big rock in view, its set is reported unavailable, not scored
    keep = label != 3
    m2 = ai.label_metrics({k: v[keep] for k, v in pix.items()}, n_boot=50)
    assert "big_rock" in m2["unavailable"] and not any(r["set"] == "big_rock" for r in m2["rows"])


def test_reference_directions_come_from_the_runs_own_evaluation(tmp_path):
    assert {k: v[0] for k, v in ai.reference_signs(tmp_path).items()} == {"row": 1, "brightness": 1, "contrast": 1}
    rows = [{"set": "protocol", "predictor": "row", "sign": -1}, {"set": "slip", "predictor": "contrast", "sign": -1}]
    (tmp_path / "metrics.json").write_text(json.dumps({"rows": rows}))
    signs = ai.reference_signs(tmp_path)
    assert signs["row"][0] == -1 and "metrics.json" in signs["row"][1]
    assert signs["contrast"][0] == 1   # only the protocol set's direction is taken


def test_binned_bootstrap_equals_the_exact_one():
    from jtrav import metrics as jm

    rng = np.random.default_rng(1)
    n, G = 3000, 9
    group = rng.integers(0, G, n)
    y = rng.random(n) < 0.3
    boot = jm.SolBootstrap(np.arange(G), n_boot=300, seed=0)
    keys = [jm.RANKED_KEYS.index(k) for k in ("auroc", "ap")]
    # few distinct scores (ties): every score its own bin, so exact
    s = np.round(rng.random(n) + 0.4 * y, 2)
    exact = boot.ranked(jm.Ranked(s, y), group)[:, keys]
    np.testing.assert_allclose(ai.binned_bootstrap(s, y, group, boot.counts_BxG), exact, atol=1e-12)
    # continuous scores in 256 quantile bins: within the pairs that share a bin
    s = rng.random(n) + 0.4 * y
    exact = boot.ranked(jm.Ranked(s, y), group)[:, keys]
    got = ai.binned_bootstrap(s, y, group, boot.counts_BxG, bins=256)
    assert np.abs(got - exact).max() < 5e-3
    assert np.abs(got - exact).max() > 0    # binned, not a copy of the exact path


def _resampled_counts(root, factor):
    """Scored pixels per class at the trained resolution, computed here from the written files."""
    counts = np.zeros(4, np.int64)
    for s in ai.find_samples(root)[0]:
        a = ai.load_sample(s)
        lab = g.resample_to(a["label"], factor=factor, nearest=True)
        rov = g.resample_to(a["rover"].astype(np.uint8), factor=factor, nearest=True) > 0
        far = g.resample_to(a["beyond"].astype(np.uint8), factor=factor, nearest=True) > 0
        ok = (lab != 255) & ~rov & ~far
        counts += np.bincount(lab[ok], minlength=4)[:4]
    return counts


def test_evaluation_end_to_end_with_the_tiny_run(layout, ci_run, tmp_path):
    root, stems = layout
    out = tmp_path / "out"
    from jtrav.inference import Predictor

    m = ai.evaluate_ai4mars(ci_run["run"], root, Predictor.from_workdir(ci_run["run"]), labels="test-min3", out=out,
                            max_pixels_per_image=None, n_boot=100, progress=False, print_table=False)
    geo = m["geometry"]
    want = g.rad_per_pixel(g.nominal_model("msl")) / g.trained_rad_per_pixel(ci_run["run"])
    assert geo["factor"] == pytest.approx(want) and geo["source_mrad_per_px"] == pytest.approx(0.82)
    assert geo["window_hw"] == _trained_hw(ci_run)
    assert m["images"] == len(stems) and m["skipped"] == {}
    # exactly the labelled, non-rover, within-range pixels are scored, class by class
    counts = _resampled_counts(root, want)
    assert m["pixels_scored"] == m["pixels_sampled"] == counts.sum()
    assert [m["pixels_per_class"][c] for c in ai.CLASSES] == counts.tolist()
    # every masking rule removed pixels of the written images (at full resolution)
    assert all(v > 0 for v in m["excluded"].values())
    assert {r["predictor"] for r in m["rows"]} == set(ai.PREDICTORS)
    for r in m["rows"]:
        assert 0.0 <= r["auroc"] <= 1.0
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["geometry"]["factor"] == pytest.approx(want)
    assert saved["layout"] == {"release": "0.1", "folder": str(root / "msl")}
    assert (out / "ai4mars_examples.png").is_file()
    table = ai.format_table(saved)
    assert "model AUROC minus reference, hazard" in table and "big_rock" in table


def _trained_hw(ci_run):
    from input_pipeline.m2020 import open_dataset

    return list(open_dataset(ci_run["world"]).sols[0].frames[0].load_left().shape)


def test_the_job_runs_and_a_wrong_layout_ends_in_one_line(layout, ci_run, tmp_path, capsys):
    import launch

    root, _ = layout
    out = tmp_path / "o"
    assert launch.main(["evaluate-ai4mars", "--workdir", str(ci_run["run"]), "--data", str(root), "--limit", "2",
                        "--n-boot", "20", "--out", str(out), "--no-progress", "--no-figures"]) == 0
    assert json.loads((out / "metrics.json").read_text())["images"] == 2
    assert "hazard" in capsys.readouterr().out
    bad = tmp_path / "dl"
    shutil.copytree(root, bad)
    shutil.rmtree(bad / "msl" / "images" / "mxy")
    assert launch.main(["evaluate-ai4mars", "--workdir", str(ci_run["run"]), "--data", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{bad / 'msl' / 'images' / 'mxy'}: missing folder" in err[0]
    assert launch.main(["evaluate-ai4mars", "--workdir", str(ci_run["run"]), "--data", str(root),
                        "--mission", "pathfinder"]) == 2


def _tiny_download(mission_dir, label_sets=("train", "test-min1", "test-min2", "test-min3")):
    """Empty files in the folders of one mission's part of a download: enough for the reader's pairing."""
    stem = "NLA_400000001EDR_F0000001NCAM00001M1"
    for d, name in ((ai.IMAGE_DIR, f"{stem}.JPG"), (ai.ROVER_DIR, ai.mask_names(stem)[0]),
                    (ai.RANGE_DIR, ai.mask_names(stem)[1])):
        mission_dir.joinpath(*d).mkdir(parents=True)
        mission_dir.joinpath(*d, name).touch()
    for labels in label_sets:
        lab = mission_dir.joinpath(*ai.LABEL_SETS[labels])
        lab.mkdir(parents=True)
        (lab / f"{stem}{'_merged' if labels.startswith('test') else ''}.png").touch()
    return stem


@pytest.mark.parametrize("release, parts", [("0.1", ("msl",)), ("0.6", ("msl", "ncam"))])
def test_both_release_layouts_are_found_and_named(tmp_path, release, parts):
    """Release 0.1's msl/images/... and release 0.6's msl/ncam/images/...: found under the folder
    given, under the zip's top folder inside it, or given directly; the release is said."""
    top = tmp_path / f"ai4mars-dataset-merged-{release}"
    folder = top.joinpath(*parts)
    stem = _tiny_download(folder)
    for given in (top, tmp_path, folder):
        assert ai.locate(given, "msl") == (folder, release), given
        for labels in ai.LABEL_SETS:
            samples, skipped = ai.find_samples(given, labels=labels)
            assert [(x.name, x.image.parent, x.label.parent) for x in samples] == [
                (stem, folder.joinpath(*ai.IMAGE_DIR), folder.joinpath(*ai.LABEL_SETS[labels]))] and not skipped


def test_neither_layout_is_one_clear_error_naming_the_missing_folder(tmp_path):
    with pytest.raises(ai.LayoutError, match=f"{tmp_path / 'msl'}: missing folder.*ncam"):
        ai.locate(tmp_path, "msl")
    (tmp_path / "msl" / "ncam" / "images" / "edr").mkdir(parents=True)  # release 0.6 without its labels
    with pytest.raises(ai.LayoutError, match=f"{tmp_path / 'msl' / 'ncam' / 'images' / 'mxy'}: missing folder"):
        ai.find_samples(tmp_path, labels="test-min3")
    for d in ("mxy", "rng-30m"):
        (tmp_path / "msl" / "ncam" / "images" / d).mkdir()
    with pytest.raises(ai.LayoutError, match="masked-gold-min3-100agree: missing folder"):
        ai.find_samples(tmp_path, labels="test-min3")
