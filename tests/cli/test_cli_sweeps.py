"""`circumnav sweep-study` and `circumnav reproduce --sweeps`, in-process at the quick sizes.

One test runs the command, its resumed re-run and the sweeps part of reproduce, so that the
sweep-bias block function is compiled once (under pytest-xdist, in one worker only).
"""

import json

from circumnav_jax.cli import commands, commands_sweeps
from circumnav_jax.cli import main as cli


def test_sweep_study_runs_resumes_and_joins_reproduce(tmp_path, capsys, monkeypatch):
    out = tmp_path / "bias"
    assert cli.main(["sweep-study", "sweep-bias", "--quick", "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["study"] == "sweep-bias" and s["trials"] == 4 and s["seed"] == 0
    assert s["a"] == [0.01, 0.3] and s["vio_sigma"] == [0.005, 0.02]
    assert set(s["rmse_steady"]) == {"rls", "kf", "modified_kf", "bias_compensated_kf"}
    r = s["sweep"]
    assert r["complete"] and r["blocks"] == 2 and r["blocks_computed_now"] == 2 and r["blocks_skipped"] == 0
    assert "| VIO sigma |" in (out / "report.md").read_text()
    assert set(s["figures"]) == {"heatmap_rmse.png", "heatmap_radial_bias.png", "vs_vio_sigma.png"}
    for f in s["figures"]:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "sweep.zarr" / ".zmetadata").is_file() and (out / "results.json").is_file()

    # the same command again resumes: every block already in the store, none recomputed
    assert cli.main(["sweep-study", "sweep-bias", "--quick", "--out", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["sweep"]["blocks_computed_now"] == 0 and again["sweep"]["blocks_skipped"] == 2
    assert again["rmse_steady"] == s["rmse_steady"]

    # reproduce --sweeps: the sweep studies join the index and results.json (here only
    # sweep-bias and no paper study, to keep the test short)
    monkeypatch.setattr(commands, "STUDIES", ())
    monkeypatch.setattr(commands_sweeps, "SWEEP_STUDY_RUNS",
                        {"sweep-bias": commands_sweeps.SWEEP_STUDY_RUNS["sweep-bias"]})
    rep = tmp_path / "rep"
    assert cli.main(["reproduce", "--quick", "--sweeps", "--out", str(rep)]) == 0
    text = capsys.readouterr().out
    assert "sweep-bias: 4 trials per grid point" in text and "2 blocks computed" in text
    res = json.loads((rep / "results.json").read_text())
    assert res["quick"] and set(res["sweeps"]) == {"sweep-bias"}
    assert res["sweeps"]["sweep-bias"]["rmse_steady"] == s["rmse_steady"]  # same seed, same numbers
    index = (rep / "report.md").read_text()
    assert "- [sweep-bias](sweep-bias/report.md): sweep study, 4 trials per grid point" in index
    assert (rep / "sweep-bias" / "heatmap_rmse.png").is_file()


def test_sweep_study_choices_and_errors(tmp_path, capsys):
    assert cli.main(["sweep-study", "nope"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice" in err and "sweep-formation" in err
    assert cli.main(["sweep-study", "sweep-dkf", "--trials", "0"]) == 2
    assert "positive integer" in capsys.readouterr().err
    assert cli.main(["sweep-study", "sweep-dkf", "--quick", "--dask-local", "2", "--scheduler", "tcp://x:1",
                     "--out", str(tmp_path / "d"), "--json"]) == 2
    assert json.loads(capsys.readouterr().out)["error"] == "give --scheduler or --dask-local, not both"
    assert not (tmp_path / "d").exists()
    # reproduce without --sweeps is unchanged: no sweeps key, no sweep-study runs
    args = cli.build_parser().parse_args(["reproduce", "--quick"])
    assert args.sweeps is False and cli.build_parser().parse_args(["reproduce", "--sweeps"]).sweeps is True
    assert list(commands_sweeps.SWEEP_STUDY_RUNS) == ["sweep-bias", "sweep-dkf", "sweep-formation"]
