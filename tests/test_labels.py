"""Labels: track projection vs a per-point loop, track geometry, occlusion, PSDs, hazards, masks."""

import dataclasses
import json

import numpy as np
import pytest
from scipy import ndimage

from input_pipeline import hazards, labels, masks, segments
from jtrav.deploy import frames
from jtrav.deploy.cahvore import CameraModel


@pytest.fixture(scope="module")
def cam(fixtures_dir):
    """The real NavCam model, uncropped to the full sensor, turned to look 40 deg down the +x axis, 16x binned."""
    m = CameraModel.from_dict(json.loads((fixtures_dir / "m2020_navcam_left_sol629.json").read_text()))
    m = dataclasses.replace(m, H=m.H + 1273 * m.A, V=m.V + 953 * m.A, width=5120, height=3840)
    yaw, pitch = np.arctan2(m.A[1], m.A[0]), np.arcsin(m.A[2])
    R = frames.euler_to_matrix(0.0, pitch - np.deg2rad(40), 0.0) @ frames.euler_to_matrix(0.0, 0.0, -yaw)
    return m.transformed(R, m.C - R @ m.C).binned(16)


def _drive(n=1400, *, speed=0.04, yaw_rate=0.0, hz=8.0):
    t = np.arange(n) / hz
    yaw = yaw_rate * t
    step = speed / hz
    xy = np.cumsum(np.c_[np.cos(yaw), np.sin(yaw)] * step, axis=0) - [step, 0]
    q = frames.euler_to_quat(np.zeros(n), np.zeros(n), yaw)
    rng = np.random.default_rng(0)
    # VO intervals every 200 samples (25 s: 1 m at 4 cm/s), the last one ending after the last sample.
    start = t[0] + 100.0 + np.arange(0, n, 200) / hz
    return {"time": t + 100.0, "position": np.c_[xy, np.zeros(n)], "quaternion": q,
            "accel": rng.normal(0, 0.1, (n, 3)), "rocker_bogie": rng.normal(0, 0.01, (n, 4)),
            "tilt": np.abs(rng.normal(0, 0.02, n)), "slip": np.clip(0.1 + 0.05 * np.sin(t / 5), 0, 1),
            "segment_start_time": start, "segment_end_time": np.append(start[1:], t[-1] + 100.0 + 1 / hz)}


def _ground_range(cam):
    """Range image of the flat ground z = 0 (rover frame of the image)."""
    o, d = cam.pixel_rays()
    t = -o[..., 2] / d[..., 2]
    return np.where(d[..., 2] > 1e-6, t, np.nan).astype(np.float32), o, d


def _slow_rasterise(cam, P, seg, hw):
    best = {}
    for p, s in zip(P, seg):
        uv = cam.project(p[None])[0]
        if not np.all(np.isfinite(uv)):
            continue
        x, y = int(np.rint(uv[0])), int(np.rint(uv[1]))
        if not (0 <= x < hw[1] and 0 <= y < hw[0]):
            continue
        r = float(np.linalg.norm(p - cam.C))
        if (x, y) not in best or r < best[(x, y)][0]:
            best[(x, y)] = (r, int(s))
    return best


def test_track_projection_matches_slow_loop(cam):
    tel = _drive(yaw_rate=0.01)
    seg = segments.build_segments(tel)
    pose = frames.Pose(tel["position"][0], tel["quaternion"][0])
    hw = (cam.height, cam.width)
    P, d = labels.wheel_points(tel["position"][:200], tel["quaternion"][:200], seg.dist_T[:200], pose, cam.C,
                               labels.ifov_rad(cam, hw))
    keep = np.random.default_rng(1).choice(len(P), 1500, replace=False)  # the loop is slow
    P, s = P[keep], np.floor(d[keep]).astype(int)
    fast = labels.rasterise(cam, P, s, hw)
    slow = _slow_rasterise(cam, P, s, hw)
    assert len(fast.uv_Nx2) == len(slow) > 100
    for (x, y), r, sg in zip(fast.uv_Nx2.tolist(), fast.range_N, fast.seg_N):
        assert slow[(x, y)][1] == sg
        assert abs(slow[(x, y)][0] - r) < 1e-4


