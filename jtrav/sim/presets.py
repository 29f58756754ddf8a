"""Presets of the synthetic world: `get_config(preset)` -> ml_collections.ConfigDict.

`ci` is a few seconds in all, `default` is the main job's world (~2-3 min on 2 cores), `full` is
paper scale (~500 sols, ~43,000 stereo pairs). Every sourced number is cited to its primary source in
docs/sim.md; the rest are modelling choices, marked there as approximations.
"""

import ml_collections

PRESETS = ("ci", "default", "full")

# The size each preset's frames are resized to for the encoder (H, W), a multiple of its 14-px
# patches close to the native NavCam size: ci 120 x 160 -> 112 x 154 (8 x 11 patches), default
# 240 x 320 -> 238 x 322 (17 x 23). The main job, the sweep and the tests' ci features use it.
FEATURES_IMAGE_SIZE = {"ci": (112, 154), "default": (238, 322)}

from jtrav.sim.classes import CLASS_INDEX, CLASSES  # noqa: F401  (index -> name; one record per class there)

# Regions: log-odds biases of each class (softmax over smooth random fields), large-scale tilt
# (deg), low-frequency relief amplitude (m) and rock cover k (Golombek & Rapp). Regions mix the
# same classes differently, so a split by region is a domain shift, not a new world.
REGIONS = {
    "crater_floor": dict(
        bias=dict(bedrock=0.6, layered_bedrock=-1.5, regolith=1.0, gravel=0.6, sand=0.2, ripples=-0.6, dune=-3.0),
        tilt_deg=(0.5, 3.0), relief_m=0.15, rock_cover=0.05, ripple_wavelength_m=(1.0, 3.0), ripple_height_m=(0.03, 0.10),
        dune_height_m=(0.4, 0.8)),
    "ripple_field": dict(
        bias=dict(bedrock=-0.8, layered_bedrock=-3.0, regolith=0.4, gravel=-0.2, sand=0.6, ripples=1.4, dune=0.0),
        tilt_deg=(0.5, 3.0), relief_m=0.15, rock_cover=0.02, ripple_wavelength_m=(1.0, 5.0), ripple_height_m=(0.08, 0.20),
        dune_height_m=(0.6, 1.4)),
    "delta_front": dict(
        bias=dict(bedrock=0.5, layered_bedrock=1.1, regolith=0.2, gravel=0.8, sand=-0.4, ripples=-1.2, dune=-3.0),
        tilt_deg=(3.0, 8.0), relief_m=0.4, rock_cover=0.15, ripple_wavelength_m=(1.0, 3.0), ripple_height_m=(0.03, 0.10),
        dune_height_m=(0.4, 0.8)),
    "rim_slopes": dict(
        bias=dict(bedrock=0.4, layered_bedrock=0.0, regolith=0.6, gravel=0.2, sand=0.8, ripples=-0.6, dune=-0.8),
        tilt_deg=(9.0, 18.0), relief_m=0.3, rock_cover=0.08, ripple_wavelength_m=(1.0, 3.0), ripple_height_m=(0.03, 0.10),
        dune_height_m=(0.5, 1.0)),
}

# Route policies per region (planner.ROUTES), drawn once per sol: probabilities, an approximation of
# how often operators take each kind of drive there. Slopes are climbed where there are slopes.
ROUTE_PROBABILITIES = {
    "crater_floor": dict(avoid_sand=0.35, direct=0.35, cross_ripples=0.3),
    "ripple_field": dict(avoid_sand=0.25, direct=0.15, cross_ripples=0.6),
    "delta_front": dict(avoid_sand=0.3, direct=0.3, cross_ripples=0.2, climb_sandy_slope=0.2),
    "rim_slopes": dict(avoid_sand=0.2, direct=0.2, climb_sandy_slope=0.6),
}


