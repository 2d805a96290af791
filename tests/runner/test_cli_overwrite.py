"""`cosim run`, `replay` and `sweep` never overwrite a file without --force."""

from __future__ import annotations

import pytest
from runner_helpers import cli, summary

from cosim.cli import _default_out

QUICK = ("fig4-leader-switch", "--fdm", "planar", "--set", "duration=2", "--set",
         "advisor.enabled=false", "--no-png", "-q")


@pytest.mark.parametrize("name", ["summary.png", "recording.rrd", "mavlink.tlog",
                                  "telemetry.parquet", "scenario.toml"])
def test_a_folder_holding_any_run_file_is_refused(capsys, tmp_path, name):
    out = tmp_path / "r"
    out.mkdir()
    (out / name).write_bytes(b"a previous run's")
    code, _, err = cli(capsys, "run", *QUICK, "--out", out)
    assert code == 2 and f"--out {out}: holds a previous run's files ({name})" in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert (out / name).read_bytes() == b"a previous run's"    # untouched
    assert not (out / "summary.json").exists()


def test_force_replaces_the_previous_run_whole(capsys, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "mavlink.tlog").write_bytes(b"old")      # this run writes none: removed too
    (out / "notes.txt").write_text("mine")           # not a run's file: kept
    code, _, err = cli(capsys, "run", *QUICK, "--out", out, "--no-rrd", "--force")
    assert code == 0, err
    assert summary(out)["status"] == "completed"
    assert not (out / "mavlink.tlog").exists() and (out / "notes.txt").read_text() == "mine"


def test_other_files_in_the_folder_are_no_reason_to_refuse(capsys, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    code, _, err = cli(capsys, "run", *QUICK, "--out", out, "--no-rrd")
    assert code == 0, err


def test_an_existing_rrd_file_is_refused_unless_forced(capsys, tmp_path):
    rrd = tmp_path / "other.parquet"
    rrd.write_bytes(b"another run's table")
    code, _, err = cli(capsys, "run", *QUICK, "--out", tmp_path / "r", "--rrd", rrd)
    assert code == 2 and f"--rrd {rrd}: exists; choose another name or add --force" in err
    assert rrd.read_bytes() == b"another run's table"
    assert not (tmp_path / "r").exists()
    code, _, err = cli(capsys, "run", *QUICK, "--out", tmp_path / "r", "--rrd", rrd, "--force")
    assert code == 0, err
    assert rrd.read_bytes()[:4] != b"anot"


def test_an_rrd_that_names_one_of_the_runs_files_is_refused(capsys, tmp_path):
    out = tmp_path / "r"
    code, _, err = cli(capsys, "run", *QUICK, "--out", out, "--rrd", out / "telemetry.parquet",
                       "--force")
    assert code == 2 and "is one of the run's own files" in err


@pytest.mark.parametrize("cmd", [["run", *QUICK], ["replay", "."], ["sweep", "small.toml"]])
def test_an_empty_out_is_refused(capsys, tmp_path, monkeypatch, cmd):
    monkeypatch.chdir(tmp_path)
    if cmd[0] == "replay":
        (tmp_path / "scenario.toml").write_text("")
    code, _, err = cli(capsys, *cmd, "--out", "")
    assert code == 2 and "--out: empty folder name" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == (
        ["scenario.toml"] if cmd[0] == "replay" else [])


def test_replays_of_one_run_get_folders_of_their_own(capsys, tmp_path):
    out = tmp_path / "r"
    code, _, err = cli(capsys, "run", *QUICK, "--out", out, "--no-rrd")
    assert code == 0, err
    for _ in range(2):     # within the same second: the second folder gets a suffix
        code, _, err = cli(capsys, "replay", out, "--no-rrd", "--no-png", "-q")
        assert code == 0, err
    replays = sorted(p.name for p in out.iterdir() if p.name.startswith("replay-"))
    assert len(replays) == 2


def test_default_out_adds_a_suffix_when_taken(tmp_path):
    first = _default_out(tmp_path, "x")
    first.mkdir()
    second = _default_out(tmp_path, "x")
    assert second != first and second.name.startswith(first.name)
