"""Cost map and planner (jtrav.deploy.costmap, jtrav.deploy.planner): the cost formula, the parameter
file's errors, the MAX_GLOBAL_HAZARD fault, an obstacle avoided."""

import json

import numpy as np
import pytest

from jtrav.deploy import costmap, heightmap, planner

PARAMS = costmap.load_params()


def _flat_map(z_fn=None, hazard_fn=None, box=(-5, 25, -10, 10)):
    """A height map filled from dense points of a surface (z down) with an optional hazard per point."""
    hm = heightmap.HeightMap.covering(*box, cell_m=PARAMS.heightmap_cell_m)
    xs = np.arange(box[0], box[1], 0.03)
    ys = np.arange(box[2], box[3], 0.03)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = np.zeros_like(X) if z_fn is None else z_fn(X, Y)
    H = None if hazard_fn is None else hazard_fn(X, Y).ravel()
    hm.add_points(np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1), H)
    return hm


def test_hazard_cost_formula_and_limits():
    p = PARAMS.replace(avg_hazard_cost_threshold=0.1, avg_hazard_cost_weight=20.0, max_global_avg_hazard=0.45)
    h = np.array([0.0, 0.1, 0.15, 0.3, 0.45, 0.5])
    assert np.allclose(costmap.hazard_cost(h, p), [0.0, 0.0, 1.0, 4.0, 7.0, 8.0])
    zeros = np.zeros_like(h)
    cost, untrav, glob = costmap.costs(zeros, zeros, zeros, h, np.ones_like(h, bool), p)
    assert np.allclose(cost, costmap.hazard_cost(h, p))
    assert glob.tolist() == [False] * 5 + [True] and untrav.tolist() == glob.tolist()
    # each geometric limit makes a cell untraversable on its own, and the cost grows with each term
    for k, (t, r, s) in enumerate(((p.max_tilt_deg + 1, 0, 0), (0, p.max_roughness_m * 1.1, 0), (0, 0, p.max_step_m + 0.01))):
        c, u, g = costmap.costs(np.array([t]), np.array([r]), np.array([s]), np.array([0.0]), np.array([True]), p)
        assert u[0] and not g[0] and c[0] > 1.0
    # unknown geometry costs unknown_cell_cost and is never untraversable on geometry
    c, u, _ = costmap.costs(np.array([np.nan]), np.array([np.nan]), np.array([np.nan]), np.array([p.unknown_avg_hazard]),
                            np.array([False]), p)
    assert c[0] == pytest.approx(p.unknown_cell_cost + costmap.hazard_cost(p.unknown_avg_hazard, p)) and not u[0]


def test_cost_map_averages_the_hazard_of_the_footprint_and_fills_unseen_cells():
    hm = _flat_map(hazard_fn=lambda X, Y: np.where(X < 10, 0.3, 0.1), box=(0, 20, 0, 8))
    cm = costmap.terrain_analysis(hm, PARAMS)
    xc = cm.origin_xy[0] + np.arange(cm.shape[0]) * cm.cell_m
    assert np.allclose(cm.avg_hazard[xc < 10 - PARAMS.footprint_m], 0.3)
    assert np.allclose(cm.avg_hazard[(xc > 10 + PARAMS.footprint_m) & (xc < 19)], 0.1)
    empty = heightmap.HeightMap.covering(0, 20, 0, 8, cell_m=PARAMS.heightmap_cell_m)
    assert np.all(costmap.terrain_analysis(empty, PARAMS).avg_hazard == PARAMS.unknown_avg_hazard)


def test_parameter_file_errors_name_the_file_and_the_key(tmp_path):
    good = json.loads(costmap.PARAMS_FILE.read_text())
    f = tmp_path / "p.json"
    for change, pattern in (({"avg_hazard_cost_weight": "high"}, "'avg_hazard_cost_weight' must be a finite number"),
                            ({"max_step_m": -1}, "'max_step_m' must be > 0"),
                            ({"max_global_hazard": 0.4}, "unknown key 'max_global_hazard'"),
                            ({"costmap_cell_m": 0.45}, "whole multiple")):
        f.write_text(json.dumps({**good, **change}))
        with pytest.raises(ValueError, match=pattern) as err:
            costmap.load_params(f)
        assert str(f) in str(err.value)
    d = dict(good)
    del d["max_tilt_deg"]
    f.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="'max_tilt_deg' is missing"):
        costmap.load_params(f)
    f.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        costmap.load_params(f)


