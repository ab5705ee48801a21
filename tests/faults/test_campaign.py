"""The fault campaign's driver (``circumnav faults``): how sections become a verdict.

The sections' own behaviour is tested beside them (tests/faults/test_*.py,
tests/onboard/test_full_disk.py); here the driver runs stand-in sections so each invariant can
be made to fail, plus one real end-to-end run of the cheapest real section through the CLI.
"""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import pytest
from matplotlib.figure import Figure

from circumnav_jax.cli.main import main
from circumnav_jax.faults import campaign


def _fig(result):
    fig = Figure(figsize=(3, 2))
    fig.add_subplot().bar([0, 1], [result.get("a", 1), 2])
    return fig


GOOD = {
    "packets": {"packets_sent_bad": 900, "packets_accepted_bad": 0, "packets_accepted_good": 300,
                "deadline_misses": 2, "steps": 300},
    "mavlink": {"mavlink_garbage_bytes": 10_000, "mavlink_wrong_sent": 40, "mavlink_wrong_accepted": 0,
                "mavlink_good_accepted_fraction": 1.0},
    "full_disk": {"log_write_errors": 5, "steps_after_disk_full": 100, "kept_flying": True, "reported": True},
    "kill_resume": {"kills": 2, "resumes_identical": 2},
    "torn_logs": {"torn_logs": 50, "complete_records_lost": 0, "partial_records_returned": 0},
}


@pytest.fixture
def stand_ins(monkeypatch):
    """Replace every section by one returning a copy of ``results[name]`` (or raising it)."""
    results = {k: dict(v) for k, v in GOOD.items()}

    def section(name):
        def run(out_dir, *, seed, quick):
            r = results[name]
            if isinstance(r, Exception):
                raise r
            return dict(r)
        return run, _fig
    monkeypatch.setattr(campaign, "_section", section)
    return results


def test_all_invariants_holding_is_ok_and_the_outputs_say_so(stand_ins, tmp_path):
    s = campaign.run_campaign(tmp_path, seed=3)
    assert s["ok"] and all(s["checks"].values()) and len(s["checks"]) == len(campaign.INVARIANTS)
    assert s["packets_accepted_bad"] == 0 and s["kills"] == s["resumes_identical"] == 2
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["packets_sent_bad"] == 900 and on_disk["sections"]["torn_logs"]["torn_logs"] == 50
    report = (tmp_path / "report.md").read_text()
    assert "all invariants hold" in report and "| packets | bad packets accepted (must be 0) | 0 |" in report
    for name in campaign.SECTIONS:
        img = mpimg.imread(tmp_path / f"{name}.png")
        assert img.shape[0] > 100 and img.std() > 0  # a drawn figure, not a blank canvas


@pytest.mark.parametrize("section, key, value, broken", [
    ("packets", "packets_accepted_bad", 1, "no bad packet accepted"),
    ("packets", "packets_sent_bad", 0, "no bad packet accepted"),  # nothing sent shows nothing
    ("mavlink", "mavlink_wrong_accepted", 3, "no wrong MAVLink message accepted"),
    ("full_disk", "kept_flying", False, "the loop kept flying on a full disk and said so"),
    ("full_disk", "reported", False, "the loop kept flying on a full disk and said so"),
    ("kill_resume", "resumes_identical", 1, "every kill resumed to the identical result"),
    ("kill_resume", "kills", 0, "every kill resumed to the identical result"),
    ("torn_logs", "complete_records_lost", 1, "no complete record lost from a torn log"),
    ("torn_logs", "partial_records_returned", 2, "no partial record returned from a torn log"),
])
def test_each_broken_invariant_fails_the_campaign(stand_ins, tmp_path, section, key, value, broken):
    stand_ins[section][key] = value
    s = campaign.run_campaign(tmp_path)
    assert not s["ok"]
    assert [k for k, v in s["checks"].items() if not v] == [broken]
    assert "FAILED" in (tmp_path / "report.md").read_text()


def test_a_section_that_raises_is_recorded_and_the_others_run(stand_ins, tmp_path):
    stand_ins["mavlink"] = RuntimeError("socket gone")
    s = campaign.run_campaign(tmp_path)
    assert not s["ok"] and s["errors"] == {"mavlink": "RuntimeError: socket gone"}
    assert "socket gone" in (tmp_path / "mavlink" / "error.txt").read_text()
    assert s["torn_logs"] == 50 and s["checks"]["no wrong MAVLink message accepted"] is False


def test_a_subset_checks_only_its_own_invariants(stand_ins, tmp_path):
    s = campaign.run_campaign(tmp_path, sections=("torn_logs",))
    assert s["ok"] and set(s["checks"]) == {"no complete record lost from a torn log",
                                            "no partial record returned from a torn log"}
    with pytest.raises(ValueError, match="unknown fault section 'disk'"):
        campaign.run_campaign(tmp_path, sections=("torn_logs", "disk"))


def test_cli_names_a_bad_section(capsys):
    assert main(["faults", "--sections", "packets,nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_cli_runs_the_torn_log_section_end_to_end(tmp_path, capsys):
    """The real torn-log section, quick, through ``circumnav faults --json``."""
    rc = main(["faults", "--quick", "--sections", "torn_logs", "--out", str(tmp_path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["ok"], out
    assert out["torn_logs"] > 0 and out["complete_records_lost"] == 0 and out["partial_records_returned"] == 0
    assert (tmp_path / "torn_logs.png").exists() and (tmp_path / "report.md").exists()
