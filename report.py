"""The reporting half of the evaluation: rollout records, statistics, tables and figures.

evaluate.py runs the paper's protocol (Sec. IV-B/C) and appends one JSON line
per rollout to results/<task>/<condition>.jsonl (`RolloutResult`,
`append_result`). Everything a reader sees is rebuilt from those lines alone
(`python evaluate.py --tables-only --results DIR`, i.e. `write_tables`): Table 1,
Table 2, the pairs table (paired differences, exact McNemar), Fig. 3, and the
tables beyond the paper (future providers, touch, AFM-stage seeds, a positive
control's placements), each with a footer naming the files, predicate,
episode -> seed mapping and checkpoints that produced it, and learning curves
from the training logs committed beside the records. The fairness checks
of `tally` refuse a table whose cells were not measured alike. The paper's own
numbers are never written here: every output is labelled as measured by this
project.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import textwrap
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from typing import Sequence

from PIL import Image, ImageDraw, ImageFont

import storage
from protocol import (ALL_CONDITIONS, CONDITIONS, MODEL_OF, PROVIDER_CONDITIONS, PROVIDERS, TASK_NAMES, TITLES,
                      TOUCH_BLIND, TOUCH_BLIND_CONDITIONS, VISION, VISION_LABEL, condition_label, split_condition)

BASELINE = "act"
FAMILY = ("zero-train", "ifm", "forced-zero", "oracle")  # Table 2 / Fig. 3 columns
FAMILY_SHORT = {"zero-train": "Zero-Train", "ifm": "IFM", "forced-zero": "Forced-Zero", "oracle": "Oracle"}
MISSING = "–"  # a cell with no rollouts yet


@dataclass(frozen=True)
class TableConfig:
    figure_size: tuple[int, int] = (800, 500)  # Fig. 3 PNG (width, height) in pixels
    font_size: int = 14
    average_decimals: int = 1                   # "14.9%" as in the paper's Average row and Table 2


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
    file_checkpoints: dict[tuple[str, str], tuple[str, ...]] = field(default_factory=dict)  # -> the file's digests
    placements: dict[tuple[str, str], dict[int, dict]] = field(default_factory=dict)  # -> episode -> outcome
                                                                  # (positive controls: goal, placed)
    donors: dict[tuple[str, str], dict[int, int]] = field(default_factory=dict)  # -> episode -> camera demo,
                                                                  # where another episode's (visual-mismatch)
    sources: dict[str, dict] = field(default_factory=dict)      # a consolidated folder: task -> its draw
    reruns: dict[tuple[str, str], tuple[tuple[str, ...], dict[int, bool]]] = field(default_factory=dict)
                                                                  # -> (digests, outcomes) of `rerun_path`

    @property
    def checkpoints(self) -> set[str]:
        return {c for digests in self.file_checkpoints.values() for c in digests}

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
        files = f"`{results_dir}/<task>/<condition>.jsonl`"
        if self.sources:
            files = (f"`<folder>/<task>/<condition>.jsonl`, each task's row from the one training draw "
                     f"`{results_dir}/{SOURCES}` names (" + "; ".join(
                         f"{TITLES[t]}: {s['folder']}, {s['machine']}" for t, s in self.sources.items()) + ")")
        return (f"Measured by this project (pybullet), not the paper's numbers: {rollouts} rollouts from "
                f"{len(self.files)} files {files}; predicate {predicates}; "
                f"horizon (policy calls) {horizons}; "
                f"episode->seed mapping sha256 {self.mapping_digest()[:12]}; {len(self.checkpoints)} checkpoints; "
                f"regenerate with `python evaluate.py --tables-only --results {results_dir}`")


def tasks_text(n: int) -> str:
    """'1 task', '4 tasks'."""
    return f"{n} task" if n == 1 else f"{n} tasks"


SOURCES = "sources.json"   # in a consolidated folder: {task: {"folder": draw folder, "machine": its CPU}}
RERUNS = "reruns"           # in a task folder: reruns of a condition from another file of its checkpoint


def read_sources(results_dir: str) -> dict[str, dict] | None:
    """A consolidated folder's task -> draw map, in Table 1's row order; None for a folder of records."""
    path = os.path.join(results_dir, SOURCES)
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        sources = json.load(f)
    bad = [t for t, s in sources.items() if t not in TITLES or not {"folder", "machine"} <= set(s)]
    if bad:
        raise ValueError(f"{path}: entries {bad} need a known task and its 'folder' and 'machine'")
    return {t: sources[t] for t in TITLES if t in sources}


def tally_sources(results_dir: str, sources: dict[str, dict]) -> Tally:
    """One Tally over the tasks of several folders: each task's whole row from its own draw (`read_sources`),
    checked by `tally` there, so that a consolidated table never mixes two draws within a row."""
    out = Tally(sources=sources)
    for task, source in sources.items():
        part = tally(source["folder"], [task])
        for name in ("counts", "outcomes", "predicates", "horizons", "mapping", "placements", "file_checkpoints",
                     "donors", "reruns"):
            getattr(out, name).update(getattr(part, name))
        out.files += part.files
    return out


def rerun_path(results_dir: str, task: str, condition: str) -> str:
    """`<task>/reruns/<condition>.jsonl`: the condition rerun from the checkpoint file that a condition of its own
    policy (touch-blind, a provider) was run from, where the condition's own records name another file of the
    same weights (retrained bit for bit on another machine): `base_outcomes` pairs the two."""
    return os.path.join(results_dir, task, RERUNS, f"{condition}.jsonl")


def checked_records(out: "Tally", path: str, task: str, condition: str) -> dict[int, dict]:
    """A results file's records (none if absent), refused unless they share the task's reset seeds, predicate and
    horizon with every file read before (Sec. IV-B): otherwise the cells of one row are not comparable."""
    if not os.path.isfile(path):
        return {}
    records = read_results(path)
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
    return records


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
            records = checked_records(out, results_path(results_dir, task, condition), task, condition)
            if not records:
                continue
            out.outcomes[task, condition] = {e: bool(r["success"]) for e, r in records.items()}
            out.file_checkpoints[task, condition] = tuple(sorted({str(r["checkpoint"]) for r in records.values()}))
            if all("goal" in (r.get("outcome") or {}) for r in records.values()):   # a positive control's
                out.placements[task, condition] = {e: r["outcome"] for e, r in records.items()}
            donors = {e: (r.get("future") or {}).get("camera_demo", e) for e, r in records.items()}
            if any(d != e for e, d in donors.items()):
                out.donors[task, condition] = donors
            out.counts[task, condition] = (sum(out.outcomes[task, condition].values()), len(records))
            out.files.append(results_path(results_dir, task, condition))
            rerun = checked_records(out, rerun_path(results_dir, task, condition), task, condition)
            if rerun:
                out.reruns[task, condition] = (tuple(sorted({str(r["checkpoint"]) for r in rerun.values()})),
                                               {e: bool(r["success"]) for e, r in rerun.items()})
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


def base_outcomes(t: Tally, task: str, a: str, b: str) -> tuple[dict[int, bool] | None, str]:
    """B's outcomes to pair with A's on `task` (None where either never ran) and where they come from: "" (B's
    records), RERUNS (B's rerun from A's checkpoint file) or "other" (B's records, of another file than A's).

    A condition against its own base (a provider, touch-blind) compares one policy under two conditions. Where
    B's records name another file (B trained on one machine, A run from a bit-identical retrain on another),
    B's rerun from A's file (`rerun_path`) is what A pairs with; without one the pair is flagged."""
    if (task, a) not in t.outcomes or (task, b) not in t.outcomes:
        return None, ""
    if split_condition(a)[0] != b or t.file_checkpoints[task, a] == t.file_checkpoints[task, b]:
        return t.outcomes[task, b], ""
    digests, rerun = t.reruns.get((task, b), ((), {}))
    if digests == t.file_checkpoints[task, a]:
        return rerun, RERUNS
    return t.outcomes[task, b], "other"


def pairs_table(t: Tally, results_dir: str, pairs=PAIRS + EXTRA_PAIRS) -> Table:
    """Paired differences over shared episodes, per task and pooled over tasks, with exact McNemar p."""
    rows, sources = [], set()
    for a, b in pairs:
        bases = [base_outcomes(t, task, a, b) for task in t.tasks]
        per_task = [paired(t.outcomes[task, a], base) if base is not None else None
                    for task, (base, _) in zip(t.tasks, bases)]
        present = [d for d in per_task if d is not None]
        if not present and (a, b) not in PAIRS:
            continue                                   # EXTRA_PAIRS appear once they have rollouts
        pooled = sum(present[1:], present[0]) if present else None
        marks = [" †" if source == "other" else "" for _, source in bases]
        sources |= {source for _, source in bases}
        rows.append((f"{condition_label(a)} vs {condition_label(b)}",
                     [(paired_text(d) + m, "") for d, m in zip((*per_task, pooled), (*marks, ""))]))
    caption = ("Paired differences, A minus B, in points of success rate over the episodes both ran (same reset "
               "seeds); in brackets the episodes only A : only B succeeded and the exact two-sided McNemar p. "
               "Pooled: discordant episodes summed over tasks. Measured by this project in pybullet."
               + (f" Where B's own records name another checkpoint file than A's, A is paired with B rerun from "
                  f"A's file (`<task>/{RERUNS}/`)." if RERUNS in sources else "")
               + (" † A's and B's records name different checkpoint files (B's retrained or saved under other "
                  "code): one policy only if the two hold the same weights, which these records do not show."
                  if "other" in sources else ""))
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


def condition_rows(t: Tally, keys: list[tuple[str, str]], cfg: TableConfig) -> tuple[list, str]:
    """One row per (condition key, label): its cell on every task, then its total over the tasks every row
    ran (Tally.pooled); returns the rows and the caption's note on what was pooled."""
    shared, note = t.pooled([key for key, _ in keys], "The Average column pools")
    rows = []
    for key, label in keys:
        cells = [(cell_text(*t.counts[task, key]) if (task, key) in t.counts else MISSING, "") for task in t.tasks]
        total = t.total(key, shared)
        rows.append((label, cells + [(cell_text(*total, cfg.average_decimals) if total else MISSING, "")]))
    return rows, note


