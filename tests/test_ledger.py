"""The results ledger: lines appended once per run identity and seed, tables built from the
lines alone (mean ± std over seeds, checked against numbers computed by hand), and the tables
committed in README.md and docs/RESULTS.md are what the committed ledger gives."""

import json
from pathlib import Path

import pytest

from qsgf.experiments import ledger

ROOT = Path(__file__).resolve().parents[1]


def line(task="robosuite:Lift", method="lowdim", algorithm="bcq", seed=0, rate=1.0, experiment="lowdim", sha="a" * 64):
    return {
        "task": task,
        "method": method,
        "variant": {"experiment": experiment, "cell": "x"},
        "algorithm": algorithm,
        "seed": seed,
        "success_rate": rate,
        "episodes": 50,
        "horizon": 400,
        "reset_seeds": [2**31 + seed * 100_000 + e for e in range(50)],
        "gradient_steps": 10_000,
        "commit": "abc1234",
        "config_sha256": sha,
        "wall_s": {"rl_seed": 60.0},
        "machine": {"cores": 2, "cpu": "test", "torch": "2.15.0"},
        "date": f"2026-12-2{seed}T10:00:00+00:00",
    }


def test_a_seed_is_appended_once_and_a_broken_line_is_named(tmp_path):
    path = tmp_path / "ledger.jsonl"
    assert ledger.append(line(seed=0), path) and ledger.append(line(seed=1), path)
    assert not ledger.append(line(seed=0, rate=0.5), path)  # the same run and seed: kept as first written
    assert [r["success_rate"] for r in ledger.read(path)] == [1.0, 1.0]
    assert ledger.append(line(seed=0, rate=0.5, sha="b" * 64), path)  # another run identity
    with pytest.raises(ValueError, match="lacks"):
        ledger.append({"task": "t"}, path)
    path.write_text(path.read_text() + "{not json\n")
    with pytest.raises(ValueError, match=r"line 4"):
        ledger.read(path)


def test_a_table_is_the_mean_and_spread_of_the_selected_lines():
    lines = [
        line(seed=0, rate=0.94),
        line(seed=1, rate=1.00),
        line(seed=2, rate=0.98),
        line(task="robosuite:Can", seed=0, rate=0.5),
        line(method="qgfs", seed=0, rate=0.2),
        line(method="qgfs", seed=1, rate=0.4),
        line(seed=0, rate=0.0, experiment="other"),
    ]
    text = ledger.table(lines, {"experiment": "lowdim", "algorithm": "bcq"})
    rows = [r for r in text.splitlines() if r.startswith("| robosuite")]
    # mean of 0.94, 1.00, 0.98 = 0.9733; population std = 0.0249
    assert rows[0] == "| robosuite:Lift | bcq | 0.97 ± 0.02 (3 × 50) | 0.30 ± 0.10 (2 × 50) |"
    assert rows[1] == "| robosuite:Can | bcq | 0.50 ± 0.00 (1 × 50) | - |"
    assert "6 ledger line(s), commits abc1234, 2026-12-20 to 2026-12-22" in text
    assert ledger.table(lines, {"experiment": "none"}) == "No ledger line matches this table yet.\n"


def test_a_cost_table_is_each_stages_median_and_a_cells_total():
    """Minutes by stage, the median over a row's lines (computed by hand here); a cell's total
    is its stages and 3 seeds one after another, only where every stage it needs is there; the
    first lines' name of the seed's time ("seed") reads as rl_seed."""
    chain = {"views": 120.0, "semantics": 60.0, "rl_data": 300.0, "pretrain": 1200.0, "probe": 90.0}
    qgfs = [line(task="robosuite:Can", method="qgfs", seed=s, sha="q" * 64) for s in range(3)]
    for entry, seed_s in zip(qgfs, (600.0, 930.0, 1500.0)):
        entry["wall_s"] = {**chain, "rl_seed": seed_s}
    old = line(task="robosuite:Can", seed=0)
    old["wall_s"] = {"seed": 240.0, "final_evaluation": 30.0}
    lowdim = [line(task="robosuite:Can", seed=s, sha="l" * 64) for s in (1, 2)]
    for entry, seed_s in zip(lowdim, (120.0, 360.0)):
        entry["wall_s"] = {"rl_data": 300.0, "rl_seed": seed_s}
    text = ledger.table([*qgfs, old, *lowdim], {"task": "robosuite:Can", "shows": "cost"})
    rows = [r for r in text.splitlines() if r.startswith("| ")]
    assert rows[0] == "| task | method | algorithm | views | semantics | rl_data | pretrain | probe | rl_seed | cell (3 seeds) |"
    # qgfs: stages 1770 s, median seed 930 s -> (1770 + 2790) / 60 = 76 min
    assert rows[1] == "| robosuite:Can | qgfs | bcq | 2.0 | 1.0 | 5.0 | 20.0 | 1.5 | 15.5 | 76 |"
    # lowdim: the median of 240, 120 and 360 s is 4 min; rl_data from the lines that have it; 5 + 3 x 4 = 17 min
    assert rows[2] == "| robosuite:Can | lowdim | bcq | - | - | 5.0 | - | - | 4.0 | 17 |"
    qgfs[0]["wall_s"].pop("views")
    for entry in qgfs[1:]:
        entry["wall_s"].pop("views")
    assert "| robosuite:Can | qgfs | bcq | 1.0 | 5.0 | 20.0 | 1.5 | 15.5 | - |" in ledger.table(qgfs, {"shows": "cost"})
    with pytest.raises(ValueError, match="shows=costs is none of success, cost"):
        ledger.render("<!-- ledger: shows=costs -->\n<!-- /ledger -->", qgfs)


