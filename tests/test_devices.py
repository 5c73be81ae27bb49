"""Devices: `qsgf.devices.resolve_device` and its refusals, checkpoints read onto the CPU and
moved, the stages run with an explicit device = "cpu" giving what their default ("auto") gives
here, the renderer's copy through the CPU, and the `--device` flag. Tests that need a GPU are
marked `cuda` and skipped where torch sees none."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qsgf import config as config_io
from qsgf import rasterize
from qsgf.atomic import RL_CHECKPOINT, atomic_save, load_checkpoint
from qsgf.devices import module_device, resolve_device
from qsgf.pretraining import PretrainConfig, load_model
from qsgf.pretraining.train import pretrain
from qsgf.rl import dapg
from qsgf.rl.algorithms import config_for, train_offline
from qsgf.rl.config import RLConfig
from qsgf.rl.toy import PointMassReach
from synthetic_data import write_tabletop_dataset
from test_pretrain import small_config
from test_rl import bandit, demo_arrays

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU")
needs_no_cuda = pytest.mark.skipif(CUDA, reason="checks the refusal on a machine without a GPU")


@pytest.fixture(scope="module")
def tabletop(tmp_path_factory):
    return write_tabletop_dataset(tmp_path_factory.mktemp("data") / "tabletop.h5")


# resolve_device


def test_auto_is_cuda_where_torch_sees_a_gpu_else_the_cpu():
    assert resolve_device("auto") == torch.device("cuda" if CUDA else "cpu")
    assert resolve_device() == resolve_device("auto")
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(" cpu ") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")


@needs_no_cuda
def test_auto_is_the_cpu_here():
    assert resolve_device("auto") == torch.device("cpu")


@needs_no_cuda
@pytest.mark.parametrize("spec", ["cuda", "cuda:0", "cuda:3"])
def test_cuda_without_a_gpu_is_refused_in_one_line_naming_the_key(spec):
    with pytest.raises(ValueError, match=r"^device: .* asks for a CUDA GPU, but torch sees none") as err:
        resolve_device(spec)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"^train\.device: "):
        resolve_device(spec, "train.device")


@pytest.mark.parametrize("spec", ["gpu", "GPU", "cuda:", "cuda:x", "cuda:-1", "cuda0", "mps", "", "cpu:0", "auto,cpu"])
def test_a_malformed_spec_is_refused_naming_the_key(spec):
    with pytest.raises(ValueError, match=r"^device must be one of auto, cpu, cuda, cuda:N") as err:
        resolve_device(spec)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"^--device must be one of"):
        resolve_device(spec, "--device")


def test_a_spec_that_is_not_a_string_is_refused():
    with pytest.raises(ValueError, match=r"^device must be a string"):
        resolve_device(0)


@needs_cuda
def test_a_gpu_number_torch_does_not_have_is_refused():
    count = torch.cuda.device_count()
    assert resolve_device("cuda:0") == torch.device("cuda", 0)
    assert resolve_device("cuda").type == "cuda"
    with pytest.raises(ValueError, match=rf"^device: 'cuda:{count}' asks for GPU {count}, but torch sees {count}"):
        resolve_device(f"cuda:{count}")


def test_module_device_of_parameters_buffers_or_neither():
    assert module_device(torch.nn.Linear(2, 2)) == torch.device("cpu")
    bare = torch.nn.Module()
    assert module_device(bare) == torch.device("cpu")
    assert module_device(bare, torch.device("meta")) == torch.device("meta")
    bare.register_buffer("b", torch.zeros(1, device="meta"))
    assert module_device(bare) == torch.device("meta")


# Configs and commands


def test_every_stage_config_has_a_device_key_defaulting_to_auto():
    from qsgf.semantics.checkpoints import ModelOptions

    assert PretrainConfig().train.device == "auto"
    assert RLConfig().device == "auto"
    assert ModelOptions().device == "auto"
    assert config_io.from_dict(RLConfig, {"device": "cuda:1"}).device == "cuda:1"
    assert config_io.from_dict(PretrainConfig, {"train": {"device": "cpu"}}).train.device == "cpu"


@pytest.mark.parametrize("command", [["eval", "RUN"], ["render", "MODEL", "DATA"], ["probe", "MODEL", "DATA"], ["semantics", "DATA"]])
def test_the_device_flag_is_checked_first_and_refused_in_one_line(command, capsys):
    from qsgf.cli import build_parser, main

    assert build_parser().parse_args(command).device == "auto"
    assert main([*command, "--device", "gpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"qsgf {command[0]}: --device must be one of") and "\n" not in err


# Checkpoints


def test_a_checkpoint_saved_on_the_cpu_loads_onto_the_resolved_device(tmp_path):
    weights = {"w": torch.arange(6.0).reshape(2, 3), "step": 3}
    atomic_save(weights, tmp_path / "ckpt.pt", RL_CHECKPOINT)
    state = load_checkpoint(tmp_path / "ckpt.pt")
    assert state["w"].device == torch.device("cpu")  # read onto the CPU, whatever wrote it
    device = resolve_device("auto")
    moved = state["w"].to(device)
    assert moved.device.type == device.type
    torch.testing.assert_close(moved.cpu(), weights["w"], rtol=0, atol=0)


def test_a_pretrained_model_and_its_encoder_load_onto_the_device_asked_for(tabletop, tmp_path):
    import qsgf

    dataset, _ = tabletop
    pretrain(small_config(dataset, tmp_path / "run", max_steps=1), progress=False)
    model, _ = load_model(tmp_path / "run" / "model.pt", "cpu")
    assert {p.device.type for p in model.parameters()} == {"cpu"}
    model, _ = load_model(tmp_path / "run" / "model.pt")
    assert {p.device.type for p in model.parameters()} == {resolve_device("auto").type}
    encoder = qsgf.load_encoder(tmp_path / "run" / "model.pt", device="cpu")
    assert encoder.device == torch.device("cpu") and "device='cpu'" in repr(encoder)
    assert qsgf.load_encoder(tmp_path / "run" / "model.pt").device.type == resolve_device("auto").type
    with pytest.raises(ValueError, match="^device must be one of"):
        load_model(tmp_path / "run" / "model.pt", "gpu")


@needs_cuda
def test_a_checkpoint_written_on_a_gpu_loads_onto_the_cpu(tabletop, tmp_path):
    dataset, _ = tabletop
    cfg = small_config(dataset, tmp_path / "run", max_steps=1)
    cfg.train.device = "cuda"
    assert pretrain(cfg, progress=False)["device"].startswith("cuda")
    assert load_checkpoint(tmp_path / "run" / "model.pt")["model"]
    model, _ = load_model(tmp_path / "run" / "model.pt", "cpu")
    assert {p.device.type for p in model.parameters()} == {"cpu"}


# Each stage with device = "cpu" given gives what its default gives (here both are the CPU)


def test_pretraining_on_the_cpu_given_explicitly_matches_the_default(tabletop, tmp_path):
    dataset, _ = tabletop
    explicit = small_config(dataset, tmp_path / "cpu", max_steps=2)
    explicit.train.device = "cpu"
    default = small_config(dataset, tmp_path / "default", max_steps=2)
    assert default.train.device == "auto"
    r_cpu, r_default = pretrain(explicit, progress=False), pretrain(default, progress=False)
    assert r_cpu["device"] == "cpu" and r_default["device"] == str(resolve_device("auto"))
    if CUDA:
        return  # the GPU's arithmetic differs; equality is for machines where auto is the CPU
    a = load_checkpoint(tmp_path / "cpu" / "model.pt")["model"]
    b = load_checkpoint(tmp_path / "default" / "model.pt")["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("name", ["bcq", "iql", "iris"])
def test_offline_rl_on_the_cpu_given_explicitly_matches_the_default(name, tmp_path):
    small = {"steps": 20, "hidden": [16, 16]} | ({"vae_hidden": [16, 16]} if name != "iql" else {})
    if name == "iris":
        small |= {"horizon": 2, "proposals": 4}
    agents = [
        train_offline(name, config_for(name, small), bandit(200), tmp_path / folder, progress=False, device=device)["agent"]
        for folder, device in (("explicit", "cpu"), ("default", resolve_device("auto")))
    ]
    obs = np.zeros((3, 2), np.float32)
    actions = []
    for agent in agents:
        torch.manual_seed(0)  # BCQ and IRIS act on samples of their VAE's prior
        actions.append(agent.act(obs))
    assert all(isinstance(x, np.ndarray) and x.shape == (3, 2) for x in actions)
    if not CUDA:
        for k, v in agents[0].agent.state_dict().items():
            assert torch.equal(agents[1].agent.state_dict()[k], v), k
        np.testing.assert_array_equal(actions[0], actions[1])


def test_dapg_on_the_cpu_given_explicitly_matches_the_default(tmp_path):
    obs, act = demo_arrays(episodes=4)
    cfg = dapg.DAPGConfig(total_steps=64, num_envs=1, rollout_steps=32, hidden=(8, 8), bc_epochs=2, update_epochs=1, eval_episodes=1)
    runs = [
        dapg.train(cfg, lambda s: PointMassReach(), tmp_path / "cpu", (obs, act), progress=False, device="cpu"),
        dapg.train(cfg, lambda s: PointMassReach(), tmp_path / "default", (obs, act), progress=False, device=resolve_device("auto")),
    ]
    assert all(r["iterations"] == 2 for r in runs)
    if not CUDA:
        for k, v in runs[0]["agent"].state_dict().items():
            assert torch.equal(runs[1]["agent"].state_dict()[k], v), k
        assert runs[0]["curve"] == runs[1]["curve"]


def test_the_hse_autoencoder_on_the_cpu_given_explicitly_matches_the_default_device():
    from qsgf.semantics.autoencoder import AutoencoderConfig, TrainConfig, train_autoencoder

    x = torch.nn.functional.normalize(torch.randn(300, 16, generator=torch.Generator().manual_seed(0)), dim=-1)
    train = TrainConfig(epochs=3, batch_size=64)
    (a, history_a), (b, history_b) = (train_autoencoder(x, AutoencoderConfig(dim=16), train, device=d) for d in ("cpu", "auto"))
    assert module_device(a).type == "cpu" and module_device(b).type == resolve_device("auto").type
    if not CUDA:
        assert history_a == history_b
        for k, v in a.state_dict().items():
            assert torch.equal(b.state_dict()[k], v), k


# The renderer's copy through the CPU


def _scene(edge_cases: bool = True):
    from conftest import random_scene

    return random_scene(2, 12, 4, 10, 8, seed=3, edge_cases=edge_cases)


def test_the_copy_through_the_cpu_renders_and_differentiates_as_the_cpu_renderer():
    """The fallback for CUDA tensors without gsplat, run here on CPU tensors (its copies are
    then no-ops): outputs and gradients are the CPU renderer's, bit for bit."""
    from qsgf.render import _rasterize_through_cpu

    results = []
    for through_cpu in (False, True):
        scene = {k: v.clone().requires_grad_(k not in ("viewmats", "Ks")) for k, v in _scene().items()}
        if through_cpu:
            out = _rasterize_through_cpu(**scene, width=10, height=8, near=0.01, background=None, eps2d=0.3)
        else:
            out = rasterize(**scene, width=10, height=8)
        (out.features.sum() + out.alpha.sum() + 0.5 * out.depth.sum()).backward()
        results.append((out, {k: scene[k].grad for k in ("means", "quats", "scales", "opacities", "features")}))
    (a, grads_a), (b, grads_b) = results
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    for k in grads_a:
        assert torch.equal(grads_a[k], grads_b[k]), k


@needs_cuda
def test_cuda_tensors_render_on_the_gpu_path_and_gradients_come_back_to_the_gpu():
    from qsgf.render import _gsplat

    cpu = {k: v.float() for k, v in _scene(edge_cases=False).items()}
    gpu = {k: v.cuda().requires_grad_(k not in ("viewmats", "Ks")) for k, v in cpu.items()}
    out = rasterize(**gpu, width=10, height=8)
    assert all(t.device.type == "cuda" for t in out)
    out.features.sum().backward()
    assert gpu["means"].grad is not None and gpu["means"].grad.device.type == "cuda"
    reference = rasterize(**cpu, width=10, height=8)
    if _gsplat() is None:  # the copy through the CPU: the CPU renderer's numbers exactly
        for x, y in zip(out, reference):
            assert torch.equal(x.cpu(), y)
    else:  # gsplat: the same image to float32 tolerance away from its edge cases
        torch.testing.assert_close(out.alpha.cpu(), reference.alpha, rtol=1e-2, atol=1e-2)
