"""benchmarks/compare_arms.py: a steady arm and a swinging arm are told apart by every steadiness column, the
window reads only the end of each run, and bad input is one line and exit code 2; plot_seeds.py names each committed
copy by its file, and copies each run as its seed (refusing two under one name, saying when a copy is replaced);
a progress.csv whose last row was cut short reads without it."""

import os
import sys

from conftest import ROOT, run_script

SCRIPT = os.path.join(ROOT, "benchmarks", "compare_arms.py")


def write(path, values, step=10_000):
    with open(path, "w") as f:
        f.write("global_step,eval/success_rate\n")
        for i, v in enumerate(values):
            f.write(f"{(i + 1) * step},{v}\n")
            f.write(f"{(i + 1) * step + 5},\n")  # a training row without an evaluation is skipped
    return str(path)


def test_steady_and_swinging_arms(tmp_path):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import compare_arms  # noqa: PLC0415

    learn = [0.0, 0.3, 0.6]
    steady = compare_arms.evals(write(tmp_path / "a.csv", learn + [0.92] * 10), "eval/success_rate")
    swing = compare_arms.evals(write(tmp_path / "b.csv", learn + [1.0, 0.5] * 5), "eval/success_rate")
    late = compare_arms.evals(write(tmp_path / "c.csv", learn + [0.2] * 7 + [0.9] * 3), "eval/success_rate")
    assert len(steady) == 13 and steady[3] == (40_000, 0.92)
    first, held, least, low, mean, share, wleast, spread, jump = compare_arms.steadiness([steady], 50_000, 50)
    assert (first, held, least, low, mean, share, wleast, jump) == (
        "40k",
        "100% of 10",
        "0.92",
        "0",
        "0.92",
        "100% of 5",
        "0.92",
        "0.000",
    )
    assert spread == f"0.000 ({(0.92 * 0.08 / 50) ** 0.5:.3f})"
    first, held, least, low, mean, share, wleast, spread, jump = compare_arms.steadiness([swing], 50_000, 50)
    assert (first, held, least, low, share, wleast, jump) == (
        "40k",
        "50% of 10",
        "0.50",
        "5",
        "40% of 5",
        "0.50",
        "0.500",
    )
    assert float(spread.split()[0]) > 0.25
    # the window is each run's last 50k steps: the late learner's mean there is (2 x 0.2 + 3 x 0.9) / 5
    first, _, _, _, mean, _, _, _, _ = compare_arms.steadiness([late], 50_000, 50)
    assert first == "110k" and mean == "0.62"
    # --window-from: the evaluations from that step on (the late learner's last three)
    _, _, _, _, mean, share, *_ = compare_arms.steadiness([late], 50_000, 50, window_from=110_000)
    assert (mean, share) == ("0.90", "100% of 3")
    # pooled over seeds
    _, held, *_ = compare_arms.steadiness([steady, swing], 50_000, 50)
    assert held == "75% of 20"


def test_bad_input_one_line(tmp_path):
    ok = write(tmp_path / "a.csv", [0.5])
    empty = write(tmp_path / "e.csv", [])
    for args, message in (
        (["--arm", "x"], "names no CSV"),
        (["--arm", "x", str(tmp_path / "nope.csv")], "cannot read"),
        (["--arm", "x", ok, "--metric", "eval/nope"], "cannot read"),
        (["--arm", "x", empty], "has no eval/success_rate"),
        (["--arm", "x", ok, "--window", "0"], "--window must be positive"),
        (["--arm", "x", ok, "--eval-episodes", "-1"], "--eval-episodes must be positive"),
        (["--arm", "x", ok, "--window-from", "20000"], "x: no evaluation from step 20000 on"),
        (["--arm", "x", ok, "--until", "5000"], "has no eval/success_rate by step 5000"),
    ):
        p = run_script(SCRIPT, [str(tmp_path / "o.png"), *args], tmp_path, timeout=60)
        lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
        assert p.returncode == 2 and len(lines) == 1, p.stderr
        assert lines[0].startswith("compare_arms.py: error: ") and message in lines[0], p.stderr
        assert not (tmp_path / "o.png").exists()
    p = run_script(SCRIPT, [str(tmp_path / "o.png"), "--arm", "x", ok], tmp_path, timeout=60)
    assert p.returncode == 0 and (tmp_path / "o.png").stat().st_size > 0, p.stderr


def test_until_reads_every_run_to_the_same_step(tmp_path):
    """--until: the late learner's 0.9 at 110k is past step 100k, so read to there it has none."""
    late = write(tmp_path / "c.csv", [0.0, 0.3, 0.6] + [0.2] * 7 + [0.9] * 3)
    table = lambda *extra: run_script(SCRIPT, [str(tmp_path / "o.png"), "--arm", "late", late, *extra], tmp_path)
    whole, cut = table(), table("--until", "100000")
    assert whole.returncode == 0 and cut.returncode == 0, whole.stderr + cut.stderr
    assert whole.stdout.splitlines()[-1].startswith("| late | 1 | 110k |")
    assert cut.stdout.splitlines()[-1].startswith("| late | 1 | - |")


