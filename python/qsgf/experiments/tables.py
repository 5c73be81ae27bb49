"""The tables of `qsgf experiment`: results.md laid out as the paper's Tables I and II, its
ablations and the linear probe, with one CSV per table named after it."""

from __future__ import annotations

import csv
from pathlib import Path

from qsgf.atomic import atomic_path
from qsgf.envs.registry import simulator
from qsgf.experiments.grid import ExperimentConfig, algorithms_for

# What an offline cell reports of its best-evaluated checkpoint, evaluated again (qsgf.rl.runner).
SELECTED_KEYS = ("selected_mean", "selected_std", "selected_success_rates", "selected_steps", "selected_episodes")


def _fmt(r: dict | None, prefix: str = "") -> str:
    if r is None:
        return "-"
    if not r["ok"]:
        return "failed"
    if f"{prefix}mean" not in r:
        return "-"
    return f"{r[prefix + 'mean']:.2f} ± {r[prefix + 'std']:.2f}"


def _probe_cell(row: dict, key: str) -> str:
    r = row[key]
    rest = f", at rest {r['at_rest_mm']:.1f}" if "at_rest_mm" in r else ""
    return f"{r['position_mm']:.1f}" + (f" / {r['orientation_deg']:.1f}°" if "orientation_deg" in r else "") + rest


def write_tables(
    cfg: ExperimentConfig, results: dict[str, dict], root: Path, wall_s: float | None = None, probes: dict[tuple, dict] | None = None
) -> list[Path]:
    """results.md (all tables, failures listed with their errors) and one CSV per table;
    `probes` ((task, method, mode, inputs) -> qsgf.probe result) make a table of their own."""
    main_mode, main_inputs = cfg.semantic_modes[0], cfg.input_views[0]
    by = {
        (r["cell"]["task"], r["cell"]["method"], r["cell"]["algorithm"], r["cell"]["mode"], r["cell"]["inputs"]): r
        for r in results.values()
    }
    tables = []  # (title, header, rows, CSV name)
    ms = [t for t in cfg.tasks if simulator(t).online_rl]
    rm = [t for t in cfg.tasks if not simulator(t).online_rl]
    if ms:
        rows = [[t.split(":")[1], *[_fmt(by.get((t, m, "dapg", main_mode, main_inputs))) for m in cfg.methods]] for t in ms]
        tables.append(
            ("Table I: ManiSkill tasks, DAPG (success rate, mean ± std over seeds)", ["task", *cfg.methods], rows, "maniskill-dapg")
        )
    if rm:
        rows = [
            [t.split(":")[1], a.upper(), *[_fmt(by.get((t, m, a, main_mode, main_inputs))) for m in cfg.methods]]
            for t in rm
            for a in algorithms_for(cfg, t)
        ]
        tables.append(
            ("Table II: robomimic tasks (success rate, mean ± std over seeds)", ["task", "algorithm", *cfg.methods], rows, "robomimic")
        )
        selected = [r for r in results.values() if r["ok"] and "selected_mean" in r]
        if selected:
            rows = [
                [t.split(":")[1], a.upper(), *[_fmt(by.get((t, m, a, main_mode, main_inputs)), "selected_") for m in cfg.methods]]
                for t in rm
                for a in algorithms_for(cfg, t)
            ]
            tables.append(
                (
                    "Table II, the checkpoint robomimic keeps: each seed's best-evaluated policy, evaluated again on "
                    f"{selected[0]['selected_episodes']} fresh episodes (success rate, mean ± std over seeds)",
                    ["task", "algorithm", *cfg.methods],
                    rows,
                    "robomimic-selected",
                )
            )
    if len(cfg.semantic_modes) > 1:
        rows = [
            [t.split(":")[1], a, *[_fmt(by.get((t, cfg.methods[0], a, mode, main_inputs))) for mode in cfg.semantic_modes]]
            for t in cfg.tasks
            for a in algorithms_for(cfg, t)
        ]
        tables.append(("Ablation: semantic levels", ["task", "algorithm", *cfg.semantic_modes], rows, "ablation-semantic-levels"))
    if len(cfg.input_views) > 1:
        rows = [
            [t.split(":")[1], a, *[_fmt(by.get((t, cfg.methods[0], a, main_mode, i))) for i in cfg.input_views]]
            for t in cfg.tasks
            for a in algorithms_for(cfg, t)
        ]
        views = [f"{i} views" for i in cfg.input_views]
        tables.append(("Ablation: number of input views", ["task", "algorithm", *views], rows, "ablation-input-views"))
    probed_methods = [m for m in cfg.methods if any(k[1] == m for k in (probes or {}))]
    if probed_methods:
        rows = []
        for t in cfg.tasks:
            mine = {k[1]: v for k, v in probes.items() if k[0] == t and k[2] == main_mode and k[3] == main_inputs}
            if mine:
                first = next(iter(mine.values()))
                rows.append(
                    [
                        t.split(":")[1],
                        _probe_cell(first, "proprio"),
                        *[
                            f"{_probe_cell(mine[m], 'encoder')} (random {_probe_cell(mine[m], 'random_encoder')})" if m in mine else "-"
                            for m in probed_methods
                        ],
                    ]
                )
        tables.append(
            (
                "Linear probe: the object's pose from the state, on held-out RL episodes (position error mm / orientation "
                "error °, then the position error on the steps before the object moves; lower is better; in brackets "
                "the same architecture untrained)",
                ["task", "proprio", *probed_methods],
                rows,
                "linear-probe",
            )
        )
    done = [r for r in results.values() if r["ok"]]
    evaluation = sorted({(r.get("episodes"), r.get("horizon")) for r in done}, key=str)
    lines = [
        f"# {cfg.name}: results",
        "",
        f"Success rate, mean ± std over seeds {list(cfg.seeds)}; each seed evaluated over "
        + ", ".join(f"{e} episodes at horizon {h}" for e, h in evaluation)
        + " (an episode ends at its first success)."
        + (f" Wall time of this run: {wall_s / 60:.1f} min (products found from earlier runs not redone)." if wall_s is not None else "")
        + f" Semantics of the learned methods: {cfg.semantics.masks} masks, {cfg.semantics.embedder} embedder."
        + " Curves: curves/*.png. Every cell: cells.json.",
        "",
    ]
    written = []
    for title, header, rows, name in tables:
        lines += [f"## {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in rows] + [""]
        path = root / f"{name}.csv"
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
        written.append(path)
    failures = [r for r in results.values() if not r["ok"]]
    if failures:
        lines += ["## Failed cells", ""] + [f"- {'/'.join(str(v) for v in r['cell'].values())}: {r['error']}" for r in failures] + [""]
    md = root / "results.md"
    with atomic_path(md) as tmp:
        Path(tmp).write_text("\n".join(lines))
    return [md, *written]