def table3(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Table:
    """Table 3 (beyond the paper): every future provider x {AFM, IFM}, per task and averaged over the tasks every
    row ran, with intervals."""
    rows, note = condition_rows(t, provider_rows(), cfg)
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
    rows, note = condition_rows(t, [(key, label) for key, label in touch_rows() if t.total(key)], cfg)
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
    rollouts pair with each seed's, and a comparison with it is not pooled (its 50 episodes would count once
    per seed, and McNemar's test would read them as independent pairs)."""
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
                pooled = MISSING if "act" in (a, b) else paired_text(sum(present[1:], present[0]))
                pair_rows.append((f"{TITLES[task]}: {condition_label(a)} vs {condition_label(b)}",
                                  [(paired_text(d), "") for d in per_seed] + [(pooled, "")]))
    header = [*(f"seed {k}" for k in seeds)]
    footer = base.footer(results_dir) + f"; seeds {', '.join(map(str, seeds))} from `{results_dir}/seed<k>/`"
    counts = Table(["Task: condition", *header, "All seeds"], count_rows, [],
                   "Successes per AFM-stage seed (the same baseline checkpoint for every seed), and over all seeds "
                   "with the Wilson 95 % interval. Measured by this project in pybullet.", footer)
    pairs = Table(["Task: A vs B", *header, "Pooled over seeds"], pair_rows, [],
                  "Paired differences per AFM-stage seed, A minus B in points (only A : only B, exact McNemar p); "
                  "pooled: discordant episodes summed over seeds (not against the baseline: its one checkpoint's episodes "
                  "would count once per seed). Measured by this project in pybullet.", footer)
    return counts, pairs


def placement_row(label: str, outcomes: dict[int, dict], donor_goals: dict[int, int] | None) -> tuple:
    """One row of the placement table; donor_goals (episode -> its future's goal) adds the donor's column."""
    n = len(outcomes)
    goal = sum(o["placed"] == o["goal"] for o in outcomes.values())
    other = sum(o["placed"] is not None and o["placed"] != o["goal"] for o in outcomes.values())
    chosen = [o["placed"] for o in outcomes.values() if o["placed"] is not None]
    favourite = max(set(chosen), key=chosen.count) if chosen else None
    share = f"{chosen.count(favourite)}/{len(chosen)} in compartment {favourite}" if chosen else MISSING
    donors = (f"{sum(o['placed'] == donor_goals[e] for e, o in outcomes.items())}/{n}" if donor_goals is not None
              else MISSING)
    return label, [(f"{goal}/{n}", ""), (f"{other}/{n}", ""), (f"{n - goal - other}/{n}", ""), (share, ""),
                   (donors, "")]


def placement_table(t: Tally, results_dir: str) -> Table:
    """A positive control's rollouts by where the object ended: in the goal compartment (a success's place),
    in another compartment, or in none; and the goals' share. A policy that ignores the future can place well
    but hit the goal only as often as its one favourite compartment is the goal. A future from another
    episode's demo is split by whether that episode's goal is this one's: only a different goal can tell
    reading the future (placed in the donor's compartment) from ignoring it."""
    goals: dict[str, dict[int, int]] = {}
    for (task, _), outcomes in t.placements.items():
        goals.setdefault(task, {}).update({e: o["goal"] for e, o in outcomes.items()})
    rows = []
    for (task, condition), outcomes in t.placements.items():
        label = f"{TITLES[task]}: {condition_label(condition)}"
        rows.append(placement_row(label, outcomes, None))
        donors = t.donors.get((task, condition), {})
        known = any(d in goals[task] for e, d in donors.items() if d != e)   # retrieval's donors: training demos
        for same, name in ((True, "same"), (False, "another")) if known else ():
            part = {e: o for e, o in outcomes.items()            # a donor never rolled out here has no known goal
                    if donors[e] in goals[task] and (goals[task][donors[e]] == o["goal"]) == same}
            rows.append(placement_row(f"{label}, donor of {name} goal", part,
                                      {e: goals[task][donors[e]] for e in part}))
    spread = "; ".join(f"{TITLES[task]} goals " + ", ".join(f"{k}: {list(g.values()).count(k)}"
                                                             for k in sorted(set(g.values())))
                       for task, g in goals.items())
    caption = ("Where each rollout left the object (the task's placement clauses, at the rollout's end): in the goal "
               "compartment, in another one, in none; the most used compartment among the placed; and, for a future "
               "from another episode's demo, in that episode's goal compartment, split by whether its goal is this "
               "episode's. " + spread + ". Measured by this project in pybullet.")
    return Table(["Task: condition", "In the goal", "In another", "In none", "Most used", "In the donor's"], rows,
                 [], caption, t.footer(results_dir))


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
# Learning curves: the training logs committed beside a task's records
# ---------------------------------------------------------------------------

TRAIN_LOG = "{arm}_train_log.jsonl"      # runs/<preset>/<task>/<arm>/log.jsonl, copied beside the rollout records
CURVE_ARMS = ("act", "afm", "ifm", "zero-train")
ARM_COLOURS = {"act": (200, 30, 30), "afm": (60, 120, 60), "ifm": (110, 150, 200), "zero-train": (150, 150, 150)}
MODALITY_DASH = {"H": (1, 0), "L": (6, 4), "R": (2, 3)}  # (on, off) pixels


def train_logs(task_dir: str) -> dict[str, list[dict]]:
    """arm -> its training log's records (each line one logged step), for the logs present in task_dir."""
    logs = {}
    for arm in CURVE_ARMS:
        path = os.path.join(task_dir, TRAIN_LOG.format(arm=arm))
        if os.path.isfile(path):
            with open(path) as f:
                logs[arm] = [json.loads(line) for line in f if line.strip()]
    return logs


def mean_abs_gate(record: dict) -> float:
    """The mean |tanh g| of the 12 slot gates at a logged step."""
    gates = [abs(v) for k, v in record.items() if k.startswith("gate/s")]
    return sum(gates) / len(gates)


def plot_panel(draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int], title: str,
               series: list[tuple[str, list[tuple[float, float]], tuple, tuple]], font, small, log_y: bool = False) -> None:
    """Lines (label, [(step, value)], colour, dash) in box (left, upper, right, lower), axes with end labels."""
    left, upper, right, lower = box
    draw.text((left, upper - 14), title, fill="black", font=small, anchor="lm")
    draw.line([(left, upper), (left, lower), (right, lower)], fill="black", width=1)
    points = [(x, y) for _, line, _, _ in series for x, y in line if not log_y or y > 0]
    if not points:
        draw.text(((left + right) / 2, (upper + lower) / 2), "not logged", fill="black", font=small, anchor="mm")
        return
    fy = (lambda v: math.log10(v)) if log_y else (lambda v: v)
    x0, x1 = min(x for x, _ in points), max(x for x, _ in points)
    y0, y1 = min(fy(y) for _, y in points), max(fy(y) for _, y in points)
    x1, y1 = (x1 if x1 > x0 else x0 + 1), (y1 if y1 > y0 else y0 + 1e-9)

    def at(x: float, y: float) -> tuple[float, float]:
        return (left + (right - left) * (x - x0) / (x1 - x0), lower - (lower - upper) * (fy(y) - y0) / (y1 - y0))

    for value, anchor, row in ((y1, "rt", upper), (y0, "rb", lower)):
        shown = 10 ** value if log_y else value
        draw.text((left - 4, row), f"{shown:.3g}", fill="black", font=small, anchor=anchor)
    draw.text((left, lower + 4), f"step {x0:g}", fill="black", font=small, anchor="lt")
    draw.text((right, lower + 4), f"{x1:g}", fill="black", font=small, anchor="rt")
    for k, (label, line, colour, (on, off)) in enumerate(series):
        pts = [at(x, y) for x, y in line if not log_y or y > 0]
        for a, b in zip(pts, pts[1:]):
            length = math.dist(a, b)
            pieces = [(0.0, length)] if off == 0 else [(d, min(d + on, length)) for d in
                                                       range(0, max(1, math.ceil(length)), on + off)]
            for d0, d1 in pieces:                                      # dashes of `on` px every `on + off`
                u0, u1 = d0 / max(length, 1e-9), d1 / max(length, 1e-9)
                draw.line([(a[0] + (b[0] - a[0]) * u0, a[1] + (b[1] - a[1]) * u0),
                           (a[0] + (b[0] - a[0]) * u1, a[1] + (b[1] - a[1]) * u1)], fill=colour, width=2)
        draw.text((right - 4, upper + 4 + 12 * k), label, fill=colour, font=small, anchor="rt")


