"""Evaluation (paper Sec. IV-B/C): fair rollouts of every condition, then Table 1, Table 2 and Fig. 3.

`python evaluate.py --task put_shelf --conditions act,zero-train,ifm,forced-zero,oracle --episodes 50-99`
rolls every condition out on the same episodes with one evaluator: the same
reset seeds (results/<task>/mapping.json, taken from the data manifest and
checked before every run), preprocessing (act.preprocess) and normalisation
(the checkpoint's), temporal aggregation, horizon, early stop on success and
camera contract. The conditions differ only in the checkpoint they load and
in what the future memory is given (`future_inputs`).

Every rollout appends one JSON line to results/<task>/<condition>.jsonl; the
tables and the figure are regenerated from those lines alone
(`python evaluate.py --tables-only --results results`), so a number in them can
always be traced to the rollouts, the success predicate, the episode -> reset
seed mapping and the checkpoints that produced it (each output's footer says
which). The paper's own numbers are never written here: every output is
labelled as measured by this project.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import math
import multiprocessing as mp
import os
import sys
import tempfile
import textwrap
import time
import warnings
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from typing import Sequence

import numpy as np
import torch
import torch.utils.mkldnn
from PIL import Image, ImageDraw, ImageFont
from tqdm import tqdm

import act
import oracle
import sim_tasks
import storage
import tactile
import train

# Condition keys (CLI) -> Table 1 column names, in the paper's column order (Sec. IV-C).
CONDITIONS = {
    "act": "UniVTAC-ACT*",
    "zero-train": "AFM Zero-Train",
    "ifm": "IFM",
    "forced-zero": "AFM Forced-Zero",
    "oracle": "AFM Oracle",
}
# Beyond the paper: UniVTAC's vision-only ACT, the baseline trained without tactile streams (act.tactile = ()).
VISION = "vision"
VISION_LABEL = "ACT vision-only"
# Condition -> the arm whose checkpoint it loads (Sec. IV-C): Forced-Zero is the AFM Oracle checkpoint.
CONDITION_ARMS = {"act": "act", "zero-train": "zero-train", "ifm": "ifm", "forced-zero": "afm", "oracle": "afm",
                  VISION: "act"}
ORACLE_CONDITIONS = ("ifm", "oracle")   # given the paired demo's frames at evaluation
# Future providers beyond the paper (oracle.py), each given to the AFM ('oracle') and the IFM checkpoint;
# results go to <condition>@<provider>.jsonl, the oracle keeps the plain condition names.
PROVIDERS = ("oracle", "visual-mismatch", "tactile-mismatch", "tactile-shift", "retrieval")
MODEL_OF = {"oracle": "AFM", "ifm": "IFM"}
PROVIDER_CONDITIONS = tuple(f"{c}@{p}" for p in PROVIDERS[1:] for c in ORACLE_CONDITIONS)
# Beyond the paper: any condition with every current tactile image replaced by its sensor's no-contact image
# (tactile.no_contact_image); the oracle-fed ones keep their oracle future. Results: <condition>@touch-blind.jsonl.
TOUCH_BLIND = "touch-blind"
TOUCH_BLIND_CONDITIONS = tuple(f"{c}@{TOUCH_BLIND}" for c in CONDITIONS)
ALL_CONDITIONS = (*CONDITIONS, *PROVIDER_CONDITIONS, *TOUCH_BLIND_CONDITIONS, VISION)


def split_condition(condition: str) -> tuple[str, str]:
    """'oracle@retrieval' -> ('oracle', 'retrieval'); a Table 1 condition -> (itself, 'oracle')."""
    base, _, provider = condition.partition("@")
    return base, provider or "oracle"


def condition_label(condition: str) -> str:
    base, provider = split_condition(condition)
    if base == VISION:
        return VISION_LABEL
    if provider == TOUCH_BLIND:
        return f"{CONDITIONS[base]} ({TOUCH_BLIND})"
    return CONDITIONS[base] if provider == "oracle" else f"{MODEL_OF[base]} ({provider})"
BASELINE = "act"
FAMILY = ("zero-train", "ifm", "forced-zero", "oracle")  # Table 2 / Fig. 3 columns
FAMILY_SHORT = {"zero-train": "Zero-Train", "ifm": "IFM", "forced-zero": "Forced-Zero", "oracle": "Oracle"}
# Task keys -> Table 1 row names, in the paper's row order.
TASK_NAMES = {
    "put_shelf": "Put Shelf",
    "pull_out_key": "Pull Out Key",
    "lift_bottle": "Lift Bottle",
    "insert_hdmi": "Insert HDMI",
    "insert_hole": "Insert Hole",
    "insert_tube": "Insert Tube",
    "lift_can": "Lift Can",
}
# Positive controls (not in the paper): evaluated like a task, never in "all" nor in a seven-task average.
CONTROL_NAMES = {"put_shelf_choice": "Put Shelf Choice (control)"}
TITLES = {**TASK_NAMES, **CONTROL_NAMES}
MISSING = "–"  # a cell with no rollouts yet


@dataclass(frozen=True)
class TableConfig:
    figure_size: tuple[int, int] = (800, 500)  # Fig. 3 PNG (width, height) in pixels
    font_size: int = 14
    average_decimals: int = 1                   # "14.9%" as in the paper's Average row and Table 2


@dataclass(frozen=True)
class EvalConfig:
    preset: str = "cpu"               # train.PRESETS key: image sizes and the runs/<preset>/ checkpoints
    data: str = "data"                # demos: the manifest's reset seeds and the oracle's reference frames
    runs: str = "runs"
    results: str = "results"
    workers: int = 2                  # rollout processes (one torch thread each)
    envs: int = 8                     # episodes per worker stepped in lockstep, one batched forward per call
    tactile_shift: int = 5            # stored frames the tactile-shift provider delays touch behind vision
    seed: int = 0                     # AFM-stage seed of the AFM-family checkpoints (train.py --seed); the
                                      # baseline is the seed-0 one of every seed
    max_calls: int | None = None      # cap on policy calls per rollout; None = the task's horizon (the protocol).
                                      # A cap is a deviation: it is recorded in every line and table footer
    gif: str | None = None            # write the first rollout (first condition, first episode) as a GIF
    gif_scale: int = 3                # nearest-neighbour upscaling of the GIF


# ---------------------------------------------------------------------------
# Results files: one JSON line per rollout
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class RolloutResult:
    """One rollout's line in results/<task>/<condition>.jsonl."""
    episode: int
    seed: int                 # the reset seed of the episode (the manifest's mapping)
    success: bool
    steps: int                # policy calls until success or the horizon
    seconds: float
    checkpoint: str           # sha256 (12 hex) of the checkpoint file that acted
    predicate_version: str    # version of the success predicate that judged it
    condition: str            # ALL_CONDITIONS key; must match the file it is in
    mapping: str              # sha256 (12 hex) of results/<task>/mapping.json's rows when it ran
    horizon: int              # policy-call limit in force: the task's horizon unless EvalConfig.max_calls capped it
    future: dict | None = None  # what the future memory was given: provider, camera_demo, tactile_demo (the demos
                                # whose camera / tactile frames it read), tactile_shift; None without a future
    outcome: dict | None = None  # Task.outcome at the rollout's end (a positive control's goal and where the
                                 # object went); None, and then not written, for the seven tasks


REQUIRED_FIELDS = tuple(f for f in RolloutResult.__dataclass_fields__ if f not in ("future", "outcome"))


def results_path(results_dir: str, task: str, condition: str) -> str:
    return os.path.join(results_dir, task, f"{condition}.jsonl")


def append_result(path: str, result: RolloutResult) -> None:
    """Append one line, first cutting a partial last line left by an interrupted run.

    A line is written with one write() and fsync'd, so after a crash the file
    holds complete lines plus at most one partial tail; that tail is a rollout
    that never finished, so dropping it loses nothing that was recorded.
    """
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "ab+") as f:
        size = f.seek(0, os.SEEK_END)
        if size:
            f.seek(0)
            data = f.read()
            if not data.endswith(b"\n"):
                f.truncate(data.rfind(b"\n") + 1)
        record = {k: v for k, v in asdict(result).items() if k != "outcome" or v is not None}
        f.write((json.dumps(record, sort_keys=True) + "\n").encode())
        f.flush()
        os.fsync(f.fileno())


def read_results(path: str) -> dict[int, dict]:
    """episode -> record of one results file; a truncated last line is ignored, a duplicate counts once.

    The first record of an episode wins (a rerun skips finished episodes, so a
    duplicate can only come from two runs racing; the first is what was kept).
    A broken line anywhere but last means the file was edited: refused.
    """
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    records: dict[int, dict] = {}
    for number, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            record = json.loads(raw)
            if not isinstance(record, dict) or any(key not in record for key in REQUIRED_FIELDS):
                raise ValueError("missing fields")
        except ValueError:
            if number == len(lines):  # no newline after it: the rollout in flight when interrupted
                continue
            raise ValueError(f"{path}:{number}: not a complete rollout record (needs {', '.join(REQUIRED_FIELDS)}); "
                             "delete that line and rerun evaluate.py to redo the episode") from None
        records.setdefault(int(record["episode"]), record)
    return records


