"""jtrav.evaluate: the alarm threshold comes from calib only, the slip cut is the training split's,
reference predictors and label sets on synthetic predictions, paired differences, seeds; and one
evaluation of an untrained model on a tiny written dataset (every stored pixel scored)."""

import json

import numpy as np
import pytest
import scipy.stats

from jtrav import evaluate as je
from jtrav import metrics as jm

CUT = 0.3


def fake_pred(rng, *, n_sols=4, per_sol=120, n_neg=40, ref=True, true=True, shift=0.0):
    """Predictions of a split: slip rises with the image row of a driven pixel, rocks sit high in
    the image; q50 follows slip with noise. Sols 10, 11, ..."""
    sol = np.repeat(np.arange(10, 10 + n_sols), per_sol)
    n = sol.size
    row = rng.uniform(0, 1, n)
    true_slip = np.clip(0.5 * (1 - row) + 0.05 * rng.normal(size=n), 0, 1)
    slip = np.clip(true_slip + 0.05 * rng.normal(size=n), 0, 1).astype(np.float32)
    q50 = np.clip(slip + shift + 0.1 * rng.normal(size=n), 0, 1)
    q = np.stack([q50 - 0.1, q50, q50 + 0.1], 1)
    nsol = np.repeat(np.arange(10, 10 + n_sols), n_neg // n_sols)
    qn = np.tile([[0.2, 0.5, 0.9]], (nsol.size, 1)) + 0.1 * rng.normal(size=(nsol.size, 1))
    frame = rng.integers(0, 6, n)
    seg = rng.integers(0, 3, n)
    out = {"q_track": q, "slip": slip, "track_sol": sol, "track_frame": frame, "track_seg": seg,
           "track_row": row, "q_neg": qn, "neg_sol": nsol, "neg_row": rng.uniform(0, 0.4, nsol.size),
           "q_dense": np.zeros((0, 3)), "dense_slip": np.zeros(0), "uncapped": True,
           "track_ref": None, "neg_ref": None, "track_true_slip": None}
    if ref:
        cls = (row > 0.5).astype(np.float32)
        out["track_ref"] = np.stack([1 + 8 * row, rng.uniform(size=n), rng.uniform(size=n), cls], 1)
        out["neg_ref"] = np.stack([rng.uniform(2, 7, nsol.size), rng.uniform(size=nsol.size),
                                   rng.uniform(size=nsol.size), np.zeros(nsol.size)], 1)
    if true:
        out["track_true_slip"] = true_slip
    return out


ECFG = {"n_boot": 200, "boot_seed": 0, "rock_band_m": (3.0, 5.0), "q50_bands": 4}


def _metrics(test, calib, **kw):
    return je.compute_metrics(test, calib, slip_threshold=CUT, ecfg=ECFG, class_table={"mean_slip": [0.3, 0.1],
                              "pixels": [1, 1], "default": 0.2}, **kw)


def _row(m, set_name, predictor):
    return next(r for r in m["rows"] if r["set"] == set_name and r["predictor"] == predictor)


@pytest.fixture(scope="module")
def preds():
    rng = np.random.default_rng(0)
    return fake_pred(rng), fake_pred(rng, per_sol=100)


def test_threshold_is_chosen_on_calib_only(preds):
    test, calib = preds
    m = _metrics(test, calib)
    # changing every test prediction moves no threshold, of the model or of a reference
    other = dict(test, q_track=test["q_track"][::-1].copy() * 0.5, q_neg=test["q_neg"] * 0.1)
    m2 = _metrics(other, calib)
    assert m2["threshold"] == m["threshold"]
    for r in m["rows"]:
        if r["set"] == "protocol":
            assert _row(m2, "protocol", r["predictor"])["threshold"] == r["threshold"]
    assert m2["auroc"] != m["auroc"]
    # changing calib does move it
    m3 = _metrics(test, dict(calib, q_track=calib["q_track"] * 0.5))
    assert m3["threshold"] != m["threshold"]


def test_no_test_pixel_enters_the_threshold_choice(preds, monkeypatch):
    test, calib = preds
    seen = []
    real = jm.threshold_for_max_f1

    def spy(score, unsafe):
        seen.append(np.asarray(score).size)
        return real(score, unsafe)

    monkeypatch.setattr(jm, "threshold_for_max_f1", spy)
    _metrics(test, calib)
    n_calib = len(calib["slip"]) + len(calib["q_neg"])
    assert len(test["slip"]) + len(test["q_neg"]) != n_calib
    assert len(seen) == 6 and all(n == n_calib for n in seen)  # model + 5 references, calib rows only


def test_unsafe_is_the_passed_training_cut_inclusive():
    rng = np.random.default_rng(1)
    test, calib = fake_pred(rng), fake_pred(rng)
    test["slip"][:5] = CUT  # exactly at the cut: unsafe
    m = _metrics(test, calib)
    assert m["slip_unsafe_threshold"] == CUT
    assert m["n_track_unsafe"] == int(np.sum(test["slip"] >= CUT))
    # not a cut of the test (or calib) split: its own p90 would label another count
    assert np.quantile(test["slip"], 0.9) != CUT
    assert _row(m, "slip", "model")["n_unsafe"] == m["n_track_unsafe"]
    assert _row(m, "protocol", "model")["n_unsafe"] == m["n_track_unsafe"] + len(test["q_neg"])
    score, unsafe = je.hazard_labels(test, CUT)
    assert unsafe[:5].all() and unsafe[len(test["slip"]):].all()


def test_protocol_point_values_match_hazard_metrics_and_references_are_oriented(preds):
    test, calib = preds
    m = _metrics(test, calib)
    model = _row(m, "protocol", "model")
    for k in je.PROTOCOL_METRICS:
        assert model[k] == pytest.approx(m[k]), k
        lo, hi = model[f"ci_{k}"]
        assert lo <= hi
    # slip rises as the row falls (and rocks sit high): the row prior is flipped on calib
    row = _row(m, "protocol", "row")
    assert row["sign"] == -1 and row["auroc"] > 0.7
    assert _row(m, "slip", "row")["sign"] == -1
    assert {r["predictor"] for r in m["rows"] if r["set"] == "slip"} == {
        "model", "row", "range", "brightness", "contrast", "terrain_lookup", "ceiling"}
    assert not any(r["predictor"] == "ceiling" for r in m["rows"] if r["set"] != "slip")
    assert _row(m, "slip", "ceiling")["auroc"] > _row(m, "slip", "brightness")["auroc"]


def test_slip_spearman_over_pixels_and_intervals_match_scipy(preds):
    test, calib = preds
    r = _row(_metrics(test, calib), "slip", "model")
    assert r["spearman"] == pytest.approx(scipy.stats.spearmanr(test["q_track"][:, 1], test["slip"]).statistic)
    key = np.stack([test["track_sol"], test["track_frame"], test["track_seg"]], 1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    mean = np.array([test["q_track"][inv == i, 1].mean() for i in range(inv.max() + 1)])
    slip = np.array([test["slip"][inv == i][0] for i in range(inv.max() + 1)])
    assert r["n_intervals"] == len(mean)
    assert r["spearman_intervals"] == pytest.approx(scipy.stats.spearmanr(mean, slip).statistic)


def test_rock_band_uses_only_pixels_in_the_band(preds):
    test, calib = preds
    r = _row(_metrics(test, calib), "rock_band", "model")
    rng_t, rng_n = test["track_ref"][:, 0], test["neg_ref"][:, 0]
    inb = lambda x: (x >= 3) & (x < 5)
    assert r["n"] == int(inb(rng_t).sum() + inb(rng_n).sum())
    assert r["n_unsafe"] == int(inb(rng_n).sum())


def test_paired_difference_against_an_identical_reference_is_zero(preds):
    test, calib = preds
    # a model whose score is the (flipped) image row itself: traversability = max(q90 - q10, q50) = 1 - row
    def as_row(p):
        s = 1 - np.r_[p["track_row"]]
        sn = 1 - p["neg_row"]
        return dict(p, q_track=np.stack([0 * s, s, s], 1), q_neg=np.stack([0 * sn, sn, sn], 1))
    m = _metrics(as_row(test), as_row(calib))
    p = next(x for x in m["paired"] if x["set"] == "protocol" and x["metric"] == "auroc")
    assert p["predictor"] == "row" and p["diff"] == 0.0 and p["ci"] == [0.0, 0.0]


def test_datasets_without_reference_columns_mark_them_unavailable():
    rng = np.random.default_rng(2)
    m = _metrics(fake_pred(rng, ref=False, true=False), fake_pred(rng, ref=False, true=False))
    assert {r["predictor"] for r in m["rows"]} == {"model", "row"}
    un = m["references_unavailable"]
    assert {"range", "brightness", "contrast", "terrain_lookup", "ceiling"} <= set(un)
    assert any(k.startswith("rock_band") for k in un)
    text = je.format_table(je.json_safe({**m, "encoder": "x", "data_dir": "d", "split": "test"}))
    assert "n/a range" in text and "slip only" in text


def test_calibration_by_band_and_class(preds):
    test, calib = preds
    m = _metrics(test, calib)
    bands = m["calibration"]["by_q50_band"]
    assert sum(b["n"] for b in bands) == len(test["slip"])
    q, y = test["q_track"], test["slip"]
    assert m["calibration"]["coverage_q50"] == pytest.approx(np.mean(y <= q[:, 1]))
    b0 = bands[0]
    m0 = (q[:, 1] >= b0["q50_lo"]) & (q[:, 1] <= b0["q50_hi"])
    assert b0["coverage_q10_q90"] == pytest.approx(np.mean((y[m0] >= q[m0, 0]) & (y[m0] <= q[m0, 2])))
    by = {x["class"]: x for x in m["slip_auroc_by_class"]}
    cls = test["track_ref"][:, 3]
    for c, x in by.items():
        sel = cls == c
        unsafe = test["slip"][sel] >= CUT
        if 0 < unsafe.sum() < unsafe.size:
            from sklearn.metrics import roc_auc_score
            from jtrav.losses import traversability

            assert x["auroc"] == pytest.approx(roc_auc_score(unsafe, np.asarray(traversability(q[sel]))))


def test_table_lists_model_and_references_with_intervals(preds):
    test, calib = preds
    m = je.json_safe({**_metrics(test, calib), "encoder": "x", "data_dir": "d", "split": "test"})
    json.dumps(m, allow_nan=False)
    text = je.format_table(m)
    for s in ("protocol", "slip only", "rocks (", "paired differences", "best trivial = ", "ceiling", "terrain_lookup",
              "calibration", "AUROC", "max-F1", "["):
        assert s in text, s


def test_seed_summary_mean_and_std():
    rng = np.random.default_rng(3)
    ms = [je.json_safe(_metrics(fake_pred(rng), fake_pred(rng))) for _ in range(3)]
    s = je.summarize_seeds(ms)
    a = np.array([m["auroc"] for m in ms])
    assert s["metrics"]["auroc"]["mean"] == pytest.approx(a.mean())
    assert s["metrics"]["auroc"]["std"] == pytest.approx(a.std(ddof=1))
    row = next(r for r in s["rows"] if r["set"] == "slip" and r["predictor"] == "row")
    assert row["auroc"]["values"] == pytest.approx([_row(m, "slip", "row")["auroc"] for m in ms])
    assert "seeds" in je.format_seeds_table(s)
    assert je.seed_workdir("runs/x", 0).name == "x" and je.seed_workdir("runs/x", 3).name == "seed_3"


# --- one evaluation end to end on a tiny written dataset (untrained model) ---------------------------
GRID, DIM, NF = (3, 4), 8, 5


def _example(rng, sol, frame, n_track):
    n_seg, n_neg = 3, int(rng.integers(1, 30))
    row = rng.uniform(0, 47, n_track)
    seg = rng.integers(0, n_seg, n_track).astype(np.int32)
    seg_slip = rng.uniform(0, 0.6, n_seg).astype(np.float32)
    return {
        "feats": rng.standard_normal((*GRID, DIM)).astype(np.float16), "image_hw": np.array([48, 64], np.int32),
        "sol_index": sol, "frame_index": frame,
        "track_uv": np.stack([rng.uniform(0, 63, n_track), row], 1).astype(np.float32),
        "track_slip": seg_slip[seg], "track_seg": seg,
        "track_ref": np.stack([1 + row / 6, rng.uniform(size=n_track), rng.uniform(size=n_track),
                               rng.integers(0, 3, n_track)], 1).astype(np.float32),
        "seg_psd": rng.standard_normal((n_seg, NF)).astype(np.float32), "seg_slip": seg_slip,
        "seg_true_slip": np.clip(seg_slip + 0.02, 0, 1).astype(np.float32),
        "neg_uv": rng.uniform(0, 47, (n_neg, 2)).astype(np.float32),
        "neg_ref": np.stack([rng.uniform(2, 8, n_neg), rng.uniform(size=n_neg), rng.uniform(size=n_neg),
                             np.zeros(n_neg)], 1).astype(np.float32),
        "mask_uv": rng.uniform(0, 47, (5, 2)).astype(np.float32),
        "dense_uv": rng.uniform(0, 47, (7, 2)).astype(np.float32), "dense_slip": rng.uniform(0, 1, 7).astype(np.float32),
    }


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from input_pipeline import pipeline, records

    if not hasattr(pipeline, "STORED") or "track_ref" not in records.ROW_FIELDS:
        pytest.skip("the input pipeline has no reference columns / uncapped read yet")
    root = tmp_path_factory.mktemp("eval")
    rng = np.random.default_rng(0)
    # 4 reference columns: a dataset made before the per-pixel truth columns still evaluates
    feats = records.example_features(grid=GRID, dim=DIM, num_freq=NF, num_ref=4)
    shards, frame, stored = {}, 0, {}
    for split, sols in (("train", [0, 1]), ("calib", [2, 3]), ("test", [4, 5, 6])):
        shards[split] = []
        for i, sol in enumerate(sols):
            # some images hold far more rows than the config's eval caps (smoke: 128 track)
            exs = [_example(rng, sol, f, int(rng.integers(20, 400))) for f in range(4)]
            stored.setdefault(split, []).extend(exs)
            shards[split].append(records.write_shard(root, feats, split, i, len(sols), exs))
            frame += 4
    records.write_metadata(root, features=feats, split_shards=shards, metadata={"encoder": "test", "grid": list(GRID), "dim": DIM, "F": NF,
                           "splits": {"train": [0, 1], "calib": [2, 3], "test": [4, 5, 6]}}, description="t")
    return root, stored


def _untrained_run(root, monkeypatch, *, n_boot):
    """An untrained smoke model on the tiny dataset, served by a patched train.load_model; its config."""
    from experiments.smoke import get_config
    from jtrav import train as jt
    from jtrav.models.traversability import build_model

    config = get_config()
    config.eval.n_boot = n_boot
    model = build_model(config.model, feat_dim=DIM, psd_dim=NF)
    run = {"data_dir": str(root), "encoder": "test", "dim": DIM, "num_freq": NF, "slip_unsafe_threshold": 0.37,
           "train_split": "train"}
    monkeypatch.setattr(jt, "load_model", lambda wd: (model, run, config))
    return config


def test_evaluate_scores_every_stored_pixel_with_the_runs_cut(tiny_run, tmp_path, monkeypatch):
    root, stored = tiny_run
    config = _untrained_run(root, monkeypatch, n_boot=100)
    m = je.evaluate(tmp_path, root, out=tmp_path, progress=False, print_table=False)
    test = stored["test"]
    assert m["uncapped"] is True
    assert m["n_track"] == sum(len(e["track_slip"]) for e in test) > config.eval.max_sizes.track
    assert m["n_neg"] == sum(len(e["neg_uv"]) for e in test)
    assert m["slip_unsafe_threshold"] == 0.37
    assert m["n_track_unsafe"] == sum(int(np.sum(e["track_slip"] >= 0.37)) for e in test)
    assert m["bootstrap"]["test_sols"] == [4, 5, 6]
    # the class lookup is the training split's mean slip per class
    tr = stored["train"]
    cls = np.concatenate([e["track_ref"][:, 3] for e in tr])
    slip = np.concatenate([e["track_slip"] for e in tr])
    assert m["class_table"]["mean_slip"][1] == pytest.approx(slip[cls == 1].mean(), rel=1e-6)
    assert {r["predictor"] for r in m["rows"] if r["set"] == "slip"} >= {"model", "row", "ceiling", "terrain_lookup"}
    assert (tmp_path / "roc_pr.png").is_file() and (tmp_path / "hazard_overlays.png").is_file()
    saved = json.loads((tmp_path / "metrics.json").read_text())
    for k in ("auroc", "ap", "precision", "recall", "f1", "max_f1", "spearman", "rows", "paired"):
        assert k in saved, k


def test_evaluate_another_split_leaves_the_runs_metrics(tiny_run, tmp_path, monkeypatch):
    """--split calib scores the calib sols into WORKDIR/eval_calib and never touches WORKDIR/metrics.json."""
    root, stored = tiny_run
    _untrained_run(root, monkeypatch, n_boot=50)
    (tmp_path / "metrics.json").write_text("{}")
    m = je.evaluate(tmp_path, None, progress=False, figures=False, print_table=False, split="calib")
    assert m["split"] == "calib" and m["bootstrap"]["test_sols"] == [2, 3]
    assert m["n_track"] == sum(len(e["track_slip"]) for e in stored["calib"])
    assert json.loads((tmp_path / "eval_calib" / "metrics.json").read_text())["split"] == "calib"
    assert (tmp_path / "metrics.json").read_text() == "{}"


def test_jobs_refuse_bad_seed_flags(capsys):
    import launch
    from jtrav.errors import UsageError
    from jtrav.jobs import default, evaluate as ev

    # the jobs raise UsageError; launch.py makes it one line and exit status 2
    assert launch.main(["default", "--seeds", "0"]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err
    assert launch.main(["evaluate", "--workdir", "w", "--seeds", "2", "--out", "o"]) == 2
    assert "--seeds" in capsys.readouterr().err
    with pytest.raises(UsageError):
        default.main(["--seeds", "0"])
    with pytest.raises(UsageError):
        ev.main(["--workdir", "w", "--seeds", "2", "--out", "o"])


def test_raw_sols_get_features_with_the_runs_settings_under_the_workdir(tmp_path, monkeypatch):
    from input_pipeline import features

    feats = tmp_path / "feats"
    feats.mkdir()
    settings = {"encoder": "texture", "weights": None, "image_size": [112, 154], "split_seed": 3, "seed": 0,
                "track_length_m": 6.0}
    (feats / "metadata.json").write_text(json.dumps({"settings": settings}))
    raw = tmp_path / "new_world"
    raw.mkdir()
    (raw / "manifest.json").write_text("{}")
    assert je.is_raw_dataset(raw) and not je.is_raw_dataset(feats)
    got = {}
    monkeypatch.setattr(features, "build_features", lambda data, out, **kw: got.update(data=data, out=out, **kw))
    out = je.features_for_raw(tmp_path / "run", {"data_dir": str(feats)}, raw, progress=False)
    assert out == tmp_path / "run" / "eval_features" / "new_world" and got["out"] == out
    assert got["encoder"] == "texture" and got["image_size"] == (112, 154) and got["split_seed"] == 3
    assert got["track_length_m"] == 6.0
    (feats / "metadata.json").write_text(json.dumps({"settings": {}}))
    with pytest.raises(ValueError, match="settings.encoder"):
        je.features_for_raw(tmp_path / "run", {"data_dir": str(feats)}, raw)


def test_the_cut_is_the_training_splits_p90_of_every_stored_pixel(tiny_run):
    from experiments.smoke import get_config
    from jtrav.data import Source
    from jtrav.train import slip_quantile

    root, stored = tiny_run
    config = get_config()
    config.data.dir = str(root)
    cut, n = slip_quantile(Source(config.data), "train", 0.9)
    train = np.concatenate([e["track_slip"] for e in stored["train"]])
    assert n == train.size and cut == pytest.approx(np.quantile(train, 0.9))
    for split in ("calib", "test"):  # the other splits would give another cut
        assert np.quantile(np.concatenate([e["track_slip"] for e in stored[split]]), 0.9) != pytest.approx(cut)


def test_without_calib_the_runs_thresholds_and_directions_are_reused(preds):
    test, calib = preds
    first = je.json_safe(_metrics(test, calib))
    m = _metrics(test, None, fallback_threshold=first["threshold"], prior=first)
    assert m["threshold"] == first["threshold"] and m["threshold_source"] == "run"
    for r in m["rows"]:
        old = _row(first, r["set"], r["predictor"])
        assert r["sign"] == old["sign"]
        if r["set"] == "protocol":
            assert r["threshold"] == pytest.approx(old["threshold"])
    with pytest.raises(ValueError, match="no calib sols"):
        _metrics(test, None)


def test_pixel_oracle_row_and_paired_against_truth_references():
    """A 6-column track_ref (pixel_slip, pixel_pitch_deg) gives a `pixel_oracle` slip row, scored like
    sklearn on the same pixels, never in a set with rocks; paired entries against terrain_lookup and it."""
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(5)

    def with_pixel(p):
        n, nn = len(p["slip"]), len(p["q_neg"])
        px = np.clip(p["track_true_slip"] + 0.02 * rng.normal(size=n), 0, 1)
        p = dict(p, track_ref=np.c_[p["track_ref"], px, rng.normal(size=n)],
                 neg_ref=np.c_[p["neg_ref"], np.full((nn, 2), np.nan)])
        return p

    test, calib = with_pixel(fake_pred(rng)), with_pixel(fake_pred(rng))
    m = _metrics(test, calib)
    r = _row(m, "slip", "pixel_oracle")
    assert r["auroc"] == pytest.approx(roc_auc_score(test["slip"] >= CUT, test["track_ref"][:, 4]))
    assert r["direction_from"] == "fixed" and r["sign"] == 1
    assert not any(x["predictor"] == "pixel_oracle" for x in m["rows"] if x["set"] != "slip")
    assert r["auroc"] > _row(m, "slip", "terrain_lookup")["auroc"]
    roles = {(p["set"], p["against"], p["metric"]) for p in m["paired"]}
    for role in ("terrain_lookup", "pixel_oracle", "ceiling"):
        assert ("slip", role, "auroc") in roles and ("slip", role, "spearman") in roles
    p = next(x for x in m["paired"] if x["set"] == "slip" and x["against"] == "pixel_oracle" and x["metric"] == "auroc")
    assert p["diff"] == pytest.approx(_row(m, "slip", "model")["auroc"] - r["auroc"])
    assert p["ci"][0] <= p["diff"] <= p["ci"][1]
    text = je.format_table(je.json_safe({**m, "encoder": "x", "data_dir": "d", "split": "test"}))
    assert "pixel_oracle" in text
    # a 4-column dataset says why the row is missing
    m4 = _metrics(fake_pred(rng), fake_pred(rng))
    assert "pixel_oracle" in m4["references_unavailable"]


def test_choose_direction_is_the_calib_rule():
    """One rule for every predictor: the sign and the protocol threshold come from calib; an earlier
    run's row only without calib sols; the model keeps the threshold chosen for it."""
    from jtrav.evaluate.scoring import choose_direction

    score = np.array([0.9, 0.8, 0.2, 0.1])
    unsafe = np.array([False, False, True, True])  # low = unsafe on calib: the sign flips
    sign, thr, how = choose_direction("brightness", "protocol", (score, unsafe), {"sign": 1, "threshold": 5.0},
                                      model_threshold=0.3)
    assert (sign, how) == (-1, "calib") and -0.2 <= thr <= -0.1
    assert choose_direction("brightness", "slip", None, {"sign": -1}, model_threshold=0.3) == (-1, None, "run")
    assert choose_direction("brightness", "protocol", None, None, model_threshold=0.3) == (1, None, "default")
    assert choose_direction("model", "protocol", (score, unsafe), None, model_threshold=0.3) == (1, 0.3, "default")
    # a truth reference's direction is fixed (it is a slip): only its threshold comes from calib
    sign, thr, how = choose_direction("ceiling", "protocol", (1 - score, unsafe), None, model_threshold=0.3)
    assert sign == 1 and how == "calib" and thr is not None
