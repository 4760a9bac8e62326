"""The protocol's vocabulary (Sec. IV-A, IV-C): tasks, splits, conditions and future providers, named once.

A task's title and split live on its class (`sim_tasks.py`), a provider's recipe in `oracle.PROVIDERS`;
this module gathers them and names the conditions: Table 1's five columns and the ones beyond the paper.
train.py, evaluate.py, report.py and tools/ read every such name here, so a new task or provider is added in
one place (its class, its `oracle.PROVIDERS` entry) and a new condition here.
"""
from __future__ import annotations

import oracle
import sim_tasks

# ----------------------------------------------------------------------------- tasks and splits

# Task keys -> Table 1 row names, in the paper's row order (the registry's order).
TASK_NAMES = {name: task.title for name, task in sim_tasks.TASKS.items()}
# Positive controls (not in the paper): evaluated like a task, never in "all" nor in a seven-task average.
CONTROL_NAMES = {name: task.title for name, task in sim_tasks.CONTROLS.items()}
TITLES = {**TASK_NAMES, **CONTROL_NAMES}


def parse_tasks(text: str) -> list[str]:
    """--task: 'all' (the seven, in Table 1's order), one task or control, or a comma list of either kind."""
    tasks = list(TASK_NAMES) if text == "all" else [t.strip() for t in text.split(",")]
    unknown = [t for t in tasks if t not in TITLES]
    if unknown:
        raise ValueError(f"--task {','.join(unknown)}: unknown task; valid: all, {', '.join(TASK_NAMES)}; "
                         f"controls (never in 'all'): {', '.join(CONTROL_NAMES)}")
    if set(tasks) & set(TASK_NAMES) and set(tasks) & set(CONTROL_NAMES):
        raise ValueError(f"--task {text}: run a positive control on its own (its own --runs / --results), never "
                         "beside the seven tasks, so that no average mixes them")
    return tasks


def split_episodes(task: str) -> dict[str, list[int]]:
    """The task's train / dev / eval episodes (Sec. IV-A, plus our development episodes): see `Task.splits`."""
    return {name: list(episodes) for name, episodes in sim_tasks.get_task(task).splits.items()}


# ----------------------------------------------------------------------------- conditions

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
# Future providers beyond the paper (oracle.PROVIDERS), each given to the AFM ('oracle') and the IFM checkpoint;
# results go to <condition>@<provider>.jsonl, the oracle keeps the plain condition names.
PROVIDERS = tuple(oracle.PROVIDERS)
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
