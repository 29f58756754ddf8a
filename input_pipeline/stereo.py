"""Stereo range from a NavCam left/right pair, the way a rover computes it.

1. Linearise: the two CAHVORE (or CAHVOR / CAHV) models become a rectified CAHV pair with one A, H
   and V (so a 3-D point lands on the same rectified line in both images), the baseline along the
   rectified rows, the focal length of the original models at their centre.
2. Rectify: each rectified pixel's ray is projected through the original model (`cv2.remap` maps).
3. Match: OpenCV semi-global block matching (`cv2.StereoSGBM_create`, MODE_SGBM_3WAY) left to
   right and, on the pair turned upside down and mirrored, right to left; a pixel survives only
   where the two disparities agree within `lr_max_diff_px`, its match falls inside the right
   image and the range is within [min_range_m, max_range_m]; its disparity is the mean of the two
   (which cancels the bias of SGBM's one-way aggregation paths on sloping ground: `disparity`).
4. Triangulate: depth along the rectified axis Z = f B / d, then back into the left image's own
   grid: every original left pixel samples the rectified disparity at the rectified position of its
   own ray, and its range is the distance along `left_model.unproject` (the same convention as the
   synthetic truth range images, docs/dataset.md). Invalid pixels are NaN.

CAHVORE is non-central: a ray enters at C + s(theta) O rather than at C. The rectified pair is
central at the original C's, so rectified rays start at C, and the maps project the point
MAP_RANGE_M (10 m) along each rectified ray through the original model. For the Mars 2020 NavCam
(E ~ 1e-8) the pupil moves at most 6.3e-9 m from C, and the pixel of a ray from C differs
between 2 m and 80 m by at most 5e-7 px (measured at 320 x 240), so one map serves every range.
The range is measured from the unprojected origin: the offset (C - origin) . dir is added exactly.
"""

from __future__ import annotations

import dataclasses
import functools
import json

import cv2
import numpy as np

from jtrav.deploy.cahvore import CameraModel

BANDS_M = ((0.0, 3.0), (3.0, 6.0), (6.0, 10.0), (10.0, 20.0), (20.0, 40.0))
MAP_RANGE_M = 10.0
SGBM_KEYS = ("min_range_m", "block_size", "num_disparities", "uniqueness", "speckle_window", "speckle_range", "mode")


# ---------------------------------------------------------------- linearisation
@dataclasses.dataclass(frozen=True, eq=False)
class Rectification:
    """A rectified CAHV pair and the pixel maps between it and the original images.

    map_left_RxCx2 / map_right_RxCx2: original (sample, line) of each rectified pixel (NaN: outside
    the original image); back_HxWx2: rectified-left (sample, line) of each original left pixel's ray;
    range_scale_HxW = 1 / (dir . A) turns rectified depth into range along the original ray, and
    range_offset_HxW = (C - origin) . dir is the pupil offset of a non-central model along it.
    """

    left: CameraModel
    right: CameraModel
    baseline_m: float
    focal_px: float
    map_left_RxCx2: np.ndarray
    map_right_RxCx2: np.ndarray
    back_HxWx2: np.ndarray
    range_scale_HxW: np.ndarray
    range_offset_HxW: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return self.left.height, self.left.width


def _axes(m: CameraModel):
    """(unit A, unit image-right, unit image-down, hs, vs) of a model (its central focal lengths)."""
    a = m.A / np.linalg.norm(m.A)
    h, v = m.H - (m.H @ a) * a, m.V - (m.V @ a) * a
    hs, vs = np.linalg.norm(h), np.linalg.norm(v)
    return a, h / hs, v / vs, hs, vs


def _check_model(name: str, m) -> None:
    if not isinstance(m, CameraModel):
        raise ValueError(f"{name} must be a CameraModel, got {type(m).__name__}")
    if m.width is None or m.height is None:
        raise ValueError(f"{name} has no width/height; stereo needs the image size of the model")


