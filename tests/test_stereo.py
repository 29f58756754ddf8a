"""Stereo range: rectified CAHV pair, SGBM with a left-right check, range in the left image's grid, quality table."""

import dataclasses

import numpy as np
import pytest

from input_pipeline import stereo
from jtrav.deploy import frames
from jtrav.sim import camera

GROUND_Z = 0.0          # ROVER_NAV, z down: the cameras are ~1.95 m above this plane


@pytest.fixture(scope="module")
def pair():
    """The simulator's NavCam pair (fisheye CAHVORE, 0.4244 m baseline), 32x binned to 160 x 120."""
    return camera.navcam_pair(bin_factor=32, pitch_deg=28.0, baseline_m=0.4244)


@pytest.fixture(scope="module")
def skew_pair(pair):
    """A pair as a real head has it: the right camera toed in 1 deg, rolled 0.5 deg, 1 cm low."""
    left, right = pair
    R = frames.euler_to_matrix(np.deg2rad(0.5), np.deg2rad(0.3), np.deg2rad(-1.0))
    right = right.transformed(R, right.C - R @ right.C, frame=right.frame)
    return left, dataclasses.replace(right, C=right.C + [0.0, 0.0, 0.01])


def _texture(x, y):
    """A smooth random texture on the ground (60 plane waves, 0.12 - 1.5 m)."""
    rng = np.random.default_rng(0)
    out = np.zeros_like(x)
    for _ in range(60):
        lam = np.exp(rng.uniform(np.log(0.12), np.log(1.5)))
        th, ph = rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
        out += np.cos(2 * np.pi / lam * (x * np.cos(th) + y * np.sin(th)) + ph)
    return out / np.sqrt(30)


def _ground_range(o, d):
    t = (GROUND_Z - o[..., 2]) / d[..., 2]
    return np.where((d[..., 2] > 0) & (t < 200), t, np.nan)


