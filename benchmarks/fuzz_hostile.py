"""Mutation fuzz of every reader through the recon command line, for a time budget (issue 16).

    PYTHONPATH=$PWD python benchmarks/fuzz_hostile.py --budget-seconds 600 --seed 1 --out /tmp/fuzz

Round-robin over the seed files of tests/hostile/corpus.py (PLY ascii / binary LE / BE with a list
element before the vertices, PCD ascii / binary / binary_compressed, LAS, NPY, NPZ, XYZ, PTS, CSV,
a .conf with its scans, and OBJ / OFF / STL / PLY meshes for ``check`` and as ``reconstruct``
inputs), each mutant a few seeded bit flips, edge-value bytes and number tokens, 32-bit fields set
to edge values, chunks deleted, duplicated or inserted, truncation.  Each runs in a forked child
with the harness's checks (tests/hostile/harness.py): tracebacks, exit 70, crashes, hangs, inputs
modified, partial outputs, leaks, the documented exit codes and one-line messages, peak memory.

Prints the counts per format and in all; writes OUT/summary.json and, for each failing mutant, the
mutated file and its command line under OUT/failures/<case>/ (rerun it with ``recon`` there).
Exit status 1 if any mutant failed.  The CI test runs a bounded version of this
(tests/test_hostile_corpus.py::test_regression_hostile_fuzz_bounded).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.hostile import harness  # noqa: E402  (sets the thread variables before numpy loads)


def main(argv=None) -> int:
    import numpy as np

    from tests.hostile import formats as F
    from tests.hostile.corpus import fuzz_case, seeds

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget-seconds", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="fuzz_hostile_out")
    ap.add_argument("--formats", help="comma-separated subset of the seed formats")
    ap.add_argument("--max-cases", type=int, default=10**9)
    ap.add_argument("--memory-limit-mib", type=float, default=2048)
    a = ap.parse_args(argv)

    P, N = F.sphere_points(300, seed=7)
    V, Fc = F.icosphere(1)
    table = seeds(P, N, V, Fc)
    conf_extra = {"scans/a.ply": F.ply_points(P[:150], "binary_little_endian"), "scans/b.xyz": F.xyz_text(P[150:])}
    fmts = a.formats.split(",") if a.formats else list(table)
    unknown = [f for f in fmts if f not in table]
    if unknown:
        ap.error(f"unknown formats {unknown}; expected some of {sorted(table)}")
    out = Path(a.out)
    (out / "failures").mkdir(parents=True, exist_ok=True)
    info = harness.prepare_parent()
    work = Path(harness.tempfile.mkdtemp(prefix="recon-fuzz-"))
    os.chmod(work, 0o755)
    as_limit = int(info["vm_kib"] * 1024 + 4 * 2**30) if info.get("vm_kib") else None
    rngs = {f: np.random.default_rng([a.seed, 1000 + k]) for k, f in enumerate(fmts)}
    results = []
    t0 = time.monotonic()
    i = 0
    try:
        while time.monotonic() - t0 < a.budget_seconds and i < a.max_cases:
            fmt = fmts[i % len(fmts)]
            case = fuzz_case(fmt, table[fmt], rngs[fmt], i // len(fmts), conf_extra)
            r = harness.run_case(case, work, as_limit=as_limit, memory_limit_mib=a.memory_limit_mib)
            results.append(r)
            if r["failures"]:
                dst = out / "failures" / case.name
                dst.mkdir(parents=True, exist_ok=True)
                for rel, data in case.files.items():
                    (dst / rel).parent.mkdir(parents=True, exist_ok=True)
                    (dst / rel).write_bytes(data)
                (dst / "case.json").write_text(json.dumps({"argv": case.argv, "allowed": case.allowed, **r}, indent=1))
                print(f"FAIL {case.name}: exit {r['exit']} {','.join(r['failures'])} | {r['stderr_first'][:120]}",
                      flush=True)
            harness._force_rmtree(work / case.name)
            i += 1
    finally:
        harness._force_rmtree(work)
    summary = harness.summarize(results, time.monotonic() - t0, info)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(harness.format_table(summary))
    print(f"{len(results)} mutants in {time.monotonic() - t0:.0f} s (seed {a.seed})")
    return 1 if summary["totals"]["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
