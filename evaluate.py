"""Evaluation (paper Sec. IV-B/C): the results files, Table 1, Table 2 and Fig. 3 from measured rollouts.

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
import hashlib
import io
import json
import math
import os
import sys
import tempfile
import textwrap
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from typing import Sequence

from PIL import Image, ImageDraw, ImageFont

# Condition keys (CLI) -> Table 1 column names, in the paper's column order (Sec. IV-C).
CONDITIONS = {
    "act": "UniVTAC-ACT*",
    "zero-train": "AFM Zero-Train",
    "ifm": "IFM",
    "forced-zero": "AFM Forced-Zero",
    "oracle": "AFM Oracle",
}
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
    checkpoint: str           # sha256 of the checkpoint file that acted
    predicate_version: str    # version of the success predicate that judged it


REQUIRED_FIELDS = tuple(RolloutResult.__dataclass_fields__)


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
        f.write((json.dumps(asdict(result), sort_keys=True) + "\n").encode())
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
    files: list[str] = field(default_factory=list)
    predicates: dict[str, str] = field(default_factory=dict)    # task -> predicate version
    mapping: dict[str, dict[int, int]] = field(default_factory=dict)  # task -> episode -> reset seed
    checkpoints: set[str] = field(default_factory=set)

    @property
    def tasks(self) -> list[str]:
        return [t for t in TASK_NAMES if any((t, c) in self.counts for c in CONDITIONS)]

    def total(self, condition: str) -> tuple[int, int] | None:
        """(successes, rollouts) of a condition over all tasks (the Average row), None if it never ran."""
        pairs = [self.counts[t, condition] for t in self.tasks if (t, condition) in self.counts]
        return (sum(k for k, _ in pairs), sum(n for _, n in pairs)) if pairs else None

    def mapping_digest(self) -> str:
        """sha256 of the episode -> reset-seed mapping the rollouts used, over all tasks."""
        canonical = json.dumps({t: sorted(m.items()) for t, m in sorted(self.mapping.items())})
        return hashlib.sha256(canonical.encode()).hexdigest()

    def footer(self, results_dir: str) -> str:
        rollouts = sum(n for _, n in self.counts.values())
        predicates = ", ".join(sorted(set(self.predicates.values())))
        return (f"Measured by this project (pybullet), not the paper's numbers: {rollouts} rollouts from "
                f"{len(self.files)} files `{results_dir}/<task>/<condition>.jsonl`; predicate {predicates}; "
                f"episode->seed mapping sha256 {self.mapping_digest()[:12]}; {len(self.checkpoints)} checkpoints; "
                f"regenerate with `python evaluate.py --tables-only --results {results_dir}`")


def tally(results_dir: str, tasks: Sequence[str] = tuple(TASK_NAMES)) -> Tally:
    """Count successes for every results file present, refusing results that were not produced fairly.

    Fairness (Sec. IV-B): within a task every condition must have used the same
    reset seed for each episode and the same success predicate; otherwise the
    cells of one row are not comparable and the table is refused.
    """
    out = Tally()
    for task in tasks:
        for condition in CONDITIONS:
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
                predicate = out.predicates.setdefault(task, str(record["predicate_version"]))
                if predicate != str(record["predicate_version"]):
                    raise ValueError(f"{path}: episode {episode} was judged by predicate "
                                     f"{record['predicate_version']!r}, other {task} results by {predicate!r}; "
                                     "rerun the outdated condition")
                out.checkpoints.add(str(record["checkpoint"]))
            successes = sum(bool(r["success"]) for r in records.values())
            out.counts[task, condition] = (successes, len(records))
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


def cell_text(k: int, n: int, decimals: int | None = None) -> str:
    """'k/n, p%'; decimals=None prints whole percents when exact (k/50 always is), else one decimal."""
    if decimals is None:
        decimals = 0 if (100 * k) % n == 0 else 1
    return f"{k}/{n}, {percent(k, n, decimals)}"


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
               second: bool = True, text=cell_text) -> tuple[str, list[tuple[str, str]]]:
    """One labelled row of cells from (successes, rollouts) pairs, None where nothing ran."""
    rates = [Fraction(*p) if p else None for p in pairs]
    marks = rank_marks(rates, second)
    cells = [(text(*p, decimals) if r is not None else MISSING, m) for p, r, m in zip(pairs, rates, marks)]
    return label, cells


def table1(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Table:
    """Table 1: one row per task, one column per condition, Average row 'k/350, p%'."""
    rows = [marked_row(TASK_NAMES[task], [t.counts.get((task, c)) for c in CONDITIONS], None)
            for task in t.tasks]
    average = marked_row("Average", [t.total(c) for c in CONDITIONS], cfg.average_decimals)
    caption = ("Success per task and condition, measured by this project in pybullet. The highest score in each "
               "row is bold (ties all bold); the second-highest distinct score is underlined (ties all underlined).")
    return Table(["Task", *CONDITIONS.values()], rows, [average], caption, t.footer(results_dir))


def table2(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Table:
    """Table 2: AFM-family totals; as in the paper only the best average is marked (bold)."""
    totals = [t.total(c) for c in FAMILY]
    successes = ("Successes", [(f"{p[0]}/{p[1]}" if p else MISSING, "") for p in totals])
    average = marked_row("Average SR", totals, cfg.average_decimals, second=False,
                         text=percent)
    rollouts = sum(p[1] for p in totals if p)
    caption = f"AFM-family average performance across {rollouts} rollouts, measured by this project in pybullet."
    return Table(["", *FAMILY_SHORT.values()], [successes, average], [], caption, t.footer(results_dir))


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

def family_chart(t: Tally, results_dir: str, cfg: TableConfig = TableConfig()) -> Image.Image:
    """Bars: the four AFM-family average success rates; dashed line: the UniVTAC-ACT* average."""
    width, height = cfg.figure_size
    font = ImageFont.load_default(size=cfg.font_size)
    small = ImageFont.load_default(size=max(8, cfg.font_size - 5))
    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    totals = {c: t.total(c) for c in (*FAMILY, BASELINE)}
    rates = {c: 100 * Fraction(*p) if p else None for c, p in totals.items()}
    top = max(10, 10 * math.ceil(1.15 * max((float(r) for r in rates.values() if r is not None), default=0) / 10))
    left, right, upper, lower = 70, width - 30, 50, height - 80

    def y_of(value) -> float:  # percent -> pixel row
        return lower - (lower - upper) * float(value) / top


    draw.text((width // 2, 20), "Average success rate within the AFM family (this project, pybullet)",
              fill="black", font=font, anchor="mm")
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

    footer = t.footer(results_dir)
    chars_per_line = max(20, int(len(footer) * (width - 20) / max(1.0, draw.textlength(footer, font=small))))
    for row, text in enumerate(textwrap.wrap(footer, chars_per_line)):
        draw.text((10, lower + 34 + row * (cfg.font_size - 2)), text, fill=(90, 90, 90), font=small)
    return img


# ---------------------------------------------------------------------------
# Writing every output
# ---------------------------------------------------------------------------

def write_atomic(path: str, data: bytes) -> None:
    folder = os.path.dirname(path) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; outputs are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_tables(results_dir: str, tasks: Sequence[str] = tuple(TASK_NAMES),
                 cfg: TableConfig = TableConfig()) -> list[str]:
    """Regenerate table1.{md,tex}, table2.{md,tex} and fig3_family.png in results_dir; returns their paths."""
    t = tally(results_dir, tasks)
    outputs = {}
    for name, table in (("table1", table1(t, results_dir, cfg)), ("table2", table2(t, results_dir, cfg))):
        outputs[f"{name}.md"] = to_markdown(table).encode()
        outputs[f"{name}.tex"] = to_latex(table).encode()
    png = io.BytesIO()
    family_chart(t, results_dir, cfg).save(png, format="PNG")
    outputs["fig3_family.png"] = png.getvalue()
    paths = []
    for name, data in outputs.items():
        path = os.path.join(results_dir, name)
        write_atomic(path, data)
        paths.append(path)
    return paths


def parse_tasks(text: str) -> list[str]:
    tasks = list(TASK_NAMES) if text == "all" else [t.strip() for t in text.split(",")]
    unknown = [t for t in tasks if t not in TASK_NAMES]
    if unknown:
        raise ValueError(f"--task {','.join(unknown)}: unknown task; valid: all, {', '.join(TASK_NAMES)}")
    return tasks


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default="results", help="folder of <task>/<condition>.jsonl files")
    parser.add_argument("--task", default="all", help="task name, comma list, or 'all' (rows of Table 1)")
    parser.add_argument("--tables-only", action="store_true",
                        help="regenerate Table 1, Table 2 and Fig. 3 from existing JSONL without rollouts")
    args = parser.parse_args(argv)
    if not args.tables_only:
        parser.error("this evaluate.py only regenerates tables so far: pass --tables-only")
    try:
        paths = write_tables(args.results, parse_tasks(args.task))
    except (ValueError, FileNotFoundError) as err:
        print(f"evaluate.py: {err}", file=sys.stderr)
        return 2
    markdown = open(os.path.join(args.results, "table1.md")).read()
    print(markdown)
    print("wrote " + ", ".join(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