def test_plot_seeds_names_a_committed_copy_by_its_file(tmp_path):
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import plot_seeds  # noqa: PLC0415

    rows = "global_step,wall_time,eval/success_rate\n10000,60.0,0.5\n"
    for name, seed in [
        ("seed2.csv", 2),
        ("seed1_rerun_partial.csv", "1 (rerun partial)"),
        ("herk4_seed1_partial.csv", "1 (herk4 partial)"),
        ("c256x3_g098_explore_seed1.csv", "1 (c256x3 g098 explore)"),
        ("other.csv", None),
    ]:
        (tmp_path / name).write_text(rows)
        assert plot_seeds.evals(str(tmp_path / name), "eval/success_rate") == (seed, [(10_000, 1.0, 0.5)])


def test_plot_seeds_copies_each_run_as_its_seed_and_refuses_two_under_one_name(tmp_path):
    """--copy-csv-to names a run's copy by its config's seed, whatever --label-by prints (her_k 16 is no file name);
    two runs of one seed would overwrite each other, so that is one line, exit code 2, and nothing written."""
    rows = "global_step,wall_time,eval/success_rate\n10000,60.0,0.5\n"
    runs = []
    for name, seed in [("a", 1), ("b", 2), ("c", 1)]:
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(f'{{"seed": {seed}, "her_k": 16}}')
        (tmp_path / name / "progress.csv").write_text(rows)
        runs.append(str(tmp_path / name / "progress.csv"))
    script, out = os.path.join(ROOT, "benchmarks", "plot_seeds.py"), tmp_path / "copies"
    args = lambda *paths: [str(tmp_path / "o.png"), *paths, "--copy-csv-to", str(out), "--label-by", "seed,her_k"]
    p = run_script(script, args(*runs[:2]), tmp_path, timeout=60)
    assert p.returncode == 0, p.stderr
    assert sorted(os.listdir(out)) == ["seed1.csv", "seed2.csv"] and "| seed 1, her_k 16 |" in p.stdout
    for f in out.iterdir():
        f.unlink()
    (tmp_path / "o.png").unlink()
    p = run_script(script, args(*runs), tmp_path, timeout=60)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "two runs as seed1.csv" in lines[0], p.stderr
    assert not os.listdir(out) and not (tmp_path / "o.png").exists()


def test_plot_seeds_copies_again_in_place_replaces_with_a_word_and_copies_runs_without_an_evaluation(tmp_path):
    """A copy refreshed as its run goes on replaces the old one and says so; a copy given again as an input is left
    as it is (it was shutil's SameFileError); a run with no evaluation yet is copied too; and inputs with no
    evaluation at all are one line, exit code 2, and no PNG."""
    script, out = os.path.join(ROOT, "benchmarks", "plot_seeds.py"), tmp_path / "copies"
    for name, rows in [("a", "10000,60.0,0.5\n20000,120.0,0.7\n"), ("b", "10000,60.0,\n")]:
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(f'{{"seed": {1 if name == "a" else 2}}}')
        (tmp_path / name / "progress.csv").write_text("global_step,wall_time,eval/success_rate\n" + rows)
    out.mkdir()
    (out / "seed1.csv").write_text("global_step,wall_time,eval/success_rate\n10000,60.0,0.5\n")
    runs = [str(tmp_path / "a" / "progress.csv"), str(tmp_path / "b" / "progress.csv")]
    p = run_script(script, [str(tmp_path / "o.png"), *runs, "--copy-csv-to", str(out)], tmp_path, timeout=60)
    assert p.returncode == 0, p.stderr
    assert f"{out / 'seed1.csv'} replaced (1 rows, now 2)" in p.stderr
    assert sorted(os.listdir(out)) == ["seed1.csv", "seed2.csv"]
    assert (out / "seed1.csv").read_text() == (tmp_path / "a" / "progress.csv").read_text()
    p = run_script(script, [str(tmp_path / "p.png"), str(out / "seed1.csv"), "--copy-csv-to", str(out)], tmp_path)
    assert p.returncode == 0 and "replaced" not in p.stderr, p.stderr
    p = run_script(script, [str(tmp_path / "r.png"), *runs], tmp_path, timeout=60)  # no --copy-csv-to: a plot alone
    assert p.returncode == 0 and (tmp_path / "r.png").stat().st_size > 0 and "| 1 | 10,000 (1.0)" in p.stdout, p.stderr
    p = run_script(script, [str(tmp_path / "q.png"), runs[1]], tmp_path, timeout=60)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and lines == ["plot_seeds.py: error: no run has a eval/success_rate yet: nothing to plot"]
    assert not (tmp_path / "q.png").exists()


def test_a_last_row_cut_short_is_left_out(tmp_path, monkeypatch):
    """A copy taken while the run wrote its last row (or a truncated file) reads as the rows before it: plot_run.py
    gave a TypeError traceback on the cut row's missing cells, and a cut number would read as another."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "benchmarks"))
    from runs_csv import read_progress  # noqa: PLC0415

    path = tmp_path / "progress.csv"
    path.write_text("global_step,eval/success_rate,charts/nu\r\n100,0.5,0.8\r\n200,0.6,0.8\r\n300,0.7,0.")
    assert [r["global_step"] for r in read_progress(path)] == ["100", "200"]
    path.write_text("global_step,eval/success_rate,charts/nu\r\n100,0.5,0.8\r\n200,0.6\r\n")  # a row short of cells
    assert [r["global_step"] for r in read_progress(path)] == ["100"]
    p = run_script(os.path.join(ROOT, "benchmarks", "plot_run.py"), [str(path), str(tmp_path / "r.png")], tmp_path)
    assert p.returncode == 0 and "1 rows, last step 100" in p.stdout, p.stderr
