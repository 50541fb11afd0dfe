"""The hostile-input corpus (issue 16) and the harness that runs it.

- :mod:`tests.hostile.corpus` builds the cases: small files in every format recon reads, each
  broken in one documented way (or mutated at random, seeded), and the command line to run on
  them (``reconstruct``, ``check``, ``sweep``, ``batch``) with the exit codes it may end with.
- :mod:`tests.hostile.harness` runs them: one forked child per case from a parent that imported
  recon once, and checks tracebacks, exit 70, hangs, crashes (signals), inputs modified, partial
  outputs, leaked file contents, one-line error messages and peak memory.

``python -m tests.hostile.harness --out DIR`` runs the corpus and writes ``DIR/summary.json``;
``tests/test_hostile_corpus.py`` is the CI test (``-m hostile``); ``benchmarks/fuzz_hostile.py``
runs many more mutations for a time budget.
"""
