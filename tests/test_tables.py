"""report.py: results files, Table 1 / Table 2 formatting rules, Fig. 3 PNG, the CLI."""
from __future__ import annotations

import json
import os
from fractions import Fraction

import pytest
from PIL import Image

import evaluate as ev
import report
from report import (RolloutResult, TableConfig, append_result, cell_text, percent, rank_marks, read_results,
                    results_path, table1, table2, tally, to_latex, to_markdown, write_tables)


def write_results(root, task: str, condition: str, successes: list[bool], first_episode=50, predicate="v1",
                  seed_offset=1000, horizon=250, as_condition=None, checkpoint=None) -> str:
    path = results_path(str(root), task, condition)
    for i, ok in enumerate(successes):
        e = first_episode + i
        append_result(path, RolloutResult(episode=e, seed=seed_offset + e, success=ok, steps=120, seconds=3.5,
                                          checkpoint=checkpoint or f"sha-{task}-{condition}", predicate_version=predicate,
                                          condition=as_condition or condition, mapping="m" * 12, horizon=horizon))
    return path


def k_of_n(k: int, n: int) -> list[bool]:
    return [True] * k + [False] * (n - k)


# ---------------------------------------------------------------------------
# Marking rules
# ---------------------------------------------------------------------------

def test_two_tied_best_both_bold_next_distinct_underlined():
    rates = [Fraction(k, 50) for k in (10, 7, 10, 3, 7)]
    assert rank_marks(rates) == ["best", "second", "best", "", "second"]


def test_all_equal_all_bold_nothing_underlined():
    assert rank_marks([Fraction(4, 50)] * 5) == ["best"] * 5
    assert rank_marks([Fraction(0, 50)] * 3) == ["best"] * 3


def test_second_is_the_next_distinct_value_not_the_second_cell():
    # three tied at the top: the underline goes to the next lower value, never to a tied best
    assert rank_marks([Fraction(5), Fraction(5), Fraction(5), Fraction(1), Fraction(0)]) == \
        ["best", "best", "best", "second", ""]
    # the same rate from different n is a tie
    assert rank_marks([Fraction(1, 2), Fraction(25, 50), Fraction(1, 3)]) == ["best", "best", "second"]


def test_missing_cells_never_marked_and_second_can_be_switched_off():
    assert rank_marks([None, Fraction(1, 5), None, Fraction(2, 5)]) == ["", "second", "", "best"]
    assert rank_marks([None, None]) == ["", ""]
    assert rank_marks([Fraction(1, 5), Fraction(2, 5)], second=False) == ["", "best"]


# ---------------------------------------------------------------------------
# Percentages
# ---------------------------------------------------------------------------

def test_percentages_and_rounding():
    assert cell_text(21, 50) == "21/50, 42% [29–56%]"
    assert cell_text(0, 50) == "0/50, 0% [0–7%]" and cell_text(50, 50) == "50/50, 100% [93–100%]"
    assert cell_text(1, 3) == "1/3, 33.3% [6–79%]"          # not a whole percent -> one decimal
    assert percent(52, 350, 1) == "14.9%" and percent(70, 350, 1) == "20.0%"
    assert percent(1, 16, 1) == "6.3%"                      # 6.25 rounds half up (float round() gives 6.2)
    assert percent(1, 8, 0) == "13%" and percent(3, 8, 0) == "38%"
    assert percent(2, 3, 2) == "66.67%"


# ---------------------------------------------------------------------------
# Results files
# ---------------------------------------------------------------------------

def test_truncated_last_line_ignored_and_cut_before_the_next_append(tmp_path):
    path = write_results(tmp_path, "put_shelf", "ifm", [True, False, True])
    with open(path, "ab") as f:
        f.write(b'{"episode": 53, "seed": 10')                 # a rollout in flight when interrupted
    records = read_results(path)
    assert sorted(records) == [50, 51, 52]
    write_results(tmp_path, "put_shelf", "ifm", [True], first_episode=53)
    lines = open(path).read().splitlines()
    assert len(lines) == 4 and all(json.loads(line)["episode"] == 50 + i for i, line in enumerate(lines))
    assert sorted(read_results(path)) == [50, 51, 52, 53]


