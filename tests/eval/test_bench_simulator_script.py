"""benchmarks/bench_simulator.py: a smoke run (a short rotation scene), and its --write folder checked first."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import bench_simulator  # noqa: E402


def _main(monkeypatch, *argv):
    """``bench_simulator.main()`` as the command line ``bench_simulator.py ARGV`` runs it."""
    monkeypatch.setattr(sys, "argv", ["bench_simulator.py", *argv])
    return bench_simulator.main()


def test_smoke_written_to_a_folder(tmp_path, monkeypatch, capsys):
    _main(monkeypatch, "--scene", "rotation", "--duration", "0.05", "--write", str(tmp_path / "new"))
    line = capsys.readouterr().out.strip()
    assert re.fullmatch(r"rotation +0\.1 s simulated in +[\d.]+ s \(x[\d.]+ real time; target < 60 s for 10 s\); "
                        r"render steps \d+; events left [\d.]+ M, right [\d.]+ M", line), line
    assert sorted(p.suffix for p in (tmp_path / "new").glob("*.hdf5")) == [".hdf5", ".hdf5"]


def test_a_write_folder_that_cannot_be_made_is_refused_before_the_run(tmp_path, monkeypatch, capsys):
    """--write naming a file, or a folder below one, was a traceback of mkdir after the warm-up simulation; it is
    refused first, naming --write."""
    monkeypatch.setattr(bench_simulator, "run_simulation", lambda *a, **k: pytest.fail("simulated"))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(SystemExit):
        _main(monkeypatch, "--duration", "0.05", "--write", str(blocker / "x"))
    assert f"--write {blocker / 'x'}: {blocker} is a file, so no folder can be made there" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _main(monkeypatch, "--duration", "0.05", "--write", str(blocker))
    assert f"--write {blocker} is a file; name a folder to write into" in capsys.readouterr().err