def _render(model, ss=3):
    """8-bit image of the textured plane z = GROUND_Z (3 x 3 samples per pixel); sky: a flat 200."""
    h, w = model.height, model.width
    acc = np.zeros((h, w))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    for i in range(ss):
        for j in range(ss):
            o, d = model.unproject(np.stack([xs + (j + 0.5) / ss - 0.5, ys + (i + 0.5) / ss - 0.5], -1))
            t = _ground_range(o, d)
            p = o + np.nan_to_num(t)[..., None] * d
            acc += np.where(np.isfinite(t), 128 + 40 * _texture(p[..., 0], p[..., 1]), 200.0)
    return np.clip(np.rint(acc / ss ** 2), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene(pair):
    left, right = pair
    return _render(left), _render(right), _ground_range(*left.pixel_rays()).astype(np.float32)


def _points(n, seed=0):
    """Points 2-50 m ahead of the cameras, spread over the field."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(2, 50, n)
    az, el = rng.uniform(-0.6, 0.6, n), rng.uniform(-0.9, 0.1, n)
    return np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), -r * np.sin(el)] + [0.9, 0.75, -1.95]


def _bilinear(map_RxCx2, xy_Nx2):
    x, y = xy_Nx2[:, 0], xy_Nx2[:, 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    m = map_RxCx2.astype(np.float64)
    return ((m[y0, x0] * (1 - fx) + m[y0, x0 + 1] * fx) * (1 - fy)
            + (m[y0 + 1, x0] * (1 - fx) + m[y0 + 1, x0 + 1] * fx) * fy)


# ---------------------------------------------------------------- linearisation
def test_rectified_pair_has_parallel_rows(skew_pair):
    left, right = skew_pair
    rect = stereo.rectify_models(left, right)
    P = _points(2000)
    uvl, uvr = rect.left.project(P), rect.right.project(P)
    assert np.all(np.isfinite(uvl)) and np.all(np.isfinite(uvr))
    assert np.abs(uvl[:, 1] - uvr[:, 1]).max() < 1e-6                  # same rectified line
    depth = (P - rect.left.C) @ rect.left.A
    np.testing.assert_allclose(uvl[:, 0] - uvr[:, 0], rect.focal_px * rect.baseline_m / depth, rtol=1e-9)
    np.testing.assert_allclose(rect.baseline_m, np.linalg.norm(right.C - left.C), rtol=1e-12)
    hs = np.linalg.norm(left.H - (left.H @ left.A) * left.A)
    assert abs(rect.focal_px / hs - 1) < 0.01                          # focal close to the original
    # the rectified grid covers the left image's field out to 50 deg from the axis
    assert rect.left.width > left.width and rect.left.height > left.height


def test_maps_follow_the_original_models(skew_pair):
    """A point's original pixel, read from the remap tables at its rectified pixel (and back)."""
    left, right = skew_pair
    rect = stereo.rectify_models(left, right)
    P = _points(3000, seed=1)
    for model, r_model, table in ((left, rect.left, rect.map_left_RxCx2), (right, rect.right, rect.map_right_RxCx2)):
        uv, xy = model.project(P), r_model.project(P)
        ok = (np.all(np.isfinite(uv), 1) & (xy[:, 0] > 1) & (xy[:, 1] > 1) & (xy[:, 0] < r_model.width - 2)
              & (xy[:, 1] < r_model.height - 2) & (uv[:, 0] > 1) & (uv[:, 1] > 1)
              & (uv[:, 0] < model.width - 2) & (uv[:, 1] < model.height - 2))
        assert ok.sum() > 500
        got = _bilinear(table, xy[ok])
        assert np.abs(got - uv[ok]).max() < 0.05       # bilinear interpolation of a smooth map
    uv, xy = left.project(P), rect.left.project(P)
    ok = np.all(np.isfinite(uv), 1) & (uv[:, 0] > 1) & (uv[:, 1] > 1) & (uv[:, 0] < left.width - 2) & (
        uv[:, 1] < left.height - 2)
    assert np.abs(_bilinear(rect.back_HxWx2, uv[ok]) - xy[ok]).max() < 0.05


def test_rectification_is_cached(pair):
    assert stereo.rectify_models(*pair) is stereo.rectify_models(*pair)


# ---------------------------------------------------------------- range
def test_plane_range_matches_truth(pair, scene):
    left, right = pair
    img_l, img_r, truth = scene
    rng = stereo.stereo_range(img_l, img_r, left, right)
    assert rng.shape == truth.shape and rng.dtype == np.float32
    near = np.isfinite(truth) & (truth < 10)
    both = near & np.isfinite(rng)
    assert both.sum() / near.sum() > 0.8
    rel = np.abs(rng[both] - truth[both]) / truth[both]
    assert np.median(rel) < 0.02 and np.percentile(rel, 90) < 0.08
    # sky: no ground, no range
    assert np.isfinite(rng[np.isnan(truth)]).mean() < 0.05
    # no overlap: ground the right camera does not see (left edge) has no range
    o, d = left.pixel_rays()
    uv = right.project(o + np.nan_to_num(truth)[..., None] * d)
    unseen = np.isfinite(truth) & ((uv[..., 0] < -2) | (uv[..., 0] > right.width + 1))
    assert unseen.sum() > 100 and not np.isfinite(rng[unseen]).any()


def test_range_is_along_the_ray_not_depth(pair, scene):
    """At the image edge range and depth differ by > 30 %: the range must follow truth there."""
    left, right = pair
    img_l, img_r, truth = scene
    rng = stereo.stereo_range(img_l, img_r, left, right)
    _, d = left.pixel_rays()
    edge = np.isfinite(rng) & np.isfinite(truth) & (d @ (left.A / np.linalg.norm(left.A)) < 0.75) & (truth < 10)
    assert edge.sum() > 50
    assert np.median(np.abs(rng[edge] - truth[edge]) / truth[edge]) < 0.03


def test_rotated_second_pass_cancels_the_path_bias(pair, scene):
    """MODE_SGBM aggregates down the image only: ground range comes out long; the mean with the
    upside-down right-to-left pass cancels it (measured: +0.56 % alone, -0.15 % fused)."""
    left, right = pair
    img_l, img_r, truth = scene

    def bias(**kw):
        r = stereo.stereo_range(img_l, img_r, left, right, mode="sgbm", **kw)
        m = np.isfinite(r) & (truth < 6)
        return np.median((r[m] - truth[m]) / truth[m])

    assert bias(fuse="left") > 0.004
    assert abs(bias()) < 0.003


def test_left_right_check_removes_an_inconsistent_patch(pair, scene):
    left, right = pair
    img_l, img_r, truth = scene
    img_r = img_r.copy()
    img_r[60:90, 60:100] = np.random.default_rng(1).integers(0, 256, (30, 40))
    o, d = left.pixel_rays()
    uv = right.project(o + np.nan_to_num(truth)[..., None] * d)
    hidden = np.isfinite(truth) & (uv[..., 0] > 62) & (uv[..., 0] < 98) & (uv[..., 1] > 62) & (uv[..., 1] < 88)
    assert hidden.sum() > 500

    def wrong(r):
        with np.errstate(invalid="ignore"):
            return np.mean(np.isfinite(r[hidden]) & (np.abs(r[hidden] - truth[hidden]) > 0.1 * truth[hidden]))

    checked = stereo.stereo_range(img_l, img_r, left, right)
    unchecked = stereo.stereo_range(img_l, img_r, left, right, lr_check=None)
    assert np.isfinite(checked[hidden]).mean() < 0.1
    assert wrong(checked) < 0.06 and wrong(unchecked) > 0.1       # measured: 0.031 and 0.152
    np.testing.assert_array_equal(stereo.stereo_range(img_l, img_r, left, right, lr_max_diff_px=None), unchecked)


def test_twelve_bit_input(pair, scene):
    left, right = pair
    img_l, img_r, truth = scene
    r8 = stereo.stereo_range(img_l, img_r, left, right)
    l12, r12 = ((im.astype(np.uint32) * 4095 // 255).astype(np.uint16) for im in (img_l, img_r))
    r12_range = stereo.stereo_range(l12, r12, left, right, bits=12)
    same = np.isfinite(r8) & np.isfinite(r12_range)
    assert same.sum() > 0.9 * np.isfinite(r8).sum()
    assert np.median(np.abs(r8[same] - r12_range[same])) < 0.01
    with pytest.raises(ValueError, match=r"left has values outside \[0, 255\] for bits=8"):
        stereo.stereo_range(l12, r12, left, right, bits=8)


def test_bad_inputs_name_what_is_wrong(pair, scene):
    left, right = pair
    img_l, img_r, _ = scene
    with pytest.raises(ValueError, match=r"right image is \(120, 150\) but right_model is 120 x 160"):
        stereo.stereo_range(img_l, img_r[:, :150], left, right)
    small = left.binned(2)
    with pytest.raises(ValueError, match=r"left image is \(120, 160\) but left_model is 60 x 80"):
        stereo.stereo_range(img_l, img_r, small, right)
    with pytest.raises(ValueError, match="left_model is 80x60 but right_model is 160x120"):
        stereo.rectify_models(small, right)
    with pytest.raises(ValueError, match="right_model has no width/height"):
        stereo.stereo_range(img_l, img_r, left, dataclasses.replace(right, width=None, height=None))
    with pytest.raises(ValueError, match="right_model.C is not to the right of left_model.C"):
        stereo.stereo_range(img_r, img_l, right, left)
    with pytest.raises(ValueError, match="left must be a 2-D grayscale image"):
        stereo.stereo_range(img_l[..., None], img_r, left, right)
    with pytest.raises(ValueError, match="left has dtype float32; give bits="):
        stereo.stereo_range(img_l.astype(np.float32), img_r, left, right)
    with pytest.raises(ValueError, match="num_disparities must be a positive multiple of 16"):
        stereo.stereo_range(img_l, img_r, left, right, num_disparities=40)
    with pytest.raises(ValueError, match="unknown stereo option 'blocksize'"):
        stereo.stereo_range(img_l, img_r, left, right, blocksize=5)


# ---------------------------------------------------------------- quality
def test_quality_by_band():
    truth = np.array([1.0, 2.0, 4.0, 8.0, np.nan, np.nan])
    rng = np.array([1.1, np.nan, 4.4, 8.0, 5.0, np.nan])
    rows = stereo.quality(rng, truth, bands_m=((0, 3), (3, 6), (6, 10), (10, 20)))
    by = {r["band"]: r for r in rows}
    assert [r["band"] for r in rows] == ["0-3 m", "3-6 m", "6-10 m", "10-20 m", "no truth"]
    assert by["0-3 m"]["n_truth"] == 2 and by["0-3 m"]["valid_fraction"] == 0.5
    np.testing.assert_allclose(by["0-3 m"]["median_abs_error_m"], 0.1)
    np.testing.assert_allclose(by["3-6 m"]["median_rel_error"], 0.1)
    np.testing.assert_allclose(by["3-6 m"]["median_error_m"], 0.4)
    assert by["6-10 m"]["median_abs_error_m"] == 0.0
    assert by["10-20 m"]["n_truth"] == 0 and np.isnan(by["10-20 m"]["valid_fraction"])
    assert by["no truth"]["n_truth"] == 2 and by["no truth"]["valid_fraction"] == 0.5
    with pytest.raises(ValueError, match=r"range is \(6,\) but truth is \(5,\)"):
        stereo.quality(rng, truth[:5])
    assert "| 0-3 m | 2 | 0.500 |" in stereo.format_quality(rows)