def test_broken_line_in_the_middle_refused(tmp_path):
    path = write_results(tmp_path, "put_shelf", "ifm", [True, True])
    lines = open(path).read().splitlines()
    with open(path, "w") as f:
        f.write(lines[0] + "\n" + '{"episode": 7}' + "\n" + lines[1] + "\n")
    with pytest.raises(ValueError, match=r"ifm\.jsonl:2: not a complete rollout record"):
        read_results(path)


def test_duplicate_episodes_counted_once(tmp_path):
    write_results(tmp_path, "put_shelf", "oracle", [True, False])
    write_results(tmp_path, "put_shelf", "oracle", [False, True])  # episodes 50, 51 again
    t = tally(str(tmp_path))
    assert t.counts["put_shelf", "oracle"] == (1, 2)                # first record of each episode wins


def test_mismatched_mapping_or_predicate_refused(tmp_path):
    write_results(tmp_path, "lift_can", "act", [True, True])
    write_results(tmp_path, "lift_can", "ifm", [True, True], seed_offset=2000)
    with pytest.raises(ValueError, match=r"ifm\.jsonl: episode 50 ran from reset seed 2050"):
        tally(str(tmp_path))
    os.remove(results_path(str(tmp_path), "lift_can", "ifm"))
    write_results(tmp_path, "lift_can", "ifm", [True, True], predicate="v2")
    with pytest.raises(ValueError, match="predicate 'v2'"):
        tally(str(tmp_path))


def test_mismatched_horizon_or_misfiled_condition_refused(tmp_path):
    write_results(tmp_path, "lift_can", "act", [True, True])
    write_results(tmp_path, "lift_can", "oracle", [True, True], horizon=20)      # a --max-calls run beside a full one
    with pytest.raises(ValueError, match=r"oracle\.jsonl: episode 50 ran with a horizon of 20 policy calls"):
        tally(str(tmp_path))
    os.remove(results_path(str(tmp_path), "lift_can", "oracle"))
    write_results(tmp_path, "lift_can", "oracle", [True], as_condition="ifm")
    with pytest.raises(ValueError, match="is a rollout of condition 'ifm', not 'oracle'"):
        tally(str(tmp_path))


def test_no_results_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no results"):
        tally(str(tmp_path))


# ---------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------

def small_benchmark(root) -> None:
    """Two tasks x five conditions with hand-chosen counts out of 4 rollouts each."""
    counts = {"put_shelf": {"act": 1, "zero-train": 2, "ifm": 3, "forced-zero": 2, "oracle": 3},
              "lift_can": {"act": 0, "zero-train": 1, "ifm": 1, "forced-zero": 1, "oracle": 4}}
    for task, row in counts.items():
        for condition, k in row.items():
            write_results(root, task, condition, k_of_n(k, 4))


def test_table1_rows_marks_and_average_row(tmp_path):
    small_benchmark(tmp_path)
    t = tally(str(tmp_path))
    table = table1(t, str(tmp_path))
    assert table.header == ["Task", "UniVTAC-ACT*", "AFM Zero-Train", "IFM", "AFM Forced-Zero", "AFM Oracle"]
    assert [label for label, _ in table.rows] == ["Put Shelf", "Lift Can"]      # the paper's row order
    put_shelf = table.rows[0][1]
    assert put_shelf == [("1/4, 25% [5–70%]", ""), ("2/4, 50% [15–85%]", "second"), ("3/4, 75% [30–95%]", "best"),
                         ("2/4, 50% [15–85%]", "second"), ("3/4, 75% [30–95%]", "best")]
    lift_can = table.rows[1][1]
    assert [m for _, m in lift_can] == ["", "second", "second", "second", "best"]
    label, average = table.summary[0]
    assert label == "Average"
    assert average == [("1/8, 12.5% [2–47%]", ""), ("3/8, 37.5% [14–69%]", ""), ("4/8, 50.0% [22–78%]", "second"),
                       ("3/8, 37.5% [14–69%]", ""), ("7/8, 87.5% [53–98%]", "best")]   # totals over tasks, re-ranked

    md = to_markdown(table)
    assert "| Put Shelf | 1/4, 25% [5–70%] | <ins>2/4, 50% [15–85%]</ins> | **3/4, 75% [30–95%]** | " \
           "<ins>2/4, 50% [15–85%]</ins> | **3/4, 75% [30–95%]** |" in md
    tex = to_latex(table)
    assert "Average & 1/8, 12.5\\% [2–47\\%] & 3/8, 37.5\\% [14–69\\%] & \\underline{4/8, 50.0\\% [22–78\\%]} & " \
           "3/8, 37.5\\% [14–69\\%] & \\textbf{7/8, 87.5\\% [53–98\\%]} \\\\" in tex
    assert tex.count("\\midrule") == 2 and "\\toprule" in tex and "\\bottomrule" in tex


