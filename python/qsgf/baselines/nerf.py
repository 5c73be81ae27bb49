"""NeRF-RL (Driess et al. 2022) and SNeRL (Shim et al. 2023) baselines: the multi-view encoder's z
conditions a NeRF that is rendered at the target view by volumetric rendering.

    C(r) = sum_i T_i (1 - exp(-sigma_i delta_i)) c_i,   T_i = exp(-sum_{j<i} sigma_j delta_j)

NeRF-RL's z is compositional (`per_object`, its default): the encoder runs once per object on
that object's pixels (the views' RGB times the object's mask from the simulator's segmentation,
the mask as a fourth channel), giving one latent z_k per object; z is their concatenation. One
field conditioned on z_k gives each object's density sigma_k and colour c_k at a point, and the
scene's are their composition (Driess et al., Sec. III-B):

    sigma = sum_k sigma_k,   c = sum_k sigma_k c_k / sigma.

The objects are every object the dataset's segmentation shows (`objects` = ()), or the ones
named, the others then sharing one more latent ("rest"). SNeRL keeps one scene latent, as its
paper.

with stratified coarse samples and importance-sampled fine samples along each ray (two MLPs,
as NeRF). As in NeRF, the density (and SNeRL's semantic outputs) depend on the point and z
only, the colour also on the viewing direction (gamma(d), `direction_frequencies`). The
encoder sees RGB only, as both papers' (`depth_input` = false; true gives it the depth every
other method here reads). SNeRL adds a semantic field (the simulator's object labels,
cross-entropy) and a field distilling an image teacher's features (qsgf.baselines.teachers:
EfficientNet-Lite0, or DINO's features given as a file), with its loss weights on the coarse
and the fine renders (rgb MSE + 0.004 CE + 0.04 feature MSE); as in its authors' code, the two
maps composite with the density's weights held fixed. Decisions: the encoder is QGFS's Omega; each ray is
sampled only inside the workspace box (rays that miss it are background, as the targets are);
`rays` random target pixels per sample and step; the MLPs are smaller than the papers' 8x256
by default (4x128, configurable) so that the CPU configs run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F
from torch import nn

from qsgf.config import Range
from qsgf.geometry import MAX_FREQUENCIES, positional_encoding
from qsgf.model.encoder import EncoderConfig, MultiViewEncoder
from qsgf.model.losses import psnr


@dataclass
class NeRFConfig:
    rays: Annotated[int, Range(ge=1, le=1_000_000)] = 256  # per sample and step (at most the target's pixels are drawn)
    # Samples along each ray: the importance sampling needs two coarse depths to draw between;
    # NeRF takes 64 and 128, and every sample is a row through the MLP per ray.
    coarse: Annotated[int, Range(ge=2, le=1024)] = 32
    fine: Annotated[int, Range(ge=1, le=1024)] = 32
    layers: Annotated[int, Range(ge=1, le=64)] = 4
    width: Annotated[int, Range(ge=2, le=4096)] = 128  # the colour head is width / 2 wide
    frequencies: Annotated[int, Range(ge=0, le=MAX_FREQUENCIES)] = 6
    direction_frequencies: Annotated[int, Range(ge=0, le=MAX_FREQUENCIES)] = 4  # NeRF's L for the viewing direction
    depth_input: bool = False  # the encoder reads RGB only, as the NeRF-RL and SNeRL papers
    semantic: bool = False  # SNeRL's semantic and feature fields
    classes: Annotated[int, Range(ge=0)] = 0  # semantic classes (objects + background); set from the dataset
    # SNeRL's distilled features (qsgf.baselines.teachers): "efficientnet" (ships in a package)
    # or "file" (feature maps computed elsewhere, e.g. DINO's, at `teacher_file`).
    teacher: str = "efficientnet"
    teacher_file: str = ""
    feature_dim: Annotated[int, Range(ge=0)] = 0  # set from the teacher
    # Loss weights beside the RGB loss (of order 1): up to 1000 (a huge weight makes the loss infinite).
    ce_weight: Annotated[float, Range(ge=0, le=1000)] = 0.004
    feature_weight: Annotated[float, Range(ge=0, le=1000)] = 0.04
    # NeRF-RL's per-object latents and compositional field (SNeRL: false, one scene latent).
    per_object: bool = True
    objects: tuple[str, ...] = ()  # object names with a latent each; (): every object the dataset shows
    object_latent: Annotated[int, Range(ge=1, le=4096)] = 32  # size of each object's latent; z is slots x object_latent
    # Set from the dataset (qsgf.pretraining.config.resolve): the latents' objects in order
    # ("rest": the objects not named), and per segmentation id its slot (0: background).
    slots: tuple[str, ...] = ()
    slot_of_id: tuple[int, ...] = ()


REST = "rest"  # the slot of the objects `objects` does not name


def object_slots(table: dict[int, tuple[str, str]], seen: set[int], objects: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """(slots, slot_of_id) of a segmentation table (id -> (object, part); 0 background) given
    the ids a dataset shows (`seen`): each named object (or, with none named, each object
    seen) is a slot 1..K; with names, every other object seen is the slot "rest"."""
    names = {o for i, (o, _) in table.items() if i != 0}
    if objects:
        unknown = sorted(set(objects) - names)
        if unknown:
            raise ValueError(f"nerf.objects: {unknown} are not objects of the dataset's segmentation; its objects: {sorted(names)}")
        rest = sorted({table[i][0] for i in seen if i in table and i != 0} - set(objects))
        slots = tuple(objects) + ((REST,) if rest else ())
    else:
        slots = tuple(sorted({table[i][0] for i in seen if i in table and i != 0}))
    if not slots:
        raise ValueError("dataset: NeRF-RL's object latents need objects in the segmentation; it shows none")
    return slots, slot_ids(table, slots)


def slot_ids(table: dict[int, tuple[str, str]], slots: tuple[str, ...]) -> tuple[int, ...]:
    """Per segmentation id of `table`, its object's slot: 1 + the index of its name in `slots`,
    else the "rest" slot if there is one, else 0 (background)."""
    slot_of_id = [0] * (max(table) + 1)
    for i, (o, _) in table.items():
        if i != 0:
            slot_of_id[i] = 1 + slots.index(o) if o in slots else (1 + slots.index(REST) if REST in slots else 0)
    return tuple(slot_of_id)


def compose(sigmas: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The scene's density and values at each point from the objects': sigmas (K, ...) and
    values (K, ..., C) -> sigma = sum_k sigma_k (...), value = sum_k sigma_k v_k / sigma
    (..., C); where every density is 0 the value is the objects' mean."""
    sigma = sigmas.sum(0)
    weights = sigmas / sigma.clamp_min(1e-10)
    weights = torch.where(sigma > 0, weights, torch.full_like(weights, 1.0 / len(sigmas)))
    return sigma, (weights[..., None] * values).sum(0)