def curves_chart(task_dir: str, title: str, cfg: TableConfig = TableConfig()) -> Image.Image | None:
    """One PNG per task: the baseline's loss, the AFM family's losses (the same batches at the same step),
    the mean |tanh| of their slot gates and, where logged, the content share of their slot-attention logits
    per modality (afm.content_share), against step. None without any training log."""
    logs = train_logs(task_dir)
    if not logs:
        return None
    width, height = cfg.figure_size[0], 4 * 190 + 60
    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    font, small = ImageFont.load_default(size=cfg.font_size), ImageFont.load_default(size=max(8, cfg.font_size - 5))
    draw.text((width // 2, 16), f"Training curves: {title} (this project, pybullet)", fill="black", font=font,
              anchor="mm")
    family = [a for a in CURVE_ARMS[1:] if a in logs]

    def series(arms, value, dash=(1, 0), suffix=""):
        return [(arm + suffix, [(r["step"], value(r)) for r in logs[arm] if value(r) is not None], ARM_COLOURS[arm],
                 dash) for arm in arms]

    panels = [("UniVTAC-ACT* loss (L1 + KL), log scale", series([a for a in ("act",) if a in logs],
                                                                  lambda r: r["loss"]), True),
              ("AFM-family loss (Eq. 12), log scale", series(family, lambda r: r["loss"]), True),
              ("mean |tanh g| of the 12 slot gates", series(family, mean_abs_gate), False),
              ("content share of the slot-attention logits (H solid, L dashed, R dotted)",
               [line for m in MODALITY_DASH for line in series(
                   [a for a in ("afm", "ifm") if a in logs], lambda r, m=m: r.get(f"content_share/{m}"),
                   MODALITY_DASH[m], f" {m}")], False)]
    for k, (name, lines, log_y) in enumerate(panels):
        upper = 60 + 190 * k
        plot_panel(draw, (70, upper, width - 30, upper + 140), name, lines, font, small, log_y)
    return img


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
    """Regenerate every table and figure of `table_outputs` in results_dir; returns their paths."""
    paths = []
    for name, data in table_outputs(results_dir, tasks, cfg).items():
        path = os.path.join(results_dir, name)
        storage.atomic_write_bytes(path, data)
        paths.append(path)
    return paths


def table_outputs(results_dir: str, tasks: Sequence[str] | None = None,
                  cfg: TableConfig = TableConfig()) -> dict[str, bytes]:
    """File name (relative to results_dir) -> bytes: table1.{md,tex}, table2.{md,tex}, pairs.{md,tex} and
    fig3_family.png, and table3.{md,tex} with fig_providers.png once a provider beyond the oracle has rollouts,
    touch.{md,tex} once a touch-blind or vision-only one has, and so on. tasks=None: `table_tasks`."""
    sources = read_sources(results_dir)
    t = (tally_sources(results_dir, sources) if sources
         else tally(results_dir, table_tasks(results_dir) if tasks is None else tasks))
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
    for task in () if sources else t.tasks:                 # a consolidated folder's curves stay in its draws
        chart = curves_chart(os.path.join(results_dir, task), TITLES[task], cfg)
        if chart is not None:
            png = io.BytesIO()
            chart.save(png, format="PNG")
            outputs[os.path.join(task, "curves.png")] = png.getvalue()
    return outputs