def rectify_models(left_model: CameraModel, right_model: CameraModel, *, scale: float = 1.0,
                   max_angle_deg: float = 50.0) -> Rectification:
    """The rectified CAHV pair of two models and the maps to and from the original images.

    The rectified rows run along the baseline C_right - C_left; A is the mean of the two axes made
    orthogonal to it; the focal length is `scale` x the mean central focal length of the originals;
    the grid covers the part of the left and right fields (their pixels within `max_angle_deg` of
    the rectified axis) that both see. Cached per pair of models.
    """
    _check_model("left_model", left_model)
    _check_model("right_model", right_model)
    if (left_model.width, left_model.height) != (right_model.width, right_model.height):
        raise ValueError(f"left_model is {left_model.width}x{left_model.height} but right_model is "
                         f"{right_model.width}x{right_model.height}")
    if not (np.isfinite(scale) and 0.1 <= scale <= 4.0):
        raise ValueError(f"scale must be in [0.1, 4], got {scale!r}")
    if not (np.isfinite(max_angle_deg) and 5.0 <= max_angle_deg <= 85.0):
        raise ValueError(f"max_angle_deg must be in [5, 85], got {max_angle_deg!r}")
    key = (json.dumps(left_model.to_dict(), sort_keys=True), json.dumps(right_model.to_dict(), sort_keys=True))
    return _rectify_cached(*key, float(scale), float(max_angle_deg))


@functools.lru_cache(maxsize=16)
def _rectify_cached(left_json: str, right_json: str, scale: float, max_angle_deg: float) -> Rectification:
    left, right = CameraModel.from_dict(json.loads(left_json)), CameraModel.from_dict(json.loads(right_json))
    aL, hL, vL, hsL, vsL = _axes(left)
    aR, _, _, hsR, vsR = _axes(right)
    b = right.C - left.C
    base = float(np.linalg.norm(b))
    if base < 1e-6:
        raise ValueError("left_model and right_model have the same C: no stereo baseline")
    h = b / base
    if h @ hL < np.cos(np.deg2rad(30.0)):
        raise ValueError(f"right_model.C is not to the right of left_model.C along the image rows "
                         f"(baseline {np.round(b, 4).tolist()} is {np.degrees(np.arccos(np.clip(h @ hL, -1, 1))):.0f} "
                         f"deg from the left image's right axis)")
    a = aL + aR
    a = a - (a @ h) * h
    a /= np.linalg.norm(a)
    v = np.cross(a, h)
    if v @ vL < 0:      # a mirrored (left-handed) image: keep rows running down as in the original
        v = -v
    f = scale * float(np.mean([hsL, vsL, hsR, vsR]))

    # Field both cameras see: every original pixel within max_angle_deg of the rectified axis.
    cos_max = np.cos(np.deg2rad(max_angle_deg))
    boxes = []
    for m in (left, right):
        _, d = m.pixel_rays()
        d = d.reshape(-1, 3)
        da = d @ a
        ok = np.isfinite(da) & (da > cos_max)
        if not ok.any():
            raise ValueError("no pixel of the cameras lies within max_angle_deg of the rectified axis")
        x, y = f * (d[ok] @ h) / da[ok], f * (d[ok] @ v) / da[ok]
        boxes.append((x.min(), x.max(), y.min(), y.max()))
    x0, x1 = max(b_[0] for b_ in boxes), min(b_[1] for b_ in boxes)
    y0, y1 = max(b_[2] for b_ in boxes), min(b_[3] for b_ in boxes)
    if x1 - x0 < 8 or y1 - y0 < 8:
        raise ValueError("the left and right fields of view do not overlap")
    hc, vc = -np.floor(x0), -np.floor(y0)
    width, height = int(np.ceil(x1) + hc) + 1, int(np.ceil(y1) + vc) + 1
    cahv = dict(type="CAHV", A=a.tolist(), H=(f * h + hc * a).tolist(), V=(f * v + vc * a).tolist(),
                width=width, height=height, frame=left.frame)
    rect_l = CameraModel.from_dict(dict(cahv, C=left.C.tolist()))
    rect_r = CameraModel.from_dict(dict(cahv, C=right.C.tolist()))

    def to_original(rect, orig):
        _, d = rect.pixel_rays()
        uv = orig.project(rect.C + MAP_RANGE_M * d)
        w, hh = orig.width, orig.height
        inside = (uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] <= hh - 0.5)
        uv[~inside] = np.nan
        return uv.astype(np.float32)

    o, d = left.pixel_rays()
    back = rect_l.project(left.C + MAP_RANGE_M * d).astype(np.float32)
    scale_hw = (1.0 / (d @ a)).astype(np.float32)
    offset_hw = ((left.C - o) * d).sum(-1).astype(np.float32)
    out = Rectification(left=rect_l, right=rect_r, baseline_m=base, focal_px=f,
                        map_left_RxCx2=to_original(rect_l, left), map_right_RxCx2=to_original(rect_r, right),
                        back_HxWx2=back, range_scale_HxW=scale_hw, range_offset_HxW=offset_hw)
    for arr in (out.map_left_RxCx2, out.map_right_RxCx2, out.back_HxWx2, out.range_scale_HxW, out.range_offset_HxW):
        arr.setflags(write=False)
    return out