class ObjectEncoder(nn.Module):
    """NeRF-RL's encoder: Omega (with a mask channel) run once per object slot on the views'
    RGB times that object's mask; z (B, slots x object_latent) concatenates the objects'
    latents in slot order. It needs the views' segmentation (the simulator's ids)."""

    def __init__(self, encoder: EncoderConfig, config: NeRFConfig):
        super().__init__()
        if not config.slots or not config.slot_of_id:
            raise ValueError("nerf.slots: NeRF-RL's object encoder needs its objects (set from the dataset)")
        self.omega = MultiViewEncoder(dataclasses.replace(encoder, latent=config.object_latent, mask=True))
        self.slots = tuple(config.slots)
        self.object_latent = config.object_latent
        self.latent_dim = len(self.slots) * config.object_latent
        self.register_buffer("slot_of_id", torch.tensor(config.slot_of_id, dtype=torch.int64), persistent=False)

    def check_segmentation_table(self, table: dict[int, tuple[str, str]], where: str) -> None:
        """Raise unless `table` (an env's or a dataset's id -> (object, part)) gives every id the
        slot the pretraining's did: the same scene, built the same way."""
        theirs, ours = slot_ids(table, self.slots), tuple(self.slot_of_id.tolist())
        n = max(len(theirs), len(ours))
        pad = lambda t: t + (0,) * (n - len(t))
        if pad(theirs) != pad(ours):
            bad = [i for i, (a, b) in enumerate(zip(pad(theirs), pad(ours))) if a != b]
            raise ValueError(
                f"{where}: its segmentation ids name other objects than the NeRF-RL pretraining's "
                f"(ids {bad[:8]} differ; objects {list(self.slots)}): pretrain on data of this task"
            )

    def masks(self, segmentation: torch.Tensor) -> torch.Tensor:
        """(K, B, V, H, W) float: each slot's pixels (ids the table does not know: background)."""
        ids = segmentation.long()
        known = (ids >= 0) & (ids < len(self.slot_of_id))
        slot = torch.where(known, self.slot_of_id[ids.clamp(0, len(self.slot_of_id) - 1)], torch.zeros_like(ids))
        return torch.stack([(slot == k + 1).float() for k in range(len(self.slots))])

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor, segmentation: torch.Tensor | None = None
    ) -> torch.Tensor:
        if segmentation is None:
            raise ValueError(
                "segmentation: NeRF-RL's object encoder needs the views' segmentation (the simulator's ids, "
                "(V, H, W) per step, as datasets and environments give it)"
            )
        masks = self.masks(segmentation)  # (S, B, V, H, W)
        S, B = masks.shape[:2]
        fold = lambda t: t[None].expand(S, *t.shape).reshape(S * B, *t.shape[1:])
        z = self.omega(
            (rgb[None] * masks[..., None]).reshape(S * B, *rgb.shape[1:]), fold(depth), fold(K), fold(cam2world), mask=masks.flatten(0, 1)
        )
        return z.reshape(S, B, -1).transpose(0, 1).reshape(B, self.latent_dim)


