"""The results ledger: one JSON line per finished RL seed, kept in the repository
(docs/results/ledger.jsonl), from which every results table of README.md and docs/RESULTS.md
is built (`qsgf results`), so that a table shows only what a run wrote and anyone can see
where each number came from.

A line holds what the seed measured (success rate over its evaluation episodes, their reset
seeds, horizon, gradient steps), what it was measured on (task, method, variant, algorithm,
seed, the resolved config's hash, the commit) and what it cost (the wall time of each stage,
the machine). `train-rl` appends a seed's line when the seed finishes, where its `ledger` names a
file (`qsgf experiment` passes its own); a line already there for the same run identity and
seed is not written twice.

A table is a block of a Markdown file between `<!-- ledger: KEY=VALUE ... -->` and
`<!-- /ledger -->`: the keys select lines (any field of a line, `experiment` for the variant's
experiment name), `rows` and `columns` name the fields the table is laid out by. `qsgf results`
rewrites every block from the ledger; `qsgf results --check` fails where a committed block is
not what the ledger gives.
"""

from __future__ import annotations

import fcntl
import json
import os
import platform
import re
import subprocess
from pathlib import Path

import numpy as np

from qsgf.atomic import atomic_path
from qsgf.reset_seeds import EVALUATION_START

LEDGER = Path("docs/results/ledger.jsonl")
FIELDS = (
    "task",
    "method",
    "variant",
    "algorithm",
    "seed",
    "success_rate",
    "episodes",
    "horizon",
    "reset_seeds",
    "gradient_steps",
    "commit",
    "config_sha256",
    "wall_s",
    "machine",
    "date",
)
BLOCK = re.compile(r"(<!-- ledger:(?P<spec>[^>]*)-->\n)(?P<body>.*?)(<!-- /ledger -->)", re.S)


def machine() -> dict:
    """Cores, CPU model and torch version of this machine."""
    import torch

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu": cpu, "torch": torch.__version__}


def commit() -> str:
    """The checkout's commit (short hash, "+dirty" when tracked files differ from it), or "" outside a checkout."""
    root = Path(__file__).resolve().parents[3]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""
    return head + ("+dirty" if dirty else "")


# The type each field must hold (bool is not an int here); success_rate also lies in [0, 1] and
# is a whole number of the episodes; seeds, episodes and steps are >= 0.
TYPES = {
    "task": str,
    "method": str,
    "variant": dict,
    "algorithm": str,
    "seed": int,
    "success_rate": (int, float),
    "episodes": int,
    "horizon": int,
    "reset_seeds": list,
    "gradient_steps": int,
    "commit": str,
    "config_sha256": str,
    "wall_s": dict,
    "machine": dict,
    "date": str,
}


def check_line(line: dict) -> dict:
    """A line with every field, each of its type and range; a one-line error naming the first
    that is missing or wrong."""
    if not isinstance(line, dict):
        raise ValueError(f"a ledger line is a JSON object, got {type(line).__name__}")
    missing = [k for k in FIELDS if k not in line]
    if missing:
        raise ValueError(f"ledger line of {line.get('task')}/{line.get('method')}/seed {line.get('seed')} lacks {missing}")
    for key, kind in TYPES.items():
        value = line[key]
        if isinstance(value, bool) or not isinstance(value, kind):
            raise ValueError(f"{key} must be {getattr(kind, '__name__', 'a number')}, got {value!r}")
    for key in ("seed", "episodes", "horizon", "gradient_steps"):
        if line[key] < 0:
            raise ValueError(f"{key} must be >= 0, got {line[key]}")
    rate, episodes = line["success_rate"], line["episodes"]
    if not (0.0 <= rate <= 1.0 and episodes > 0 and abs(rate * episodes - round(rate * episodes)) < 1e-6):
        raise ValueError(f"success_rate {rate!r} is not a share of {episodes} episodes in [0, 1]")
    seeds = line["reset_seeds"]
    if len(seeds) != episodes:
        raise ValueError(f"episodes {episodes}, but {len(seeds)} reset_seeds (one per evaluation episode)")
    outside = [s for s in seeds if isinstance(s, bool) or not isinstance(s, int) or not EVALUATION_START <= s < 2**32]
    if outside:
        raise ValueError(
            f"reset_seeds: {outside[0]!r} is outside the evaluation range {EVALUATION_START}..{2**32 - 1} "
            "(collection draws from below it: an evaluation there may start where training started)"
        )
    return line