def test_tracks_lie_on_the_wheel_strips_and_are_visible(cam):
    tel = _drive()
    seg = segments.build_segments(tel)
    pose = frames.Pose(tel["position"][0], tel["quaternion"][0])
    rng_img, o, d = _ground_range(cam)
    track, win = labels.project_track(tel, seg, pose, cam, rng_img.shape, rng_img, t_image=tel["time"][0])
    assert seg.dist_T[win.stop - 1] == pytest.approx(labels.TRACK_LENGTH_M, abs=0.01)
    assert track.visible_N.mean() > 0.99 and len(track.uv_Nx2) > 500
    # Back onto the ground: every pixel centre lies on a front-wheel strip (half a pixel of slack).
    u = track.uv_Nx2
    g = o[u[:, 1], u[:, 0]] + rng_img[u[:, 1], u[:, 0], None] * d[u[:, 1], u[:, 0]]
    slack = 0.5 * labels.ifov_rad(cam, rng_img.shape) * np.linalg.norm(g - cam.C, axis=1) * 2.5 + 0.01
    off = np.min(np.abs(np.abs(g[:, 1:2]) - 1.0625), axis=1)
    assert np.all(off <= labels.WHEEL_WIDTH_M / 2 + slack)
    assert np.all((g[:, 0] >= 1.185 - slack) & (g[:, 0] <= 1.185 + 6.0 + slack))
    # Segments follow distance: far pixels belong to later segments.
    assert np.corrcoef(g[:, 0], track.seg_N)[0, 1] > 0.95
    # Each wheel's ribbon is one piece without holes (dense enough sampling).
    for side in (-1, 1):
        m = np.zeros(rng_img.shape, bool)
        sel = np.sign(g[:, 1]) == side
        m[u[sel, 1], u[sel, 0]] = True
        assert ndimage.label(m, structure=np.ones((3, 3)))[1] == 1
        assert ndimage.binary_fill_holes(m).sum() == m.sum()