def rectify_images(left_HxW: np.ndarray, right_HxW: np.ndarray, rect: Rectification):
    """(left_RxC, right_RxC, valid_left_RxC, valid_right_RxC): both images in the rectified grid."""
    out = []
    for img, m in ((left_HxW, rect.map_left_RxCx2), (right_HxW, rect.map_right_RxCx2)):
        mx, my = np.nan_to_num(m[..., 0], nan=-1.0), np.nan_to_num(m[..., 1], nan=-1.0)
        out.append(cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
    return out[0], out[1], np.isfinite(rect.map_left_RxCx2[..., 0]), np.isfinite(rect.map_right_RxCx2[..., 0])


# ---------------------------------------------------------------- matching
def sgbm_settings(width: int, focal_px: float, baseline_m: float, *, min_range_m: float = 1.5,
                  block_size: int | None = None, num_disparities: int | None = None, uniqueness: int = 10,
                  speckle_window: int | None = None, speckle_range: int = 2, mode: str = "3way") -> dict:
    """SGBM parameters for a rectified image `width` wide (keyword names of cv2.StereoSGBM_create).

    numDisparities covers ranges down to min_range_m (f B / min_range_m, rounded up to 16);
    blockSize ~ width / 64 (odd, 3..11): 7 for the 426 px wide rectified grid of a 320 x 240 NavCam,
    3 for 160 x 120; P1 = 8 bs^2, P2 = 32 bs^2 (OpenCV's suggested smoothness penalties); speckle
    windows of ~(width / 32)^2 pixels, speckle_range in disparity pixels; mode "3way"
    (MODE_SGBM_3WAY), "sgbm" (5 paths) or "hh" (8 paths, ~2x the time).
    """
    if num_disparities is None:
        num_disparities = int(np.ceil(focal_px * baseline_m / min_range_m / 16.0) * 16)
    if num_disparities <= 0 or num_disparities % 16:
        raise ValueError(f"num_disparities must be a positive multiple of 16, got {num_disparities!r}")
    if block_size is None:
        block_size = int(np.clip(round(width / 64.0), 3, 11)) | 1
    if block_size < 1 or block_size % 2 == 0:
        raise ValueError(f"block_size must be a positive odd integer, got {block_size!r}")
    if speckle_window is None:
        speckle_window = int(round((width / 32.0) ** 2))
    modes = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
             "hh": cv2.STEREO_SGBM_MODE_HH}
    if mode not in modes:
        raise ValueError(f"mode must be one of {sorted(modes)}, got {mode!r}")
    return dict(minDisparity=0, numDisparities=int(num_disparities), blockSize=int(block_size),
                P1=8 * block_size ** 2, P2=32 * block_size ** 2, disp12MaxDiff=-1,
                uniquenessRatio=int(uniqueness), speckleWindowSize=int(speckle_window),
                speckleRange=int(speckle_range), preFilterCap=63, mode=modes[mode])


def _sgbm(left8, right8, params):
    """Left-to-right disparity in pixels (NaN: invalid); the image is padded on the left so that
    the first numDisparities columns get disparities too (OpenCV leaves them invalid)."""
    n = params["numDisparities"]
    pad = lambda im: cv2.copyMakeBorder(im, 0, 0, n, 0, cv2.BORDER_REPLICATE)  # noqa: E731
    raw = cv2.StereoSGBM_create(**params).compute(pad(left8), pad(right8))[:, n:]
    d = raw.astype(np.float32) / 16.0
    d[raw <= 0] = np.nan
    return d


LR_CHECKS = ("two_pass", "opencv", None)