def _base() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.preset = ""
    c.n_sols = 3
    c.regions = ["crater_floor", "ripple_field", "delta_front"]
    c.splits = dict(train=0.6, calibration=0.2, test=0.2)   # by sol, stratified over regions (input_pipeline/splits.py)
    c.routes = {r: dict(p) for r, p in ROUTE_PROBABILITIES.items()}
    c.sol_length_m = (5.0, 8.0)          # planned drive length per sol (straight-line goal distance)

    c.grid = ml_collections.ConfigDict(dict(
        cell_m=0.05,          # height-map cell
        back_m=4.0,           # map extent behind the start
        ahead_m=8.0,          # beyond the goal: what the last frames look at
        side_m=7.0,           # each side of the straight start-goal line
        coarse_m=0.25,        # grid of the low-frequency fields
        heading_jitter_deg=25.0,  # drives head N, E, S or W give or take this (the grid is axis-aligned)
    ))
    c.rocks = ml_collections.ConfigDict(dict(
        d_min_m=0.10, d_max_m=1.5,     # listed rocks; smaller stones are gravel roughness
        height_ratio=(0.45, 0.1),      # rock height / D ~ N(mean, sd): ~0.5 D, no primary source (docs/sim.md)
        belly_limit_m=0.25,            # rocks taller than this may not pass under the belly
    ))
    c.camera = ml_collections.ConfigDict(dict(
        bin=32,                 # binning of the 5120 x 3840 NavCam field
        pitch_deg=28.0,         # mast elevation below the horizon for drive imaging
        baseline_m=0.4244,      # derived from JPL's NavCam models (m2020-urdf-models)
        bits=8,                 # 8 -> 8-bit PNG; 12 -> 12-bit values in a 16-bit PNG
    ))
    c.render = ml_collections.ConfigDict(dict(
        t_near_m=0.3, t_far_m=80.0,
        step_floor_px=1.0,      # smallest march step, in pixel footprints at the current range ...
        far_m=15.0,             # ... growing as range / far_m beyond far_m (detail there is sub-pixel)
        tile_m=0.5,             # tiles of the local slope bound of the safe march step
        max_iter=160, refine_iter=6,
        read_noise=1.5, full_well=4000.0, exposure_target=0.72,   # in DN of a 12-bit sensor
    ))
    c.drive = ml_collections.ConfigDict(dict(
        wheel_speed_mps=0.042,  # maximum wheel speed 4.2 cm/s (JPL Robotics, Mars 2020 Mobility)
        stop_s=4.0,             # stop at each imaging position
        frame_spacing_m=1.0,    # one stereo pair per metre of wheel odometry
        telemetry_hz=8.0,
        path_step_m=0.04,       # arc-length resolution of the physics
        slip_limit=0.5,         # fault protection: the drive ends after a segment above this
        vo_sigma_m=0.004,       # visual-odometry error per axis per segment (approximation)
    ))
    c.planner = ml_collections.ConfigDict(dict(
        lookahead_m=4.5, advance_m=0.5, n_arcs=15, max_curvature=0.35,
        wheel_margin_m=0.10,     # clearance kept between a wheel edge and a rock
        slope_cost_deg=12.0, max_tilt_deg=25.0,
    ))
    return c


def get_config(preset: str = "default") -> ml_collections.ConfigDict:
    """The configuration of a preset: 'ci', 'default' or 'full'."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {PRESETS}")
    c = _base()
    c.preset = preset
    if preset == "ci":
        pass
    elif preset == "default":
        c.n_sols = 40                          # 10 per region: every split draws from every region
        c.regions = ["crater_floor", "ripple_field", "delta_front", "rim_slopes"]
        c.sol_length_m = (18.0, 26.0)
        c.splits = dict(train=0.55, calibration=0.15, test=0.3)   # test sized in high-slip intervals (docs/sim.md)
        c.grid.cell_m = 0.04
        c.grid.ahead_m = 14.0
        c.grid.side_m = 12.0
        c.camera.bin = 16
    elif preset == "full":
        c.n_sols = 500
        c.regions = ["crater_floor", "ripple_field", "delta_front", "rim_slopes"]
        c.sol_length_m = (70.0, 95.0)       # ~45 km over 500 sols, one pair per metre
        c.grid.cell_m = 0.025
        c.grid.ahead_m = 18.0
        c.grid.side_m = 12.0
        c.grid.heading_jitter_deg = 10.0     # keeps a 90 m drive's axis-aligned map near 8 M cells
        c.rocks.d_min_m = 0.06
        c.camera.bin = 4            # 1280 x 960, the 4x4-binned full-field NavCam product
        c.camera.bits = 12
        c.render.step_floor_px = 2.0
    c.lock()
    return c
