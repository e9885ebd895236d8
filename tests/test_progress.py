"""The sweep's compact console (pipelines/progress.py): rows, best-so-far, failures."""

from __future__ import annotations

from types import SimpleNamespace

from pipelines.progress import HEADER, ConsoleTable, format_row


def _trial(tid: str, last: dict | None = None, error_file: str | None = None):
    return SimpleNamespace(trial_id=tid, last_result=last or {}, error_file=error_file)


def test_rows_track_stage_epoch_and_the_best_final_objective(capsys, tmp_path):
    table = ConsoleTable(mode="min")
    a, b = _trial("tune_trial_aaaa1111"), _trial("tune_trial_bbbb2222")
    table.on_trial_start(0, [], a)
    table.on_trial_result(0, [], a, {"initial/epoch": 1.0, "objective": 0.9})
    table.on_trial_result(0, [], a, {"refine/epoch": 2.0, "objective": 0.1})  # a stage's value is not "best"
    final_a = {"objective": 0.5, "val/depth_err_mean": 0.5}
    table.on_trial_result(0, [], a, final_a)  # the merged result: no row until the trial ends
    a.last_result = final_a
    table.on_trial_complete(0, [], a)
    final_b = {"objective": 0.7, "val/depth_err_mean": 0.7}
    table.on_trial_result(0, [], b, final_b)
    b.last_result = final_b
    table.on_trial_complete(0, [], b)
    err = tmp_path / "error.txt"
    err.write_text("Traceback (most recent call last):\n  ...\nInjectedFailure: refine stage\n")
    table.on_trial_error(0, [], _trial("tune_trial_cccc3333", error_file=str(err)))
    stopped = _trial("tune_trial_dddd4444", last={"initial/epoch": 1.0, "objective": 2.0})
    table.on_trial_complete(0, [], stopped)  # ended before its merge (e.g. ASHA)

    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == HEADER
    assert [ln.split() for ln in lines[1:]] == [
        ["aaaa1111", "RUNNING", "-", "-", "-", "-"],
        ["aaaa1111", "RUNNING", "initial", "1", "0.9000", "-"],
        ["aaaa1111", "RUNNING", "refine", "2", "0.1000", "-"],
        ["aaaa1111", "TERMINATED", "merged", "-", "0.5000", "0.5000"],
        ["bbbb2222", "TERMINATED", "merged", "-", "0.7000", "0.5000"],  # worse: the best stays
        ["cccc3333", "ERROR", "-", "-", "-", "0.5000", "InjectedFailure:", "refine", "stage"],
        ["dddd4444", "STOPPED", "-", "-", "-", "0.5000"],
    ]


def test_max_mode_and_the_table_survives_pickling():
    import pickle

    table = ConsoleTable(mode="max")
    for v in (0.2, 0.6, 0.4):
        t = _trial("x_1", last={"objective": v, "val/depth_err_mean": 1.0})
        table.on_trial_result(0, [], t, t.last_result)
    assert table.best == 0.6
    assert pickle.loads(pickle.dumps(table)).best == 0.6
    assert format_row("abc", "RUNNING", None, 3, float("nan"), 12345.678).split() == [
        "abc", "RUNNING", "-", "3", "-", "1.235e+04"]


def test_method_summary_compares_the_merge_with_both_stages():
    from pipelines.progress import method_summary

    m = {"objective": 0.8, "val/depth_err_mean": 0.8, "val_initial/depth_err_mean": 1.0,
         "val_refine/depth_err_mean": 0.9, "val/merged_frac": 0.234, "val/iou2d": 0.5, "val_initial/iou2d": 0.4,
         "val_refine/iou2d": 0.45}
    assert method_summary(m) == (
        "val depth_err_mean (lower is better): merged 0.8000 vs initial 1.0000 vs refinement 0.9000 "
        "(merged 20.0 % better than initial), 23.4 % of columns merged; iou2d 50.0 / 40.0 / 45.0 %")
    # the objective's direction: a higher IoU is better; a merge of nothing equals the initial stage
    worse = method_summary({**m, "objective": 0.3, "val/iou2d": 0.3}, "iou2d")
    assert "(merged 25.0 % worse than initial)" in worse and worse.endswith("columns merged")
    same = method_summary({**m, "val/depth_err_mean": 1.0, "objective": 1.0, "val/merged_frac": 0.0})
    assert "(merged equal to initial), 0.0 % of columns merged" in same
