"""JPL camera models CAHV, CAHVOR and CAHVORE in NumPy.

Equations: Yakimovsky and Cunningham 1978 (CAHV), Gennery 2001/2006 (CAHVOR radial distortion,
CAHVORE: "Generalized Camera Calibration Including Fish-Eye Lenses", IJCV 68(3), 2006), with the
conventions of JPL's cmod library: pixel (sample, line) = (x, y), pixel centres at integers,
x = (P - C).H / (P - C).A, y = (P - C).V / (P - C).A for the distortion-free part.

CAHVORE, for a point p = P - C: zeta = p.O, lambda = |p - zeta O|, u = (p - zeta O) / lambda.
The ray enters at the entrance pupil C + s(theta) O at angle theta to O, where
s(theta) = (theta / sin theta - 1) (e0 + e1 theta^2 + e2 theta^4); theta solves (Newton's method)
    zeta sin(theta) - lambda cos(theta) - (theta - sin theta)(e0 + e1 theta^2 + e2 theta^4) = 0.
The linearity L maps theta to chi = tan(L theta) / L (L > 0), theta (L = 0), sin(L theta) / L
(L < 0); the radial terms give chi' = chi (1 + r0 + r1 chi^2 + r2 chi^4), and the pixel is the
CAHV projection of the direction O + chi' u. Model types: 1 perspective (L = 1), 2 fisheye
(L = 0), 3 general (L = mparm). CAHVOR is the case L = 1, E = 0 (chi = lambda / zeta).

NaN rules (a row of the output is all-NaN, never a wrong pixel or ray):
- project: non-finite input; P == C; a point outside the model's one-to-one field: behind the
  camera (CAHV: (P - C).A <= 0; CAHVOR and perspective CAHVORE: zeta <= 0), L theta >= pi/2
  (L > 0), |L| theta >= pi/2 (L < 0), theta >= pi, chi at or past the fold of the radial
  polynomial (where d chi'/d chi reaches 0), an image direction O + chi' u pointing away from A.
  CAHVORE with E != 0 (non-central) also: a point whose pupil equation may have more than one
  root (too close to the camera: see `cahvore_math.pupil_bounds`; 0.19-0.9 m depending on the angle for a
  fisheye with E ~ 0.1, under 4e-9 m for the NavCam), a point beyond the model's field (1.25 x the largest angle of its image border
  from O when width/height are known, else the linearity's limit capped at pi - 0.2), and a
  Newton solve that has not converged after the fallback iterations.
- unproject: non-finite input; a pixel whose CAHV ray is at or beyond 90 degrees from O; a pixel
  at or past the fold of the radial polynomial; theta >= pi; |L chi| >= 1 for L < 0.
Newton's method: a fixed number of steps (THETA_ITERS, CHI_ITERS) for every point; a point whose
last fixed step is still larger than the tolerance is iterated further (up to FALLBACK_ITERS)
and is NaN if it still has not converged. The fixed steps suffice everywhere in the NavCam image
at any range (tested); strong E terms (~0.1) need the fallback within ~2 m of the camera.

O is renormalised internally: labels print it to 6 digits (|O| = 1 + 8.4e-6 for the Mars 2020
NavCam fixture), and an unnormalised O makes cmod's own 2D->3D->2D drift by 2e-4 px there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import SimpleNamespace

import numpy as np

from jtrav.deploy import cahvore_math as cm
from jtrav.deploy.cahvore_math import (CHI_ITERS, CHI_TOL, FALLBACK_ITERS, LINEARITY, THETA_ITERS,  # noqa: F401
                                       THETA_TOL, TYPES)
from jtrav.deploy import pds4


def _vec(name: str, value) -> np.ndarray:
    try:
        v = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers, got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    v.setflags(write=False)
    return v


def _size(name: str, value) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not float(value).is_integer() or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _offset(name: str, value) -> int:
    if isinstance(value, bool) or not float(value).is_integer() or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True, eq=False)
class CameraModel:
    """An immutable CAHV / CAHVOR / CAHVORE camera model (vectors float64, frame = coordinate frame name)."""

    type: str
    C: np.ndarray
    A: np.ndarray
    H: np.ndarray
    V: np.ndarray
    O: np.ndarray | None = None
    R: np.ndarray | None = None
    E: np.ndarray | None = None
    mtype: int | None = None
    mparm: float | None = None
    width: int | None = None
    height: int | None = None
    frame: str | None = None
    _k: SimpleNamespace = dataclasses.field(init=False, repr=False, compare=False)

    # ---------------------------------------------------------------- construction
    def __post_init__(self):
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        if self.type not in TYPES:
            raise ValueError(f"type must be one of {TYPES}, got {self.type!r}")
        for name in "CAHV":
            put(name, _vec(name, getattr(self, name)))
        for name in "ORE":
            needed = name in self.type[4:]
            if needed:
                put(name, _vec(name, getattr(self, name)) if getattr(self, name) is not None else None)
                if getattr(self, name) is None:
                    raise ValueError(f"{name} is required for a {self.type} model")
            elif getattr(self, name) is not None:
                raise ValueError(f"{name} is given but a {self.type} model has none")
        if self.type == "CAHVORE":
            if self.mtype not in (1, 2, 3) or isinstance(self.mtype, bool):
                raise ValueError(f"mtype must be 1 (perspective), 2 (fisheye) or 3 (general), got {self.mtype!r}")
            mparm = 0.0 if self.mparm is None and self.mtype != 3 else self.mparm
            if mparm is None or not np.isfinite(float(mparm)):
                raise ValueError(f"mparm must be a finite number for mtype {self.mtype}, got {self.mparm!r}")
            put("mtype", int(self.mtype))
            put("mparm", float(mparm))
        elif self.mtype is not None or self.mparm is not None:
            raise ValueError(f"mtype/mparm are given but a {self.type} model has none")
        put("width", _size("width", self.width))
        put("height", _size("height", self.height))
        if self.frame is not None and not isinstance(self.frame, str):
            raise ValueError(f"frame must be a string or None, got {self.frame!r}")
        put("_k", cm.terms(self))
        if self.type == "CAHVORE" and self._k.has_E:
            self._k.__dict__.update(cm.pupil_bounds(self._k, self.width, self.height))

    @classmethod
    def from_dict(cls, d: Mapping) -> "CameraModel":
        """From a dict with the keys of `to_dict` (as in tests/fixtures/*.json); others are ignored."""
        if not isinstance(d, Mapping):
            raise ValueError(f"camera model must be a mapping, got {type(d).__name__}")
        if "type" not in d:
            raise ValueError("camera model dict has no 'type'")
        names = [f.name for f in dataclasses.fields(cls) if f.init]
        return cls(**{n: d[n] for n in names if n in d})  # extra keys ("source", ...) are ignored

    def to_dict(self) -> dict:
        """Plain JSON-able dict: type, C A H V (O R, E, mtype, mparm by type), width, height, frame if set."""
        d = {"type": self.type}
        for name in "CAHVORE":
            if getattr(self, name) is not None:
                d[name] = [float(v) for v in getattr(self, name)]
        for name in ("mtype", "mparm", "width", "height", "frame"):
            if getattr(self, name) is not None:
                d[name] = getattr(self, name)
        return d

    @classmethod
    def from_pds4_label(cls, path) -> "CameraModel":
        """The geom:CAHVORE_Model / CAHVOR_Model / CAHV_Model of a PDS4 label, its frame and image size."""
        d = pds4.camera_model_fields(path)
        try:
            return cls.from_dict(d)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err

    def __eq__(self, other):
        if not isinstance(other, CameraModel):
            return NotImplemented
        return all(
            (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in ((getattr(self, f.name), getattr(other, f.name))
                         for f in dataclasses.fields(self) if f.compare))

    __hash__ = None

    @property
    def linearity(self) -> float | None:
        return None if self.type == "CAHV" else self._k.L

    @property
    def is_central(self) -> bool:
        return not (self.type == "CAHVORE" and self._k.has_E)

    # ---------------------------------------------------------------- 3D -> 2D
    def project(self, P_Nx3) -> np.ndarray:
        """Pixels (sample, line) of 3D points (..., 3) in the model's frame; NaN rows by the module rules."""
        return self._project_core(P_Nx3)[0]

    def _project_core(self, P):
        """(uv, number of points that needed Newton iterations past the fixed count)."""
        P = np.asarray(P, dtype=np.float64)
        if P.ndim < 1 or P.shape[-1] != 3:
            raise ValueError(f"P must have shape (..., 3), got {P.shape}")
        flat = P.reshape(-1, 3)
        uv = np.empty((flat.shape[0], 2))
        n_fb = 0
        with np.errstate(all="ignore"):
            for i in range(0, flat.shape[0], cm.CHUNK):
                x, y, n = cm.forward(self._k, flat[i:i + cm.CHUNK])
                uv[i:i + cm.CHUNK, 0], uv[i:i + cm.CHUNK, 1] = x, y
                n_fb += n
        return uv.reshape(P.shape[:-1] + (2,)), n_fb

    # ---------------------------------------------------------------- 2D -> 3D
    def unproject(self, uv_Nx2) -> tuple[np.ndarray, np.ndarray]:
        """Rays (origin (..., 3), unit direction (..., 3)) of pixels (..., 2); NaN rows by the module rules."""
        out = self._unproject_core(uv_Nx2)
        return out[0], out[1]

    def _unproject_core(self, uv):
        uv = np.asarray(uv, dtype=np.float64)
        if uv.ndim < 1 or uv.shape[-1] != 2:
            raise ValueError(f"uv must have shape (..., 2), got {uv.shape}")
        flat = uv.reshape(-1, 2)
        n = flat.shape[0]
        origin, direction = np.empty((n, 3)), np.empty((n, 3))
        n_fb = 0
        with np.errstate(all="ignore"):
            for i in range(0, n, cm.CHUNK):
                j = slice(i, i + cm.CHUNK)
                n_fb += cm.inverse(self._k, flat[j], origin[j], direction[j])
        shape = uv.shape[:-1] + (3,)
        return origin.reshape(shape), direction.reshape(shape), n_fb

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every pixel centre: (origin_HxWx3, dir_HxWx3), row index = line."""
        if self.width is None or self.height is None:
            raise ValueError("pixel_rays needs the model's width and height")
        ys, xs = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        return self.unproject(np.stack([xs, ys], axis=-1))

    # ---------------------------------------------------------------- derived models
    def cropped(self, first_sample: int, first_line: int, width: int, height: int) -> "CameraModel":
        """The model of a subframe whose pixel (0, 0) is this model's (first_sample, first_line)."""
        fs, fl = _offset("first_sample", first_sample), _offset("first_line", first_line)
        width, height = _size("width", width), _size("height", height)
        if self.width is not None and fs + width > self.width:
            raise ValueError(f"crop [{fs}, {fs + width}) exceeds width {self.width}")
        if self.height is not None and fl + height > self.height:
            raise ValueError(f"crop [{fl}, {fl + height}) exceeds height {self.height}")
        # x' = x - fs  <=>  H' = H - fs A  (x = p.H / p.A), exact for all three model types
        return dataclasses.replace(self, H=self.H - fs * self.A, V=self.V - fl * self.A, width=width,
                                   height=height)

    def binned(self, factor: int) -> "CameraModel":
        """The model of the image binned factor x factor.

        New pixel i covers old pixels factor*i .. factor*i + factor - 1, so its centre is old
        x = factor * i + (factor - 1) / 2; a partial block at the edge is dropped (size // factor).
        """
        s = _size("factor", factor)
        off = (s - 1) / 2.0
        return dataclasses.replace(
            self, H=(self.H - off * self.A) / s, V=(self.V - off * self.A) / s,
            width=None if self.width is None else self.width // s,
            height=None if self.height is None else self.height // s)

    def stereo_partner(self, baseline_m: float) -> "CameraModel":
        """The right camera of a stereo pair: same orientation, C moved baseline_m along image-right."""
        b = float(baseline_m)
        if not np.isfinite(b):
            raise ValueError(f"baseline_m must be finite, got {baseline_m!r}")
        right = self.H - (self.H @ self.A) / (self.A @ self.A) * self.A  # hs * image x axis
        return dataclasses.replace(self, C=self.C + b * right / np.linalg.norm(right))

    def transformed(self, R_3x3, t_3, frame: str | None = None) -> "CameraModel":
        """The same camera in another frame, p_new = R p_old + t; `frame` names the new frame."""
        R = np.asarray(R_3x3, dtype=np.float64)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"R must be a finite 3x3 matrix, got shape {R.shape}")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) <= 0:
            raise ValueError("R must be a rotation matrix (orthonormal, det +1)")
        t = _vec("t", t_3)
        rot = {n: None if getattr(self, n) is None else R @ getattr(self, n) for n in "AHVO"}
        return dataclasses.replace(self, C=R @ self.C + t, frame=frame, **rot)
