"""Weights & Biases behind the `wandb` extra: `--wandb PROJECT` mirrors a run's TensorBoard
logs through W&B's own TensorBoard patching, one W&B run per run folder (the same id when the
folder's run resumes), finished when the writer closes; without the package it is one line and
nothing is written. W&B itself is stood in for by a module that records its calls."""

import json
import os
import subprocess
import sys
from pathlib import Path

from synthetic_data import write_tabletop_dataset
from test_plugins import ROOT, _install

FAKE_WANDB = """
import json, os
from types import SimpleNamespace

def _log(*call):
    with open(os.environ["FAKE_WANDB_LOG"], "a") as f:
        f.write(json.dumps(call) + "\\n")

def init(**kw):
    _log("init", kw)
    return SimpleNamespace(finish=lambda: _log("finish"))

tensorboard = SimpleNamespace(patch=lambda root_logdir: _log("patch", root_logdir), unpatch=lambda: _log("unpatch"))
"""


def _qsgf(site: Path, log: Path, *args: str) -> subprocess.CompletedProcess:
    import qsgf

    here = Path(qsgf.__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(here)]), "FAKE_WANDB_LOG": str(log)}
    env.pop("QSGF_WANDB", None)
    return subprocess.run([sys.executable, "-m", "qsgf", *args], capture_output=True, text=True, env=env, cwd=site, timeout=600)


def test_wandb_mirrors_a_run_and_resumes_it_under_the_same_id(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    _install(site)  # the toy pretraining method, quick to train
    dataset, _ = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=3, steps=1)
    log, out = tmp_path / "calls.jsonl", tmp_path / "pre"
    args = (
        *("pretrain", str(ROOT / "configs" / "pretrain-quickstart.toml")),
        *("--set", "method=toy", "--set", f"data.dataset={dataset}", "--set", "data.semantics=", "--set", f"train.out={out}"),
    )
    missing = _qsgf(site, log, *args, "--set", "train.max_steps=2", "--wandb", "qsgf-tests")  # wandb not importable yet
    assert missing.returncode == 2 and missing.stderr.strip().count("\n") == 0
    assert 'pip install "qsgf[wandb]"' in missing.stderr and not out.exists() and not log.exists()
    (site / "wandb.py").write_text(FAKE_WANDB)
    first = _qsgf(site, log, *args, "--set", "train.max_steps=2", "--wandb", "qsgf-tests")
    assert first.returncode == 0, first.stderr[-2000:]
    more = _qsgf(site, log, *args, "--set", "train.max_steps=4", "--wandb", "qsgf-tests")  # resumes the same run folder
    assert more.returncode == 0, more.stderr[-2000:]
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert [c[0] for c in calls] == ["patch", "init", "finish", "unpatch"] * 2
    inits = [c[1] for c in calls if c[0] == "init"]
    assert all(i["project"] == "qsgf-tests" and i["name"] == "pre" and i["resume"] == "allow" and i["dir"] == str(out) for i in inits)
    assert inits[0]["id"] == inits[1]["id"]  # the resumed run continues its W&B run
    assert inits[1]["config"]["method"] == "toy"  # the run folder's config.json
    assert all(c[1] == str(out / "tb") for c in calls if c[0] == "patch")
    assert any((out / "tb").iterdir())  # TensorBoard's own events are written as without W&B
    # Without --wandb nothing reaches W&B.
    plain = _qsgf(site, log, *args, "--set", "train.max_steps=5")
    assert plain.returncode == 0 and len(log.read_text().splitlines()) == len(calls)