def test_table1_missing_cell_and_partial_counts(tmp_path):
    write_results(tmp_path, "insert_hole", "act", k_of_n(1, 3))
    write_results(tmp_path, "insert_hole", "oracle", k_of_n(2, 3))
    table = table1(tally(str(tmp_path)), str(tmp_path))
    cells = table.rows[0][1]
    assert cells[0] == ("1/3, 33.3% [6–79%]", "second") and cells[4] == ("2/3, 66.7% [21–94%]", "best")
    assert cells[1] == (report.MISSING, "") and cells[2] == (report.MISSING, "")


def test_averages_compare_only_the_tasks_every_condition_ran(tmp_path):
    """A baseline on two tasks beside an AFM family on one: the own-task Average row is shown but not ranked,
    the ranked row, Table 2, Table 3's Average column and both figures pool the shared task only."""
    write_results(tmp_path, "put_shelf", "act", k_of_n(4, 4))
    write_results(tmp_path, "lift_can", "act", k_of_n(0, 4))
    for condition, k in {"zero-train": 1, "ifm": 2, "forced-zero": 1, "oracle": 3}.items():
        write_results(tmp_path, "lift_can", condition, k_of_n(k, 4))
    write_results(tmp_path, "put_shelf", "ifm@retrieval", k_of_n(2, 4))
    write_results(tmp_path, "lift_can", "ifm@retrieval", k_of_n(4, 4))
    t = tally(str(tmp_path))
    table = table1(t, str(tmp_path))
    (own_label, own), (shared_label, shared) = table.summary
    assert own_label == "Average" and [m for _, m in own] == [""] * 5    # 4/8 vs 3/4 would compare task sets
    assert own[0][0] == "4/8, 50.0% [22–78%]" and own[4][0] == "3/4, 75.0% [30–95%]"
    assert shared_label == "Average, the 1 task every column ran"
    assert shared[0] == ("0/4, 0.0% [0–49%]", "") and shared[4] == ("3/4, 75.0% [30–95%]", "best")
    assert "pools only the 1 task every one of them ran (Lift Can)" in table.caption
    assert "Lift Can" not in table2(t, str(tmp_path)).caption          # the family ran the same task: no note
    t3 = report.table3(t, str(tmp_path))
    average = {label: cells[-1][0] for label, cells in t3.rows}
    assert average["IFM (oracle)"] == "2/4, 50.0% [15–85%]"
    assert average["IFM (retrieval)"] == "4/4, 100.0% [51–100%]"                  # not 6/8 over both tasks
    assert "The Average column pools only the 1 task" in t3.caption
    for chart in (report.family_chart, report.provider_chart):
        alone = chart(t, str(tmp_path))
        os.remove(results_path(str(tmp_path), "put_shelf", "act"))
        os.remove(results_path(str(tmp_path), "put_shelf", "ifm@retrieval"))
        same = chart(tally(str(tmp_path)), str(tmp_path))               # only Lift Can: the same bars and line
        plot = (0, 40, alone.size[0], alone.size[1] - 80)               # above the footer, whose text differs
        assert alone.crop(plot).tobytes() == same.crop(plot).tobytes()
        write_results(tmp_path, "put_shelf", "act", k_of_n(4, 4))
        write_results(tmp_path, "put_shelf", "ifm@retrieval", k_of_n(2, 4))