@dataclass
class Tally:
    """Success counts per (task, condition) and where they came from."""
    counts: dict[tuple[str, str], tuple[int, int]] = field(default_factory=dict)  # -> (successes, rollouts)
    outcomes: dict[tuple[str, str], dict[int, bool]] = field(default_factory=dict)  # -> episode -> success
    files: list[str] = field(default_factory=list)
    predicates: dict[str, str] = field(default_factory=dict)    # task -> predicate version
    horizons: dict[str, int] = field(default_factory=dict)      # task -> policy-call limit of its rollouts
    mapping: dict[str, dict[int, int]] = field(default_factory=dict)  # task -> episode -> reset seed
    checkpoints: set[str] = field(default_factory=set)
    placements: dict[tuple[str, str], dict[int, dict]] = field(default_factory=dict)  # -> episode -> outcome
                                                                  # (positive controls: goal, placed)

    @property
    def tasks(self) -> list[str]:
        return [t for t in TITLES if any((t, c) in self.counts for c in ALL_CONDITIONS)]

    def total(self, condition: str, tasks: Sequence[str] | None = None) -> tuple[int, int] | None:
        """(successes, rollouts) of a condition over `tasks` (default: all), None if it never ran there."""
        pairs = [self.counts[t, condition] for t in (self.tasks if tasks is None else tasks)
                 if (t, condition) in self.counts]
        return (sum(k for k, _ in pairs), sum(n for _, n in pairs)) if pairs else None

    def pooled(self, conditions: Sequence[str], who: str) -> tuple[list[str], str]:
        """The tasks an average that compares `conditions` may pool, and a sentence naming them for a caption
        ('' when each condition ran exactly those): a mean over tasks another condition never ran compares
        task sets, not conditions (seven tasks' baseline against four tasks' AFM family, say)."""
        ran = [c for c in conditions if self.total(c)]
        shared = [t for t in self.tasks if all((t, c) in self.counts for c in ran)]
        if all(self.total(c) == self.total(c, shared) for c in conditions):
            return shared, ""
        names = ", ".join(TITLES[t] for t in shared) or "none"
        return shared, f"{who} only the {tasks_text(len(shared))} every one of them ran ({names})."

    def mapping_digest(self) -> str:
        """sha256 of the episode -> reset-seed mapping the rollouts used, over all tasks."""
        canonical = json.dumps({t: sorted(m.items()) for t, m in sorted(self.mapping.items())})
        return hashlib.sha256(canonical.encode()).hexdigest()

    def footer(self, results_dir: str) -> str:
        rollouts = sum(n for _, n in self.counts.values())
        predicates = ", ".join(sorted(set(self.predicates.values())))
        horizons = ", ".join(f"{TITLES[t]} {h}" for t, h in self.horizons.items())
        return (f"Measured by this project (pybullet), not the paper's numbers: {rollouts} rollouts from "
                f"{len(self.files)} files `{results_dir}/<task>/<condition>.jsonl`; predicate {predicates}; "
                f"horizon (policy calls) {horizons}; "
                f"episode->seed mapping sha256 {self.mapping_digest()[:12]}; {len(self.checkpoints)} checkpoints; "
                f"regenerate with `python evaluate.py --tables-only --results {results_dir}`")


def tasks_text(n: int) -> str:
    """'1 task', '4 tasks'."""
    return f"{n} task" if n == 1 else f"{n} tasks"


def tally(results_dir: str, tasks: Sequence[str] = tuple(TASK_NAMES)) -> Tally:
    """Count successes for every results file present, refusing results that were not produced fairly.

    Fairness (Sec. IV-B): within a task every condition must have used the same
    reset seed for each episode, the same success predicate and the same
    horizon; otherwise the cells of one row are not comparable and the table is
    refused.
    """
    out = Tally()
    for task in tasks:
        for condition in ALL_CONDITIONS:
            path = results_path(results_dir, task, condition)
            if not os.path.isfile(path):
                continue
            records = read_results(path)
            if not records:
                continue
            for episode, record in records.items():
                seed = out.mapping.setdefault(task, {}).setdefault(episode, int(record["seed"]))
                if seed != int(record["seed"]):
                    raise ValueError(f"{path}: episode {episode} ran from reset seed {record['seed']} but another "
                                     f"condition of {task} used {seed}; rerun it with the task's manifest mapping")
                if record["condition"] != condition:
                    raise ValueError(f"{path}: episode {episode} is a rollout of condition {record['condition']!r}, "
                                     f"not {condition!r}; the file was edited or moved: delete that line")
                predicate = out.predicates.setdefault(task, str(record["predicate_version"]))
                if predicate != str(record["predicate_version"]):
                    raise ValueError(f"{path}: episode {episode} was judged by predicate "
                                     f"{record['predicate_version']!r}, other {task} results by {predicate!r}; "
                                     "rerun the outdated condition")
                horizon = out.horizons.setdefault(task, int(record["horizon"]))
                if horizon != int(record["horizon"]):
                    raise ValueError(f"{path}: episode {episode} ran with a horizon of {record['horizon']} policy "
                                     f"calls, other {task} results with {horizon}; rerun it with the same --max-calls")
                out.checkpoints.add(str(record["checkpoint"]))
            out.outcomes[task, condition] = {e: bool(r["success"]) for e, r in records.items()}
            if all(r.get("outcome") for r in records.values()):
                out.placements[task, condition] = {e: r["outcome"] for e, r in records.items()}
            out.counts[task, condition] = (sum(out.outcomes[task, condition].values()), len(records))
            out.files.append(path)
    if not out.counts:
        raise FileNotFoundError(f"{results_dir}: no results/<task>/<condition>.jsonl files; run "
                                "`python evaluate.py --task TASK` first or point --results at them")
    return out


# ---------------------------------------------------------------------------
# Formatting: "k/n, p%" cells, bold best, underline second-best distinct
# ---------------------------------------------------------------------------

def percent(k: int, n: int, decimals: int) -> str:
    """100 k / n rounded half up (exact arithmetic, so 0.5 never drifts) with `decimals` digits."""
    scaled = math.floor(Fraction(100 * k, n) * 10 ** decimals + Fraction(1, 2))
    whole, frac = divmod(scaled, 10 ** decimals)
    return f"{whole}.{frac:0{decimals}d}%" if decimals else f"{whole}%"


Z95 = 1.959963984540054   # two-sided 95 % normal quantile


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate k/n (as fractions): unlike p +- z sqrt(p(1-p)/n) it stays
    inside [0, 1] and is not empty at 0/50 or 50/50."""
    p, z2 = k / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def interval_text(k: int, n: int) -> str:
    """'[lo–hi%]': the Wilson 95 % interval in whole percents."""
    lo, hi = (math.floor(100 * x + 0.5) for x in wilson(k, n))
    return f"[{lo}–{hi}%]"


def cell_text(k: int, n: int, decimals: int | None = None) -> str:
    """'k/n, p% [lo–hi%]'; decimals=None prints whole percents when exact (k/50 always is), else one decimal.
    The bracket is the Wilson 95 % interval."""
    if decimals is None:
        decimals = 0 if (100 * k) % n == 0 else 1
    return f"{k}/{n}, {percent(k, n, decimals)} {interval_text(k, n)}"


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Exact two-sided McNemar p-value from the discordant pairs: P(a split at least this uneven) under
    Binomial(only_a + only_b, 1/2). 1.0 when no episode is discordant."""
    n, low = only_a + only_b, min(only_a, only_b)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(low + 1)) / 2 ** n) if n else 1.0


@dataclass(frozen=True)
class Paired:
    """Two conditions on the episodes both ran: discordant counts, difference of rates, exact p."""
    shared: int
    only_a: int
    only_b: int

    @property
    def p(self) -> float:
        return mcnemar_exact(self.only_a, self.only_b)

    def __add__(self, other: "Paired") -> "Paired":
        return Paired(self.shared + other.shared, self.only_a + other.only_a, self.only_b + other.only_b)


def paired(a: dict[int, bool], b: dict[int, bool]) -> Paired | None:
    """Paired comparison of two conditions' episode -> success maps (same reset seeds: checked by `tally`)."""
    shared = sorted(set(a) & set(b))
    if not shared:
        return None
    return Paired(len(shared), sum(a[e] and not b[e] for e in shared), sum(b[e] and not a[e] for e in shared))


def paired_text(d: Paired | None) -> str:
    """'+6.0 pts (5:2, p 0.45)': A minus B in points, episodes only A / only B succeeded, exact McNemar p."""
    if d is None:
        return MISSING
    sign = "+" if d.only_a >= d.only_b else "-"
    return f"{sign}{percent(abs(d.only_a - d.only_b), d.shared, 1)[:-1]} pts ({d.only_a}:{d.only_b}, p {d.p:.2g})"


def rank_marks(rates: Sequence[Fraction | None], second: bool = True) -> list[str]:
    """'best' for every cell at the row maximum, 'second' for every cell at the next distinct value.

    Ties are all marked (the paper's Table 1 rule); when every cell is equal
    they are all best and nothing is second. None (no rollouts) is never marked.
    """
    distinct = sorted({r for r in rates if r is not None}, reverse=True)
    best = distinct[0] if distinct else None
    runner_up = distinct[1] if second and len(distinct) > 1 else None
    return ["best" if r is not None and r == best else "second" if r is not None and r == runner_up else ""
            for r in rates]


@dataclass
class Table:
    """A renderer-agnostic table: header, body rows and an optional summary row below a rule."""
    header: list[str]
    rows: list[tuple[str, list[tuple[str, str]]]]       # (label, [(text, mark)])
    summary: list[tuple[str, list[tuple[str, str]]]]    # rows below the midrule
    caption: str
    footer: str


def marked_row(label: str, pairs: Sequence[tuple[int, int] | None], decimals: int | None,
               second: bool = True, text=cell_text, rank: bool = True) -> tuple[str, list[tuple[str, str]]]:
    """One labelled row of cells from (successes, rollouts) pairs, None where nothing ran; rank=False marks none."""
    rates = [Fraction(*p) if p else None for p in pairs]
    marks = rank_marks(rates, second) if rank else [""] * len(rates)
    cells = [(text(*p, decimals) if r is not None else MISSING, m) for p, r, m in zip(pairs, rates, marks)]
    return label, cells


