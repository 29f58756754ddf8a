"""The synthetic world's NavCam stereo pair, built from the real Mars 2020 NavCam-left flight model.

`data/m2020_navcam_left_sol629.json` is the CAHVORE model of a sol-629 NAVCAM_LEFT product (a
1296 x 976 subframe at first sample 1273, first line 953 of the 5120 x 3840 sensor), pointed to
the rover's right and 10 deg down. For drive imaging it is: extended to the full field, re-pointed
forward and `pitch_deg` down, binned, and paired with a right camera one stereo baseline away.
"""

import functools
import json
import pathlib

import numpy as np

from jtrav.deploy.cahvore import CameraModel

FIXTURE = pathlib.Path(__file__).with_name("data") / "m2020_navcam_left_sol629.json"
SENSOR_WH = (5120, 3840)             # Maki et al. 2020 (Space Sci. Rev. 216:137): CMV20000, 5120 x 3840
SUBFRAME_FIRST = (1273, 953)         # first sample, first line of the fixture's subframe
# Left camera centre when the head looks forward (derived, approximate): the label's centre rotated
# -90 deg about a mast azimuth axis placed so the pair straddles it across the view direction.
FORWARD_LEFT_CENTRE = (0.744, 0.553)


def _full_field(d):
    """The fixture model over the whole sensor: pixel x' = x + first_sample (H' = H + fs A)."""
    A = np.array(d["A"])
    fs, fl = SUBFRAME_FIRST
    full = dict(d)
    full["H"] = list(np.array(d["H"]) + fs * A)
    full["V"] = list(np.array(d["V"]) + fl * A)
    full["width"], full["height"] = SENSOR_WH
    full.pop("source", None)
    return CameraModel.from_dict(full)


def _axes(m):
    """Orthonormal (forward, right, down) of a model in its frame."""
    f = m.A / np.linalg.norm(m.A)
    r = m.H - (m.H @ f) * f
    r /= np.linalg.norm(r)
    return f, r, np.cross(f, r)


@functools.lru_cache(maxsize=8)
def navcam_pair(*, bin_factor, pitch_deg, baseline_m):
    """(left, right) CameraModels in ROVER_NAV, forward-looking, binned by `bin_factor`."""
    d = json.loads(FIXTURE.read_text())
    full = _full_field(d)
    f, r, dn = _axes(full)
    p = np.deg2rad(pitch_deg)
    f2 = np.array([np.cos(p), 0.0, np.sin(p)])
    r2 = np.array([0.0, 1.0, 0.0])
    R = np.stack([f2, r2, np.cross(f2, r2)], 1) @ np.stack([f, r, dn], 0)
    c_new = np.array([FORWARD_LEFT_CENTRE[0], FORWARD_LEFT_CENTRE[1], full.C[2]])
    left = full.transformed(R, c_new - R @ full.C, frame="ROVER_NAV_FRAME")
    if bin_factor > 1:
        left = left.binned(bin_factor)
    return left, left.stereo_partner(baseline_m)


@functools.lru_cache(maxsize=8)
def pixel_rays(*, bin_factor, pitch_deg, baseline_m):
    """Rays of both cameras in ROVER_NAV: (origin_2xHxWx3, dir_2xHxWx3), float64."""
    left, right = navcam_pair(bin_factor=bin_factor, pitch_deg=pitch_deg, baseline_m=baseline_m)
    ol, dl = left.pixel_rays()
    orr, dr = right.pixel_rays()
    return np.stack([ol, orr]), np.stack([dl, dr])


def from_config(cfg):
    c = cfg.camera
    return dict(bin_factor=int(c.bin), pitch_deg=float(c.pitch_deg), baseline_m=float(c.baseline_m))