def test_planner_drives_around_an_obstacle():
    box = lambda X, Y: np.where((np.abs(X - 8) < 1.0) & (np.abs(Y) < 1.5), -0.5, 0.0)   # noqa: E731  a 0.5 m block
    hm = _flat_map(z_fn=box)
    cm = costmap.terrain_analysis(hm, PARAMS)
    tree = planner.build_tree(PARAMS)
    assert tree.n_paths == 14 * 11 * 11
    x, y, yaw = 0.0, 0.0, 0.0
    visited = []
    for _ in range(25):
        out = planner.plan(tree, (x, y, yaw), hm, cm, (16.0, 0.0), PARAMS)
        k = int(np.searchsorted(tree.s_S, PARAMS.drive_step_m))
        x, y, yaw = out["site"][min(k, len(out["site"]) - 1)]
        visited.append((x, y))
        if np.hypot(16.0 - x, y) < 1.0:
            break
    v = np.array(visited)
    assert np.hypot(16.0 - v[-1, 0], v[-1, 1]) < 1.0
    # the rover's centre never comes within half its width of the block
    dx = np.maximum(np.abs(v[:, 0] - 8) - 1.0, 0)
    dy = np.maximum(np.abs(v[:, 1]) - 1.5, 0)
    assert np.hypot(dx, dy).min() > 1.0
    # without the block the straight line is taken
    out = planner.plan(tree, (0.0, 0.0, 0.0), _flat_map(), costmap.terrain_analysis(_flat_map(), PARAMS), (16.0, 0.0), PARAMS)
    assert np.abs(out["site"][:, 1]).max() < 0.05


def test_max_global_hazard_fault():
    """A band of average hazard above max_global_avg_hazard across a 6 m wide corridor: the rover drives up
    to it, looks along it and, once no path can make drive_step_m without entering it, the planner raises
    the fault."""
    wall = lambda X, Y: np.where(np.abs(X - 5.0) < 1.0, 0.9, 0.0)     # noqa: E731
    hm = _flat_map(hazard_fn=wall, box=(-5, 25, -3, 3))
    cm = costmap.terrain_analysis(hm, PARAMS)
    assert cm.global_hazard.any()
    tree = planner.build_tree(PARAMS)
    x, y, yaw = 0.0, 0.0, 0.0
    with pytest.raises(planner.PlannerFault) as err:
        for _ in range(15):
            out = planner.plan(tree, (x, y, yaw), hm, cm, (16.0, 0.0), PARAMS)
            k = int(np.searchsorted(tree.s_S, PARAMS.drive_step_m))
            x, y, yaw = out["site"][min(k, len(out["site"]) - 1)]
    assert err.value.code == "MAX_GLOBAL_HAZARD"
    xc = cm.origin_xy[0] + np.arange(cm.shape[0]) * cm.cell_m
    assert x < xc[cm.global_hazard.any(1)].min()                     # it stopped before the band's cells
    # the same band below max_global_avg_hazard only costs: the rover crosses it
    soft = _flat_map(hazard_fn=lambda X, Y: np.where(np.abs(X - 5.0) < 1.0, 0.3, 0.0))
    cm = costmap.terrain_analysis(soft, PARAMS)
    x, y, yaw = 0.0, 0.0, 0.0
    for _ in range(12):
        out = planner.plan(tree, (x, y, yaw), soft, cm, (16.0, 0.0), PARAMS)
        k = int(np.searchsorted(tree.s_S, PARAMS.drive_step_m))
        x, y, yaw = out["site"][min(k, len(out["site"]) - 1)]
    assert x > 7.0


def _wedge_map(yaw_deg, hazard_fn, hm=None, box=(-8, 20, -14, 14)):
    """Flat ground seen as a NavCam sees it: a +-45 deg wedge from 1 to 7 m about yaw_deg, plus the
    ground under the rover (r < 1.5 m); hazard per point from hazard_fn."""
    hm = hm or heightmap.HeightMap.covering(*box, cell_m=PARAMS.heightmap_cell_m)
    X, Y = np.meshgrid(np.arange(box[0], box[1], 0.03), np.arange(box[2], box[3], 0.03), indexing="ij")
    r, a = np.hypot(X, Y), (np.degrees(np.arctan2(Y, X)) - yaw_deg + 180) % 360 - 180
    seen = ((r < 7) & (r > 1.0) & (np.abs(a) < 45)) | (r <= 1.5)
    hm.add_points(np.stack([X[seen], Y[seen], np.zeros(seen.sum())], 1), hazard_fn(X, Y)[seen])
    return hm


def test_a_fault_on_unseen_ground_offers_a_look_around():
    """Sand above max_global_avg_hazard fills the view ahead; the best path turns 90 deg onto ground the
    cameras have not seen, so ACE cannot pass its committed metre. The fault says which way to look;
    with that view added, the same plan passes, turning that way."""
    sand = lambda X, Y: np.where((X > 1.2) & (X < 7) & (np.abs(Y) < 5), 0.9, 0.0)     # noqa: E731
    hm = _wedge_map(0.0, sand)
    tree = planner.build_tree(PARAMS)
    with pytest.raises(planner.PlannerFault) as err:
        planner.plan(tree, (0.0, 0.0, 0.0), hm, costmap.terrain_analysis(hm, PARAMS), (12.0, 0.0), PARAMS)
    assert "unknown terrain" in str(err.value) and err.value.look_turn is not None
    assert abs(np.degrees(err.value.look_turn)) == 90.0
    hm = _wedge_map(np.degrees(err.value.look_turn), sand, hm)
    out = planner.plan(tree, (0.0, 0.0, 0.0), hm, costmap.terrain_analysis(hm, PARAMS), (12.0, 0.0), PARAMS)
    assert out["turn"] == err.value.look_turn