def test_table2_family_averages(tmp_path):
    small_benchmark(tmp_path)
    table = table2(tally(str(tmp_path)), str(tmp_path))
    assert table.header == ["", "Zero-Train", "IFM", "Forced-Zero", "Oracle"]
    assert table.rows[0] == ("Successes", [("3/8", ""), ("4/8", ""), ("3/8", ""), ("7/8", "")])
    assert table.rows[1] == ("Average SR", [("37.5%", ""), ("50.0%", ""), ("37.5%", ""), ("87.5%", "best")])
    assert table.rows[2] == ("95% interval", [("[14–69%]", ""), ("[22–78%]", ""), ("[14–69%]", ""), ("[53–98%]", "")])
    assert "across 32 rollouts" in table.caption                     # the family only, not the baseline


def test_outputs_written_with_footer_and_figure_size(tmp_path):
    small_benchmark(tmp_path)
    cfg = TableConfig(figure_size=(640, 400))
    paths = write_tables(str(tmp_path), cfg=cfg)
    names = sorted(os.path.basename(p) for p in paths)
    assert names == ["fig3_family.png", "pairs.md", "pairs.tex", "table1.md", "table1.tex", "table2.md", "table2.tex"]
    digest = tally(str(tmp_path)).mapping_digest()[:12]
    for name in names[1:]:
        text = open(tmp_path / name).read()
        assert "not the paper's numbers" in text and digest in text and "predicate v1" in text
        assert "horizon (policy calls) Put Shelf 250, Lift Can 250" in text
        assert "--tables-only --results" in text
    img = Image.open(tmp_path / "fig3_family.png")
    assert img.format == "PNG" and img.size == (640, 400)
    red = sum(1 for px in img.convert("RGB").getdata() if px == (200, 30, 30))
    assert red > 100                                                 # the dashed UniVTAC-ACT* line is drawn
    assert not any(f.startswith(".tmp_") for f in os.listdir(tmp_path))  # atomic writes left no temp file


def test_figure_without_baseline_has_no_dashed_line(tmp_path):
    write_results(tmp_path, "put_shelf", "oracle", k_of_n(2, 4))
    img = report.family_chart(tally(str(tmp_path)), str(tmp_path))
    assert img.size == TableConfig().figure_size
    assert (200, 30, 30) not in set(img.convert("RGB").getdata())


def test_cli_tables_only(tmp_path, capsys):
    small_benchmark(tmp_path)
    assert ev.main(["--tables-only", "--results", str(tmp_path), "--task", "lift_can"]) == 0
    out = capsys.readouterr().out
    assert "| Lift Can |" in out and "Put Shelf" not in out
    assert ev.main(["--tables-only", "--results", str(tmp_path), "--task", "lift_cam"]) == 2
    err = capsys.readouterr().err
    assert "--task lift_cam: unknown task" in err and err.count("\n") == 1
    # without --tables-only it evaluates: no demos there, so a one-line refusal before any rollout
    assert ev.main(["--results", str(tmp_path), "--data", str(tmp_path / "none"), "--task", "lift_can"]) == 2
    err = capsys.readouterr().err
    assert "no manifest for task 'lift_can'" in err and err.count("\n") == 1


# ---------------------------------------------------------------------------
# Statistics: Wilson intervals, exact McNemar, paired differences
# ---------------------------------------------------------------------------

def test_wilson_interval_matches_hand_worked_values():
    # 21/50: p = .42, z^2/n = .076829; centre .425712, half-width .131962 (worked by hand)
    lo, hi = report.wilson(21, 50)
    assert lo == pytest.approx(0.29375, abs=1e-4) and hi == pytest.approx(0.55767, abs=1e-4)
    # 0/50: [0, (z^2/n) / (1 + z^2/n)] = [0, .071348]; 50/50 mirrors it
    assert report.wilson(0, 50) == pytest.approx((0.0, 0.071348), abs=1e-5)
    assert report.wilson(50, 50) == pytest.approx((1 - 0.071348, 1.0), abs=1e-5)
    assert report.interval_text(1, 4) == "[5–70%]"          # (.04559, .69936)