def test_occluded_track_pixels_dropped(cam):
    tel = _drive()
    seg = segments.build_segments(tel)
    pose = frames.Pose(tel["position"][0], tel["quaternion"][0])
    rng_img, o, d = _ground_range(cam)
    occ = rng_img.copy()
    occ[: cam.height // 2] = np.minimum(occ[: cam.height // 2], 2.0)  # a wall 2 m away hides the top half
    occ[-5:, :] = np.nan  # no stereo at the bottom rows
    vis, _ = labels.project_track(tel, seg, pose, cam, occ.shape, rng_img, t_image=tel["time"][0])
    hid, _ = labels.project_track(tel, seg, pose, cam, occ.shape, occ, t_image=tel["time"][0])
    np.testing.assert_array_equal(vis.uv_Nx2, hid.uv_Nx2)
    top, bottom = hid.uv_Nx2[:, 1] < cam.height // 2, hid.uv_Nx2[:, 1] >= cam.height - 5
    assert top.any() and not hid.visible_N[top | bottom].any()
    assert hid.visible_N[~top & ~bottom].mean() > 0.99


def test_until_next_image_stops_the_track(cam):
    tel = _drive()
    seg = segments.build_segments(tel)
    pose = frames.Pose(tel["position"][0], tel["quaternion"][0])
    t0 = tel["time"][0]
    full, _ = labels.project_track(tel, seg, pose, cam, (cam.height, cam.width), t_image=t0)
    short, win = labels.project_track(tel, seg, pose, cam, (cam.height, cam.width), t_image=t0, t_stop=t0 + 24.9)
    assert seg.dist_T[win.stop - 1] == pytest.approx(0.995, abs=0.006)
    assert 0 < len(short.uv_Nx2) < len(full.uv_Nx2) and short.seg_N.max() == 0 < full.seg_N.max()


def test_segments_and_psd_lengths():
    tel = _drive(n=2000, speed=0.04)
    tel["slip"] = np.where(np.arange(2000) < 1000, 0.1, 0.5)
    seg = segments.build_segments(tel)
    assert seg.num == int(np.floor(seg.dist_T[-1])) + 1 == 10
    assert seg.psd_SxF.shape == (seg.num, segments.F) == (10, 9 * 33)
    assert np.all(seg.count_S[:-1] == 200)  # 1 m at 4 cm/s and 8 Hz
    np.testing.assert_allclose(seg.slip_S[:5], 0.1, atol=1e-6)
    np.testing.assert_allclose(seg.slip_S[5:], 0.5, atol=1e-6)
    x = np.sin(2 * np.pi * 2.0 * np.arange(300) / 8.0)[:, None] * np.ones((1, 9))
    for n in (5, 17, 64, 300):  # any segment length gives the same F; 2 Hz is bin 16 of 0..4 Hz
        p = segments.segment_psd(x[:n], fs=8.0)
        assert p.shape == (segments.F,) and np.all(np.isfinite(p))
        if n >= 17:
            assert np.argmax(p[: segments.N_FREQ]) == 16
    assert np.all(segments.segment_psd(x[:2], fs=8.0) == np.log10(segments.LOG_EPS))
    bad = dict(tel, accel=tel["accel"][:, :2])
    with pytest.raises(ValueError, match="accel"):
        segments.build_segments(bad)
    # Real data without VO interval times: one line naming the file and the field, no distance fallback.
    no_vo = {k: v for k, v in tel.items() if k != "segment_end_time"}
    with pytest.raises(ValueError, match="sol_x/telemetry.npz: field 'segment_end_time' is missing"):
        segments.build_segments(no_vo, name="sol_x/telemetry.npz")
    overlap = dict(tel, segment_start_time=tel["segment_start_time"] + np.r_[0, 30.0, np.zeros(8)])
    with pytest.raises(ValueError, match="segment_"):
        segments.build_segments(overlap)


def test_segments_are_the_vo_intervals():
    # Intervals of unequal length (not 1 m apart) with a constant slip each: a segment is exactly one
    # interval, so its slip is that interval's value (a 1 m distance cut would average two of them).
    tel = _drive(n=1200, speed=0.04)
    start = tel["time"][0] + np.array([0.0, 10.0, 47.5, 80.0, 120.0])
    end = np.append(start[1:], tel["time"][-1] + 0.125)
    k = np.searchsorted(start, tel["time"], side="right") - 1
    value = np.array([0.05, 0.4, 0.1, 0.3, 0.2])
    tel = dict(tel, segment_start_time=start, segment_end_time=end, slip=value[k])
    seg = segments.build_segments(tel)
    assert seg.num == 5
    np.testing.assert_allclose(seg.slip_S, value, rtol=1e-6)
    np.testing.assert_array_equal(seg.seg_T, k)
    np.testing.assert_array_equal(seg.count_S, np.bincount(k))
    np.testing.assert_array_equal(seg.at_time([start[0] - 1, start[2], end[-1]]), [-1, 2, -1])


def _plane_box_range(cam, *, slope=(0.05, -0.03), box=((4.0, 5.0), (-0.5, 0.5), 0.3)):
    """Range image of a tilted plane z = a x + b y with a box of height h standing on it (slab method)."""
    o, d = cam.pixel_rays()
    a, b = slope
    den = d[..., 2] - a * d[..., 0] - b * d[..., 1]
    t_plane = np.where(den > 1e-6, -(o[..., 2] - a * o[..., 0] - b * o[..., 1]) / den, np.inf)
    (x0, x1), (y0, y1), h = box
    zc = a * (x0 + x1) / 2 + b * (y0 + y1) / 2
    lo, hi = np.array([x0, y0, zc - h]), np.array([x1, y1, zc + 0.5])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    tn, tf = np.nanmax(np.minimum(t1, t2), axis=-1), np.nanmin(np.maximum(t1, t2), axis=-1)
    t_box = np.where((tn <= tf) & (tf > 0), tn, np.inf)
    r = np.minimum(t_plane, t_box)
    return np.where(np.isfinite(r), r, np.nan).astype(np.float32), (t_box < t_plane)


def test_hazards_found_on_plane_with_box(cam):
    rng_img, on_box = _plane_box_range(cam)
    uv = hazards.hazard_pixels(cam, rng_img, stride=1)
    hit = on_box[uv[:, 1], uv[:, 0]]
    assert len(uv) > 50 and hit.mean() > 0.97  # flagged pixels are the box
    assert len(uv) > 0.6 * on_box.sum()  # most of the box (its lowest 15 cm is not a hazard)
    flat, _ = _plane_box_range(cam, box=((40.0, 41.0), (0.0, 1.0), 0.3))
    assert len(hazards.hazard_pixels(cam, flat, stride=1)) < 5  # the bare plane has none
    ex = uv[: len(uv) // 2]
    left = hazards.hazard_pixels(cam, rng_img, stride=1, exclude_uv=ex, dilate_px=0)
    assert not ({tuple(p) for p in left.tolist()} & {tuple(p) for p in ex.tolist()})


def test_mask_expansion_selects_covered_regions(tmp_path):
    img = np.full((120, 160), 40, np.uint8)
    img[30:90, 40:120] = 200  # a bright patch; the tracks run over its middle
    img = img + np.random.default_rng(0).integers(0, 6, img.shape).astype(np.uint8)
    ys, xs = np.mgrid[35:85, 50:110]
    track = np.stack([xs.ravel(), ys.ravel()], 1)
    for method in ("slic", "felzenszwalb"):
        uv, used = masks.expand(img, track, source=method)
        m = np.zeros(img.shape, bool)
        m[uv[:, 1], uv[:, 0]] = True
        assert used == method
        assert m[ys, xs].all() and m[img < 100].mean() < 0.01  # the track, never the dark ground
        assert m.sum() > len(track) * 1.1  # grown into the patch the track mostly covers
    from PIL import Image

    lab = np.zeros(img.shape, np.uint8)
    lab[30:90, 40:120], lab[:20, :] = 3, 7
    path = tmp_path / "masks" / "frame.png"
    path.parent.mkdir()
    Image.fromarray(lab).save(path)
    uv, used = masks.expand(img, track, mask_path=path)
    assert used == "file" and len(uv) == 60 * 80  # region 3 only, the track lies inside it
    with pytest.raises(ValueError, match="frame.png"):
        masks.expand(img[:100], track[track[:, 1] < 100], source="file", mask_path=path)