def composite(sigma: torch.Tensor, values: torch.Tensor, t: torch.Tensor, far: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Volumetric rendering of samples at depths t (R, S) with densities sigma (R, S) and
    values (R, S, C): returns (R, C) and the weights (R, S). The last interval ends at `far`."""
    delta = torch.cat([t[:, 1:] - t[:, :-1], (far[:, None] - t[:, -1:]).clamp_min(0)], dim=1)
    alpha = 1 - torch.exp(-sigma * delta)
    transmittance = torch.exp(-torch.cumsum(torch.cat([torch.zeros_like(sigma[:, :1]), sigma[:, :-1] * delta[:, :-1]], 1), 1))
    weights = transmittance * alpha
    return (weights[..., None] * values).sum(1), weights


def stratified(near: torch.Tensor, far: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """(R, n) depths, one uniform draw in each of n equal bins of [near, far] (bin centres
    without a generator)."""
    u = torch.rand(len(near), n, generator=generator) if generator is not None else torch.full((len(near), n), 0.5)
    u, edges = u.to(near.device), torch.linspace(0, 1, n + 1, device=near.device)  # drawn on the CPU (the generator's)
    frac = edges[:-1] + (edges[1:] - edges[:-1]) * u
    return near[:, None] + (far - near)[:, None] * frac


def importance(t: torch.Tensor, weights: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """n depths drawn from the piecewise-constant density of the coarse weights (inverse CDF)."""
    w = weights[:, :-1] + 1e-5
    pdf = w / w.sum(1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, 1)], 1)
    u = torch.rand(len(t), n, generator=generator) if generator is not None else torch.linspace(0, 1, n).expand(len(t), n)
    u = u.to(t.device)
    idx = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(1, cdf.shape[1] - 1)
    lo, hi = torch.gather(cdf, 1, idx - 1), torch.gather(cdf, 1, idx)
    t_lo, t_hi = torch.gather(t, 1, idx - 1), torch.gather(t, 1, idx)
    frac = (u - lo) / (hi - lo).clamp_min(1e-8)
    return t_lo + frac * (t_hi - t_lo)


def camera_rays(K: torch.Tensor, cam2world: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Origins and directions (H*W, 3) of pixel centres; t along a direction is the depth."""
    pixels = {"dtype": torch.float64, "device": K.device}
    v, u = torch.meshgrid(torch.arange(H, **pixels) + 0.5, torch.arange(W, **pixels) + 0.5, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
    d_cam = pix @ torch.linalg.inv(K.double()).T
    c2w = cam2world.double()
    return c2w[:3, 3].expand(len(pix), 3).float(), (d_cam @ c2w[:3, :3].T).float()


def box_interval(origins: torch.Tensor, dirs: torch.Tensor, box) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test: (near, far, hit) of each ray against the box (xmin, ymin, zmin, xmax, ymax, zmax)."""
    b = torch.as_tensor(box, dtype=origins.dtype, device=origins.device)
    inv = 1 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t0, t1 = (b[:3] - origins) * inv, (b[3:] - origins) * inv
    near = torch.minimum(t0, t1).max(-1).values.clamp_min(1e-3)
    far = torch.maximum(t0, t1).min(-1).values
    return near, far, far > near


class FieldMLP(nn.Module):
    """(gamma(x) (+) x, z) -> density (softplus) [and SNeRL's class logits, features];
    with gamma(d) (+) d of the viewing direction also, the colour (sigmoid RGB), as NeRF."""

    def __init__(self, latent: int, cfg: NeRFConfig):
        super().__init__()
        self.cfg = cfg
        self.point_inputs = 3 + 6 * cfg.frequencies
        layers: list[nn.Module] = []
        for i in range(cfg.layers):
            # In place: nothing else reads a Linear's output.
            layers += [nn.Linear(self.point_inputs + latent if i == 0 else cfg.width, cfg.width), nn.ReLU(inplace=True)]
        self.body = nn.Sequential(*layers)
        self.extra = (cfg.classes + cfg.feature_dim) if cfg.semantic else 0
        self.head = nn.Linear(cfg.width, 1 + self.extra)
        view = 3 + 6 * cfg.direction_frequencies
        self.colour = nn.Sequential(nn.Linear(cfg.width + view, cfg.width // 2), nn.ReLU(inplace=True), nn.Linear(cfg.width // 2, 3))

    def forward(self, x: torch.Tensor, d: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x points (..., 3), d unit viewing directions (..., 3), z (..., L), broadcastable against
        each other -> density (...), values (..., C) at their broadcast shape.

        The first layer of the body, W [x, gamma(x), z] + b, is computed as W_x [x, gamma(x)] + b
        plus W_z z, and the colour layer's W [h, d, gamma(d)] as W_h h + W_d [d, gamma(d)]: the
        same function, with each product taken at the shape its input has, so that a ray's
        direction (R, 1, 3) and an object's latent (K, R, 1, L) are not repeated at every point
        and object before the products (NeRF-RL's composition evaluates K fields at the same
        points)."""
        first, P = self.body[0], self.point_inputs
        point = F.linear(torch.cat([x, positional_encoding(x, self.cfg.frequencies)], -1), first.weight[:, :P], first.bias)
        h = self.body[2:](torch.relu(point + F.linear(z, first.weight[:, P:])))
        out = self.head(h)
        colour, W = self.colour[0], self.cfg.width
        direction = F.linear(torch.cat([d, positional_encoding(d, self.cfg.direction_frequencies)], -1), colour.weight[:, W:])
        rgb = self.colour[2](torch.relu(F.linear(h, colour.weight[:, :W], colour.bias) + direction))
        values = [torch.sigmoid(rgb)]
        if self.extra:
            values += [out[..., 1 : 1 + self.cfg.classes], out[..., 1 + self.cfg.classes :]]  # features: linear, as SNeRL's head
        return F.softplus(out[..., 0]), torch.cat(values, -1)


TEACHERS = ("efficientnet", "file")


class NeRFRL(nn.Module):
    """NeRF-RL; with `semantic` = True, SNeRL."""

    def __init__(self, encoder: EncoderConfig, config: NeRFConfig, workspace, scene_center, scene_scale: float):
        super().__init__()
        if config.semantic and config.classes < 2:
            raise ValueError("snerl.classes: the semantic field needs the number of object classes (set from the dataset)")
        if config.semantic and (config.teacher not in TEACHERS or config.feature_dim < 1):
            raise ValueError(
                f"snerl.teacher must be one of {TEACHERS} with its feature_dim set (from the teacher), "
                f"got {config.teacher!r} with feature_dim {config.feature_dim}"
            )
        self._teacher = None  # EfficientNet-Lite0, built on first use; not part of the saved state
        self.encoder = ObjectEncoder(encoder, config) if config.per_object else MultiViewEncoder(encoder)
        self.config = config
        field_latent = config.object_latent if config.per_object else encoder.latent
        self.coarse = FieldMLP(field_latent, config)
        self.fine = FieldMLP(field_latent, config)
        self.workspace = tuple(workspace)
        self.register_buffer("center", torch.tensor(scene_center, dtype=torch.float32))
        self.scale = float(scene_scale)

    def field(self, field: FieldMLP, x: torch.Tensor, view: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Density and values at points x (R, S, 3) seen along `view` (R, 1, 3), for rays' z (R, L): one
        field of z, or with `per_object` the composition of the objects' fields (`compose`)."""
        if not self.config.per_object:
            return field(x, view, z[:, None])
        zk = z.reshape(len(z), -1, self.config.object_latent).transpose(0, 1)  # (K, R, L_k)
        sigmas, values = field(x, view, zk[:, :, None])  # broadcast to (K, R, S)
        return compose(sigmas, values)

    def render_rays(
        self, z: torch.Tensor, origins: torch.Tensor, dirs: torch.Tensor, generator: torch.Generator | None
    ) -> dict[str, torch.Tensor]:
        """z (R, L) per ray; returns coarse and fine (R, C) values, zero for rays that miss the workspace."""
        near, far, hit = box_interval(origins, dirs, self.workspace)
        near, far = torch.where(hit, near, torch.zeros_like(near)), torch.where(hit, far, torch.ones_like(far))
        out = {}
        t = stratified(near, far, self.config.coarse, generator)
        for name, field, t_s in (("coarse", self.coarse, t), ("fine", self.fine, None)):
            if t_s is None:
                t_s = torch.sort(
                    torch.cat([t, importance(t, out["coarse_weights"].detach(), self.config.fine, generator).detach()], 1), 1
                ).values
            x = (origins[:, None] + t_s[..., None] * dirs[:, None] - self.center) / self.scale
            view = F.normalize(dirs, dim=-1)[:, None]  # (R, 1, 3): one direction per ray
            sigma, values = self.field(field, x, view, z)
            value, weights = composite(sigma, values, t_s, far)
            if values.shape[-1] > 3:
                # SNeRL's semantic and feature maps composite with the weights held fixed, so that
                # their losses shape those fields, not the density (as its authors' code does).
                value = torch.cat([value[:, :3], (weights.detach()[..., None] * values[..., 3:]).sum(1)], -1)
            out[name] = value * hit[:, None]
            out[f"{name}_weights"] = weights
        return out

    def teacher_features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, H, W, feature_dim): the teacher's features of the target views, from the batch
        (`snerl.teacher = "file"`) or by EfficientNet-Lite0 on the target RGB; 0 at pixels
        outside the workspace, like every other target (rays there render nothing)."""
        if "target_teacher" in batch:
            return batch["target_teacher"]
        if self.config.teacher != "efficientnet":
            raise ValueError('snerl.teacher = "file": the samples carry no teacher features; give snerl.teacher_file')
        if self._teacher is None:
            from qsgf.baselines.teachers import EfficientNetTeacher

            object.__setattr__(self, "_teacher", EfficientNetTeacher())  # not a submodule: its weights ship with a package
        features = self._teacher.to(batch["target_rgb"].device)(batch["target_rgb"])
        inside = batch.get("target_inside")
        return features if inside is None else features * inside[..., None].to(features.dtype)

    def _targets(self, batch, i: int, pixels: torch.Tensor, teacher: torch.Tensor | None) -> dict[str, torch.Tensor]:
        tgt = {"rgb": batch["target_rgb"][i].reshape(-1, 3)[pixels]}
        if self.config.semantic:
            tgt["object"] = batch["target_object"][i].reshape(-1)[pixels]
            tgt["features"] = teacher[i].reshape(-1, self.config.feature_dim)[pixels]
        return tgt

    def _rays(self, batch, z, pixels_per_sample, generator):
        H, W = batch["target_rgb"].shape[1:3]
        teacher = self.teacher_features(batch) if self.config.semantic else None
        origins, dirs, zs, targets = [], [], [], []
        for i in range(len(z)):
            o, d = camera_rays(batch["target_K"][i], batch["target_cam2world"][i], H, W)
            pix = pixels_per_sample(i, H * W).to(o.device)
            origins.append(o[pix])
            dirs.append(d[pix])
            zs.append(z[i].expand(len(pix), -1))
            targets.append(self._targets(batch, i, pix, teacher))
        return torch.cat(origins), torch.cat(dirs), torch.cat(zs), {k: torch.cat([t[k] for t in targets]) for k in targets[0]}

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(1_000_003 + step)
        z = self.encoder(batch["rgb"], batch["depth"], batch["K"], batch["cam2world"], batch.get("segmentation"))
        o, d, zr, tgt = self._rays(batch, z, lambda i, n: torch.randperm(n, generator=g)[: self.config.rays], g)
        out = self.render_rays(zr, o, d, g)
        rgb_loss = sum(((out[k][:, :3] - tgt["rgb"]) ** 2).mean() for k in ("coarse", "fine"))
        losses = {"rgb": rgb_loss, "psnr": torch.tensor(psnr(out["fine"][:, :3].detach().clamp(0, 1), tgt["rgb"]))}
        total = rgb_loss
        if self.config.semantic:
            # SNeRL's loss on both the coarse and the fine renders: rgb + 0.004 CE + 0.04 feature MSE.
            c = self.config.classes
            ce = sum(F.cross_entropy(out[k][:, 3 : 3 + c], tgt["object"]) for k in ("coarse", "fine"))
            feat = sum(((out[k][:, 3 + c :] - tgt["features"]) ** 2).mean() for k in ("coarse", "fine"))
            total = total + self.config.ce_weight * ce + self.config.feature_weight * feat
            losses.update(ce=ce, feature=feat)
        losses["total"] = total
        return losses

    @torch.no_grad()
    def render_image(self, batch: dict[str, torch.Tensor], i: int, chunk: int = 4096) -> torch.Tensor:
        """(H, W, C) fine values of every pixel of sample i's target view (evenly spaced samples)."""
        H, W = batch["target_rgb"].shape[1:3]
        seg = batch.get("segmentation")
        z = self.encoder(
            batch["rgb"][i : i + 1],
            batch["depth"][i : i + 1],
            batch["K"][i : i + 1],
            batch["cam2world"][i : i + 1],
            None if seg is None else seg[i : i + 1],
        )
        o, d = camera_rays(batch["target_K"][i], batch["target_cam2world"][i], H, W)
        parts = [
            self.render_rays(z.expand(len(o[j : j + chunk]), -1), o[j : j + chunk], d[j : j + chunk], None)["fine"]
            for j in range(0, len(o), chunk)
        ]
        return torch.cat(parts).reshape(H, W, -1)

    @torch.no_grad()
    def metrics(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """Novel-view PSNR of the target RGB."""
        p = [psnr(self.render_image(batch, i)[..., :3].clamp(0, 1), batch["target_rgb"][i]) for i in range(len(batch["rgb"]))]
        return {"psnr": sum(p) / len(p)}

    @torch.no_grad()
    def picture_rows(self, batch: dict[str, torch.Tensor]) -> list[list[torch.Tensor]]:
        """Per sample: inputs | target | rendered RGB [| SNeRL's rendered features]."""
        rows = []
        for i in range(len(batch["rgb"])):
            img = self.render_image(batch, i)
            row = [*batch["rgb"][i], batch["target_rgb"][i], img[..., :3].clamp(0, 1)]
            if self.config.semantic:  # the first three feature channels, stretched to the image's range
                f = img[..., 3 + self.config.classes : 6 + self.config.classes]
                row.append((f - f.amin()) / (f.amax() - f.amin()).clamp_min(1e-6))
            rows.append(row)
        return rows