def _text(path: Path, what: str) -> str:
    """The UTF-8 text of `path`, or a one-line error naming `what` and the file."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{what}: {path} is not UTF-8 text (byte {err.start}): give the Markdown or JSON-lines file itself") from None


def read(path: str | os.PathLike = LEDGER) -> list[dict]:
    """Every line of the ledger at `path` (none if there is no file); a malformed line is an
    error naming its number."""
    path = Path(path)
    if not path.exists():
        return []
    lines, seen = [], {}
    for n, text in enumerate(_text(path, "ledger").splitlines(), 1):
        if text.strip():
            try:
                line = check_line(json.loads(text))
            except (json.JSONDecodeError, ValueError) as err:
                raise ValueError(f"ledger {path}, line {n}: {err}") from None
            key = (line["config_sha256"], line["seed"])
            if key in seen:
                raise ValueError(f"ledger {path}, line {n}: the same run and seed as line {seen[key]} (a seed counts once)")
            seen[key] = n
            lines.append(line)
    return lines


def append(line: dict, path: str | os.PathLike) -> bool:
    """Appends `line` under an exclusive lock (seeds finish in processes side by side) unless a
    line of the same run identity (`config_sha256`) and seed is there; returns whether it wrote."""
    check_line(line)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.seek(0)
        for text in f.read().splitlines():
            if text.strip():
                old = json.loads(text)
                if old.get("config_sha256") == line["config_sha256"] and old.get("seed") == line["seed"]:
                    return False
        f.write(json.dumps(line, separators=(",", ":")) + "\n")
        f.flush()
        os.fsync(f.fileno())
    return True


def config_sha256(cfg, inputs: dict) -> str:
    """The hash of what a seed's result depends on: the run's identity (algorithm,
    hyperparameters, encoder settings, env) with the dataset and encoder as contents, and how
    long it trained and was evaluated; not its paths, workers, threads or device."""
    import hashlib
    from dataclasses import asdict

    from qsgf.rl.runner import run_identity, seed_settings

    identity = {**run_identity(asdict(cfg)), "dataset": inputs["dataset"], "inputs": inputs, "settings": seed_settings(cfg)}
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()


def seed_line(cfg, method: str, seed: int, record: dict, variant: dict, stage_costs: dict[str, float] | None = None) -> dict:
    """The ledger line of one finished seed of train-rl config `cfg` (qsgf.rl.config.RLConfig),
    from its final.json `record`; `variant` says which experiment and cell it belongs to,
    `stage_costs` what the products it stands on cost to make (qsgf.experiments.costs)."""
    import datetime

    final = record["final"]
    steps = final.get("gradient_steps", final.get("env_steps", record["curve"][-1]["steps"] if record["curve"] else 0))
    return {
        "task": cfg.env.id,
        "method": method,
        "variant": variant,
        "algorithm": cfg.algorithm,
        "seed": seed,
        "success_rate": final["success_rate"],
        "episodes": final["episodes"],
        "horizon": final["horizon"],
        "reset_seeds": final["reset_seeds"],
        "gradient_steps": steps,
        "commit": commit(),
        "config_sha256": config_sha256(cfg, record["inputs"]),
        "wall_s": {**(stage_costs or {}), "rl_seed": round(record["wall_s"], 1)},
        "machine": machine(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def record_seed(path: str | os.PathLike, variant: dict, stage_costs: dict[str, float], cfg, method: str, seed: int, record: dict) -> None:
    """`qsgf.rl.runner.train_rl`'s `on_finished` for the ledger at `path` (with functools.partial)."""
    append(seed_line(cfg, method, seed, record, variant, stage_costs), path)


# --- tables -----------------------------------------------------------------------------


def _field(line: dict, key: str):
    if key in ("experiment", "label"):
        return line["variant"].get(key, "")
    return line.get(key)


KEYS = (*FIELDS, "experiment", "label")  # what a block may select by, or lay out as rows and columns
LAYOUT = ("rows", "columns", "shows")  # a block's keys that lay it out instead of selecting
SHOWS = ("success", "cost")  # what a block's cells hold: success rates (the default), or what a cell cost


def _spec(text: str) -> dict[str, str]:
    spec = {}
    for part in text.split():
        key, sep, value = part.partition("=")
        if not sep:
            raise ValueError(f"ledger block <!-- ledger:{text}-->: {part!r} is not KEY=VALUE")
        if key == "shows":
            if value not in SHOWS:
                raise ValueError(f"ledger block <!-- ledger:{text}-->: shows={value} is none of {', '.join(SHOWS)}")
            spec[key] = value
            continue
        named = value.split(",") if key in ("rows", "columns") else [key]
        unknown = [k for k in named if k not in KEYS]
        if unknown:
            raise ValueError(f"ledger block <!-- ledger:{text}-->: {unknown} are not ledger fields ({', '.join(KEYS)})")
        spec[key] = value
    return spec


def select(lines: list[dict], spec: dict[str, str]) -> list[dict]:
    """The lines whose fields match every selecting key of `spec` (comma-separated values: any of them)."""
    chosen = []
    for line in lines:
        if all(str(_field(line, k)) in v.split(",") for k, v in spec.items() if k not in LAYOUT):
            chosen.append(line)
    return chosen


def cell_text(lines: list[dict]) -> str:
    """Mean ± std of the seeds' success rates, with seeds × episodes."""
    if not lines:
        return "-"
    rates = [line["success_rate"] for line in lines]
    episodes = sorted({line["episodes"] for line in lines})
    return f"{np.mean(rates):.2f} ± {np.std(rates):.2f} ({len(rates)} × {'/'.join(map(str, episodes))})"


def _sources(chosen: list[dict]) -> str:
    commits = sorted({line["commit"] for line in chosen})
    dates = sorted(line["date"][:10] for line in chosen)
    return f"{len(chosen)} ledger line(s), commits {', '.join(commits)}, {dates[0]} to {dates[-1]}"