def disparity(left8_RxC, right8_RxC, *, valid_left_RxC=None, valid_right_RxC=None, params: dict,
              lr_check: str | None = "two_pass", lr_max_diff_px: float | None = 1.0, second_pass: str = "rotated",
              fuse: str = "mean", min_texture: float = 0.0):
    """Left-image disparity (pixels, NaN: invalid) of a rectified 8-bit pair, left-right checked.

    lr_check "two_pass": a second SGBM run matches the right image against the left one (the pair
    mirrored left-right, so OpenCV's left-image matcher serves; second_pass "rotated" also mirrors
    the rows, "mirrored" does not), and a left pixel is kept where its disparity and the right
    image's disparity at its match (linearly interpolated) differ by at most lr_max_diff_px; fuse
    "mean" returns the mean of the two, "left" the left-to-right one.
    Why "rotated" + "mean": SGBM aggregates along paths that run one way down the image only (5 of
    the 8 directions in MODE_SGBM, 3 in MODE_SGBM_3WAY), which biases the disparity of a ground
    plane (disparity growing down the image) toward the rows above; turning the pair upside down
    for the second pass gives it the opposite bias, and the mean cancels it (measured in
    docs/labels.md, "Stereo range").
    "opencv": OpenCV's own check (disp12MaxDiff), whose right disparities come from the same cost
    volume as the left ones (one pass, cheaper, not an independent match; kept for comparison: on
    the default world it gave exactly the table of no check at all); None (or lr_max_diff_px=None):
    no check.
    """
    if lr_check not in LR_CHECKS:
        raise ValueError(f"lr_check must be one of {LR_CHECKS}, got {lr_check!r}")
    if lr_max_diff_px is None:       # the first version's way of turning the check off
        lr_check, lr_max_diff_px = None, 1.0
    if isinstance(lr_max_diff_px, bool) or not isinstance(lr_max_diff_px, (int, float, np.number)) or not (
            np.isfinite(lr_max_diff_px) and lr_max_diff_px >= 0):
        raise ValueError(f"lr_max_diff_px must be a non-negative number, got {lr_max_diff_px!r}")
    if second_pass not in ("rotated", "mirrored"):
        raise ValueError(f"second_pass must be 'rotated' or 'mirrored', got {second_pass!r}")
    if fuse not in ("mean", "left"):
        raise ValueError(f"fuse must be 'mean' or 'left', got {fuse!r}")
    if lr_check == "opencv":
        params = dict(params, disp12MaxDiff=max(int(np.floor(lr_max_diff_px)), 0))
    dl = _sgbm(left8_RxC, right8_RxC, params)
    rows, cols = np.indices(dl.shape)
    width = dl.shape[1]
    xf = cols - np.nan_to_num(dl, nan=0.0)         # the match in the right image
    xn = np.clip(np.rint(xf).astype(np.int64), 0, width - 1)
    bad = ~((xf >= -0.5) & (xf <= width - 0.5))
    if valid_left_RxC is not None:
        bad |= ~valid_left_RxC
    if valid_right_RxC is not None:
        bad |= ~valid_right_RxC[rows, xn]
    if lr_check == "two_pass":
        rows_step = -1 if second_pass == "rotated" else 1
        flip = lambda im: np.ascontiguousarray(im[::rows_step, ::-1])  # noqa: E731
        dr = flip(_sgbm(flip(right8_RxC), flip(left8_RxC), params))
        x0 = np.clip(np.floor(xf).astype(np.int64), 0, width - 2)
        fx = np.clip(xf - x0, 0.0, 1.0)
        at = dr[rows, x0] * (1 - fx) + dr[rows, x0 + 1] * fx
        at = np.where(np.isfinite(at), at, dr[rows, xn])     # a neighbour invalid: the nearest one
        with np.errstate(invalid="ignore"):
            bad |= ~(np.abs(dl - at) <= lr_max_diff_px)
        if fuse == "mean":
            dl = 0.5 * (dl + at)
    if min_texture > 0:
        bs = params["blockSize"]
        im = left8_RxC.astype(np.float32)
        mean = cv2.blur(im, (bs, bs))
        sd = np.sqrt(np.maximum(cv2.blur(im * im, (bs, bs)) - mean * mean, 0))
        bad |= sd < min_texture
    dl[bad] = np.nan
    return dl.astype(np.float32)


