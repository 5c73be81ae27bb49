"""What each `qsgf` subcommand does (qsgf.cli parses the command line and calls these): one
handler per command, which reads its flags, calls the library and prints what it made. Each
imports its library inside, so that `qsgf --help` and the light commands start without
torch's import."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


class CommandError(Exception):
    """A command's one-line refusal (its message names the argument), exit status 2."""


def cmd_demo(args: argparse.Namespace) -> int:
    from qsgf import demo, set_num_threads

    if args.threads:
        set_num_threads(args.threads)
    cfg = demo.DemoConfig(out=Path(args.out), size=args.size, views=args.views, steps=args.steps, seed=args.seed)
    print(f"qsgf demo: tabletop scene, {cfg.views} views at {cfg.size}x{cfg.size}, fitting for {cfg.steps} steps ...", flush=True)
    r = demo.run(cfg)
    print(f"  {r['gaussians']} Gaussians, RGB + 3-d semantics (C = 6), {r['threads']} threads")
    print(f"  render {r['views']} views: forward {r['forward_ms']:.1f} ms, backward {r['backward_ms']:.1f} ms (median per step)")
    print(f"  fit: L1 {r['loss_first']:.4f} -> {r['loss_last']:.4f}, RGB PSNR {r['psnr_start']:.1f} -> {r['psnr_fitted']:.1f} dB")
    print(f"  pictures: {r['scene_png']} (RGB | semantics | alpha | depth), {r['fit_png']} (start | fitted | target | semantics)")
    return 0


def cmd_collect(args: argparse.Namespace) -> int:
    from qsgf.data.collect import CollectConfig, collect

    if args.control_mode and args.policy != "demo":
        raise CommandError(
            f"--control-mode: read by ManiSkill demonstration replays only (--policy demo); this run's policy is {args.policy!r}"
        )
    if args.mesh_detail is not None and args.views == 0:
        raise CommandError("--mesh-detail: read when there are cameras; --views 0 renders none")
    cfg = CollectConfig(
        env=args.env,
        out=Path(args.out),
        episodes=args.episodes,
        steps=args.steps,
        cameras=tuple(args.cameras.split(",")) if args.cameras else None,
        views=args.views,
        width=args.size,
        height=args.size,
        policy=args.policy,
        seed=args.seed,
        overwrite=args.overwrite,
        ring_subset=integers(args.ring_subset, "--ring-subset"),
        wrist=args.wrist,
        action_noise=args.noise,
        demo_replays=args.replays,
        recoveries=args.recoveries,
        successes_only=not args.failures,
        workers=args.workers,
        mesh_detail=1.0 if args.mesh_detail is None else args.mesh_detail,
        **({"control_mode": args.control_mode} if args.control_mode else {}),
    )
    r = collect(cfg, progress=not args.quiet)
    print(
        f"qsgf collect: wrote {r['path']}: {r['episodes']} episodes ({r['resumed']} kept from an interrupted run, "
        f"{r['new_episodes']} new, {r['successes_new']} of them successful) in {r['seconds']:.0f} s"
    )
    return 0


def cmd_dataset_info(args: argparse.Namespace) -> int:
    from qsgf.atomic import check_not_an_input, check_sibling
    from qsgf.data.sheets import contact_sheet, describe

    if args.png:
        check_not_an_input(args.png, {"dataset": args.file}, "--png")
    sheet = None if args.png is None else check_sibling(args.png or Path(args.file).with_suffix(".png"), "--png")
    print(describe(args.file))
    if sheet is None:
        return 0
    png = contact_sheet(args.file, sheet)
    if png is None:
        print("  no cameras (low-dimensional state only): no contact sheet")
    else:
        print(f"  contact sheet (RGB | depth | segmentation, frames x views): {png}")
    return 0


def cmd_dataset_export(args: argparse.Namespace) -> int:
    from qsgf.data.robomimic_export import export_robomimic

    out = export_robomimic(args.file, args.out, overwrite=args.overwrite)
    print(f"qsgf dataset export-robomimic: wrote {out}")
    return 0


