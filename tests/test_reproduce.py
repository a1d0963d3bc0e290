"""`fxjax reproduce` end to end at a small size: valid PNG figures, Markdown and JSON whose
numbers agree with `first_excursion` and `monte_carlo`."""

import json

import numpy as np
import pytest

import fxjax
from fxjax._cli import QUICK, apply_quick, build_parser, main
from fxjax._reproduce import TABLE_TIMES, report_times

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


# The sizes of tests/test_montecarlo.py's example runs (11 report times, 20,000 paths in
# chunks of 10,000, 20 sample paths), so that a single pytest process compiles them once.
NUM_PATHS = 20_000


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--paths", str(NUM_PATHS), "--chunk-size", "10000", "--times",
                 "11", "--trajectories", "20", "--out", str(out), "--no-progress"]) == 0
    return out


def test_quick_option_sets_small_sizes():
    args = apply_quick(build_parser().parse_args(["reproduce", "--quick", "--paths", "9"]))
    assert (args.paths, args.times, args.trajectories) == tuple(QUICK.values())
    args = apply_quick(build_parser().parse_args(["reproduce", "--paths", "9"]))
    assert (args.paths, args.times, args.trajectories) == (9, 401, 100)


@pytest.mark.parametrize("num_times", [11, 101, 401])
def test_table_times_lie_on_the_default_report_grids(num_times):
    for name, times in TABLE_TIMES.items():
        ex = getattr(fxjax.examples, name)()
        ts = report_times(ex, num_times, times)
        assert len(ts) == num_times and np.all(np.diff(ts) > 0)
        assert all(np.min(np.abs(ts - t)) < 1e-9 for t in times)
    ts = report_times(fxjax.examples.example1(), 3, (8.0,))
    np.testing.assert_allclose(ts, [0.0, 8.0, 20.0, 40.0])


def test_reproduce_writes_valid_png_figures(out_dir):
    import matplotlib.image

    for name in ("example1", "example2"):
        data = (out_dir / f"{name}.png").read_bytes()
        assert data.startswith(PNG_SIGNATURE)
        image = matplotlib.image.imread(out_dir / f"{name}.png")
        assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 300
        assert image[..., :3].std() > 0.05  # not a blank canvas


def test_reproduce_writes_markdown_tables(out_dir):
    text = (out_dir / "table.md").read_text()
    lines = text.splitlines()
    rows = [line for line in lines if line.startswith("| example |")]
    assert len(rows) == 2  # the accuracy table and the timing table
    for row in [line for line in lines if line.startswith("|")]:
        assert row.endswith("|")
    header_cols = rows[0].count("|")
    accuracy = [line for line in lines if line.startswith("| example1 |")
                or line.startswith("| example2 |")]
    assert len(accuracy) == 5 + 5 + 2  # table times of both examples + one timing row each
    assert all(line.count("|") in (header_cols, rows[1].count("|")) for line in accuracy)
    assert "float64" in lines[0] and f"{NUM_PATHS:,}" in lines[0]


def test_reproduce_json_agrees_within_statistical_error(out_dir):
    data = json.loads((out_dir / "results.json").read_text())
    assert data["dtype"] == "float64" and data["num_paths"] == NUM_PATHS
    for ex in data["examples"]:
        for row in ex["table"]:
            # 4.5 binomial SE (SE floor from p = 1e-3 for empty counts) + the model error of
            # Eq. (1) measured at 10^6 paths (< 2.5e-3, docs/accuracy.md).
            se = max(row["mc_stderr"], np.sqrt(1e-3 / NUM_PATHS))
            assert abs(row["difference"]) <= 4.5 * se + 2.5e-3
            assert row["difference"] == pytest.approx(row["p_hit_ode"] - row["p_hit_mc"])
        assert ex["ode_solve_seconds"] > 0 and ex["mc_seconds"] > 0
        assert ex["mc_seconds_per_path"] == pytest.approx(ex["mc_seconds"] / NUM_PATHS)
        assert ex["mc_over_ode_ratio"] == pytest.approx(ex["mc_seconds"]
                                                        / ex["ode_solve_seconds"])
    p_final = [ex["table"][-1]["p_hit_ode"] for ex in data["examples"]]
    assert 0.04 < p_final[0] < 0.07 and 0.2 < p_final[1] < 0.3  # the paper's Fig. 2 and 3


def test_help_explains_options_and_float64(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for option in ("--paths", "--out", "--quick", "--dt", "--float32", "--chunk-size"):
        assert option in text
    assert "float64" in text


def test_cli_rejects_bad_options_and_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--paths", "0"])
    assert exc.value.code == 2
    assert "positive integer" in capsys.readouterr().err
    assert main([]) == 2
    assert "reproduce" in capsys.readouterr().out
    assert "reproduce" in build_parser().format_help()