# ---------------------------------------------------------------- range
def _to_8bit(name: str, img, bits):
    img = np.asarray(img)
    if img.ndim != 2:
        raise ValueError(f"{name} must be a 2-D grayscale image, got shape {img.shape}")
    if bits is None:
        if img.dtype == np.uint8:
            bits = 8
        elif img.dtype == np.uint16:
            bits = 12 if img.max() <= 4095 else 16
        else:
            raise ValueError(f"{name} has dtype {img.dtype}; give bits= for a non-uint8/uint16 image")
    if bits not in (8, 10, 12, 14, 16):
        raise ValueError(f"bits must be 8, 10, 12, 14 or 16, got {bits!r}")
    if bits == 8 and img.dtype == np.uint8:
        return img
    top = float(2 ** bits - 1)
    im = img.astype(np.float32)
    if not np.all(np.isfinite(im)) or im.min() < 0 or im.max() > top:
        raise ValueError(f"{name} has values outside [0, {top:.0f}] for bits={bits}")
    return np.rint(im * (255.0 / top)).astype(np.uint8)


def _sample_back(d_RxC, back_HxWx2):
    """Rectified disparity at each original left pixel's rectified position: bilinear where the four
    neighbours are valid and agree within 1 px (a smooth surface), else the nearest pixel (so an
    occlusion edge is not blended into a depth that lies on neither side)."""
    x, y = back_HxWx2[..., 0], back_HxWx2[..., 1]
    rows, cols = d_RxC.shape
    ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= cols - 1) & (y <= rows - 1)
    x, y = np.where(ok, x, 0), np.where(ok, y, 0)
    x0, y0 = np.minimum(np.floor(x).astype(np.int64), cols - 2), np.minimum(np.floor(y).astype(np.int64), rows - 2)
    fx, fy = x - x0, y - y0
    q = np.stack([d_RxC[y0, x0], d_RxC[y0, x0 + 1], d_RxC[y0 + 1, x0], d_RxC[y0 + 1, x0 + 1]])
    with np.errstate(invalid="ignore"):
        smooth = (q.max(0) - q.min(0)) <= 1.0      # False where any neighbour is NaN
        bil = (q[0] * (1 - fx) + q[1] * fx) * (1 - fy) + (q[2] * (1 - fx) + q[3] * fx) * fy
    near = d_RxC[np.rint(y).astype(np.int64), np.rint(x).astype(np.int64)]
    out = np.where(smooth, bil, near)
    out[~ok] = np.nan
    return out.astype(np.float32)


def stereo_range(left_HxW, right_HxW, left_model: CameraModel, right_model: CameraModel, *, bits=None,
                 min_range_m: float = 1.5, max_range_m: float = 40.0, lr_check: str | None = "two_pass",
                 lr_max_diff_px: float | None = 1.0, second_pass: str = "rotated", fuse: str = "mean",
                 min_texture: float = 0.0, scale: float = 1.0, max_angle_deg: float = 50.0,
                 **sgbm_options) -> np.ndarray:
    """Range of every left pixel (metres along `left_model.unproject`, float32, NaN: invalid).

    left_HxW, right_HxW: the raw pair (uint8, or uint16 holding `bits`-bit values; bits=None reads
    8 from uint8 and 12 from uint16 up to 4095); the models must have the images' width and height.
    NaN where the left-right check fails (disparities differ by more than lr_max_diff_px; lr_check
    second_pass and fuse as in `disparity`), SGBM finds no unique match, the match leaves the right image, the block
    has less than `min_texture` DN (8-bit) standard deviation, or the range is outside
    [min_range_m, max_range_m]. sgbm_options go to `sgbm_settings` (block_size, num_disparities,
    uniqueness, speckle_window, speckle_range, mode).
    """
    unknown = sorted(set(sgbm_options) - set(SGBM_KEYS))
    if unknown:
        raise ValueError(f"unknown stereo option {unknown[0]!r}; SGBM options are {SGBM_KEYS[1:]}")
    _check_model("left_model", left_model)
    _check_model("right_model", right_model)
    for name, img, m in (("left", left_HxW, left_model), ("right", right_HxW, right_model)):
        shape = np.shape(img)
        if len(shape) != 2:
            raise ValueError(f"{name} must be a 2-D grayscale image, got shape {shape}")
        if shape != (m.height, m.width):
            raise ValueError(f"{name} image is {shape} but {name}_model is {m.height} x {m.width} (lines x samples)")
    if not (0 < min_range_m < max_range_m):
        raise ValueError(f"need 0 < min_range_m < max_range_m, got {min_range_m!r}, {max_range_m!r}")
    l8, r8 = _to_8bit("left", left_HxW, bits), _to_8bit("right", right_HxW, bits)
    rect = rectify_models(left_model, right_model, scale=scale, max_angle_deg=max_angle_deg)
    lr, rr, vl, vr = rectify_images(l8, r8, rect)
    params = sgbm_settings(rect.left.width, rect.focal_px, rect.baseline_m, min_range_m=min_range_m, **sgbm_options)
    d = disparity(lr, rr, valid_left_RxC=vl, valid_right_RxC=vr, params=params, lr_check=lr_check,
                  lr_max_diff_px=lr_max_diff_px, second_pass=second_pass, fuse=fuse, min_texture=min_texture)
    d_hw = _sample_back(d, rect.back_HxWx2)
    with np.errstate(divide="ignore", invalid="ignore"):
        rng = rect.focal_px * rect.baseline_m / d_hw * rect.range_scale_HxW + rect.range_offset_HxW
    rng[~((rng >= min_range_m) & (rng <= max_range_m))] = np.nan
    return rng.astype(np.float32)