def table1(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Table:
    """Table 1: one row per task, one column per condition, Average row 'k/350, p%'.

    Where the columns ran different tasks, the Average row (each column over its own tasks, the paper's form)
    is not ranked, and a second row pools, and ranks, only the tasks every column ran."""
    rows = [marked_row(TITLES[task], [t.counts.get((task, c)) for c in CONDITIONS], None)
            for task in t.tasks]
    shared, note = t.pooled(list(CONDITIONS), "The row below pools")
    summary = [marked_row("Average", [t.total(c) for c in CONDITIONS], cfg.average_decimals, rank=not note)]
    caption = ("Success per task and condition, measured by this project in pybullet, with the Wilson 95 % "
               "interval in brackets. The highest score in each row is bold (ties all bold); the second-highest "
               "distinct score is underlined (ties all underlined).")
    if note:
        caption += (" The columns ran different tasks: the Average row pools each column's own and is not "
                    "ranked. " + (note if shared else "No task has every column."))
        if shared:
            summary.append(marked_row(f"Average, the {tasks_text(len(shared))} every column ran",
                                      [t.total(c, shared) for c in CONDITIONS], cfg.average_decimals))
    return Table(["Task", *CONDITIONS.values()], rows, summary, caption, t.footer(results_dir))


# The comparisons the paper draws (Sec. IV-C, V): A vs B.
PAIRS = (("oracle", "ifm"), ("oracle", "forced-zero"), ("oracle", "act"), ("zero-train", "act"),
         ("oracle", "zero-train"), ("ifm", "zero-train"))
# Beyond the paper, shown once they have rollouts: each provider against its oracle, each touch-blind condition
# against itself with touch, the vision-only baseline against the baseline.
EXTRA_PAIRS = (tuple((c, split_condition(c)[0]) for c in PROVIDER_CONDITIONS + TOUCH_BLIND_CONDITIONS)
               + ((VISION, "act"),))


def pairs_table(t: Tally, results_dir: str, pairs=PAIRS + EXTRA_PAIRS) -> Table:
    """Paired differences over shared episodes, per task and pooled over tasks, with exact McNemar p."""
    rows = []
    for a, b in pairs:
        per_task = [paired(t.outcomes[task, a], t.outcomes[task, b])
                    if (task, a) in t.outcomes and (task, b) in t.outcomes else None for task in t.tasks]
        present = [d for d in per_task if d is not None]
        if not present and (a, b) not in PAIRS:
            continue                                   # EXTRA_PAIRS appear once they have rollouts
        pooled = sum(present[1:], present[0]) if present else None
        rows.append((f"{condition_label(a)} vs {condition_label(b)}",
                     [(paired_text(d), "") for d in (*per_task, pooled)]))
    caption = ("Paired differences, A minus B, in points of success rate over the episodes both ran (same reset "
               "seeds); in brackets the episodes only A : only B succeeded and the exact two-sided McNemar p. "
               "Pooled: discordant episodes summed over tasks. Measured by this project in pybullet.")
    return Table(["A vs B", *(TITLES[task] for task in t.tasks), "Pooled"], rows, [], caption,
                 t.footer(results_dir))


def table2(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Table:
    """Table 2: AFM-family totals over the tasks all four ran; as in the paper only the best average is marked."""
    shared, note = t.pooled(FAMILY, "Pooled over")
    totals = [t.total(c, shared) for c in FAMILY]
    successes = ("Successes", [(f"{p[0]}/{p[1]}" if p else MISSING, "") for p in totals])
    average = marked_row("Average SR", totals, cfg.average_decimals, second=False,
                         text=percent)
    interval = ("95% interval", [(interval_text(*p) if p else MISSING, "") for p in totals])
    rollouts = sum(p[1] for p in totals if p)
    caption = (f"AFM-family average performance across {rollouts} rollouts, measured by this project in pybullet."
               + (f" {note}" if note else ""))
    return Table(["", *FAMILY_SHORT.values()], [successes, average, interval], [], caption, t.footer(results_dir))


def provider_rows() -> list[tuple[str, str]]:
    """(condition key, label) of Table 3: each provider given to AFM, then to IFM."""
    return [(base if p == "oracle" else f"{base}@{p}", f"{MODEL_OF[base]} ({p})")
            for p in PROVIDERS for base in ("oracle", "ifm")]


def table3(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Table:
    """Table 3 (beyond the paper): every future provider x {AFM, IFM}, per task and averaged over the tasks every
    row ran, with intervals."""
    shared, note = t.pooled([key for key, _ in provider_rows()], "The Average column pools")
    rows = []
    for key, label in provider_rows():
        cells = [(cell_text(*t.counts[task, key]) if (task, key) in t.counts else MISSING, "") for task in t.tasks]
        total = t.total(key, shared)
        rows.append((label, cells + [(cell_text(*total, cfg.average_decimals) if total else MISSING, "")]))
    caption = ("Future providers (beyond the paper) given to the AFM and the IFM checkpoints: the oracle, the oracle "
               "with one effect put back (visual or tactile future of another episode, tactile delayed), and "
               "retrieval of the nearest training demo. Wilson 95 % intervals in brackets; measured by this project "
               "in pybullet." + (f" {note}" if note else ""))
    return Table(["Provider", *(TITLES[task] for task in t.tasks), "Average"], rows, [], caption,
                 t.footer(results_dir))


def touch_rows() -> list[tuple[str, str]]:
    """(condition key, label) of the touch table: the baseline with touch, touch-blind and vision-only, then each
    AFM-family condition with touch and touch-blind."""
    rows = [("act", CONDITIONS["act"]), (f"act@{TOUCH_BLIND}", condition_label(f"act@{TOUCH_BLIND}")),
            (VISION, VISION_LABEL)]
    return rows + [(key, condition_label(key)) for c in FAMILY for key in (c, f"{c}@{TOUCH_BLIND}")]


def touch_table(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Table:
    """What touch gives the policy (beyond the paper): each condition with its tactile images and touch-blind
    (every current tactile image replaced by its sensor's no-contact image), and the vision-only baseline; rows
    that ran nowhere are left out. The Average column pools the tasks every row shown ran."""
    shown = [(key, label) for key, label in touch_rows() if t.total(key)]
    shared, note = t.pooled([key for key, _ in shown], "The Average column pools")
    rows = []
    for key, label in shown:
        cells = [(cell_text(*t.counts[task, key]) if (task, key) in t.counts else MISSING, "") for task in t.tasks]
        total = t.total(key, shared)
        rows.append((label, cells + [(cell_text(*total, cfg.average_decimals) if total else MISSING, "")]))
    caption = ("What touch gives the policy (beyond the paper): each condition as trained, touch-blind (every "
               "current tactile image replaced by its sensor's no-contact image; futures unchanged), and ACT "
               "trained without tactile streams (UniVTAC's vision-only ACT). Wilson 95 % intervals in brackets; "
               "paired tests in the pairs table; measured by this project in pybullet." + (f" {note}" if note else ""))
    return Table(["Condition", *(TITLES[task] for task in t.tasks), "Average"], rows, [], caption,
                 t.footer(results_dir))


SEED_PAIRS = (("oracle", "ifm"), ("oracle", "forced-zero"), ("oracle", "zero-train"), ("ifm", "zero-train"),
              ("oracle", "act"), ("oracle", "oracle@visual-mismatch"), ("ifm", "ifm@visual-mismatch"))


def seed_folders(results_dir: str) -> dict[int, str]:
    """AFM-stage seed -> its results folder: seed 0 is results_dir, seed k its seed<k>/ (evaluate.py --seed k)."""
    found = {0: results_dir}
    if os.path.isdir(results_dir):
        for name in sorted(os.listdir(results_dir)):
            folder = os.path.join(results_dir, name)
            if name.startswith("seed") and name[4:].isdigit() and os.path.isdir(folder) and table_tasks(folder):
                found[int(name[4:])] = folder
    return dict(sorted(found.items()))


def seed_tables(results_dir: str, tasks: Sequence[str]) -> tuple[Table, Table]:
    """The AFM stage trained with several seeds from one baseline (beyond the paper): per task and condition
    the count of every seed and their sum, then the paper's comparisons per seed and pooled over seeds (the
    discordant episodes of every seed summed). The baseline is the same checkpoint for every seed: its seed-0
    rollouts pair with each seed's."""
    tallies = {k: tally(folder, tasks) for k, folder in seed_folders(results_dir).items()}
    seeds = list(tallies)
    base = tallies[0]

    def outcomes(k: int, task: str, condition: str) -> dict[int, bool] | None:
        t = base if condition == "act" else tallies[k]
        return t.outcomes.get((task, condition))

    count_rows = []
    for task in tasks:
        for condition in ("act", *FAMILY, "ifm@visual-mismatch", "oracle@visual-mismatch"):
            cells = [tallies[k].counts.get((task, condition)) for k in seeds]
            if not any(cells):
                continue
            ran = [c for c in cells if c]
            total = (sum(k for k, _ in ran), sum(n for _, n in ran))
            count_rows.append((f"{TITLES[task]}: {condition_label(condition)}",
                               [(f"{c[0]}/{c[1]}" if c else MISSING, "") for c in cells] + [(cell_text(*total), "")]))
    pair_rows = []
    for task in tasks:
        for a, b in SEED_PAIRS:
            per_seed = [paired(oa, ob) if (oa := outcomes(k, task, a)) and (ob := outcomes(k, task, b)) else None
                        for k in seeds]
            present = [d for d in per_seed if d is not None]
            if present:
                pair_rows.append((f"{TITLES[task]}: {condition_label(a)} vs {condition_label(b)}",
                                  [(paired_text(d), "") for d in (*per_seed, sum(present[1:], present[0]))]))
    header = [*(f"seed {k}" for k in seeds)]
    footer = base.footer(results_dir) + f"; seeds {', '.join(map(str, seeds))} from `{results_dir}/seed<k>/`"
    counts = Table(["Task: condition", *header, "All seeds"], count_rows, [],
                   "Successes per AFM-stage seed (the same baseline checkpoint for every seed), and over all seeds "
                   "with the Wilson 95 % interval. Measured by this project in pybullet.", footer)
    pairs = Table(["Task: A vs B", *header, "Pooled over seeds"], pair_rows, [],
                  "Paired differences per AFM-stage seed, A minus B in points (only A : only B, exact McNemar p); "
                  "pooled: discordant episodes summed over seeds. Measured by this project in pybullet.", footer)
    return counts, pairs


def placement_table(t: Tally, results_dir: str) -> Table:
    """A positive control's rollouts by where the object ended: in the goal compartment (a success's place),
    in another compartment, or in none; and the goals' share. A policy that ignores the future can place well
    but hit the goal only as often as its one favourite compartment is the goal."""
    rows = []
    for (task, condition), outcomes in t.placements.items():
        n = len(outcomes)
        goal = sum(o["placed"] == o["goal"] for o in outcomes.values())
        other = sum(o["placed"] is not None and o["placed"] != o["goal"] for o in outcomes.values())
        chosen = [o["placed"] for o in outcomes.values() if o["placed"] is not None]
        favourite = max(set(chosen), key=chosen.count) if chosen else None
        share = f"{chosen.count(favourite)}/{len(chosen)} in compartment {favourite}" if chosen else MISSING
        rows.append((f"{TITLES[task]}: {condition_label(condition)}",
                     [(f"{goal}/{n}", ""), (f"{other}/{n}", ""), (f"{n - goal - other}/{n}", ""), (share, "")]))
    goals = {}
    for (task, _), outcomes in t.placements.items():
        goals.setdefault(task, {e: o["goal"] for e, o in outcomes.items()})
    spread = "; ".join(f"{TITLES[task]} goals " + ", ".join(f"{k}: {list(g.values()).count(k)}"
                                                             for k in sorted(set(g.values())))
                       for task, g in goals.items())
    caption = ("Where each rollout left the object (the task's placement clauses, at the rollout's end): in the goal "
               "compartment, in another one, in none; and the most used compartment among the placed. " + spread
               + ". Measured by this project in pybullet.")
    return Table(["Task: condition", "In the goal", "In another", "In none", "Most used"], rows, [], caption,
                 t.footer(results_dir))


def to_markdown(table: Table) -> str:
    style = {"best": "**{}**", "second": "<ins>{}</ins>", "": "{}"}
    lines = [f"| {' | '.join(table.header)} |", "|" + "---|" * len(table.header)]
    for label, cells in table.rows + table.summary:
        lines.append(f"| {label} | " + " | ".join(style[m].format(text) for text, m in cells) + " |")
    return "\n".join([table.caption, "", *lines, "", f"_{table.footer}_", ""])


def to_latex(table: Table) -> str:
    style = {"best": "\\textbf{{{}}}", "second": "\\underline{{{}}}", "": "{}"}

    def row(label: str, cells: list[tuple[str, str]]) -> str:
        return " & ".join([label, *(style[m].format(text.replace("%", "\\%")) for text, m in cells)]) + " \\\\"

    lines = ["\\begin{table}[t]", "\\centering", f"\\caption{{{table.caption}}}", "\\small",
             "\\begin{tabular}{l" + "c" * (len(table.header) - 1) + "}", "\\toprule",
             " & ".join(table.header) + " \\\\", "\\midrule", *(row(*r) for r in table.rows)]
    if table.summary:
        lines += ["\\midrule", *(row(*r) for r in table.summary)]
    lines += ["\\bottomrule", "\\end{tabular}", f"% {table.footer}", "\\end{table}", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# Fig. 3: the AFM-family bar chart, drawn with PIL
# ---------------------------------------------------------------------------

@dataclass
class Canvas:
    """A white figure with its title drawn and the plot box every chart here uses."""
    img: Image.Image
    draw: ImageDraw.ImageDraw
    font: ImageFont.ImageFont
    small: ImageFont.ImageFont
    left: int
    right: int
    upper: int
    lower: int

    @classmethod
    def new(cls, cfg: TableConfig, title: str) -> "Canvas":
        width, height = cfg.figure_size
        img = Image.new("RGB", (width, height), "white")
        c = cls(img, ImageDraw.Draw(img), ImageFont.load_default(size=cfg.font_size),
                ImageFont.load_default(size=max(8, cfg.font_size - 5)), 70, width - 30, 50, height - 80)
        c.draw.text((width // 2, 20), title, fill="black", font=c.font, anchor="mm")
        return c

    def footer(self, text: str, cfg: TableConfig) -> Image.Image:
        """The provenance footer, wrapped under the plot; returns the finished image."""
        width = self.img.size[0]
        chars = max(20, int(len(text) * (width - 20) / max(1.0, self.draw.textlength(text, font=self.small))))
        for row, line in enumerate(textwrap.wrap(text, chars)):
            self.draw.text((10, self.lower + 34 + row * (cfg.font_size - 2)), line, fill=(90, 90, 90), font=self.small)
        return self.img


def family_chart(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Image.Image:
    """Bars: the four AFM-family average success rates; dashed line: the UniVTAC-ACT* average; all five over
    the tasks every one of them ran (Tally.pooled)."""
    c = Canvas.new(cfg, "Average success rate within the AFM family (this project, pybullet)")
    draw, font, small = c.draw, c.font, c.small
    shared, note = t.pooled((*FAMILY, BASELINE), "Bars and line pool")
    totals = {c: t.total(c, shared) for c in (*FAMILY, BASELINE)}
    rates = {c: 100 * Fraction(*p) if p else None for c, p in totals.items()}
    top = max(10, 10 * math.ceil(1.15 * max((float(r) for r in rates.values() if r is not None), default=0) / 10))
    left, right, upper, lower = c.left, c.right, c.upper, c.lower

    def y_of(value) -> float:  # percent -> pixel row
        return lower - (lower - upper) * float(value) / top

    step = 5 if top <= 30 else 10
    for tick in range(0, top + 1, step):
        y = y_of(tick)
        draw.line([(left, y), (right, y)], fill=(225, 225, 225))
        draw.text((left - 8, y), f"{tick}%", fill="black", font=font, anchor="rm")
    draw.line([(left, upper), (left, lower), (right, lower)], fill="black", width=2)

    slot = (right - left) / len(FAMILY)
    colours = [(150, 150, 150), (110, 150, 200), (230, 170, 90), (60, 120, 60)]
    for i, (condition, colour) in enumerate(zip(FAMILY, colours)):
        x0, x1 = left + slot * (i + 0.2), left + slot * (i + 0.8)
        draw.text(((x0 + x1) / 2, lower + 14), FAMILY_SHORT[condition], fill="black", font=font, anchor="mm")
        if rates[condition] is None:
            draw.text(((x0 + x1) / 2, lower - 12), "no data", fill="black", font=small, anchor="mm")
            continue
        y = y_of(rates[condition])
        draw.rectangle([x0, y, x1, lower], fill=colour, outline="black")
        draw.text(((x0 + x1) / 2, y - 10), percent(*totals[condition], cfg.average_decimals),
                  fill="black", font=font, anchor="mm")

    if rates[BASELINE] is not None:
        y = y_of(rates[BASELINE])
        for x in range(left, right, 14):  # dashed: 8 px on, 6 px off
            draw.line([(x, y), (min(x + 8, right), y)], fill=(200, 30, 30), width=2)
        label = f"{CONDITIONS[BASELINE]} {percent(*totals[BASELINE], cfg.average_decimals)}"
        draw.text((right, y - 4), label, fill=(200, 30, 30), font=small, anchor="rb")
    return c.footer(" ".join(filter(None, (note, t.footer(results_dir)))), cfg)


def provider_chart(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Image.Image:
    """Bars beside Fig. 3: average success of AFM and IFM under each provider, Wilson 95 % whiskers."""
    c = Canvas.new(cfg, "Success by future provider, AFM vs IFM (this project, pybullet)")
    draw, font, small = c.draw, c.font, c.small
    left, right, upper, lower = c.left, c.right, c.upper, c.lower
    for tick in range(0, 101, 20):
        y = lower - (lower - upper) * tick / 100
        draw.line([(left, y), (right, y)], fill=(225, 225, 225))
        draw.text((left - 8, y), f"{tick}%", fill="black", font=font, anchor="rm")
    draw.line([(left, upper), (left, lower), (right, lower)], fill="black", width=2)
    slot = (right - left) / len(PROVIDERS)
    colours = {"oracle": (60, 120, 60), "ifm": (110, 150, 200)}
    shared, note = t.pooled([key for key, _ in provider_rows()], "Bars pool")
    for i, (key, _) in enumerate(provider_rows()):
        group, base = divmod(i, 2)
        x0 = left + slot * (group + 0.15 + 0.35 * base)
        x1 = x0 + slot * 0.33
        if base == 0:
            draw.text((left + slot * (group + 0.5), lower + 14), PROVIDERS[group], fill="black", font=small,
                      anchor="mm")
        total = t.total(key, shared)
        if total is None:
            continue
        y = lower - (lower - upper) * total[0] / total[1]
        draw.rectangle([x0, y, x1, lower], fill=colours[split_condition(key)[0]], outline="black")
        lo, hi = (lower - (lower - upper) * v for v in wilson(*total))
        mid = (x0 + x1) / 2
        draw.line([(mid, lo), (mid, hi)], fill="black", width=1)
        draw.text((mid, hi - 8), percent(*total, 0), fill="black", font=small, anchor="mm")
    draw.text((right, upper - 10), "green AFM, blue IFM", fill="black", font=small, anchor="rm")
    return c.footer(" ".join(filter(None, (note, t.footer(results_dir)))), cfg)


# ---------------------------------------------------------------------------
# Writing every output
# ---------------------------------------------------------------------------

def table_tasks(results_dir: str) -> list[str]:
    """The tasks a folder's tables cover: the seven tasks that have results there, else the positive controls
    that do; a control never shares a table (or an average) with the seven."""
    has = [t for t in TITLES if os.path.isdir(os.path.join(results_dir, t))
           and any(os.path.isfile(results_path(results_dir, t, c)) for c in ALL_CONDITIONS)]
    return [t for t in has if t in TASK_NAMES] or has


def write_tables(results_dir: str, tasks: Sequence[str] | None = None,
                 cfg: TableConfig = TableConfig()) -> list[str]:
    """Regenerate table1.{md,tex}, table2.{md,tex}, pairs.{md,tex} and fig3_family.png in results_dir, and
    table3.{md,tex} with fig_providers.png once a provider beyond the oracle has rollouts, touch.{md,tex} once a
    touch-blind or vision-only one has; returns their paths. tasks=None: `table_tasks`."""
    t = tally(results_dir, table_tasks(results_dir) if tasks is None else tasks)
    outputs = {}
    for name, table in (("table1", table1(t, results_dir, cfg)), ("table2", table2(t, results_dir, cfg)),
                        ("pairs", pairs_table(t, results_dir))):
        outputs[f"{name}.md"] = to_markdown(table).encode()
        outputs[f"{name}.tex"] = to_latex(table).encode()
    figures = {"fig3_family.png": family_chart}
    if any(key in PROVIDER_CONDITIONS for _, key in t.counts):      # Table 3 once a provider has rollouts
        outputs["table3.md"], outputs["table3.tex"] = (f(table3(t, results_dir, cfg)).encode()
                                                       for f in (to_markdown, to_latex))
        figures["fig_providers.png"] = provider_chart
    if t.placements:
        outputs["placement.md"], outputs["placement.tex"] = (f(placement_table(t, results_dir)).encode()
                                                             for f in (to_markdown, to_latex))
    if len(seed_folders(results_dir)) > 1:
        counts, pairs = seed_tables(results_dir, t.tasks)
        outputs["seeds.md"] = (to_markdown(counts) + "\n" + to_markdown(pairs)).encode()
        outputs["seeds.tex"] = (to_latex(counts) + "\n" + to_latex(pairs)).encode()
    if any(key in (*TOUCH_BLIND_CONDITIONS, VISION) for _, key in t.counts):
        outputs["touch.md"], outputs["touch.tex"] = (f(touch_table(t, results_dir, cfg)).encode()
                                                     for f in (to_markdown, to_latex))
    for name, draw in figures.items():
        png = io.BytesIO()
        draw(t, results_dir, cfg).save(png, format="PNG")
        outputs[name] = png.getvalue()
    paths = []
    for name, data in outputs.items():
        path = os.path.join(results_dir, name)
        storage.atomic_write_bytes(path, data)
        paths.append(path)
    return paths


# ---------------------------------------------------------------------------
# Fairness (Sec. IV-B): one episode -> reset-seed mapping per task, checked checkpoints
# ---------------------------------------------------------------------------

def mapping_path(results_dir: str, task: str) -> str:
    return os.path.join(results_dir, task, "mapping.json")


def rows_digest(rows: dict[int, int]) -> str:
    """sha256 of a mapping's rows (episode -> reset seed), independent of key order and formatting."""
    return hashlib.sha256(json.dumps(sorted(rows.items())).encode()).hexdigest()


def manifest_seeds(data_dir: str, task: str, episodes: Sequence[int], preset: str) -> dict[int, int]:
    """episode -> reset seed of the verified demos the manifest lists (Sec. IV-A: the eval oracle of
    episode e is the demo recorded from e's own initialisation, so its seed IS the episode's reset)."""
    manifest = storage.load_manifest(data_dir, task)
    rows = {e: manifest["episodes"].get(str(e)) or {} for e in episodes}
    missing = [e for e, row in rows.items() if not storage.is_verified(row)]
    if missing:
        raise ValueError(f"{storage.manifest_path(data_dir, task)}: no verified demo for evaluation episode(s) "
                         f"{compact(missing)}; record them with `python sim_tasks.py --task {task} --episodes {compact(missing)} "
                         f"--preset {preset} --out {data_dir}`")
    return {e: int(row["seed"]) for e, row in rows.items()}


def compact(episodes: Sequence[int]) -> str:
    """[50, 51, 52, 60] -> '50-52,60' (the --episodes syntax)."""
    parts, run = [], []
    for e in sorted(episodes):
        if run and e != run[-1] + 1:
            parts.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else f"{run[0]}")
            run = []
        run.append(e)
    if run:
        parts.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else f"{run[0]}")
    return ",".join(parts)


def check_mapping(results_dir: str, data_dir: str, task: str, episodes: Sequence[int], preset: str) -> dict:
    """Load (or write, on first use) results/<task>/mapping.json and check it against the manifest.

    The mapping is the file every condition of a task evaluates from, so a
    manifest that was re-recorded since (another seed for an episode) or a
    hand-edited mapping is refused before any rollout. It grows when a new
    selection adds episodes; rows once written never change. Returns
    {'episodes': {e: seed}, 'sha256': ...} for the selected episodes' run.
    """
    path = mapping_path(results_dir, task)
    rows: dict[int, int] = {}
    stored: dict = {}
    if os.path.isfile(path):
        try:
            with open(path) as f:
                stored = json.load(f)
            rows = {int(e): int(s) for e, s in stored["episodes"].items()}
        except (ValueError, KeyError, TypeError, AttributeError):
            raise ValueError(f"{path}: not a mapping file (episodes, sha256); delete results/{task}/ to "
                             "evaluate afresh") from None
        if stored.get("task") != task or stored.get("sha256") != rows_digest(rows):
            raise ValueError(f"{path}: edited (task or sha256 does not match its rows); restore it, or delete "
                             f"results/{task}/ to evaluate afresh")
    seeds = manifest_seeds(data_dir, task, sorted(set(rows) | set(episodes)), preset)
    changed = {e: (s, seeds[e]) for e, s in rows.items() if seeds[e] != s}
    if changed:
        e, (was, now) = next(iter(changed.items()))
        raise ValueError(f"{path}: episode {e} was evaluated from reset seed {was} but the manifest now says {now} "
                         f"({len(changed)} episode(s) differ); the demos were re-recorded: restore them, or delete "
                         f"results/{task}/ to evaluate afresh")
    if set(episodes) - set(rows) or not os.path.isfile(path):
        rows.update({e: seeds[e] for e in episodes})
        mapping = {"task": task, "episodes": {str(e): s for e, s in sorted(rows.items())},
                   "manifest_sha256": manifest_digest(data_dir, task), "sha256": rows_digest(rows),
                   **({"providers": stored["providers"]} if "providers" in stored else {})}
        storage.atomic_write_bytes(path, (json.dumps(mapping, indent=1) + "\n").encode())
    return {"episodes": rows, "sha256": rows_digest(rows)}


def manifest_digest(data_dir: str, task: str) -> str:
    return storage.file_sha256(storage.manifest_path(data_dir, task))


def check_sim(data_dir: str, task: str, sim: sim_tasks.SimConfig) -> dict:
    """The manifest must have been recorded with the SimConfig and predicate the rollouts use (SPEC section 9)."""
    manifest = storage.load_manifest(data_dir, task)
    predicate = sim_tasks.get_task(task).predicate_version
    for key, want in (("sim_config", sim.to_dict()), ("predicate_version", predicate)):
        if manifest.get(key) != want:
            raise ValueError(f"{storage.manifest_path(data_dir, task)}: demos recorded with a different {key} than "
                             "this evaluation uses; evaluate with the --preset they were recorded for, or "
                             "re-record them")
    return manifest


def checkpoint_preset(preset: str, condition: str) -> str:
    """The preset a condition's checkpoint was trained under: a baseline is its preset's `baseline_preset`'s."""
    arm = CONDITION_ARMS[split_condition(condition)[0]]
    return (train.PRESETS[preset].baseline_preset or preset) if arm == "act" else preset


def checkpoint_path(runs: str, preset: str, task: str, condition: str, seed: int = 0) -> str:
    """RUNS/<preset>/<task>/<arm>[-seed<k>]/final.pt; baselines are seed 0, the vision-only one is act-vision."""
    base = split_condition(condition)[0]
    arm = CONDITION_ARMS[base]
    folder = train.arm_folder(arm, vision_only=base == VISION)
    return os.path.join(train.run_dir(runs, checkpoint_preset(preset, condition), task, folder,
                                      0 if arm == "act" else seed), "final.pt")


def check_checkpoint(path: str, condition: str, task: str, preset: str, sim: sim_tasks.SimConfig,
                     manifest: dict, seed: int = 0) -> dict:
    """The checkpoint the paper names for `condition` (Sec. IV-C), refused (one line) unless it is
    of that arm, task, preset and AFM-stage seed, trained on these demos, for these image sizes and cameras,
    with tactile streams unless the condition is the vision-only baseline."""
    base = split_condition(condition)[0]
    arm = CONDITION_ARMS[base]
    ckpt = train.load_checkpoint(path, arm, task, checkpoint_preset(preset, condition))
    if arm != "act" and ckpt.get("seed", 0) != seed:
        raise ValueError(f"{path}: trained with --seed {ckpt.get('seed', 0)}, this evaluation asks for --seed {seed}")
    if bool(ckpt["act_config"]["tactile"]) == (base == VISION):
        raise ValueError(f"{path}: reads tactile streams {ckpt['act_config']['tactile']}; condition {condition} "
                         + ("is the vision-only baseline (train it with --set act.tactile=[])" if base == VISION
                            else "needs the tactile ones (a vision-only checkpoint is evaluated as 'vision')"))
    cfg = ckpt["preset_config"]
    sizes = {"image_size": (tuple(cfg["image_size"]), tuple(sim.image_size)),
             "tactile_size": (tuple(cfg["tactile_size"]), tuple(sim.tactile_config().size))}
    for key, (trained, here) in sizes.items():
        if trained != here:
            raise ValueError(f"{path}: trained with {key} {trained}, the environment renders {here}; "
                             "evaluate with the preset it was trained with")
    cameras = tuple(sim_tasks.get_task(task).cameras)
    if tuple(ckpt["act_config"]["cameras"]) != cameras:
        raise ValueError(f"{path}: reads cameras {ckpt['act_config']['cameras']}, task {task} gives {list(cameras)}")
    here = train.demos_digest(manifest, ckpt["data"]["train_episodes"])
    if ckpt["data"]["demos_sha256"] != here:
        raise ValueError(f"{path}: trained on other demos (its demos sha256 {ckpt['data']['demos_sha256'][:12]} "
                         f"differs from the data's {here[:12]}); retrain it with `python train.py --arm "
                         f"{arm} --task {task} --preset {preset}` or point --data at its demos")
    return ckpt


# ---------------------------------------------------------------------------
# One rollout: the same loop for every condition
# ---------------------------------------------------------------------------

@dataclass
class EncodedReference:
    """The paired demo's frames encoded ONCE per rollout (Eq. 3's ResNet-18s; every weight is frozen at
    evaluation), then gathered per policy call by Eq. 2 + Eq. 1, exactly the rows training would encode."""
    reference: oracle.ReferenceTrajectory
    features: dict[str, torch.Tensor]         # stream name -> (T, D): Eq. 3's ResNet-18s (the fusion runs per call)

    @classmethod
    @torch.no_grad()
    def encode(cls, policy: act.ACTPolicy, reference: oracle.ReferenceTrajectory) -> "EncodedReference":
        frames = {n: act.image_tensor(np.array(reference.frames[n]))[None]   # a writable copy of the read-only frames
                  for n in policy.future.encoders.stream_names}
        encoded = policy.future.encode_frames(frames)                       # (1, T, D) each
        return cls(reference, {n: x[0] for n, x in encoded.items()})

    def at(self, p: int) -> dict[str, torch.Tensor]:
        """future_features of policy call p: stream name -> (1, N, D), 'phase' (1, N), 'mask' (1, N) bool."""
        idx, phi, mask = self.reference.indices_at(p)                        # Eq. 2 then Eq. 1
        valid = torch.from_numpy(mask)
        out = {n: (x[torch.from_numpy(idx)] * valid[:, None])[None] for n, x in self.features.items()}  # padding = 0 (never read)
        out["phase"], out["mask"] = torch.from_numpy(phi)[None], valid[None]
        return out


def future_inputs(condition: str, reference: EncodedReference | None, p: int) -> dict:
    """The only per-condition difference in a rollout but touch-blind's: what the future memory is given
    (Sec. IV-C)."""
    base = split_condition(condition)[0]
    if base == "forced-zero":
        return {"forced_zero": True}                  # the AFM checkpoint with every slot zeroed
    if base in ORACLE_CONDITIONS:
        return {"future_features": reference.at(p)}
    return {}                                         # baseline: no future; Zero-Train: its own literal zeros


MIN_ROWS = 2   # see policy_chunks


@torch.no_grad()
def policy_chunks(policy: act.ACTPolicy, obs: list[dict], stats: dict, futures: list[dict]) -> torch.Tensor:
    """One policy call on each of E observations with training's preprocessing. -> (E, chunk, 8) normalised.

    The current encoders (the ResNet-18s, most of the cost) run once on the
    whole batch; the transformer runs row by row. Both choices keep a rollout's
    actions bitwise independent of its batch-mates: from 2 rows on, the
    convolutions give every row the same bits whatever the batch size (a lone
    row is sent twice, because at batch 1 PyTorch takes a non-oneDNN
    convolution whose last bits differ), while the transformer's matrix
    products do change their last bits with the batch size from about 6 rows
    on. tests/test_evaluate.py checks both at the cpu preset's dimensions.
    """
    rows = obs + obs[:1] * (MIN_ROWS - len(obs))
    qpos, images = act.preprocess(np.stack([o["qpos"] for o in rows]),
                                    {n: np.stack([o["images"][n] for o in rows]) for n in policy.cfg.streams}, stats)
    tokens, grids = policy.encode_current(images)                                    # (E, M, D)
    return torch.stack([policy(qpos[i:i + 1], {}, current=(tokens[i:i + 1], grids), **futures[i])["a_hat"][0]
                        for i in range(len(obs))])


@dataclass
class Trace:
    success: bool
    steps: int                                 # policy calls made
    actions: np.ndarray                        # (steps, 8) executed, un-normalised
    frames: list[dict[str, np.ndarray]]        # observed images per call (+ the last), when captured
    outcome: dict | None = None                # Task.outcome at the end (positive controls only)


def rollouts(envs: Sequence[sim_tasks.Env], policy: act.ACTPolicy, stats: dict, condition: str,
             seeds: Sequence[int], horizon: int, references: Sequence[EncodedReference | None] | None = None,
             capture: Sequence[bool] | None = None) -> list[Trace]:
    """Reset env i to seeds[i], then step all in lockstep, one batched policy call per control step, each
    episode until its success (early stop) or `horizon`; finished episodes drop out of the batch.

    Every call predicts a chunk; the action executed is the temporal ensemble
    of all chunks covering this call (weight exp(-0.01 * age), Sec. III-C; one
    aggregator per episode), mapped back to joint targets with the checkpoint's
    training statistics.
    """
    for env in envs:
        if tuple(env.cameras) != tuple(policy.cfg.cameras):
            raise ValueError(f"camera contract: the policy reads {policy.cfg.cameras}, {env.task.name} gives "
                             f"{env.cameras}")
    references = references or [None] * len(envs)
    capture = capture or [False] * len(envs)
    blind = split_condition(condition)[1] == TOUCH_BLIND
    aggregators = [act.ChunkAggregator.from_config(policy.cfg) for _ in envs]
    obs = [env.reset(seed) for env, seed in zip(envs, seeds)]
    actions: list[list[np.ndarray]] = [[] for _ in envs]
    frames: list[list[dict]] = [[] for _ in envs]
    running = list(range(len(envs)))
    while running := [i for i in running if not envs[i].success() and envs[i].calls < horizon]:  # the recorder's
        for i in running:                                                                          # loop condition
            if capture[i]:
                frames[i].append(obs[i]["images"])
        seen = [touch_blind(obs[i], envs[i]) if blind else obs[i] for i in running]
        chunks = policy_chunks(policy, seen, stats,
                               [future_inputs(condition, references[i], envs[i].calls) for i in running])
        for i, chunk in zip(running, chunks):
            a = aggregators[i](chunk).numpy() * stats["action_std"] + stats["action_mean"]  # undo the normalisation
            actions[i].append(a.astype(np.float32))
            obs[i] = envs[i].step(a)
    for i in range(len(envs)):
        if capture[i]:
            frames[i].append(obs[i]["images"])
    return [Trace(env.success(), env.calls, np.array(a, np.float32).reshape(-1, 8), f, env.task.outcome(env))
            for env, a, f in zip(envs, actions, frames)]


def touch_blind(obs: dict, env: sim_tasks.Env) -> dict:
    """The observation with each current tactile image replaced by its sensor's no-contact image (a fixed image
    per sensor and configuration, never the episode's own frame); cameras and qpos are the same objects."""
    cfg = env.sim.tactile_config()
    blank = {n: tactile.no_contact_image(cfg, side) for n, side in zip(oracle.TACTILE_STREAMS, ("left", "right"))}
    return {**obs, "images": {**obs["images"], **blank}}


def rollout(env: sim_tasks.Env, policy: act.ACTPolicy, stats: dict, condition: str, seed: int, horizon: int,
            reference: EncodedReference | None = None, capture: bool = False) -> Trace:
    """One episode: `rollouts` with a batch of one (the same actions as inside any batch)."""
    return rollouts([env], policy, stats, condition, [seed], horizon, [reference], [capture])[0]


def gif_frame(images: dict[str, np.ndarray], cameras: Sequence[str], scale: int) -> Image.Image:
    """Cameras at their size, then tac_left and tac_right upscaled (nearest) to the camera height."""
    h = images[cameras[0]].shape[0]
    views = [Image.fromarray(images[c]) for c in cameras]
    for name in oracle.TACTILE_STREAMS:
        tac = images[name]
        views.append(Image.fromarray(tac).resize((round(h * tac.shape[1] / tac.shape[0]), h), Image.NEAREST))
    canvas = Image.new("RGB", (sum(v.width for v in views), h))
    x = 0
    for v in views:
        canvas.paste(v, (x, 0))
        x += v.width
    return canvas.resize((canvas.width * scale, h * scale), Image.NEAREST)


def write_gif(path: str, frames: list[dict[str, np.ndarray]], cameras: Sequence[str], control_hz: int,
              scale: int) -> None:
    tiles = [gif_frame(f, cameras, scale) for f in frames]
    out = io.BytesIO()
    tiles[0].save(out, format="GIF", save_all=True, append_images=tiles[1:], duration=int(1000 / control_hz), loop=0)
    storage.atomic_write_bytes(path, out.getvalue())


def reference_strip(reference: oracle.ReferenceTrajectory, cameras: Sequence[str], scale: int = 3,
                    columns: int = 4) -> Image.Image:
    """Fig. 2: one reference trajectory, `columns` frames taken at the centres of equal temporal
    segments, left to right; each column is the camera view(s) beside tac_left and tac_right."""
    T = reference.n_frames
    times = [min(T - 1, int((k + 0.5) * T / columns)) for k in range(columns)]
    tiles = [gif_frame({n: f[t] for n, f in reference.frames.items()}, cameras, scale) for t in times]
    gap = 2 * scale
    strip = Image.new("RGB", (sum(t.width for t in tiles) + gap * (columns - 1), tiles[0].height), "white")
    for k, tile in enumerate(tiles):
        strip.paste(tile, (k * (tile.width + gap), 0))
    return strip


def write_reference_strip(path: str, data_dir: str, task: str, episode: int, preset: str) -> None:
    """Fig. 2 from a verified demo of `data_dir` (the oracle's own pairing checks apply)."""
    seed = manifest_seeds(data_dir, task, [episode], preset)[episode]
    cameras = tuple(sim_tasks.get_task(task).cameras)
    reference = oracle.load_reference(data_dir, task, episode, seed,
                                      oracle.OracleConfig(n_future=train.PRESETS[preset].afm.n_future), cameras)
    out = io.BytesIO()
    reference_strip(reference, cameras).save(out, format="PNG")
    storage.atomic_write_bytes(path, out.getvalue())


# ---------------------------------------------------------------------------
# Worker processes: each rollout is one job; the parent is the only writer
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class Job:
    task: str
    condition: str
    episode: int
    seed: int
    checkpoint: str              # path
    checkpoint_sha: str          # 12 hex, checked again when the worker loads it
    mapping: str                 # 12 hex
    horizon: int
    data_dir: str
    sim: dict                    # SimConfig.to_dict()
    future: dict | None = None   # ifm/oracle: what to give the future memory (see plan_future)
    gif: str | None = None       # capture this rollout as an animated GIF
    gif_scale: int = 3
    record: bool = True          # False: a finished episode replayed only for its GIF


_WORKER: dict = {"envs": {}, "policy": None, "library": {}}


def init_worker() -> None:
    # One thread per worker: rollouts run side by side (use --workers = cores), and a result does not depend
    # on --workers (the thread count changes the last bits of oneDNN/MKL kernels; the batch size does not).
    torch.set_num_threads(1)
    train.keep_freed_memory()


def file_sha12(path: str) -> str:
    return storage.file_sha256(path)[:12]


def inference_policy(policy: act.ACTPolicy) -> act.ACTPolicy:
    """The policy as workers run it: eval mode, frozen, and its current ResNet-18s' convolution weights
    reordered once into oneDNN's layout (torch.utils.mkldnn), which PyTorch otherwise redoes on every call:
    at 64x64 that reorder, not the arithmetic, was most of a small batch's cost. Same arithmetic to ~1e-6."""
    policy.eval().requires_grad_(False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)       # to_mkldnn builds its modules with torch.jit
        policy.current_cams = torch.utils.mkldnn.to_mkldnn(policy.current_cams)
        policy.current_tacs = torch.utils.mkldnn.to_mkldnn(policy.current_tacs)
    return policy


def worker_policy(path: str, sha: str) -> tuple[act.ACTPolicy, dict]:
    """The checkpoint's policy in eval mode (no dropout) and its statistics, cached for the next job."""
    cached = _WORKER["policy"]
    if cached is not None and cached[0] == (path, sha):
        return cached[1], cached[2]
    with open(path, "rb") as f:
        data = f.read()
    if hashlib.sha256(data).hexdigest()[:12] != sha:
        raise ValueError(f"{path}: changed while evaluating (sha256 no longer {sha}); rerun evaluate.py")
    ckpt = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    policy = inference_policy(train.policy_from_checkpoint(ckpt))
    stats = {k: np.asarray(v, np.float32) for k, v in ckpt["norm"].items()}
    _WORKER["policy"] = ((path, sha), policy, stats)
    return policy, stats


def worker_envs(task: str, sim: dict, count: int) -> list[sim_tasks.Env]:
    """`count` simulators of `task`, kept by the worker for its next group."""
    envs = _WORKER["envs"].setdefault(task, [])
    envs += [sim_tasks.make_env(task, sim_tasks.SimConfig.from_dict(sim)) for _ in range(count - len(envs))]
    return envs[:count]


@torch.no_grad()
def first_frame_feature(policy: act.ACTPolicy, images: dict[str, np.ndarray]) -> np.ndarray:
    """The frozen future encoder's vision feature ('H', Eq. 3) of one frame: name -> (H, W, 3). -> (D,)"""
    frames = {n: act.image_tensor(np.array(images[n]))[None, None] for n in policy.future.encoders.stream_names}
    return policy.future.encoders(frames)["H"][0, 0].numpy()


def retrieval_library(job: Job, policy: act.ACTPolicy, load) -> dict[int, np.ndarray]:
    """Training episode -> first-frame feature of its demo, cached per worker for (checkpoint, task)."""
    key = (job.checkpoint_sha, job.task)
    if key not in _WORKER["library"]:
        _WORKER["library"] = {key: {e: first_frame_feature(policy, {n: x[0] for n, x in load(e, seed).frames.items()})
                                    for e, seed in job.future["library"]}}
    return _WORKER["library"][key]


def provide(job: Job, policy: act.ACTPolicy, env: sim_tasks.Env) -> tuple[oracle.ReferenceTrajectory, dict]:
    """The future of one rollout by its provider (oracle.py), and the record of what it was.

    Only `retrieval` looks at the environment: it resets to the episode's seed
    to see the first observation (the rollout resets again, to the same state)
    and never opens an evaluation demo.
    """
    spec = job.future
    ocfg = oracle.OracleConfig(n_future=policy.afm_cfg.n_future, frame_every=env.sim.frame_every)

    def load(episode: int, seed: int) -> oracle.ReferenceTrajectory:
        return oracle.load_reference(job.data_dir, job.task, episode, seed, ocfg, policy.cfg.cameras)

    if spec["provider"] == "retrieval":
        library = retrieval_library(job, policy, load)
        demo = oracle.nearest_demo(first_frame_feature(policy, env.reset(job.seed)["images"]), library)
        reference = load(demo, dict(job.future["library"])[demo])
        return reference, {"provider": "retrieval", "camera_demo": demo, "tactile_demo": demo, "tactile_shift": 0}
    own = load(job.episode, job.seed)
    donor = load(spec["donor"], spec["donor_seed"]) if "donor" in spec else None
    reference = {"oracle": lambda: own, TOUCH_BLIND: lambda: own,
                 "visual-mismatch": lambda: oracle.visual_mismatch(own, donor),
                 "tactile-mismatch": lambda: oracle.tactile_mismatch(own, donor),
                 "tactile-shift": lambda: oracle.tactile_shift(own, spec["shift"])}[spec["provider"]]()
    record = {"provider": spec["provider"], "tactile_shift": spec.get("shift", 0),
              "camera_demo": spec["donor"] if spec["provider"] == "visual-mismatch" else job.episode,
              "tactile_demo": spec["donor"] if spec["provider"] == "tactile-mismatch" else job.episode}
    return reference, record


def run_group(jobs: tuple[Job, ...]) -> list[tuple[Job, RolloutResult]]:
    """Rollouts of one (task, condition, checkpoint) in a worker, stepped in lockstep: same evaluator,
    preprocessing, statistics, aggregation and horizon for all. Each line's `seconds` is its share of the
    group's wall time (in proportion to its policy calls), so the lines add up to the time spent."""
    first = jobs[0]
    policy, stats = worker_policy(first.checkpoint, first.checkpoint_sha)
    envs = worker_envs(first.task, first.sim, len(jobs))
    t0 = time.perf_counter()
    references, given = [None] * len(jobs), [None] * len(jobs)
    if first.future is not None:
        provided = [provide(j, policy, env) for j, env in zip(jobs, envs)]
        references = [EncodedReference.encode(policy, ref) for ref, _ in provided]
        given = [record for _, record in provided]
    traces = rollouts(envs, policy, stats, first.condition, [j.seed for j in jobs], first.horizon, references,
                      [bool(j.gif) for j in jobs])
    seconds = time.perf_counter() - t0
    calls = sum(t.steps for t in traces)
    out = []
    for job, env, trace, future in zip(jobs, envs, traces, given):
        if job.gif:
            write_gif(job.gif, trace.frames, env.cameras, env.sim.control_hz, job.gif_scale)
        out.append((job, RolloutResult(episode=job.episode, seed=job.seed, success=trace.success, steps=trace.steps,
                                       seconds=round(seconds * trace.steps / max(1, calls), 3),
                                       checkpoint=job.checkpoint_sha, predicate_version=env.task.predicate_version,
                                       condition=job.condition, mapping=job.mapping, horizon=job.horizon,
                                       future=future, outcome=trace.outcome)))
    return out


def group_jobs(jobs: list[Job], envs: int, workers: int) -> list[tuple[Job, ...]]:
    """Consecutive jobs of one (task, condition, checkpoint) in groups of at most `envs`, smaller when that
    keeps every worker busy. Rows do not interact (see policy_chunks), so the grouping changes no result."""
    groups: list[tuple[Job, ...]] = []
    for key in dict.fromkeys((j.task, j.condition, j.checkpoint) for j in jobs):
        mine = [j for j in jobs if (j.task, j.condition, j.checkpoint) == key]
        size = max(1, min(envs, math.ceil(len(mine) / workers)))
        groups += [tuple(mine[i:i + size]) for i in range(0, len(mine), size)]
    return groups


# ---------------------------------------------------------------------------
# The evaluation: checks first, then rollouts, then the tables
# ---------------------------------------------------------------------------

def plan_future(condition: str, task: str, episodes: Sequence[int], train_episodes: Sequence[int], cfg: EvalConfig,
                seeds: dict[int, int]) -> dict[int, dict | None]:
    """episode -> the provider's plan for its future (None for conditions without one).

    Mismatched futures come from a fixed derangement (oracle.derangement) of
    the split the episodes belong to (evaluation 50-99, development, training;
    otherwise of the selection), so evaluating a subset gives each episode the
    donor it gets in the full run. Retrieval searches the checkpoint's own
    training demos only. The plan is written to mapping.json (`providers`).
    """
    base, provider = split_condition(condition)
    if base not in ORACLE_CONDITIONS:
        return {e: None for e in episodes}
    if provider == "retrieval":
        manifest = storage.load_manifest(cfg.data, task)["episodes"]
        library = [(e, manifest[str(e)]["seed"]) for e in train_episodes]
        return {e: {"provider": provider, "library": library} for e in episodes}
    if provider in ("oracle", "tactile-shift", TOUCH_BLIND):
        extra = {"shift": cfg.tactile_shift} if provider == "tactile-shift" else {}
        plans = {e: {"provider": provider, **extra} for e in episodes}
    else:
        pool = next((list(s) for s in train.split_episodes(task).values() if set(episodes) <= set(s)), episodes)
        donors = oracle.derangement(pool)
        donor_seeds = manifest_seeds(cfg.data, task, sorted({donors[e] for e in episodes}), cfg.preset)
        plans = {e: {"provider": provider, "donor": donors[e], "donor_seed": donor_seeds[donors[e]]} for e in episodes}
    record_plans(cfg.results, task, provider, plans)
    return plans


def record_plans(results_dir: str, task: str, provider: str, plans: dict[int, dict]) -> None:
    """mapping.json's `providers` section: provider -> episode -> its plan; a changed plan is refused."""
    path = mapping_path(results_dir, task)
    with open(path) as f:
        mapping = json.load(f)
    stored = mapping.setdefault("providers", {}).setdefault(provider, {})
    for e, plan in plans.items():
        if stored.get(str(e), plan) != plan:
            raise ValueError(f"{path}: episode {e} was given {stored[str(e)]} under {provider}, this run would give "
                             f"{plan} (another --tactile-shift?); use the same settings or another --results")
    if any(str(e) not in stored for e in plans):
        stored.update({str(e): plan for e, plan in sorted(plans.items())})
        storage.atomic_write_bytes(path, (json.dumps(mapping, indent=1) + "\n").encode())


def plan_task(task: str, conditions: Sequence[str], episodes: Sequence[int], cfg: EvalConfig) -> list[Job]:
    """Every check for one task, then one job per (condition, episode); finished ones get record=False."""
    preset = train.PRESETS[cfg.preset]
    sim = train.sim_config(preset)
    check_sim(cfg.data, task, sim)
    mapping = check_mapping(cfg.results, cfg.data, task, episodes, cfg.preset)
    manifest = storage.load_manifest(cfg.data, task)
    horizon = min(sim_tasks.get_task(task).horizon, cfg.max_calls or sim_tasks.get_task(task).horizon)
    jobs = []
    for condition in conditions:
        path = checkpoint_path(cfg.runs, cfg.preset, task, condition, cfg.seed)
        ckpt = check_checkpoint(path, condition, task, cfg.preset, sim, manifest, cfg.seed)
        futures = plan_future(condition, task, episodes, ckpt["data"]["train_episodes"], cfg, mapping["episodes"])
        sha = file_sha12(path)
        results = results_path(cfg.results, task, condition)
        done = read_results(results) if os.path.isfile(results) else {}
        for e, record in done.items():
            for key, want in (("seed", mapping["episodes"].get(e)), ("checkpoint", sha), ("horizon", horizon)):
                if want is not None and record[key] != want:
                    raise ValueError(f"{results}: episode {e} ran with {key} {record[key]!r}, this evaluation uses "
                                     f"{want!r}; move the file away to re-evaluate {condition}")
        jobs += [Job(task, condition, e, mapping["episodes"][e], path, sha, mapping["sha256"][:12], horizon,
                     cfg.data, sim.to_dict(), future=futures[e], record=e not in done) for e in episodes]
    return jobs


def run_jobs(jobs: list[Job], cfg: EvalConfig) -> list[tuple[Job, RolloutResult]]:
    """Rollouts in `cfg.workers` spawned processes, `cfg.envs` in lockstep in each; the parent appends each
    finished group's lines (single writer), so an interruption loses at most the groups in flight."""
    done: list[tuple[Job, RolloutResult]] = []
    if not jobs:
        return done
    score: dict[str, list[int]] = {}
    bar = tqdm(total=len(jobs), desc="rollouts", unit="rollout", dynamic_ncols=True)
    groups = group_jobs(jobs, cfg.envs, cfg.workers)
    with mp.get_context("spawn").Pool(min(cfg.workers, len(groups)), initializer=init_worker) as pool:
        for group in pool.imap_unordered(run_group, groups):
            for job, result in group:
                if job.record:
                    append_result(results_path(cfg.results, job.task, job.condition), result)
                done.append((job, result))
                k, n = score.setdefault(job.condition, [0, 0])
                score[job.condition] = [k + result.success, n + 1]
            rates = " ".join(f"{c} {k}/{n}" for c, (k, n) in score.items())
            bar.set_postfix_str(f"success {rates}; {result.seconds:.1f} s/rollout")
            bar.update(len(group))
    bar.close()
    return done


def evaluate(tasks: Sequence[str], conditions: Sequence[str], episodes: Sequence[int] | None,
             cfg: EvalConfig, log=print, split: str = "eval") -> list[RolloutResult]:
    """Run every missing rollout of tasks x conditions x episodes, append each line, regenerate the tables.

    Everything is checked for every task before the first rollout starts, so
    a bad checkpoint or mapping costs nothing. episodes=None: each task's
    episodes of `split` (eval: 50-99). Returns the rollouts recorded now.
    """
    jobs = [j for task in tasks for j in plan_task(
        task, conditions, list(train.split_episodes(task)[split] if episodes is None else episodes), cfg)]
    if cfg.gif:   # the first episode of the first condition (replayed, not re-recorded, if already done)
        jobs[0] = dataclasses.replace(jobs[0], gif=cfg.gif, gif_scale=cfg.gif_scale)
    todo = [j for j in jobs if j.record or j.gif]
    if cfg.max_calls:
        log(f"horizon capped at {cfg.max_calls} policy calls (--max-calls; recorded in every line)")
    log(f"{sum(j.record for j in jobs)} rollouts to run, {sum(not j.record for j in jobs)} already in "
        f"{cfg.results} (skipped), {cfg.workers} worker(s)")
    ran = run_jobs(todo, cfg)
    for task, condition in dict.fromkeys((j.task, j.condition) for j, _ in ran):
        mine = [r for j, r in ran if (j.task, j.condition) == (task, condition)]
        seconds, calls = sum(r.seconds for r in mine), sum(r.steps for r in mine)
        log(f"{task} {condition}: {sum(r.success for r in mine)}/{len(mine)} success, "
            f"{seconds / len(mine):.2f} s/rollout, {calls / len(mine):.0f} policy calls/rollout, "
            f"{1000 * seconds / max(1, calls):.1f} ms/call (oracle encoding included)")
    if cfg.gif:
        log(f"wrote {cfg.gif} ({jobs[0].task} {jobs[0].condition} episode {jobs[0].episode})")
    log("wrote " + ", ".join(write_tables(cfg.results)))
    return [r for j, r in ran if j.record]


def bench(tasks: Sequence[str], conditions: Sequence[str], episodes: Sequence[int], cfg: EvalConfig,
          log=print) -> list[dict]:
    """Rollout speed of each condition with 1 and `cfg.workers` workers, one episode per worker and `cfg.envs`
    in lockstep: the real `evaluate` into a temporary results folder (worker start-up included). -> rows."""
    rows = []
    settings = dict.fromkeys([(1, 1), (1, cfg.envs), (cfg.workers, 1), (cfg.workers, cfg.envs)])
    for condition in conditions:
        for workers, envs in settings:
            with tempfile.TemporaryDirectory(prefix="bench_") as results:
                t0 = time.perf_counter()
                ran = evaluate(tasks, [condition], episodes,
                               dataclasses.replace(cfg, results=results, workers=workers, envs=envs, gif=None),
                               log=lambda *_: None)
                wall = time.perf_counter() - t0
            calls = sum(r.steps for r in ran)
            rows.append({"condition": condition, "workers": workers, "envs": envs, "rollouts": len(ran),
                         "success": sum(r.success for r in ran), "calls": calls, "seconds": wall,
                         "calls_per_s": calls / wall, "rollouts_per_hour": 3600 * len(ran) / wall})
    log(f"evaluate.py --bench: preset {cfg.preset}, tasks {','.join(tasks)}, episodes {compact(episodes)}"
        + (f", --max-calls {cfg.max_calls}" if cfg.max_calls else "") + f", on {train.machine()}")
    log(f"{'condition':<13}{'workers':>8}{'envs':>6}{'rollouts':>10}{'success':>9}{'calls':>7}{'seconds':>9}"
        f"{'calls/s':>9}{'rollouts/h':>12}")
    for r in rows:
        log(f"{r['condition']:<13}{r['workers']:>8}{r['envs']:>6}{r['rollouts']:>10}{r['success']:>9}{r['calls']:>7}"
            f"{r['seconds']:>9.1f}{r['calls_per_s']:>9.1f}{r['rollouts_per_hour']:>12.0f}")
    return rows


def parse_tasks(text: str) -> list[str]:
    tasks = list(TASK_NAMES) if text == "all" else [t.strip() for t in text.split(",")]
    unknown = [t for t in tasks if t not in TITLES]
    if unknown:
        raise ValueError(f"--task {','.join(unknown)}: unknown task; valid: all, {', '.join(TASK_NAMES)}; "
                         f"controls (never in 'all'): {', '.join(CONTROL_NAMES)}")
    if set(tasks) & set(TASK_NAMES) and set(tasks) & set(CONTROL_NAMES):
        raise ValueError(f"--task {text}: evaluate a positive control on its own (its own --results), never "
                         "beside the seven tasks, so that no average mixes them")
    return tasks


def parse_conditions(text: str) -> list[str]:
    conditions = [c.strip() for c in text.split(",")]
    unknown = [c for c in conditions if c not in (*CONDITIONS, VISION)]
    if unknown or len(set(conditions)) != len(conditions):
        raise ValueError(f"--conditions {text}: use distinct names from {', '.join(CONDITIONS)} or {VISION} "
                         f"(the vision-only baseline)")
    return conditions


def without_touch(conditions: list[str]) -> list[str]:
    """--touch-blind: each condition as <condition>@touch-blind (its future, if any, is the oracle's)."""
    if VISION in conditions or any("@" in c for c in conditions):
        raise ValueError("--touch-blind: blinds the tactile inputs of the five Table 1 conditions with the oracle "
                         "future; the vision-only baseline has none and the providers are another question")
    return [f"{c}@{TOUCH_BLIND}" for c in conditions]


def with_providers(conditions: list[str], text: str) -> list[str]:
    """The conditions, each oracle-fed one (ifm, oracle) once per provider of --providers."""
    providers = [p.strip() for p in text.split(",")]
    if any(p not in PROVIDERS for p in providers) or len(set(providers)) != len(providers):
        raise ValueError(f"--providers {text}: use distinct names from {', '.join(PROVIDERS)}")
    if providers != ["oracle"] and not set(conditions) & set(ORACLE_CONDITIONS):
        raise ValueError(f"--providers {text}: providers feed the ifm and oracle conditions; add one to --conditions")
    return [c if p == "oracle" else f"{c}@{p}" for c in conditions
            for p in (providers if c in ORACLE_CONDITIONS else ["oracle"])]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--task", default=None,
                        help="task name, comma list, or 'all' (default: put_shelf; with --tables-only: all)")
    parser.add_argument("--conditions", default=",".join(CONDITIONS), help="comma list of Table 1 conditions")
    parser.add_argument("--providers", default="oracle",
                        help="futures for the ifm and oracle conditions (beyond the paper): comma list of "
                             + ", ".join(PROVIDERS) + "; results of non-oracle ones go to <condition>@<provider>.jsonl")
    parser.add_argument("--touch-blind", action="store_true",
                        help="beyond the paper: every current tactile image replaced by its sensor's no-contact "
                             f"image; results go to <condition>@{TOUCH_BLIND}.jsonl")
    parser.add_argument("--seed", type=int, default=EvalConfig.seed,
                        help="AFM-stage seed of the AFM-family checkpoints (train.py --seed); other than 0 the "
                             "results go to RESULTS/seed<k>/")
    parser.add_argument("--tactile-shift", type=int, default=EvalConfig.tactile_shift,
                        help="tactile-shift provider: stored frames the tactile futures lag behind vision")
    parser.add_argument("--episodes", default=None, help="episodes, e.g. 50-99 (default: the task's --split)")
    parser.add_argument("--split", default="eval", choices=("train", "dev", "eval"),
                        help="eval: 50-99 (the tables); dev: 100-119 (+40-49 Put Shelf) for recipe choices; "
                             "train: the training seeds. Other than eval, results go to RESULTS/<split>/")
    parser.add_argument("--preset", default=EvalConfig.preset, choices=sorted(train.PRESETS))
    parser.add_argument("--data", default=EvalConfig.data, help="demo folder (manifest seeds, oracle frames)")
    parser.add_argument("--runs", default=EvalConfig.runs, help="checkpoints: RUNS/<preset>/<task>/<arm>/final.pt")
    parser.add_argument("--results", default=EvalConfig.results, help="folder of <task>/<condition>.jsonl files")
    parser.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)),
                        help="rollout processes")
    parser.add_argument("--envs", type=int, default=EvalConfig.envs,
                        help="episodes per worker stepped in lockstep (one batched forward per call; same results)")
    parser.add_argument("--max-calls", type=int, default=None,
                        help="cap policy calls per rollout below the task's horizon (a recorded deviation)")
    parser.add_argument("--gif", default=None, help="also write the first rollout as an animated GIF here")
    parser.add_argument("--fig2", default=None,
                        help="write Fig. 2 (the reference strip of the first selected episode's demo) here and stop")
    parser.add_argument("--bench", action="store_true",
                        help="print policy calls/s and rollouts/hour per condition with 1 and --workers workers, "
                             "1 and --envs episodes each, on --episodes (default the first 8 of --split); "
                             "nothing is recorded")
    parser.add_argument("--tables-only", action="store_true",
                        help="regenerate Table 1, Table 2 and Fig. 3 from existing JSONL without rollouts")
    args = parser.parse_args(argv)
    try:
        if args.tables_only:
            paths = write_tables(args.results, parse_tasks(args.task) if args.task else None)
            print(open(os.path.join(args.results, "table1.md")).read())
            print("wrote " + ", ".join(paths))
            return 0
        for flag, value in (("--workers", args.workers), ("--envs", args.envs), ("--max-calls", args.max_calls)):
            if value is not None and value < 1:
                raise ValueError(f"{flag} {value}: must be at least 1")
        if args.tactile_shift < 0:
            raise ValueError(f"--tactile-shift {args.tactile_shift}: must be >= 0 stored frames")
        tasks = parse_tasks(args.task or "put_shelf")
        for task in tasks:
            sim_tasks.get_task(task)   # tasks the simulator does not build yet are refused before any work
        dwell = max(sim_tasks.get_task(t).dwell_calls(sim_tasks.SimConfig().control_hz) for t in tasks)
        if args.max_calls is not None and args.max_calls < dwell:
            raise ValueError(f"--max-calls {args.max_calls}: a success must persist {dwell} calls, so no rollout "
                             f"could succeed; use at least {dwell}")
        if args.fig2:
            episode = (sim_tasks.parse_episodes(args.episodes) if args.episodes
                       else list(train.split_episodes(tasks[0])["eval"]))[0]
            write_reference_strip(args.fig2, args.data, tasks[0], episode, args.preset)
            print(f"wrote {args.fig2} ({tasks[0]}, episode {episode})")
            return 0
        results = args.results if args.split == "eval" else os.path.join(args.results, args.split)
        if args.seed < 0:
            raise ValueError(f"--seed {args.seed}: must be >= 0")
        results = os.path.join(results, f"seed{args.seed}") if args.seed else results
        cfg = EvalConfig(preset=args.preset, data=args.data, runs=args.runs, results=results, workers=args.workers,
                         envs=args.envs, tactile_shift=args.tactile_shift, max_calls=args.max_calls, gif=args.gif,
                         seed=args.seed)
        conditions = with_providers(parse_conditions(args.conditions), args.providers)
        if args.touch_blind:
            conditions = without_touch(conditions)
        episodes = sim_tasks.parse_episodes(args.episodes) if args.episodes else None
        if args.bench:
            bench(tasks, conditions,
                  episodes or list(train.split_episodes(tasks[0])[args.split])[:8], cfg)
            return 0
        evaluate(tasks, conditions, episodes, cfg, split=args.split)
        print(open(os.path.join(results, "table1.md")).read())
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
