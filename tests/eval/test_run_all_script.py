"""benchmarks/run_all.py: its options are checked before any benchmark runs."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import run_all  # noqa: E402


def _main(monkeypatch, *argv):
    """``run_all.main()`` as the command line ``run_all.py ARGV`` runs it."""
    monkeypatch.setattr(sys, "argv", ["run_all.py", *argv])
    return run_all.main()


@pytest.fixture
def no_benchmark(monkeypatch):
    """Fail the test where a benchmark would be started."""
    def run(cmd, **kwargs):
        raise AssertionError(f"a benchmark was started: {cmd}")
    monkeypatch.setattr(run_all.subprocess, "run", run)


def test_an_out_that_cannot_be_written_is_refused_before_the_benchmarks(tmp_path, monkeypatch, capsys,
                                                                       no_benchmark):
    """--out below a file (or naming a folder) was found by the final write, after every benchmark had run (minutes):
    a traceback, the combined output not written. It is refused first, naming --out."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exc:
        _main(monkeypatch, "--quick", "--only", "volume", "--out", str(blocker / "bench.md"))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"--out {blocker / 'bench.md'}: {blocker} is a file, so no folder can be made there" in err
    with pytest.raises(SystemExit):
        _main(monkeypatch, "--only", "volume", "--out", str(tmp_path))
    assert f"--out {tmp_path} is a folder; name the file to write" in capsys.readouterr().err


def test_an_out_that_can_be_written_gets_the_combined_output(tmp_path, monkeypatch, capsys):
    """(the check lets a new file in a new folder through; the benchmark replaced by a stand-in)"""
    class Done:
        returncode, stdout, stderr = 0, "a table\n", ""

    monkeypatch.setattr(run_all.subprocess, "run", lambda cmd, **kwargs: Done())
    out = tmp_path / "new" / "bench.md"
    assert _main(monkeypatch, "--quick", "--only", "volume", "--out", str(out)) == 0
    assert "## volume: `python benchmarks/bench_volume.py --quick`" in out.read_text()
    assert "a table" in out.read_text()