CELL_SEEDS = 3  # a cell of the cost table: its stages and this many seeds, one after another


def stage_costs(line: dict) -> dict[str, float]:
    """A line's wall times by stage; the first lines named the RL seed's time "seed"."""
    costs = dict(line["wall_s"])
    if "rl_seed" not in costs and "seed" in costs:
        costs["rl_seed"] = costs.pop("seed")
    return costs


def cost_table(chosen: list[dict], spec: dict[str, str]) -> str:
    """What a cell cost from an empty folder, stage by stage (the lines' `wall_s`,
    qsgf.experiments.costs), in minutes: one row per value of `rows` (default task, method,
    algorithm), each stage the median over the row's lines that recorded it, and the cell's
    total (its stages and CELL_SEEDS seeds one after another) where every stage it needs is
    recorded."""
    from qsgf.experiments.costs import STAGES
    from qsgf.rl.encoders import LOWDIM

    rows = spec.get("rows", "task,method,algorithm").split(",")
    walls = [stage_costs(line) for line in chosen]
    stages = [s for s in (*STAGES, "rl_seed") if any(s in wall for wall in walls)]
    out = ["| " + " | ".join([*rows, *stages, f"cell ({CELL_SEEDS} seeds)"]) + " |", "|" + "---|" * (len(rows) + len(stages) + 1)]
    for rk in dict.fromkeys(tuple(str(_field(line, r)) for r in rows) for line in chosen):
        mine = [i for i, line in enumerate(chosen) if tuple(str(_field(line, r)) for r in rows) == rk]
        median = {s: float(np.median(v)) for s in stages if (v := [walls[i][s] for i in mine if s in walls[i]])}
        lowdim = all(chosen[i]["method"] == LOWDIM for i in mine)
        needed = ("rl_data", "rl_seed") if lowdim else ("views", "semantics", "rl_data", "pretrain", "rl_seed")
        total = "-"
        if all(s in median for s in needed):
            total = f"{(sum(median[s] for s in median if s != 'rl_seed') + CELL_SEEDS * median['rl_seed']) / 60:.0f}"
        out.append("| " + " | ".join([*rk, *(f"{median[s] / 60:.1f}" if s in median else "-" for s in stages), total]) + " |")
    cores = sorted({str(line["machine"].get("cores")) for line in chosen})
    out += [
        "",
        f"Minutes of wall time on {'/'.join(cores)}-core machines, each stage the median over the lines that recorded it "
        f"(- : not recorded, e.g. lines written before the stages' costs were); {_sources(chosen)}.",
    ]
    return "\n".join(out) + "\n"


def table(lines: list[dict], spec: dict[str, str]) -> str:
    """The Markdown table of the lines `spec` selects: one row per value of `rows` (default
    task, algorithm), one column per value of `columns` (default method), each cell mean ±
    std over seeds; a last line names the seeds, commits and dates it holds. With
    `shows=cost`, what each cell cost instead (`cost_table`)."""
    chosen = select(lines, spec)
    if not chosen:
        return "No ledger line matches this table yet.\n"
    if spec.get("shows") == "cost":
        return cost_table(chosen, spec)
    rows = spec.get("rows", "task,algorithm").split(",")
    column = spec.get("columns", "method")
    row_keys = list(dict.fromkeys(tuple(str(_field(line, r)) for r in rows) for line in chosen))
    col_keys = list(dict.fromkeys(str(_field(line, column)) for line in chosen))
    out = ["| " + " | ".join([*rows, *col_keys]) + " |", "|" + "---|" * (len(rows) + len(col_keys))]
    for rk in row_keys:
        mine = [line for line in chosen if tuple(str(_field(line, r)) for r in rows) == rk]
        cells = []
        for ck in col_keys:
            seeds = [line for line in mine if str(_field(line, column)) == ck]
            cells.append(cell_text(seeds))
        out.append("| " + " | ".join([*rk, *cells]) + " |")
    out += ["", f"Success rate, mean ± std over seeds (seeds × evaluation episodes); {_sources(chosen)}."]
    return "\n".join(out) + "\n"


def render(text: str, lines: list[dict]) -> str:
    """`text` with every ledger block rebuilt from `lines`."""

    def fill(m: re.Match) -> str:
        return m.group(1) + table(lines, _spec(m.group("spec"))) + m.group(4)

    return BLOCK.sub(fill, text)


def rebuild(files: list[Path], ledger: str | os.PathLike = LEDGER, check: bool = False) -> list[Path]:
    """Rebuilds the ledger blocks of `files`; returns the files whose blocks differ from the
    ledger (with `check`, nothing is written)."""
    if not Path(ledger).is_file():
        raise FileNotFoundError(f"--ledger: no ledger at {ledger} (the tables are built from it; give the file)")
    lines = read(ledger)
    stale = []
    for path in files:
        text = _text(path, "files")
        new = render(text, lines)
        if new != text:
            stale.append(path)
            if not check:
                with atomic_path(path, path.suffix) as tmp:
                    Path(tmp).write_text(new)
    return stale