def test_exact_mcnemar_matches_hand_worked_values():
    # 8 vs 4 discordant: 2 * (C(12,0)+...+C(12,4)) / 2^12 = 2 * 794 / 4096
    assert report.mcnemar_exact(8, 4) == pytest.approx(2 * 794 / 4096) == report.mcnemar_exact(4, 8)
    assert report.mcnemar_exact(6, 0) == pytest.approx(2 / 64)
    assert report.mcnemar_exact(0, 0) == 1.0 and report.mcnemar_exact(3, 3) == 1.0    # capped at 1


def test_pairs_table_per_task_and_pooled(tmp_path):
    """Oracle vs IFM on 4 shared episodes of two tasks: discordant counts per task, summed when pooled."""
    write_results(tmp_path, "put_shelf", "oracle", [True, True, False, True])
    write_results(tmp_path, "put_shelf", "ifm", [True, False, False, False])
    write_results(tmp_path, "lift_can", "oracle", [False, True, False, False])
    write_results(tmp_path, "lift_can", "ifm", [True, False, True, False])
    table = report.pairs_table(tally(str(tmp_path)), str(tmp_path))
    assert table.header == ["A vs B", "Put Shelf", "Lift Can", "Pooled"]
    label, cells = table.rows[0]
    assert label == "AFM Oracle vs IFM"
    assert [c for c, _ in cells] == ["+50.0 pts (2:0, p 0.5)", "-25.0 pts (1:2, p 1)", "+12.5 pts (3:2, p 1)"]
    assert all(c == report.MISSING for c, _ in table.rows[2][1])     # Oracle vs UniVTAC-ACT*: no baseline here
    assert report.paired({50: True, 51: False}, {51: True, 52: True}) == report.Paired(1, 0, 1)   # shared episodes only


def test_a_pair_of_one_condition_across_two_checkpoint_files_is_flagged(tmp_path):
    """Touch-blind against with touch means one policy: records of two checkpoint files get a dagger."""
    write_results(tmp_path, "put_shelf", "act", [True, False], checkpoint="aaa")
    write_results(tmp_path, "put_shelf", "act@touch-blind", [True, True], checkpoint="aaa")
    write_results(tmp_path, "lift_can", "act", [True, False], checkpoint="bbb")
    write_results(tmp_path, "lift_can", "act@touch-blind", [True, True], checkpoint="ccc")
    table = report.pairs_table(tally(str(tmp_path)), str(tmp_path))
    cells = dict(table.rows)["UniVTAC-ACT* (touch-blind) vs UniVTAC-ACT*"]
    assert [c for c, _ in cells] == ["+50.0 pts (1:0, p 1)", "+50.0 pts (1:0, p 1) †", "+50.0 pts (2:0, p 0.5)"]
    assert "† A's and B's records name different checkpoint files" in table.caption
    assert "†" not in report.pairs_table(tally(str(tmp_path), ["put_shelf"]), str(tmp_path)).caption


def test_a_rerun_from_the_blind_checkpoint_backs_the_pair(tmp_path):
    """B rerun from A's checkpoint file (<task>/reruns/B.jsonl) is what A pairs with: no dagger, the rerun's
    outcomes; a rerun of a third file leaves the dagger; a rerun from other reset seeds is refused."""
    write_results(tmp_path, "lift_can", "act", [True, False, False], checkpoint="bbb")
    write_results(tmp_path, "lift_can", "act@touch-blind", [True, True, False], checkpoint="ccc")
    rerun = os.path.join(str(tmp_path), "lift_can", report.RERUNS)
    write_results(rerun, "", "act", [True, False, True], checkpoint="ddd")
    table = report.pairs_table(tally(str(tmp_path)), str(tmp_path))
    assert dict(table.rows)["UniVTAC-ACT* (touch-blind) vs UniVTAC-ACT*"][0][0] == "+33.3 pts (1:0, p 1) †"
    os.remove(os.path.join(rerun, "act.jsonl"))
    write_results(rerun, "", "act", [True, False, True], checkpoint="ccc")
    t = tally(str(tmp_path))
    table = report.pairs_table(t, str(tmp_path))
    assert dict(table.rows)["UniVTAC-ACT* (touch-blind) vs UniVTAC-ACT*"][0][0] == "+0.0 pts (1:1, p 1)"
    assert "†" not in table.caption and "B rerun from A's file" in table.caption
    assert t.counts["lift_can", "act"] == (1, 3)                  # the table's own cell stays B's records
    os.remove(os.path.join(rerun, "act.jsonl"))
    write_results(rerun, "", "act", [True, False, True], checkpoint="ccc", seed_offset=2000)
    with pytest.raises(ValueError, match="reset seed"):
        tally(str(tmp_path))


