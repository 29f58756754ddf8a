from types import SimpleNamespace as S

import pytest

from input_pipeline import features, splits


def _world(n_per_region, regions=("crater_floor", "ripple_field", "delta_front", "rim_slopes")):
    return [S(name=f"sol_{i:04d}", region=regions[i % len(regions)], split=None) for i in range(n_per_region * len(regions))]


def test_every_region_reaches_every_split():
    sols = _world(6)
    a = splits.assign_splits(sols, seed=0)
    assert a == splits.assign_splits(sols, seed=0)
    per = {}
    for s in sols:
        per.setdefault(s.region, []).append(a[s.name])
    for region, got in per.items():
        assert sorted(set(got)) == ["calib", "test", "train"], region      # a plain permutation fails this often
    values = list(a.values())
    assert values.count("test") == round(0.2 * len(sols)) and values.count("calib") == round(0.2 * len(sols))


def test_stratified_over_many_seeds():
    sols = _world(5)          # 20 sols: 4 test, 4 calib; one per region each
    for seed in range(30):
        a = splits.assign_splits(sols, seed=seed)
        for split in ("test", "calib"):
            assert sorted(s.region for s in sols if a[s.name] == split) == sorted({s.region for s in sols}), (seed, split)
    assert len({tuple(sorted(splits.assign_splits(sols, seed=k).items())) for k in range(5)}) > 1     # the seed matters


def test_holdout_region_is_all_of_test():
    sols = _world(5)
    a = splits.assign_splits(sols, seed=3, holdout_region="rim_slopes")
    assert {s.name for s in sols if a[s.name] == "test"} == {s.name for s in sols if s.region == "rim_slopes"}
    assert "calib" in a.values() and "train" in a.values()
    # it overrides manifest splits
    marked = [S(name=s.name, region=s.region, split="test") for s in sols]
    assert splits.assign_splits(marked, seed=3, holdout_region="rim_slopes") == a
    with pytest.raises(ValueError, match="dune_sea"):
        splits.assign_splits(sols, seed=0, holdout_region="dune_sea")


def test_manifest_splits_are_kept_and_checked():
    sols = [S(name="a", region="r", split="calibration"), S(name="b", region="r", split="test"),
            S(name="c", region="r", split=None)]
    a = splits.assign_splits(sols, seed=0)
    assert a["a"] == "calib" and a["b"] == "test" and a["c"] in splits.SPLITS
    with pytest.raises(ValueError, match="s0"):
        splits.assign_splits([S(name="s0", region="r", split="holdout")], seed=0)
    assert splits.assign_splits([dict(name="x", region="r", split=None)], seed=0) == {"x": "train"}


def test_features_delegates_to_the_one_policy():
    sols = _world(3)
    assert features.assign_splits(sols, seed=4) == splits.assign_splits(sols, seed=4)
    assert features.assign_splits(sols, seed=4, holdout_region="delta_front") == splits.assign_splits(
        sols, seed=4, holdout_region="delta_front")


def test_simulator_manifest_uses_the_policy():
    from jtrav.sim.presets import get_config
    from jtrav.sim.run import assign_sols

    cfg = get_config("default")
    plan = assign_sols(cfg, 0)
    want = splits.assign_splits([dict(name=n, region=r, split=None) for _, n, r, _ in plan], seed=0,
                                fractions=cfg.splits)
    assert {n: splits.canonical(s, where=n) for _, n, _, s in plan} == want
    regions = {r for _, _, r, _ in plan}
    for split in ("calibration", "test"):          # stratified: as many regions as the split has sols, up to all
        got = [r for _, _, r, s in plan if s == split]
        assert len(set(got)) == min(len(got), len(regions)), split
    held = assign_sols(cfg, 0, holdout_region="ripple_field")
    assert all((s == "test") == (r == "ripple_field") for _, _, r, s in held)
