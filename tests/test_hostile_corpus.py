"""Issue 16's "Done when": the hostile corpus and a bounded mutation fuzz give all zeros.

The corpus (tests/hostile/corpus.py, 300+ cases over every reader, every command and the
situations of the issue) runs in one fresh interpreter (``python -m tests.hostile.harness``), which
forks a child per case: this pytest process has numba thread pools and other tests' state, which
a fork must not inherit.  On failure the message lists each failing case with its class, exit
code, what failed and the first stderr line; DIR/runs/<case>/ keeps what the run left.

Select it with ``-m hostile``; it is part of the default suite.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.hostile


def _run_harness(out: Path, *extra: str, timeout: float = 1500) -> dict:
    """``python -m tests.hostile.harness`` in a fresh interpreter; its summary.json.

    ``RECON_HOSTILE_JOBS`` (default: 2 where there are 2 cores or more per pytest worker, else 1: under
    ``pytest -n 2`` on 2 cores the other worker has the second core, so the cases see the load they
    see with 2 jobs alone) and ``RECON_HOSTILE_TIMEOUT_SCALE`` (default 1; e.g. 3 on a crowded machine)
    pass through."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    workers = max(1, int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")))
    jobs = os.environ.get("RECON_HOSTILE_JOBS", "2" if (os.cpu_count() or 1) >= 2 * workers else "1")
    scale = os.environ.get("RECON_HOSTILE_TIMEOUT_SCALE", "1")
    proc = subprocess.run([sys.executable, "-m", "tests.hostile.harness", "--out", str(out), "--quiet",
                           "--jobs", jobs, "--timeout-scale", scale, *extra],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    summary_path = out / "summary.json"
    assert summary_path.exists(), f"the harness wrote no summary (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
    summary = json.loads(summary_path.read_text())
    print(proc.stdout)
    return summary


def test_regression_hostile_corpus_all_zeros(tmp_path):
    """Every case of the corpus: 0 tracebacks, 0 exit 70, 0 hangs, 0 crashes, 0 inputs modified,
    0 partial outputs, 0 leaks, the documented exit code and message, memory within the limit."""
    from tests.hostile.corpus import build_cases

    cases = build_cases()
    assert len(cases) >= 300
    commands = {c.command for c in cases}
    assert {"reconstruct", "check", "sweep", "batch"} <= commands
    summary = _run_harness(tmp_path / "hostile")
    from tests.hostile.harness import format_failures, format_table

    assert summary["totals"]["cases"] == len(cases)
    assert summary["totals"]["failed"] == 0, (
        "hostile corpus failures (see %s/runs/):\n%s\n\n%s"
        % (tmp_path / "hostile", format_table(summary), format_failures(summary))
    )


def test_regression_hostile_fuzz_bounded(tmp_path):
    """A bounded mutation fuzz over every format (other seeds than the corpus's own mutants)."""
    summary = _run_harness(tmp_path / "fuzz", "--only", "^fuzz_", "--fuzz-per-format", "3", "--seed", "1")
    from tests.hostile.harness import format_failures, format_table

    assert summary["totals"]["cases"] >= 3 * 15
    assert summary["totals"]["failed"] == 0, (
        "hostile fuzz failures:\n%s\n\n%s" % (format_table(summary), format_failures(summary))
    )


def test_hostile_harness_catches_each_misbehaviour(tmp_path):
    """The harness's own cases: a hang, a segfault, a traceback, exit 70, a wrong code, an input
    written or replaced, a stray .tmp, half an output set, a leaked token (printed or written), a
    two-line error, a memory peak - each caught by exactly its check, and a clean run by none."""
    from tests.hostile.harness import SELFTEST

    summary = _run_harness(tmp_path / "selftest", "--selftest")
    got = {c["name"].removeprefix("selftest_"): sorted(c["failures"]) for c in summary["cases"]}
    assert got == {k: sorted(v) for k, v in SELFTEST.items()}


def test_hostile_corpus_covers_every_reader_and_command():
    from recon.io.points import FORMATS
    from tests.hostile.corpus import build_cases

    cases = build_cases()
    names = [c.name for c in cases]
    assert len(names) == len(set(names))
    exts = {os.path.splitext(p)[1].lower() for c in cases for p in c.files}
    exts |= {os.path.splitext(s["path"])[1].lower() for c in cases for s in c.special}
    assert set(FORMATS) <= exts, f"no case reads {sorted(set(FORMATS) - exts)}"
    assert {"reconstruct", "check", "sweep", "batch"} <= {c.command for c in cases}
    assert sum(c.secret for c in cases) >= 20  # planted tokens that must never come back
    for c in cases:
        assert c.allowed and 70 not in c.allowed, c.name


def test_hostile_mutations_are_seeded():
    import numpy as np

    from tests.hostile.formats import mutate

    data = bytes(range(256)) * 4
    a = [mutate(data, np.random.default_rng([3, i])) for i in range(20)]
    b = [mutate(data, np.random.default_rng([3, i])) for i in range(20)]
    assert a == b
    assert sum(m != data for m in a) >= 18