def cmd_dataset_import(args: argparse.Namespace) -> int:
    from qsgf.data.robomimic_export import import_robomimic

    out = import_robomimic(
        args.file,
        args.out,
        cameras=args.cameras.split(",") if args.cameras else None,
        views=args.views,
        width=args.size,
        height=args.size,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(f"qsgf dataset import-robomimic: wrote {out}")
    return 0


def cmd_dataset_rerender(args: argparse.Namespace) -> int:
    from qsgf.data.robomimic_export import rerender_dataset

    out = rerender_dataset(
        args.file,
        args.out,
        views=args.views,
        ring_subset=integers(args.ring_subset, "--ring-subset"),
        width=args.size,
        height=args.size,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    print(f"qsgf dataset rerender: wrote {out}")
    return 0


def cmd_semantics(args: argparse.Namespace) -> int:
    from qsgf.semantics.autoencoder import TrainConfig
    from qsgf.semantics.checkpoints import ModelOptions
    from qsgf.semantics.maps import compute_maps, preview

    given = {  # the models' flags given (None: left out, their defaults are ModelOptions')
        name: value
        for name, value in (
            ("clip_checkpoint", args.clip_checkpoint),
            ("clip_model", args.clip_model),
            ("sam_checkpoint", args.sam_checkpoint),
            ("sam_model", args.sam_model),
            ("sam_points_per_side", args.sam_points_per_side),
        )
        if value is not None
    }
    for name in given:
        flag = "--" + name.replace("_", "-")
        if name.startswith("clip_") and args.embedder != "clip":
            raise CommandError(f"{flag}: read by the clip embedder only; this run embeds with {args.embedder!r} (add --embedder clip)")
        if name.startswith("sam_") and args.masks != "sam":
            raise CommandError(f"{flag}: read by SAM masks only; this run takes {args.masks!r} masks (add --masks sam)")
    models = ModelOptions(**given, device=str(device_of(args)))
    from qsgf.atomic import check_sibling
    from qsgf.semantics.maps import default_output

    maps = Path(args.out) if args.out else default_output(Path(args.dataset), args.masks, args.embedder, args.mode)
    if maps.suffix == ".png":
        raise CommandError(f"--out: {maps} is the name of the maps' preview image; give the maps an .h5 name")
    check_sibling(maps.with_suffix(".png"), "preview")  # before anything is computed
    r = compute_maps(
        args.dataset,
        embedder=args.embedder,
        mode=args.mode,
        out=args.out,
        masks=args.masks,
        models=models,
        train=TrainConfig(epochs=args.epochs, lr=args.lr),
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    if r["cached"]:
        print(f"qsgf semantics: {r['path']} is up to date")
        return 0
    png = preview(args.dataset, r["path"])
    print(
        f"qsgf semantics: {r['regions']} regions, {r['dim']}-d features -> 3-d codes (autoencoder L_ae {r['loss_first']:.4f} -> {r['loss_last']:.4f}) "
        f"in {r['seconds']:.0f} s\n  maps: {r['path']}\n  autoencoder: {r['autoencoder']}\n  preview (RGB | map): {png}"
    )
    return 0


def cmd_pretrain(args: argparse.Namespace) -> int:
    from qsgf import config as config_io
    from qsgf.pretraining import PretrainConfig
    from qsgf.pretraining.train import pretrain

    cfg = config_io.load(PretrainConfig, args.config, config_io.parse_overrides(args.set))
    r = pretrain(cfg, resume=not args.restart, progress=not args.quiet)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    # Each method has its own held-out metrics (QGFS: novel-view PSNR and SSIM; CNN-AE: PSNR; CURL: accuracy).
    held = {k.split("/", 1)[1]: v for k, v in r.items() if k.startswith("eval/")}
    evals = (", held-out " + ", ".join(f"{k} {v:.3f}" for k, v in held.items())) if held else ""
    print(
        f"qsgf pretrain: {r['steps']} steps (resumed at {r['resumed_from']}) in {r['seconds']:.0f} s{evals}\n"
        f"  model: {r['out']}/model.pt\n  curves: {r['out']}/metrics.csv, TensorBoard: tensorboard --logdir {r['out']}/tb\n"
        f"  pictures: {r['out']}/images/"
    )
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from qsgf.pretraining.render import render_novel_views

    steps = tuple(integers(args.steps, "--steps") or ())
    for p in render_novel_views(args.checkpoint, args.dataset, args.out, episode=args.episode, steps=steps, device=device_of(args)):
        print(f"qsgf render: {p} (rows: ground truth | RGB | semantics | depth; one column per camera)")
    return 0


def cmd_probe(args: argparse.Namespace) -> int:
    from qsgf.atomic import check_not_an_input
    from qsgf.probe import check_out, probe, summary_line, write_result

    out = Path(args.out) if args.out else Path(args.checkpoint).with_name(f"probe-{Path(args.dataset).stem}.json")
    inputs = {"checkpoint": args.checkpoint, "dataset": args.dataset, "pretraining dataset": args.pretrain_data}
    check_not_an_input(out, inputs, "--out")
    check_out(out)
    result = probe(
        args.checkpoint, args.dataset, holdout=args.holdout, seed=args.seed, device=device_of(args), pretrain_data=args.pretrain_data
    )
    write_result(result, out)
    print(f"qsgf {summary_line(result)}\n  result: {out}")
    return 0


def cmd_train_rl(args: argparse.Namespace) -> int:
    from qsgf import config as config_io
    from qsgf.rl.config import RLConfig
    from qsgf.rl.runner import train_rl

    cfg = config_io.load(RLConfig, args.config, config_io.parse_overrides(args.set))
    r = train_rl(cfg, progress=not args.quiet)
    rates = ", ".join(f"{x:.2f}" for x in r["success_rates"])
    warm = f"; behaviour cloning alone {r['warm_start_mean']:.2f} +- {r['warm_start_std']:.2f}" if "warm_start_mean" in r else ""
    print(
        f"qsgf train-rl: {r['algorithm']} ({r['method']}) on {r['env']}: success {r['mean']:.2f} +- {r['std']:.2f} over seeds {r['seeds']} "
        f"({rates}; {r['episodes']} episodes each, horizon {r['horizon']}){warm}; dataset episodes successful: {r['dataset_success']:.2f}"
        f"\n  results: {cfg.out}/results.json\n  learning curve: {r['curve_png']}"
    )
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from qsgf.rl.policy import evaluate_checkpoint

    if args.video_episodes is not None and args.video is None:
        raise CommandError("--video-episodes: sets the episodes in the --video GIF, and this run records none; give --video")
    r = evaluate_checkpoint(
        args.run_dir,
        episodes=args.episodes,
        seed=args.seed,
        device=device_of(args),
        best=args.best,
        video=args.video,
        **({"video_episodes": args.video_episodes} if args.video_episodes is not None else {}),
        workers=args.workers,
    )
    which = " (best evaluation's policy)" if args.best else ""
    print(
        f"qsgf eval: {args.run_dir}{which}: success rate {r['success_rate']:.2f} over {args.episodes} episodes (mean return {r['return']:.2f})"
        + (f"\n  video: {args.video}" if args.video else "")
    )
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from qsgf import config as config_io
    from qsgf.experiments.grid import ExperimentConfig
    from qsgf.experiments.runner import run_experiment

    cfg = config_io.load(ExperimentConfig, args.config, config_io.parse_overrides(args.set))
    r = run_experiment(
        cfg, use_ray=args.ray is not None, ray_address=args.ray or None, source={"config": args.config, "overrides": args.set}
    )
    failed = [k for k, c in r["cells"].items() if not c["ok"]]
    print(
        f"qsgf experiment {cfg.name}: {len(r['cells']) - len(failed)} of {len(r['cells'])} cells done"
        + (f", {len(failed)} failed (listed in the table)" if failed else "")
    )
    print(Path(r["tables"][0]).read_text())
    print(f"  table: {r['tables'][0]}\n  learning curves: {r['root']}/curves/")
    return 0 if not failed else 1


def cmd_results(args: argparse.Namespace) -> int:
    from qsgf.experiments import ledger

    if not Path(args.ledger).is_file():
        raise CommandError(f"--ledger: no ledger at {args.ledger} (the tables are built from it; give the file)")
    if args.reproduce is not None and args.check:
        raise CommandError("--check: writes nothing; --reproduce runs a line again: give one")
    if args.reproduce is None and args.out is not None:
        raise CommandError("--out: the folder of --reproduce's products, and this run reproduces no line; give --reproduce N")
    if args.reproduce is not None:
        out = args.out or "results/reproduce"
        if Path(out).exists() and not Path(out).is_dir():
            raise CommandError(f"--out: {out} is a file; give a folder for the reproduced run's products")
        from qsgf.experiments.runner import reproduce

        r = reproduce(args.reproduce, args.ledger, out)
        verdict = "agrees with" if r["agrees"] else "differs from"
        print(
            f"qsgf results: line {r['line']} of {args.ledger} run again in {r['root']}: success rate {r['reproduced']:.2f}, "
            f"recorded {r['recorded']:.2f}; reset seeds {'the same' if r['same_reset_seeds'] else 'differ'}: it {verdict} the line"
        )
        return 0 if r["agrees"] else 1
    files = [Path(f) for f in args.files]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        raise CommandError(f"FILES: no file at {', '.join(missing)}")
    stale = ledger.rebuild(files, args.ledger, check=args.check)
    lines = len(ledger.read(args.ledger))
    if args.check:
        if stale:
            print(
                f"qsgf results: the tables of {', '.join(map(str, stale))} are not what {args.ledger} gives: run qsgf results",
                file=sys.stderr,
            )
            return 1
        print(f"qsgf results: every table of {len(files)} file(s) is what {args.ledger} ({lines} lines) gives")
    else:
        print(f"qsgf results: {len(stale)} of {len(files)} file(s) rewritten from {args.ledger} ({lines} lines)")
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from qsgf import doctor

    return doctor.run()


def cmd_config_list(args: argparse.Namespace) -> int:
    from qsgf.config import shipped

    for name, path in shipped().items():
        first = next((line.lstrip("# ").strip() for line in path.read_text().splitlines() if line.startswith("#")), "")
        print(f"{name:38s} {first}")
    return 0


def cmd_config_show(args: argparse.Namespace) -> int:
    from qsgf.config import shipped

    name = args.name.removesuffix(".toml").removeprefix("configs/")
    if name not in shipped():
        raise CommandError(f"name: qsgf ships no config {args.name!r}; `qsgf config list` names those it does")
    sys.stdout.write(shipped()[name].read_text())
    return 0


def cmd_save_pretrained(args: argparse.Namespace) -> int:
    from qsgf.pretrained import save_pretrained

    folder = save_pretrained(args.model, args.out)
    print(f"qsgf save-pretrained: {folder} (model.safetensors, config.json, README.md); load it with qsgf.load_encoder({str(folder)!r})")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    import qsgf

    print(f"qsgf {qsgf.__version__}; rasterizer threads: {qsgf.get_num_threads()} (RAYON_NUM_THREADS or qsgf.set_num_threads)")
    return 0


def device_of(args: argparse.Namespace):
    """The torch.device of --device (a one-line refusal naming the flag)."""
    from qsgf.devices import resolve_device

    return resolve_device(args.device, "--device")


def integers(text: str, flag: str) -> tuple[int, ...] | None:
    """ "0,1,2" -> (0, 1, 2); "" -> None."""
    if not text:
        return None
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise CommandError(f"{flag} must be comma-separated integers, e.g. 0,1; got {text!r}") from None