def test_blocks_are_rebuilt_in_place_and_checked(tmp_path):
    path, md = tmp_path / "ledger.jsonl", tmp_path / "doc.md"
    ledger.append(line(seed=0, rate=0.9), path)
    md.write_text("# Doc\n\n<!-- ledger: experiment=lowdim -->\nhand-typed 0.99\n<!-- /ledger -->\n\nprose\n")
    assert ledger.rebuild([md], path, check=True) == [md] and "hand-typed" in md.read_text()
    assert ledger.rebuild([md], path) == [md]
    assert "hand-typed" not in md.read_text() and "0.90 ± 0.00 (1 × 50)" in md.read_text() and md.read_text().endswith("prose\n")
    assert ledger.rebuild([md], path, check=True) == []
    with pytest.raises(ValueError, match="not KEY=VALUE"):
        ledger.render("<!-- ledger: oops -->\n<!-- /ledger -->", [])


def test_the_committed_tables_are_what_the_committed_ledger_gives():
    files = [ROOT / "README.md", ROOT / "docs" / "RESULTS.md"]
    lines = ledger.read(ROOT / "docs" / "results" / "ledger.jsonl")
    for path in files:
        assert ledger.render(path.read_text(), lines) == path.read_text(), f"{path}: run `qsgf results`"
    for entry in lines:
        assert min(entry["reset_seeds"]) >= 2**31, json.dumps(entry)[:200]  # evaluations from the evaluation range only


def test_a_finished_seed_lands_in_the_ledger_and_reproduces_from_nothing(tmp_path, monkeypatch):
    """The low-dim experiment at a toy budget writes one line per seed; `reproduce` runs line
    1 again from an empty folder and gets its success rate and reset seeds back."""
    pytest.importorskip("robosuite")
    from qsgf import config as config_io
    from qsgf.experiments.grid import ExperimentConfig
    from qsgf.experiments.runner import run_experiment

    monkeypatch.chdir(ROOT)  # the config names its RL config relative to the checkout
    path = tmp_path / "ledger.jsonl"
    sets = [
        'tasks=["robosuite:Lift"]',
        "seeds=[0,1]",
        'algorithms={Lift=["bcq"]}',
        "collect.rl_episodes=3",
        "collect.rl_steps=60",
        "rl.bcq.steps=8",
        "rl.eval.episodes=2",
        "rl.eval.every=8",
        "rl.env.horizon=10",
        "workers=1",
        f"out={tmp_path / 'results'}",
        f"ledger={path}",
    ]
    cfg = config_io.load(ExperimentConfig, "configs/experiment-lowdim.toml", config_io.parse_overrides(sets))
    run_experiment(cfg, log=lambda _: None, source={"config": "configs/experiment-lowdim.toml", "overrides": sets})
    lines = ledger.read(path)
    assert sorted(entry["seed"] for entry in lines) == [0, 1]
    assert all(entry["episodes"] == 2 and entry["gradient_steps"] == 8 and entry["horizon"] == 10 for entry in lines)
    first = next(i for i, entry in enumerate(lines, 1) if entry["seed"] == 0)
    from qsgf.experiments.runner import reproduce

    r = reproduce(first, path, tmp_path / "again", log=lambda _: None)
    assert r["agrees"] and r["recorded"] == lines[first - 1]["success_rate"], r
    with pytest.raises(ValueError, match="is not empty"):
        reproduce(first, path, tmp_path / "again")
