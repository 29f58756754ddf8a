"""Angular resolution of camera models, and resampling images from one resolution to another.

A model trained on one camera sees terrain texture at that camera's angular resolution (radians
per pixel). Before a model trained on our (Mars 2020-style) NavCam frames looks at another
rover's image, the image is resampled so that one of its pixels spans the angle one training
pixel spanned: `factor = rad_per_pixel(source) / trained_rad_per_pixel(run)` (> 1 enlarges).

Each mission's nominal left NavCam is in `NOMINAL`, each with its source; `nominal_model(name)`
refuses a mission that has none rather than guess one.

- `rad_per_pixel(model, uv=None)`: angle between the rays of the two pixels half a pixel either
  side of `uv` (default: the image centre), mean of the sample and line axes.
- `resample_to(image, factor=)`: OpenCV resize to round(size * factor), area filter when
  shrinking, linear when enlarging (`nearest=True` for label maps), dtype kept.
- `resampled_model(model, factor)`: the camera model of that resampled image (exact: pixel
  centres map as x' = s x + (s - 1) / 2 with s = new size / old size, OpenCV's convention, so
  H' = s H + (s - 1) / 2 A; `CameraModel.binned(k)` is the case s = 1 / k).
- `trained_rad_per_pixel(path)`: the resolution of the left NavCam of the first frame a run was
  trained on (a run folder, its features folder or the raw sols).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from jtrav.deploy.cahvore import CameraModel
from jtrav.errors import MissingFileError
from jtrav.rundir import FeaturesDir, Run
from input_pipeline import m2020

_M2020_LABEL_MODEL = pathlib.Path(__file__).resolve().parents[1] / "sim" / "data" / "m2020_navcam_left_sol629.json"


def _pinhole(*, size_px: int, rad_per_px: float) -> dict:
    """A square CAHV NavCam looking along rover +x (right +y, down +z) with the given centre IFOV."""
    f = 0.5 / np.tan(rad_per_px / 2.0)  # the pixel at the centre subtends exactly rad_per_px
    c = (size_px - 1) / 2.0             # pixel centres at integers: the optical centre between them
    return {"type": "CAHV", "C": [0.0, 0.0, 0.0], "A": [1.0, 0.0, 0.0],
            "H": [c, f, 0.0], "V": [c, 0.0, f], "width": size_px, "height": size_px,
            "frame": "ROVER_NAV_FRAME"}


@dataclasses.dataclass(frozen=True)
class NavcamGeometry:
    mission: str
    rover: str
    width: int
    height: int
    fov_deg: float | None          # horizontal field of view as published (None: derived only)
    rad_per_pixel: float           # at the image centre, as published (or measured from the model)
    source: str

    def model(self) -> CameraModel:
        """The nominal camera model (CAHV for the 1024 x 1024 NavCams; the flight CAHVORE for Mars 2020)."""
        if self.mission == "m2020":
            d = json.loads(_M2020_LABEL_MODEL.read_text())
            d.pop("source", None)
            return CameraModel.from_dict(d)
        return CameraModel.from_dict(_pinhole(size_px=self.width, rad_per_px=self.rad_per_pixel))


NOMINAL = {
    # Maki et al. 2012, "The Mars Science Laboratory Engineering Cameras", Space Sci. Rev. 170:77-93:
    # the MSL Navcams are build-to-print copies of MER's: 1024 x 1024, 45 deg square FOV, 0.82 mrad/px.
    "msl": NavcamGeometry("msl", "Curiosity", 1024, 1024, 45.0, 0.82e-3,
                          "Maki et al. 2012, Space Sci. Rev. 170:77-93 (MSL engineering cameras)"),
    # Maki et al. 2003, "Mars Exploration Rover Engineering Cameras", J. Geophys. Res. 108(E12), 8071,
    # doi:10.1029/2003JE002077 (abstract): Navcams 45 deg square FOV, 0.82 mrad/px, 1024 x 1024 detectors.
    "mer": NavcamGeometry("mer", "Spirit/Opportunity", 1024, 1024, 45.0, 0.82e-3,
                          "Maki et al. 2003, J. Geophys. Res. 108(E12) 8071, doi:10.1029/2003JE002077"),
    # The flight CAHVORE of a sol-629 NAVCAM_LEFT product's PDS4 label (1296 x 976 full-resolution
    # subframe; the same model as tests/fixtures/m2020_navcam_left_sol629.json): 0.333 mrad/px at
    # its centre, measured with rad_per_pixel (Maki et al. 2020 give 0.33 mrad/px).
    "m2020": NavcamGeometry("m2020", "Perseverance", 1296, 976, None, 0.333e-3,
                            "PDS4 label NLF_0629_0722782785_631ECM_N0301344NCAM00427_06_095J01 (flight CAHVORE)"),
}


def nominal(mission: str) -> NavcamGeometry:
    """The documented NavCam geometry of `mission`; ValueError for a mission without one."""
    if mission not in NOMINAL:
        raise ValueError(f"mission {mission!r} has no documented NavCam geometry (known: {sorted(NOMINAL)}); "
                         "its images cannot be resampled to the trained resolution, so it is refused")
    return NOMINAL[mission]


def nominal_model(mission: str) -> CameraModel:
    return nominal(mission).model()


def _angle(d1_Nx3, d2_Nx3) -> np.ndarray:
    # atan2 of |cross| and dot: accurate for the sub-milliradian angles here (arccos is not)
    cross = np.linalg.norm(np.cross(d1_Nx3, d2_Nx3), axis=-1)
    return np.arctan2(cross, np.sum(d1_Nx3 * d2_Nx3, axis=-1))


def rad_per_pixel(model: CameraModel, uv=None) -> float:
    """Mean angle (rad) between the rays of pixels one apart along each axis, centred on `uv`.

    `uv` (sample, line) defaults to the image centre ((width - 1) / 2, (height - 1) / 2).
    """
    if uv is None:
        if model.width is None or model.height is None:
            raise ValueError("rad_per_pixel: the model has no width/height; pass uv")
        uv = ((model.width - 1) / 2.0, (model.height - 1) / 2.0)
    u, v = (float(x) for x in uv)
    _, d_4x3 = model.unproject(np.array([[u - 0.5, v], [u + 0.5, v], [u, v - 0.5], [u, v + 0.5]]))
    if not np.all(np.isfinite(d_4x3)):
        raise ValueError(f"rad_per_pixel: the model has no ray at pixel {(u, v)}")
    ang = _angle(d_4x3[[0, 2]], d_4x3[[1, 3]])
    return float(ang.mean())


def _check_factor(factor) -> float:
    try:
        f = float(factor)
    except (TypeError, ValueError):
        raise ValueError(f"factor must be a positive number, got {factor!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise ValueError(f"factor must be a positive number, got {factor!r}")
    return f


def resampled_size(hw, factor) -> tuple[int, int]:
    """(H', W') = round((H, W) * factor), at least 1."""
    f = _check_factor(factor)
    return tuple(max(1, int(round(n * f))) for n in hw)


def resample_to(image_HxW, *, factor, nearest: bool = False) -> np.ndarray:
    """The image resampled by `factor` (> 1 enlarges), same dtype; `nearest` for label maps."""
    import cv2

    img = np.asarray(image_HxW)
    if img.ndim != 2 or 0 in img.shape:
        raise ValueError(f"resample_to: expected an H x W image, got shape {img.shape}")
    h2, w2 = resampled_size(img.shape, factor)
    if (h2, w2) == img.shape:
        return img.copy()
    if nearest:
        interp = cv2.INTER_NEAREST_EXACT
    else:
        # area averages the source pixels a shrunk pixel covers (no aliasing of fine texture)
        interp = cv2.INTER_AREA if h2 * w2 < img.size else cv2.INTER_LINEAR
    work = img if img.dtype != np.bool_ else img.astype(np.uint8)
    out = cv2.resize(work, (w2, h2), interpolation=interp)
    return out.astype(img.dtype, copy=False)


def resampled_model(model: CameraModel, factor) -> CameraModel:
    """The camera model of `resample_to(image, factor=factor)` of this model's image.

    Needs width and height (the new size is rounded, and the exact scale is new / old size).
    """
    if model.width is None or model.height is None:
        raise ValueError("resampled_model: the model needs width and height")
    h2, w2 = resampled_size((model.height, model.width), factor)
    sx, sy = w2 / model.width, h2 / model.height
    return dataclasses.replace(model, H=sx * model.H + (sx - 1) / 2.0 * model.A,
                               V=sy * model.V + (sy - 1) / 2.0 * model.A, width=w2, height=h2)


def _first_left_model(raw_dir: pathlib.Path) -> CameraModel:
    ds = m2020.open_dataset(raw_dir)
    for sol in ds.sols:
        if sol.frames:
            return sol.frames[0].left_model
    raise ValueError(f"{raw_dir}: no sol has a frame, so the trained camera is unknown")


def trained_data_dir(path) -> pathlib.Path:
    """The raw sols behind a run folder (run.json), a features folder (_settings.json) or raw sols."""
    p = pathlib.Path(path)
    if (p / "manifest.json").is_file():
        return p
    if Run(p).exists():
        return Run(p).raw_sols()
    if FeaturesDir(p).settings_file.is_file():
        return FeaturesDir(p).raw_sols()
    raise MissingFileError(f"{p}: neither a run (run.json), a features folder (_settings.json) nor raw "
                           "sols (manifest.json)")


def trained_rad_per_pixel(run_dir_or_data_dir) -> float:
    """Angular resolution (rad/px, image centre) of the left NavCam of the run's first training frame."""
    return rad_per_pixel(_first_left_model(trained_data_dir(run_dir_or_data_dir)))


def trained_left_model(run_dir_or_data_dir) -> CameraModel:
    return _first_left_model(trained_data_dir(run_dir_or_data_dir))
