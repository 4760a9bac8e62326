"""Minutes of each committed baseline training, read from its log: the last record's `sec_per_step` (train.py
logs the mean since the loop started) x its step. The machine of each folder is written in its README
(reports/draws/amx/: the AVX-512 + AMX machine; draws/icelake/: Ice Lake; draws/amd/: AMD, README per row;
recipe/gn_preset/: the AMX machine).
Usage (repository root): python reports/speed/scripts/train_minutes.py [LOG ...]   (default: every committed
baseline log under reports/ outside the ablation rows and the copies in reports/results/)"""
import glob
import json
import sys


def minutes(path: str) -> tuple[int, float, float]:
    """(last step, its sec_per_step, minutes of the loop up to it)."""
    with open(path) as f:
        last = [json.loads(line) for line in f if line.strip()][-1]
    return last["step"], last["sec_per_step"], last["sec_per_step"] * last["step"] / 60


def main(paths: list[str]) -> None:
    paths = paths or sorted(p for p in glob.glob("reports/**/act_train_log*.jsonl", recursive=True)
                            if "/ablation/" not in p and not p.startswith("reports/results/"))
    print(f"{'log':<64}{'steps':>6}{'s/step':>8}{'min':>7}")
    for p in paths:
        step, sec, mins = minutes(p)
        print(f"{p:<64}{step:>6}{sec:>8.3f}{mins:>7.1f}")


if __name__ == "__main__":
    main(sys.argv[1:])
