"""Shareable pretrained models: a folder with the weights as safetensors (tensors only, so that
nothing in it can run code when loaded), the resolved pretraining config and the content
identities it was trained on as JSON, and a model card (README.md) that says what it is and how
to load it. `qsgf save-pretrained MODEL.pt FOLDER` writes one; every loader of a pretrained
model (`qsgf.load_encoder`, `qsgf render`, `qsgf probe`) takes the folder where it takes a
model.pt, or a Hugging Face Hub id ("owner/name") already in the local Hugging Face cache
(`huggingface-cli download owner/name` puts it there: qsgf itself fetches nothing).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

from qsgf.atomic import PRETRAINED_MODEL, WRITER, load_checkpoint, read_json, sha256_of

FORMAT = "qsgf-pretrained-1"
WEIGHTS = "model.safetensors"
CONFIG = "config.json"
CARD = "README.md"


def save_pretrained(model_path: str | os.PathLike, folder: str | os.PathLike) -> Path:
    """The folder of `model_path` (a `qsgf pretrain` run's model.pt), written whole or not at all
    (in a temporary folder beside it, then renamed); a one-line error when `folder` exists."""
    from safetensors.torch import save_file

    folder = Path(folder)
    if folder.exists() or folder.is_symlink():
        raise FileExistsError(f"out: {folder} exists; give a new folder for the shared model")
    state = read_pretrained(model_path) if is_pretrained_folder(model_path) else load_checkpoint(model_path, "model", (PRETRAINED_MODEL,))
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    try:
        # safetensors stores each tensor once, contiguous: tied or strided weights are copied apart.
        save_file({k: v.detach().contiguous().clone() for k, v in state["model"].items()}, str(tmp / WEIGHTS), metadata={"format": FORMAT})
        meta = {
            "format": FORMAT,
            "written_by": WRITER,
            "kind": PRETRAINED_MODEL,
            "config": state["config"],
            "inputs": state.get("inputs", {}),
            "image_size": state.get("image_size"),
            "weights_sha256": sha256_of(tmp / WEIGHTS),  # read_pretrained refuses other weights put in their place
        }
        (tmp / CONFIG).write_text(json.dumps(meta, indent=1))
        (tmp / CARD).write_text(model_card(state["config"], state.get("inputs", {}), folder.name))
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def model_card(config: dict, inputs: dict, name: str) -> str:
    """README.md of a shared model: what it is, what it was trained on, how to load it."""
    data, model, train = config["data"], config["model"], config["train"]
    encoder = model.get("encoder", {})
    lines = [
        "---",
        "library_name: qsgf",
        "tags: [robotics, reinforcement-learning, gaussian-splatting, scene-representation]",
        "---",
        f"# {name}",
        "",
        f"A `{config['method']}` scene encoder pretrained with qsgf (query-based semantic Gaussian fields for robot RL):",
        f"camera arrays of {len(data.get('input_views') or []) or data.get('inputs')} ring views -> z of {encoder.get('latent', '?')} numbers.",
        "",
        "| setting | value |",
        "|---|---|",
        f"| method | {config['method']} |",
        f"| ring views, inputs | {data.get('ring_views')}, {data.get('inputs')} |",
        f"| epochs, max steps, batch, lr | {train.get('epochs')}, {train.get('max_steps')}, {train.get('batch_size')}, {train.get('lr')} |",
        f"| dataset (content) | {inputs.get('dataset', 'not recorded')} |",
        f"| HSE maps (content) | {inputs.get('semantics') or 'none'} |",
        "",
        "```python",
        "import qsgf",
        "",
        f'encoder = qsgf.load_encoder("{name}")  # a torch module: encoder(rgb, depth, K, cam2world) -> z',
        "```",
        "",
        "The weights are safetensors; config.json holds the resolved pretraining config.",
        "",
    ]
    return "\n".join(lines)


def is_pretrained_folder(path: str | os.PathLike) -> bool:
    return Path(path).is_dir() and (Path(path) / WEIGHTS).is_file()


def locate(name: str | os.PathLike, what: str = "model") -> Path | None:
    """The shared-model folder `name` names: a local folder, or a Hub id ("owner/name") in the
    local Hugging Face cache; None when `name` is a file (a model.pt); a one-line error naming
    the argument `what` for a Hub id that is not in the cache."""
    path = Path(name)
    if path.is_file():
        return None
    if is_pretrained_folder(path):
        return path
    if path.is_dir():
        raise FileNotFoundError(f"{what}: {path} is a folder without {WEIGHTS}; give a model.pt or a folder of qsgf save-pretrained")
    text = str(name)
    if text.count("/") == 1 and not text.startswith((".", "/", "~")) and not text.endswith((".pt", ".pth")):
        snapshot = cached_snapshot(text)
        if snapshot is None:
            raise FileNotFoundError(
                f"{what}: {text!r} is neither a file nor in the local Hugging Face cache; "
                f"download it first (huggingface-cli download {text}): qsgf fetches nothing itself"
            )
        return snapshot
    return None


def find_model(name: str | os.PathLike, what: str) -> Path:
    """Where the pretrained model `name` is: its model.pt, or its shared folder (`locate`); a
    one-line FileNotFoundError naming the argument `what` when there is neither."""
    folder = locate(name, what)
    if folder is not None:
        return folder
    if not Path(name).is_file():
        raise FileNotFoundError(
            f"{what}: no file at {name} (give a `qsgf pretrain` run's model.pt or checkpoints/last.pt, or a folder of qsgf save-pretrained)"
        )
    return Path(name)


def model_exists(name: str | os.PathLike) -> bool:
    """Whether `find_model` finds `name` (a model.pt, a shared folder, or a cached Hub id)."""
    try:
        find_model(name, "model")
    except FileNotFoundError:
        return False
    return True


def model_content_id(name: str | os.PathLike, what: str = "model") -> str:
    """The content identity (qsgf.provenance) of a pretrained model: its model.pt's, or for a
    shared folder that of its config.json and weights together."""
    import hashlib

    from qsgf.provenance import content_id

    found = find_model(name, what)
    if found.is_file():
        return content_id(found)
    both = content_id(found / CONFIG) + content_id(found / WEIGHTS)
    return "sha256:" + hashlib.sha256(both.encode()).hexdigest()


def model_config(name: str | os.PathLike, what: str = "model") -> dict:
    """The resolved pretraining config a model.pt or shared folder records, without its weights."""
    from qsgf.atomic import PRETRAINING_CHECKPOINT

    found = find_model(name, what)
    if found.is_file():
        return load_checkpoint(found, what, (PRETRAINED_MODEL, PRETRAINING_CHECKPOINT))["config"]
    meta = read_json(found / CONFIG, what)
    check_shared_config(meta, found / CONFIG, what)
    return meta["config"]


def cached_snapshot(repo_id: str) -> Path | None:
    """The folder the local Hugging Face cache holds for model `repo_id` at its main revision
    (the cache's own layout: models--owner--name/refs/main names snapshots/<revision>), read
    from disk alone; None when it is not there."""
    cache = os.environ.get("HF_HUB_CACHE") or os.path.join(os.environ.get("HF_HOME", os.path.expanduser("~/.cache/huggingface")), "hub")
    repo = Path(cache) / ("models--" + repo_id.replace("/", "--"))
    ref = repo / "refs" / "main"
    if not ref.is_file():
        return None
    snapshot = repo / "snapshots" / ref.read_text().strip()
    return snapshot if is_pretrained_folder(snapshot) else None


def check_shared_config(meta: dict, path: Path, what: str) -> None:
    """Refuses, in one line naming `what` and the file, a config.json (read by `read_json`) that
    is not a qsgf shared model's: another format, or a "config" that is not a pretraining config."""
    if meta.get("format") != FORMAT:
        raise ValueError(f"{what}: {path} is not a qsgf shared model's config (format {meta.get('format')!r})")
    config = meta.get("config")
    if not isinstance(config, dict) or not all(isinstance(config.get(k), dict) for k in ("data", "model", "train")):
        raise ValueError(f'{what}: {path} holds no pretraining config (its "config" needs the data, model and train tables)')


def read_pretrained(folder: str | os.PathLike) -> dict:
    """A shared model's {"model": state dict, "config", "inputs"}, as load_checkpoint reads a
    model.pt; one line naming the file when a piece is missing or not qsgf's."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    folder = Path(folder)
    meta = read_json(folder / CONFIG, "model")
    check_shared_config(meta, folder / CONFIG, "model")
    recorded = meta.get("weights_sha256")  # folders written before it was recorded load as before
    if recorded is not None and (folder / WEIGHTS).is_file() and sha256_of(folder / WEIGHTS) != recorded:
        raise ValueError(
            f"model: {folder / WEIGHTS} is not the file {folder / CONFIG} was written with (its SHA-256 differs from the recorded "
            "weights_sha256): the folder's config and model card describe other weights"
        )
    try:
        weights = load_file(str(folder / WEIGHTS))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"model: {folder / WEIGHTS} is not a readable safetensors file: {err}") from None
    return {"model": weights, "config": meta["config"], "inputs": meta.get("inputs", {}), "image_size": meta.get("image_size")}