def test_every_committed_table_rebuilds_identically_from_its_records(monkeypatch):
    """reports/: each folder's tables and figures equal a rebuild from its JSONL records, byte for byte (the
    footers name the folder as the README's commands do, relative to the repository root)."""
    from tools import check_tables
    monkeypatch.chdir(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    folders = check_tables.table_folders("reports")
    assert len(folders) > 40
    assert {f: check_tables.stale_files(f) for f in folders} == {f: [] for f in folders}


def test_consolidated_folder_takes_each_task_row_from_its_own_draw(tmp_path):
    """sources.json names one folder per task; a task's rows in other folders are never read."""
    write_results(tmp_path / "a", "put_shelf", "act", [True, True, False, False])
    write_results(tmp_path / "a", "lift_can", "act", [True, True, True, True])         # not this task's draw
    write_results(tmp_path / "b", "lift_can", "act", [False, True, False, False])
    (tmp_path / "all").mkdir()
    (tmp_path / "all" / "sources.json").write_text(json.dumps({
        "lift_can": {"folder": str(tmp_path / "b"), "machine": "B"},
        "put_shelf": {"folder": str(tmp_path / "a"), "machine": "A"}}))
    t = report.tally_sources(str(tmp_path / "all"), report.read_sources(str(tmp_path / "all")))
    assert t.tasks == ["put_shelf", "lift_can"]                                         # Table 1's row order
    assert t.counts["put_shelf", "act"] == (2, 4) and t.counts["lift_can", "act"] == (1, 4)
    write_tables(str(tmp_path / "all"))
    footer = (tmp_path / "all" / "table1.md").read_text().splitlines()[-1]
    assert "Put Shelf: " + str(tmp_path / "a") + ", A" in footer and "Lift Can: " + str(tmp_path / "b") + ", B" in footer
    (tmp_path / "all" / "sources.json").write_text(json.dumps({"lift_cam": {"folder": "x", "machine": "y"}}))
    with pytest.raises(ValueError, match="lift_cam"):
        report.read_sources(str(tmp_path / "all"))


def test_an_early_stop_outcome_is_a_failure_not_a_placement(tmp_path):
    """Version 3 records note {"early_stop": true} on a rollout its early stop ended; those rollouts count as
    failures and make no placement table (only a positive control's goal does)."""
    path = results_path(str(tmp_path), "insert_tube", "act")
    for e, ok in ((50, False), (51, False)):                    # every record with an outcome, none a goal
        append_result(path, RolloutResult(episode=e, seed=e, success=ok, steps=30, seconds=1.0, checkpoint="c" * 12,
                                          predicate_version="3", condition="act", mapping="m" * 12, horizon=100,
                                          outcome=None if ok else {"early_stop": True}))
    assert read_results(path)[51]["outcome"] == {"early_stop": True}
    t = report.tally(str(tmp_path), ["insert_tube"])
    assert t.counts["insert_tube", "act"] == (0, 2) and not t.placements


def test_pair_records_pairs_one_condition_across_two_folders(tmp_path):
    """tools.pair_records: two recipes' files of one task, paired over shared episodes; other seeds refused."""
    from tools.pair_records import pair_files
    a = write_results(tmp_path / "pre", "insert_hole", "act", [True, True, False, False])
    b = write_results(tmp_path / "scratch", "insert_hole", "act", [True, False, True, True, False], first_episode=50)
    assert pair_files(a, b) == ((2, 4), (3, 5), report.Paired(4, 1, 2))
    c = write_results(tmp_path / "other", "insert_hole", "act", [True], seed_offset=7)
    with pytest.raises(ValueError, match="reset seed"):
        pair_files(a, c)
