"""`--config.KEY=VALUE` overrides: each field keeps its type, and a bad value names the key, the value
and the type expected (never a parser's internals)."""

import ml_collections
import pytest

from jtrav.configs import apply_overrides, load_config
from jtrav.errors import ConfigError, UsageError


def _config():
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.name = "run"
    c.debug = False
    c.optional = None
    c.stage1 = dict(lr=1e-3, steps=400, quantiles=(0.1, 0.5, 0.9), grid=(16, 16), splits=["train", "calib"])
    c.lock()
    return c


@pytest.mark.parametrize("arg, key, want", [
    ("--config.seed=7", "seed", 7),
    ("--config.seed=-3", "seed", -3),
    ("--config.stage1.lr=2e-4", "stage1.lr", 2e-4),
    ("--config.stage1.lr=1", "stage1.lr", 1.0),
    ("--config.stage1.lr=inf", "stage1.lr", float("inf")),
    ("--config.debug=true", "debug", True),
    ("--config.debug=No", "debug", False),
    ("--config.name=abc", "name", "abc"),
    ("--config.name=1.5", "name", "1.5"),
    ("--config.stage1.quantiles=(0.05, 0.5, 0.95)", "stage1.quantiles", (0.05, 0.5, 0.95)),
    ("--config.stage1.quantiles=[0, 1]", "stage1.quantiles", (0.0, 1.0)),
    ("--config.stage1.grid=(3, 5)", "stage1.grid", (3, 5)),
    ("--config.stage1.grid=3,5", "stage1.grid", (3, 5)),
    ("--config.stage1.splits=train,test", "stage1.splits", ["train", "test"]),
    ("--config.stage1.splits=['a']", "stage1.splits", ["a"]),
    ("--config.optional=3", "optional", 3),
    ("--config.optional=somewhere", "optional", "somewhere"),
])
def test_values_keep_the_field_type(arg, key, want):
    c = apply_overrides(_config(), [arg])
    got = c
    for k in key.split("."):
        got = got[k]
    assert got == want and type(got) is type(want), (arg, got)


def test_space_separated_form():
    c = apply_overrides(_config(), ["--config.stage1.steps", "12", "--config.name", "x"])
    assert c.stage1.steps == 12 and c.name == "x"


@pytest.mark.parametrize("arg, message", [
    ("--config.stage1.lr=abc", "--config.stage1.lr=abc: expected a float, got 'abc'"),
    ("--config.stage1.lr=nan", "--config.stage1.lr=nan: expected a float, got 'nan'"),
    ("--config.stage1.steps=1.5", "--config.stage1.steps=1.5: expected an int, got '1.5'"),
    ("--config.stage1.steps=many", "--config.stage1.steps=many: expected an int, got 'many'"),
    ("--config.debug=maybe", "--config.debug=maybe: expected a boolean (true/false), got 'maybe'"),
    ("--config.seed=True", "--config.seed=True: expected an int, got 'True'"),
    ("--config.stage1.grid=abc", "--config.stage1.grid=abc: expected a tuple such as (16, 16), got 'abc'"),
    ("--config.stage1.grid=(1.5, 2)",
     "--config.stage1.grid=(1.5, 2): expected a tuple such as (16, 16) (int elements), got '(1.5, 2)'"),
    ("--config.stage1.quantiles=0.5",
     "--config.stage1.quantiles=0.5: expected a tuple such as (0.1, 0.5, 0.9), got '0.5'"),
    ("--config.stage1.splits=[1, 2]",
     "--config.stage1.splits=[1, 2]: expected a list such as ['train', 'calib'] (str elements), got '[1, 2]'"),
])
def test_bad_values_name_key_value_and_type(arg, message):
    with pytest.raises(ConfigError) as e:
        apply_overrides(_config(), [arg])
    assert str(e.value) == message
    assert isinstance(e.value, ValueError) and isinstance(e.value, UsageError)


def test_a_group_is_not_a_value():
    with pytest.raises(ConfigError, match=r"--config.stage1=3: this is a group of fields \(grid, lr, "):
        apply_overrides(_config(), ["--config.stage1=3"])


def test_unknown_keys():
    with pytest.raises(KeyError) as e:
        apply_overrides(_config(), ["--config.stage1.lrr=1"])
    assert str(e.value) == "--config.stage1.lrr: the config has no field 'lrr' (did you mean 'lr'?)"
    assert isinstance(e.value, UsageError)
    with pytest.raises(KeyError, match=r"no field 'zzz' \(its fields: debug, name, optional, seed, stage1\)"):
        apply_overrides(_config(), ["--config.zzz.q=1"])
    with pytest.raises(KeyError, match="--config.seed.x: seed is a value, not a group of fields"):
        apply_overrides(_config(), ["--config.seed.x=1"])


def test_a_renamed_key_names_its_new_name():
    with pytest.raises(KeyError, match=r"--config.stage1.gamma: renamed to --config.stage1.mm_logit_scale"):
        apply_overrides(_config(), ["--config.stage1.gamma=10"])


def test_malformed_arguments():
    with pytest.raises(ConfigError, match="unrecognised argument '--steps=3'"):
        apply_overrides(_config(), ["--steps=3"])
    with pytest.raises(ConfigError, match="--config.seed: missing value"):
        apply_overrides(_config(), ["--config.seed"])


def test_nothing_is_applied_when_one_override_is_bad():
    c = _config()
    for bad in ("--config.nope", "--config.stage1.lr=abc", "--config.nope=1"):
        with pytest.raises(ConfigError):
            apply_overrides(c, ["--config.seed=5", bad])
        assert c.seed == 0


def test_config_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="--config nope.py: no config file nope.py") as e:
        load_config("nope.py")
    assert isinstance(e.value, UsageError)
    f = tmp_path / "exp.py"
    f.write_text("import ml_collections\n\n"
                 "def get_config(arg=None):\n"
                 "    if arg not in (None, 'small'):\n"
                 "        raise ValueError(f'unknown argument {arg!r}')\n"
                 "    return ml_collections.ConfigDict(dict(size=1 if arg else 2))\n")
    assert load_config(f"{f}:small").size == 1
    with pytest.raises(ConfigError, match=r":big: unknown argument 'big'"):
        load_config(f"{f}:big")
    (tmp_path / "empty.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="must define get_config"):
        load_config(str(tmp_path / "empty.py"))
    (tmp_path / "notes.txt").write_text("get_config = 1\n")
    with pytest.raises(ConfigError, match="notes.txt: expected a Python file"):
        load_config(str(tmp_path / "notes.txt"))
    (tmp_path / "broken.py").write_text("def get_config(arg=None):\n    return (\n")
    with pytest.raises(ConfigError, match=r"broken.py:2: "):
        load_config(str(tmp_path / "broken.py"))
