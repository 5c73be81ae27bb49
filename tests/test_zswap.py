"""The z swap (qsgf.zswap): held-out targets rendered with the sample's own z, another scene's
and zero; its own-z figures against the pretraining's held-out evaluation, a decoder made blind
to z against one trained where z must matter, and its section of `qsgf probe`."""

from __future__ import annotations

import json
import math

import pytest
import torch

from qsgf.model.losses import feature_loss
from qsgf.pretraining import DataSection, PretrainConfig, TrainSection, build_model, load_model, resolve
from qsgf.pretraining.samples import PretrainSamples
from qsgf.pretraining.train import evaluate, pretrain
from qsgf.probe import probe, summary_line, write_result, zswap_section
from qsgf.zswap import CONDITIONS, partners, spread_picks, z_swap
from synthetic_data import tiny_pretraining_runs, write_tabletop_dataset

HELD_OUT = [1, 2]  # the last two of the three episodes


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The synthetic tabletop with two objects (3 episodes of 2 states, the blocks moved in
    each), two-step QGFS and GSRL runs on it, and a QGFS run of 40 steps holding out
    episodes 1 and 2 whose semantic code is a field of (x, z) (model.decoder.semantic_field,
    L_feat from the first step): there the semantic maps can only be met through z."""
    root = tmp_path_factory.mktemp("zswap")
    dataset, maps = write_tabletop_dataset(root / "tabletop.h5", episodes=3, two_objects=True)
    tiny = tiny_pretraining_runs(root, dataset, methods=("qgfs", "gsrl"))
    cfg = PretrainConfig(
        data=DataSection(dataset=str(dataset), holdout_episodes=2),
        train=TrainSection(out=str(root / "field"), batch_size=2, max_steps=40, lr=1e-3, threads=1, eval_every=40, eval_samples=8),
    )
    cfg.model.encoder.latent, cfg.model.encoder.channels = 16, 16
    cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 3, 16, 8
    cfg.model.decoder.semantic_field, cfg.loss.warmup_iterations = True, 0
    pretrain(cfg, progress=False)
    return dataset, maps, {**tiny, "field": root / "field" / "model.pt"}


def held_out(dataset, maps, cfg) -> PretrainSamples:
    return PretrainSamples(dataset, HELD_OUT, cfg.data.inputs, cfg.data.input_views, maps, cfg.model.workspace)


def test_partners_come_from_another_episode_where_there_is_one():
    assert partners([(1, 0), (1, 1), (2, 0), (2, 1)]) == [2, 3, 0, 1]
    assert partners([(1, 0), (1, 0), (1, 1), (2, 0)]) == [3, 3, 3, 1]
    assert partners([(2, 0), (2, 0), (2, 1)]) == [2, 2, 0]  # one episode: another step of it
    for one in ([(2, 0), (2, 0)], []):
        with pytest.raises(ValueError, match="another scene's z needs two"):
            partners(one)
    assert spread_picks(8, 16) == list(range(8)) and spread_picks(9, 3) == [0, 4, 8] and spread_picks(0, 4) == []


def test_own_z_gives_the_held_out_figures_of_the_pretraining_evaluation(runs):
    dataset, maps, models = runs
    model, cfg = load_model(models["qgfs"], "cpu")
    samples = held_out(dataset, maps, cfg)
    result = z_swap(model, samples, count=6)
    assert result["samples"] == 6 and result["pairs_across_episodes"] == 6
    for name in CONDITIONS:
        assert set(result[name]) == {"psnr", "ssim", "semantic_l1"}
        assert all(math.isfinite(v) for v in result[name].values())
    assert all(math.isfinite(v) for name in ("drop_swapped", "drop_zero") for v in result[name].values())
    assert result["z_relative_distance"] > 0
    # train.evaluate on the same samples: the held-out PSNR and SSIM that pretraining logs.
    logged = evaluate(model, samples, 6)
    assert result["own"]["psnr"] == pytest.approx(logged["eval/psnr"], abs=1e-9)
    assert result["own"]["ssim"] == pytest.approx(logged["eval/ssim"], abs=1e-9)
    # The semantic error by the loss's own L1 (L_feat with eta = 1) over the same samples.
    items = [samples[i] for i in spread_picks(len(samples), 6)]
    batch = {k: torch.stack([item[k] for item in items]) for k in items[0]}
    with torch.no_grad():
        rendered = model.render_target(batch).features[..., 3:]
    expected = float(feature_loss(batch["target_semantics"], rendered, eta=1.0))
    assert result["own"]["semantic_l1"] == pytest.approx(expected, rel=1e-5)


def test_a_decoder_blind_to_z_drops_nothing_and_a_trained_one_does(runs):
    dataset, maps, models = runs
    blind, cfg = load_model(models["qgfs"], "cpu")
    with torch.no_grad():
        blind.qgfs.decoder.query_latent.weight.zero_()  # Q_d's z columns: f_local no longer depends on z
    result = z_swap(blind, held_out(dataset, maps, cfg))
    assert result["z_relative_distance"] > 0.01  # the encoder still tells the scenes apart
    for name in ("drop_swapped", "drop_zero"):
        assert result[name] == {"psnr": 0.0, "ssim": 0.0, "semantic_l1": 0.0}

    # 40 steps on a tiny model: z changes the rendering, by how much a run this short cannot say.
    model, cfg = load_model(models["field"], "cpu")
    result = z_swap(model, held_out(dataset, maps, cfg))
    assert result["samples"] == 8 and result["pairs_across_episodes"] == 8
    for name in ("drop_swapped", "drop_zero"):
        assert result[name]["psnr"] != 0.0 and result[name]["ssim"] != 0.0 and result[name]["semantic_l1"] != 0.0
    print({k: result[k] for k in ("own", "swapped", "zero", "drop_swapped", "drop_zero", "z_relative_distance")})


def test_methods_without_a_z_conditioned_decoder_are_refused_in_one_line(runs):
    dataset, maps, models = runs
    gsrl, cfg = load_model(models["gsrl"], "cpu")
    with pytest.raises(ValueError, match=r"^z swap: method 'gsrl' has no latent z[^\n]*$"):
        z_swap(gsrl, held_out(dataset, maps, cfg), method="gsrl")
    cfg = resolve(PretrainConfig(method="cnn-ae", data=DataSection(dataset=str(dataset)))).config
    assert zswap_section("unused.pt", build_model(cfg), cfg) == {
        "skipped": "z swap: method 'cnn-ae' has no Gaussian decoder conditioned on z; the test is for QGFS"
    }


def test_the_probe_reports_the_z_swap_of_the_runs_own_held_out_episodes(runs, tmp_path):
    dataset, maps, models = runs
    result = probe(models["field"], dataset, holdout=0.34, device="cpu")
    assert {"encoder", "random_encoder", "proprio", "heldout_episodes", "method"} <= set(result)  # the probe's own keys stay
    swap = result["zswap"]
    assert swap["dataset"] == str(dataset) and swap["semantics"] == str(maps) and swap["episodes"] == HELD_OUT and swap["trained_on"]
    model, cfg = load_model(models["field"], "cpu")
    direct = z_swap(model, held_out(dataset, maps, cfg), cfg.train.eval_samples)
    assert {k: swap[k] for k in direct} == direct
    assert "another scene's" in summary_line(result)
    assert json.loads(write_result(result, tmp_path / "probe.json").read_text())["zswap"] == swap
    # Two-step runs hold out nothing, and the summary says no swap; a --pretrain-data that is not there is refused.
    skipped = probe(models["qgfs"], dataset, holdout=0.34, device="cpu")
    assert "no held-out episodes" in skipped["zswap"]["skipped"] and "another scene's" not in summary_line(skipped)
    with pytest.raises(ValueError, match=r"^--pretrain-data: no dataset at .*none.h5"):
        probe(models["field"], dataset, holdout=0.34, device="cpu", pretrain_data=tmp_path / "none.h5")