# ---------------------------------------------------------------- quality
def quality(range_HxW, truth_HxW, *, bands_m=BANDS_M) -> list[dict]:
    """Stereo against truth range, one row per truth range band, and a last row for pixels with no truth.

    Rows: band, lo_m, hi_m, n_truth (pixels with truth in the band), valid_fraction (of those with a
    finite stereo range), median_abs_error_m, p90_abs_error_m, median_rel_error (|s - t| / t),
    median_error_m (signed, s - t: a bias).
    The 'no truth' row counts stereo ranges where truth has none (sky): n_truth is the number of
    such pixels, valid_fraction the share of them with a (false) stereo range. Arrays of any
    matching shape (stack many images to pool them).
    """
    s = np.asarray(range_HxW, dtype=np.float64)
    t = np.asarray(truth_HxW, dtype=np.float64)
    if s.shape != t.shape:
        raise ValueError(f"range is {s.shape} but truth is {t.shape}")
    rows = []
    for lo, hi in bands_m:
        if not lo < hi:
            raise ValueError(f"bands_m: band ({lo}, {hi}) is empty")
        with np.errstate(invalid="ignore"):
            inb = np.isfinite(t) & (t >= lo) & (t < hi)
        both = inb & np.isfinite(s)
        signed = s[both] - t[both]
        err = np.abs(signed)
        n = int(inb.sum())
        rows.append(dict(band=f"{lo:g}-{hi:g} m", lo_m=float(lo), hi_m=float(hi), n_truth=n,
                         valid_fraction=float(both.sum() / n) if n else float("nan"),
                         median_abs_error_m=float(np.median(err)) if err.size else float("nan"),
                         p90_abs_error_m=float(np.percentile(err, 90)) if err.size else float("nan"),
                         median_rel_error=float(np.median(err / t[both])) if err.size else float("nan"),
                         median_error_m=float(np.median(signed)) if err.size else float("nan")))
    none = ~np.isfinite(t)
    n = int(none.sum())
    rows.append(dict(band="no truth", lo_m=float("nan"), hi_m=float("nan"), n_truth=n,
                     valid_fraction=float((none & np.isfinite(s)).sum() / n) if n else float("nan"),
                     median_abs_error_m=float("nan"), p90_abs_error_m=float("nan"), median_rel_error=float("nan"),
                     median_error_m=float("nan")))
    return rows


def format_quality(rows: list[dict]) -> str:
    """A Markdown table of `quality` rows."""
    out = ["| truth range | pixels | valid fraction | median abs error (m) | p90 abs error (m) | median rel error "
           "| median signed error (m) |", "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        f = lambda v, p: "-" if not np.isfinite(v) else f"{v:.{p}f}"  # noqa: E731
        out.append(f"| {r['band']} | {r['n_truth']} | {f(r['valid_fraction'], 3)} | {f(r['median_abs_error_m'], 3)} | "
                   f"{f(r['p90_abs_error_m'], 3)} | {f(r['median_rel_error'], 3)} | {f(r['median_error_m'], 3)} |")
    return "\n".join(out)
