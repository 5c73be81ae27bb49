"""A toy RL algorithm and a toy pretraining method, each one new module and one registry line
(an entry point of its own package, qsgf.plugins), run through `qsgf train-rl` and `qsgf
pretrain` with their own config sections, in fresh processes that find them installed."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from synthetic_data import write_tabletop_dataset

ROOT = Path(__file__).resolve().parents[1]

TOY_ALGORITHM = """
from dataclasses import dataclass

import numpy as np

from qsgf.rl.algorithms import Algorithm
from qsgf.rl.latent_env import rollout_success


@dataclass
class ToyConfig:
    steps: int = 2
    seed: int = 0
    action: float = 0.0  # every action's entries


class Constant:
    def __init__(self, act_dim, value):
        self.act_dim, self.value = act_dim, value

    def act(self, obs):
        return np.full((len(obs), self.act_dim), self.value, np.float32)


def train_seed(name, run):
    env = run.make_env(50_000 + run.seed)
    try:
        final = rollout_success(Constant(env.action_space.shape[0], run.config.action), env, run.eval_episodes, run.seed, run.progress)
    finally:
        env.close()
    return final, [{"steps": run.config.steps, "success_rate": final["success_rate"]}]


ALGORITHM = Algorithm(ToyConfig, train_seed, lambda stored, state: Constant(stored["act_dim"], 0.0), "gradient steps")
"""

TOY_METHOD = '''
from dataclasses import dataclass

import torch
from torch import nn

from qsgf.pretraining.methods import Method


@dataclass
class ToySection:
    weight: float = 1.0


class Toy(nn.Module):
    """The mean colour of the target view, learnt by one parameter."""

    def __init__(self, section):
        super().__init__()
        self.encoder = None
        self.colour = nn.Parameter(torch.zeros(3))
        self.weight = section.weight

    def forward(self, batch, step):
        loss = self.weight * ((batch["target_rgb"].mean((0, 1, 2)) - self.colour) ** 2).sum()
        return {"total": loss}

    def metrics(self, batch):
        return {"colour_error": float((batch["target_rgb"].mean((0, 1, 2)) - self.colour).abs().max())}

    def picture_rows(self, batch):
        return [[batch["target_rgb"][0]]]


METHOD = Method(lambda cfg: Toy(cfg.toy), "toy", ToySection)
'''


def _install(site: Path) -> None:
    """Two packages as pip leaves them: a module and a dist-info naming its entry point."""
    for name, text, group, entry in (
        ("toy_algorithm", TOY_ALGORITHM, "qsgf.algorithms", "toy = toy_algorithm:ALGORITHM"),
        ("toy_method", TOY_METHOD, "qsgf.pretraining_methods", "toy = toy_method:METHOD"),
    ):
        (site / f"{name}.py").write_text(textwrap.dedent(text))
        info = site / f"{name}-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(f"[{group}]\n{entry}\n")


def _qsgf(site: Path, *args: str) -> subprocess.CompletedProcess:
    import os

    import qsgf

    here = Path(qsgf.__file__).resolve().parents[1]  # the qsgf these tests import, installed or a checkout's python/
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(here)])}
    return subprocess.run([sys.executable, "-m", "qsgf", *args], capture_output=True, text=True, env=env, cwd=site, timeout=600)


def test_a_toy_algorithm_and_a_toy_method_run_through_the_commands(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    _install(site)
    from qsgf.data.collect import CollectConfig, collect

    data = collect(
        CollectConfig(env="robosuite:Lift", out=tmp_path / "lift.h5", episodes=2, steps=3, views=0, policy="random", seed=1), progress=False
    )["path"]
    rl = _qsgf(
        site,
        "train-rl",
        str(ROOT / "configs" / "rl-lowdim.toml"),
        *("--set", "algorithm=toy", "--set", f"dataset={data}", "--set", f"out={tmp_path / 'rl'}", "--set", "seeds=[0,1]"),
        *("--set", "env.horizon=3", "--set", "eval.episodes=2", "--set", "toy.action=0.5"),
    )
    assert rl.returncode == 0, rl.stderr[-2000:]
    results = json.loads((tmp_path / "rl" / "results.json").read_text())
    assert results["algorithm"] == "toy" and results["seeds"] == [0, 1] and results["episodes"] == 2
    stored = json.loads((tmp_path / "rl" / "config.json").read_text())
    assert stored["toy"] == {"steps": 2, "seed": 0, "action": 0.5} and "bcq" in stored
    bad = _qsgf(site, "train-rl", str(ROOT / "configs" / "rl-lowdim.toml"), "--set", "toy.nosuch=1")
    assert bad.returncode == 2 and "toy: unknown key(s) ['nosuch']" in bad.stderr

    dataset, _ = write_tabletop_dataset(tmp_path / "tabletop.h5", episodes=3, steps=1)
    pre = _qsgf(
        site,
        "pretrain",
        str(ROOT / "configs" / "pretrain-quickstart.toml"),
        *("--set", "method=toy", "--set", f"data.dataset={dataset}", "--set", "data.semantics="),
        *("--set", f"train.out={tmp_path / 'pre'}", "--set", "train.max_steps=3", "--set", "toy.weight=2.0"),
    )
    assert pre.returncode == 0, pre.stderr[-2000:]
    config = json.loads((tmp_path / "pre" / "config.json").read_text())
    assert config["method"] == "toy" and config["toy"] == {"weight": 2.0}
    assert (tmp_path / "pre" / "model.pt").exists() and "eval/colour_error" in (tmp_path / "pre" / "metrics.csv").read_text()
