"""Generated bad input (Hypothesis): every number a command's flag takes outside its bounds,
every config override of the wrong type or range, every bad value placed anywhere in the
rasterizer's inputs gets exit 2 (or a ValueError) with one line naming what was wrong, and
nothing is written."""

import math
import re
from pathlib import Path

import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from qsgf import rasterize  # noqa: E402
from qsgf.cli import COMMAND_BOUNDS, FLAG_BOUNDS, main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
# (command argv, a flag it takes): each flag of FLAG_BOUNDS on a command that has it.
FLAGS = [
    (["demo"], "size"),
    (["demo"], "views"),
    (["demo"], "steps"),
    (["demo"], "threads"),
    (["collect", "--out", "OUT/c.h5"], "episodes"),
    (["collect", "--out", "OUT/c.h5"], "steps"),
    (["collect", "--out", "OUT/c.h5"], "size"),
    (["collect", "--out", "OUT/c.h5"], "views"),
    (["collect", "--out", "OUT/c.h5"], "seed"),
    (["collect", "--out", "OUT/c.h5"], "workers"),
    (["collect", "--out", "OUT/c.h5"], "replays"),
    (["collect", "--out", "OUT/c.h5"], "noise"),
    (["collect", "--out", "OUT/c.h5"], "recoveries"),
    (["semantics", "OUT/none.h5"], "epochs"),
    (["semantics", "OUT/none.h5"], "lr"),
    (["semantics", "OUT/none.h5"], "sam_points_per_side"),
    (["eval", "OUT/seed_0"], "episodes"),
    (["eval", "OUT/seed_0"], "seed"),
    (["eval", "OUT/seed_0"], "video_episodes"),
    (["probe", "OUT/model.pt", "OUT/none.h5"], "holdout"),
]


def outside(command: str, name: str):
    least, most = COMMAND_BOUNDS.get((command, name), FLAG_BOUNDS[name])
    if isinstance(least, int) and isinstance(most, int):
        return st.one_of(st.integers(max_value=least - 1), st.integers(min_value=most + 1))
    return st.one_of(
        st.floats(max_value=least, exclude_max=True, allow_nan=False),
        st.floats(min_value=most, exclude_min=True, allow_nan=False),
        st.just(math.nan),
    )


@pytest.mark.parametrize("argv, name", FLAGS, ids=[f"{a[0]}-{n}" for a, n in FLAGS])
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_flag_outside_its_bounds_gets_one_line_and_nothing_is_written(tmp_path, capsys, argv, name, data):
    value = data.draw(outside(argv[0], name))
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    shown = repr(value) if isinstance(value, float) else str(value)
    args = [a.replace("OUT", str(out)) for a in argv] + [f"--{name.replace('_', '-')}={shown}"]  # "=": a negative value is no flag
    capsys.readouterr()  # the examples share the fixture
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert re.match(rf"qsgf {argv[0]}: --{name.replace('_', '-')} must be between .* got ", err) and "\n" not in err, err
    assert not any(out.iterdir())


# Config overrides: (config, key, a strategy of bad values).
RL = str(ROOT / "configs" / "rl-quickstart.toml")
OVERRIDES = [
    ("bcq.steps", st.integers(max_value=0)),
    ("eval.episodes", st.integers(max_value=0)),
    ("eval.every", st.integers(max_value=0)),
    ("env.size", st.one_of(st.integers(max_value=7), st.integers(min_value=2049))),
    ("threads", st.integers(max_value=-1)),
    ("workers", st.integers(max_value=0)),
    ("bcq.steps", st.text(alphabet="abcxyz", min_size=1, max_size=5).map(lambda t: f'"{t}"')),
    ("bcq.steps", st.floats(min_value=0.1, max_value=1e6).filter(lambda v: not float(v).is_integer()).map(repr)),
]


@pytest.mark.parametrize("key, values", OVERRIDES, ids=[f"{k}-{i}" for i, (k, _) in enumerate(OVERRIDES)])
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_bad_config_override_gets_one_line_naming_the_key(tmp_path, capsys, key, values, data):
    value = data.draw(values)
    out = tmp_path / "rl"
    capsys.readouterr()  # the examples share the fixture
    assert main(["train-rl", RL, "--set", f"{key}={value}", "--set", f"out={out}"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"qsgf train-rl: {key} must be") and "\n" not in err, err
    assert not out.exists()


def _scene(n: int):
    return dict(
        means=torch.rand(1, n, 3) + torch.tensor([0, 0, 2.0]),
        quats=torch.rand(1, n, 4) + 0.1,
        scales=torch.rand(1, n, 3) * 0.1 + 0.01,
        opacities=torch.rand(1, n) * 0.9,
        features=torch.rand(1, n, 3),
        viewmats=torch.eye(4)[None].clone(),
        Ks=torch.tensor([[[10.0, 0, 5], [0, 10, 5], [0, 0, 1]]]),
        width=10,
        height=8,
    )


BAD_VALUES = {
    "means": st.sampled_from([math.nan, math.inf, -math.inf]),
    "quats": st.sampled_from([math.nan, math.inf]),
    "scales": st.one_of(st.floats(max_value=-0.0009765625, width=32), st.sampled_from([math.nan, math.inf])),
    "opacities": st.one_of(st.floats(max_value=-0.0009765625, width=32), st.floats(min_value=1.0009765625, width=32), st.just(math.nan)),
    "features": st.sampled_from([math.nan, math.inf]),
}


@pytest.mark.parametrize("name", sorted(BAD_VALUES))
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_a_bad_value_anywhere_in_the_rasterizers_input_is_named(name, data):
    n = data.draw(st.integers(min_value=1, max_value=300))
    scene = _scene(n)
    tensor = scene[name]
    flat = tensor.view(-1)
    flat[data.draw(st.integers(min_value=0, max_value=flat.numel() - 1))] = data.draw(BAD_VALUES[name])
    with pytest.raises(ValueError, match=name) as err:
        rasterize(**scene)
    assert "\n" not in str(err.value)
