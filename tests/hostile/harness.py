"""Run the hostile corpus: one forked child per case, from a parent that imported recon once.

Usage::

    PYTHONPATH=$PWD python -m tests.hostile.harness --out DIR [--only REGEX] [--fuzz-per-format N]
                                                    [--seed S] [--jobs N] [--timeout-scale X]
                                                    [--memory-limit-mib M] [--selftest] [--quiet]

writes DIR/corpus/ (the generated cases), DIR/runs/<case>/ (what each run left) and
DIR/summary.json (every case's result, the totals and the counts per class), prints the counts
table, and exits 1 when any case failed.

The parent imports ``cli.main`` and every ``recon`` module and loads the compiled numba kernels
from the on-disk cache (loading runs no kernel and starts no thread pool), so a child costs a fork,
not an interpreter start.  Each child gets its own process group, no core dumps, an address-space
cap, stdout / stderr in files, the case folder as its working directory; the parent polls it with
``wait4`` (exit status, signal, peak RSS), sends the case's signal after its delay, and kills the
group on timeout (a hang).  The harness makes itself a child subreaper so that workers orphaned
by a killed ``batch`` or ``sweep`` come back to it and are killed and reaped.

Checks per case (each a count in the table):

- ``traceback``: "Traceback (most recent call last)" in stdout or stderr;
- ``exit70``: exit code 70 (recon's "internal error");
- ``crash``: death by a signal the harness did not send;
- ``hang``: still running at the case's timeout (a run then blocked on the disk, state D, gets up to
  ``IO_WAIT_GRACE_S`` more: an fsync behind a busy machine's writeback is not a hang of recon's);
- ``wrong_exit``: an exit code outside the case's allowed set (70 and crashes counted apart);
- ``inputs_modified``: an input's bytes, inode or existence changed (written, replaced, removed);
- ``partial_outputs``: a ``*.tmp`` file left anywhere, or an output set (mesh + report) half
  present, or (with previous outputs) half old and half new;
- ``injection``: a batch summary.csv cell that a spreadsheet runs as a formula, or markup from a
  file name unescaped in index.html;
- ``leak``: the planted token ``SECRET_TOKEN_93b1`` in stdout, stderr or any file the run wrote;
- ``bad_stderr``: a failure's stderr is not one ``recon: `` line naming the file (``check``: every
  line ``recon: ``-prefixed, the bad file named);
- ``unreported``: ``check`` did not report a good file given beside a bad one, a good scan of a
  batch has no mesh, or a far outlier gave a shrunken mesh (exit 0, under ``min_mesh_vertices``)
  with no note naming it;
- ``over_memory``: the child's peak RSS (``ru_maxrss``: what it touched, imports included) above
  ``--memory-limit-mib`` (default 2048).
"""

from __future__ import annotations

import os

if __name__ == "__main__":
    # Only as the harness's own process (its forked children inherit this): a test that imports
    # this module for its helpers must not change the test process's thread pools; numba refuses to
    # compile once NUMBA_NUM_THREADS differs from the value its threads were launched with.
    for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")
    os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")  # fork-safe
    os.environ.setdefault("MPLBACKEND", "Agg")

import argparse  # noqa: E402
import base64  # noqa: E402
import ctypes  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import stat  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from pathlib import Path  # noqa: E402

from tests.hostile.corpus import Case, build_cases, write_corpus  # noqa: E402
from tests.hostile.formats import SECRET  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
CHECKS = ("traceback", "exit70", "crash", "hang", "wrong_exit", "inputs_modified", "partial_outputs", "leak",
          "injection", "bad_stderr", "unreported", "over_memory")
NOBODY = 65534
_PREPARED = {"done": False, "baseline_mib": 0.0}


# ------------------------------------------------------------------------------------ the parent


def _vm_kib(field: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def prepare_parent(verbose: bool = False) -> dict:
    """Import what every command imports, and load the cached numba kernels without running them."""
    if _PREPARED["done"]:
        return _PREPARED
    import importlib
    import pkgutil

    t0 = time.monotonic()
    import cli.main  # noqa: F401
    import recon

    for mod in ("cli.reconstruct", "cli.check", "cli.sweep", "cli.batch"):
        importlib.import_module(mod)
    for m in pkgutil.walk_packages(recon.__path__, "recon."):
        try:
            importlib.import_module(m.name)
        except Exception as exc:  # an optional module missing its library: the child will say so
            if verbose:
                print(f"harness: cannot import {m.name}: {exc}", file=sys.stderr)
    for lib in ("open3d", "laspy", "trimesh", "scipy.spatial", "skimage.measure", "yaml", "pymeshlab", "psutil"):
        try:
            importlib.import_module(lib)
        except Exception:
            pass
    loaded = 0
    try:
        from numba.core.registry import CPUDispatcher

        for name, mod in list(sys.modules.items()):
            if not name.startswith("recon") or mod is None:
                continue
            for obj in list(vars(mod).values()):
                if not (isinstance(obj, CPUDispatcher) and getattr(obj, "_cache", None) is not None
                        and obj.__module__ == name):
                    continue
                try:
                    index = obj._cache._cache_file._load_index()
                except Exception:
                    continue
                for key in index:
                    try:
                        obj.compile(key[0])
                        loaded += 1
                    except Exception:
                        pass
    except Exception:
        pass
    _subreaper()
    _PREPARED.update(done=True, baseline_mib=_vm_kib("VmRSS") / 1024,
                     vm_kib=_vm_kib("VmSize"), kernels=loaded, seconds=round(time.monotonic() - t0, 2))
    return _PREPARED


# ------------------------------------------------------------------------------------ one case


def _abs(text, run_dir: Path):
    if isinstance(text, bytes):
        return text.replace(b"@ABS@", str(run_dir).encode() + b"/")
    return text.replace("@ABS@", str(run_dir) + "/")


def materialize(case: Case, run_dir: Path) -> None:
    if run_dir.exists():
        _force_rmtree(run_dir)
    run_dir.mkdir(parents=True)
    for rel, data in case.files.items():
        p = run_dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(_abs(data, run_dir))
    modes = []
    for sp in case.special:
        p = run_dir / sp["path"]
        p.parent.mkdir(parents=True, exist_ok=True)
        kind = sp["kind"]
        if kind == "mkdir":
            p.mkdir(exist_ok=True)
        elif kind == "fifo":
            os.mkfifo(p)
        elif kind == "symlink":
            os.symlink(sp["target"], p)
        elif kind == "hardlink":
            os.link(run_dir / sp["target"], p)
        elif kind == "code_copy":  # recon/ and cli/ sources, each __pycache__ a plain file
            for pkg in ("recon", "cli"):
                shutil.copytree(ROOT / pkg, p / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
                for d, _, _ in os.walk(p / pkg):
                    Path(d, "__pycache__").write_bytes(b"")
        elif kind == "sparse":
            with open(p, "wb") as fh:
                fh.write(base64.b64decode(sp.get("head", "")))
                fh.truncate(int(sp["size"]))
        if "mode" in sp or kind == "chmod":
            modes.append((p, sp["mode"]))
    if case.user:
        for dirpath, dirnames, filenames in os.walk(run_dir):
            os.chmod(dirpath, 0o777)
            for f in filenames:
                fp = os.path.join(dirpath, f)
                if not os.path.islink(fp) and stat.S_ISREG(os.lstat(fp).st_mode):
                    os.chmod(fp, 0o666)
    for p, mode in modes:
        os.chmod(p, mode)


def _force_rmtree(path: Path) -> None:
    for dirpath, _, _ in os.walk(path):
        try:
            os.chmod(dirpath, 0o755)
        except OSError:
            pass
    shutil.rmtree(path, ignore_errors=True)


def _fingerprint(path: Path):
    try:
        st = os.stat(path)
    except OSError:
        return None
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return (h.hexdigest(), st.st_ino, st.st_size)


def _tree_state(run_dir: Path) -> dict:
    """rel path -> (mtime_ns, size, inode) of every regular file (lstat; symlinks not followed)."""
    out = {}
    for dirpath, _, filenames in os.walk(run_dir):
        for f in filenames:
            p = os.path.join(dirpath, f)
            try:
                st = os.lstat(p)
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode):
                out[os.path.relpath(p, run_dir)] = (st.st_mtime_ns, st.st_size, st.st_ino)
    return out


def _child(case: Case, run_dir: Path, out_path: Path, err_path: Path, as_limit: int | None, ready_fd=None) -> None:
    code = 70
    # the case's signal may come early: hold it until recon's main runs, so that what it does to
    # a traceback or an exit code is recon's, not the harness's set-up
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM, signal.SIGHUP})
    try:
        os.setpgid(0, 0)
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        if as_limit:
            resource.setrlimit(resource.RLIMIT_AS, (as_limit, as_limit))
        os.chdir(run_dir)
        fo = os.open(out_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        fe = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fe, 2)
        os.dup2(fo, 1)
        os.close(fo)
        os.close(fe)
        if case.stdout == "closed":
            os.close(1)
        elif case.stdout == "brokenpipe":
            r, w = os.pipe()
            os.close(r)
            os.dup2(w, 1)
            os.close(w)
        env = {k: _abs(v, run_dir) for k, v in case.env.items()}
        os.environ.update(env)
        for k in [k for k, v in env.items() if v == ""]:
            os.environ.pop(k, None)
        if case.user:
            os.setgroups([])
            os.setgid(NOBODY)
            os.setuid(NOBODY)
        import faulthandler

        faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True)  # the stack, on a hang
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for s in (signal.SIGTERM, signal.SIGHUP, signal.SIGPIPE):
            signal.signal(s, signal.SIG_DFL if s != signal.SIGPIPE else signal.SIG_IGN)
        argv = [_abs(a, run_dir) for a in case.argv]
        if case.mode == "exec":
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM, signal.SIGHUP})
            full = dict(os.environ)
            full.setdefault("PYTHONPATH", str(ROOT))
            os.execve(sys.executable, [sys.executable, "-m", "cli.main", *argv], full)
        if ready_fd is not None:  # the parent's clock for the case's signal starts now
            os.write(ready_fd, b"r")
            os.close(ready_fd)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM, signal.SIGHUP})
        if argv and argv[0] == "__selftest__":
            code = _selftest_behaviour(argv[1])
        else:
            import cli.main

            code = cli.main.main(argv)
    except SystemExit as exc:
        c = exc.code
        code = 0 if c is None else (c if isinstance(c, int) else 1)
    except BaseException as exc:
        try:
            traceback.print_exc()
        except BaseException:
            pass
        code = 70
        if isinstance(exc, KeyboardInterrupt):  # as Python itself ends: killed by SIGINT
            try:
                sys.stderr.flush()
            except BaseException:
                pass
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except BaseException:
            pass
    os._exit(int(code) & 0xFF)


SELFTEST = {  # kind -> the check that must catch it (the harness's own test)
    "ok": [], "hang": ["hang"], "segv": ["crash"], "raise": ["exit70", "traceback"], "exit70": ["exit70"],
    "exit9": ["wrong_exit"], "write_input": ["inputs_modified"], "replace_input": ["inputs_modified"],
    "tmp": ["partial_outputs"], "half": ["partial_outputs"], "leak": ["leak"], "leak_file": ["leak"],
    "stderr": ["bad_stderr"], "memory": ["over_memory"],
}


def selftest_cases() -> list[Case]:
    """One case per kind of misbehaviour, each to be caught by exactly its check (see SELFTEST)."""
    out = []
    for kind in SELFTEST:
        c = Case(name=f"selftest_{kind}", cls="selftest", argv=["__selftest__", kind, "-o", "out.ply"],
                 files={"in.txt": b"input\n"}, allowed=[0, 3], timeout=20.0 if kind == "memory" else 3.0,
                 names=["in.txt"], stderr_rule="one_line", groups=[["out.ply", "out.report.json"]])
        out.append(c.finalize())
    return out


def _selftest_behaviour(kind: str) -> int:
    if kind == "hang":
        time.sleep(3600)
    elif kind == "segv":
        os.kill(os.getpid(), signal.SIGSEGV)
    elif kind == "raise":
        raise RuntimeError("selftest")
    elif kind == "exit70":
        return 70
    elif kind == "exit9":
        return 9
    elif kind == "write_input":
        with open("in.txt", "ab") as fh:
            fh.write(b"x")
    elif kind == "replace_input":
        Path("new").write_bytes(b"input\n")
        os.replace("new", "in.txt")
    elif kind == "tmp":
        Path(".out.ply.abc.tmp").write_bytes(b"")
    elif kind == "half":
        Path("out.ply").write_bytes(b"")
    elif kind == "leak":
        print("the key is", SECRET)
    elif kind == "leak_file":
        Path("summary.csv").write_text(SECRET)
    elif kind == "stderr":
        print("recon: error: something\nand a second line", file=sys.stderr)
        return 3
    elif kind == "memory":
        block = bytearray(400 * 2**20)
        block[:: 4096] = b"x" * len(block[:: 4096])
    return 0


def _kill_strays() -> int:
    """Kill and reap every remaining descendant (orphans re-parented to us as subreaper)."""
    n = 0
    try:
        import psutil

        kids = psutil.Process().children(recursive=True)
    except Exception:
        kids = []
    for k in kids:
        try:
            k.kill()
            n += 1
        except Exception:
            pass
    while True:
        try:
            pid, _ = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            if not kids:
                break
            time.sleep(0.01)
            kids = [k for k in kids if _alive(k)]
            continue
    return n


def _alive(proc) -> bool:
    try:
        return proc.is_running() and proc.status() != "zombie"
    except Exception:
        return False


def _run_once(case: Case, run_dir: Path, tag: str, n_parallel: int, as_limit: int | None, timeout: float) -> list[dict]:
    sys.stdout.flush()
    sys.stderr.flush()
    procs = []
    for j in range(n_parallel):
        out_p = run_dir.parent / f"{run_dir.name}.{tag}{j}.stdout"
        err_p = run_dir.parent / f"{run_dir.name}.{tag}{j}.stderr"
        ready_r, ready_w = os.pipe() if case.signal else (None, None)
        pid = os.fork()
        if pid == 0:
            if ready_r is not None:
                os.close(ready_r)
            _child(case, run_dir, out_p, err_p, as_limit, ready_w)
        if ready_w is not None:
            os.close(ready_w)
            os.set_blocking(ready_r, False)
        procs.append({"pid": pid, "stdout": out_p, "stderr": err_p, "status": None, "rusage": None, "hang": False,
                      "io_wait": False, "ready": ready_r})
    start = time.monotonic()
    sent = False
    ready_at = None
    while any(p["status"] is None for p in procs):
        now = time.monotonic() - start
        if case.signal and ready_at is None:
            try:
                if os.read(procs[0]["ready"], 1):
                    ready_at = now
            except BlockingIOError:
                pass
        for p in procs:
            if p["status"] is not None:
                continue
            pid, status, ru = os.wait4(p["pid"], os.WNOHANG)
            if pid:
                p["status"], p["rusage"], p["wall"] = status, ru, now
        if case.signal and not sent and ready_at is not None and _signal_due(case.signal, run_dir, now - ready_at):
            sent = True
            for p in procs:
                if p["status"] is None:
                    try:
                        os.killpg(p["pid"], case.signal["sig"])
                    except ProcessLookupError:
                        pass
        if now > timeout:
            for p in procs:
                if p["status"] is None and now < timeout + IO_WAIT_GRACE_S and _waiting_on_disk(p["pid"]):
                    # blocked in the kernel on the disk (an fsync behind a busy machine's writeback), not
                    # looping or deadlocked in recon: give it time, and note that it waited
                    p["io_wait"] = True
                    continue
                if p["status"] is None:
                    p["hang"] = True
                    try:  # where it hangs: faulthandler's dump into its stderr, then the kill
                        os.kill(p["pid"], signal.SIGUSR1)
                        time.sleep(0.5)
                    except ProcessLookupError:
                        pass
                    try:
                        os.killpg(p["pid"], signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    _, p["status"], p["rusage"] = os.wait4(p["pid"], 0)
                    p["wall"] = time.monotonic() - start
        time.sleep(0.005 if now < 1 else 0.02)
    for p in procs:
        if p["ready"] is not None:
            os.close(p["ready"])
        try:
            os.killpg(p["pid"], signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    strays = _kill_strays()
    for p in procs:
        p["strays"] = strays
    return procs


def _signal_due(spec: dict, run_dir: Path, since_ready: float) -> bool:
    """When the case's signal goes: after ``delay`` s, or as soon as a ``*.tmp`` file shows in the
    case folder (``"when": "tmp"``: during the write), or the mesh ``"file"`` has changed
    (``"when": "renamed"``: between the mesh's rename and the report's), at the latest ``delay``."""
    when = spec.get("when")
    if when == "tmp":
        try:
            if any(e.name.endswith(".tmp") for e in os.scandir(run_dir)):
                return True
        except OSError:
            pass
    elif when == "renamed":
        try:
            if os.stat(run_dir / spec["file"]).st_ino != spec["_ino"]:
                return True
        except (OSError, KeyError):
            pass
    return since_ready >= spec["delay"]


IO_WAIT_GRACE_S = 120.0  # the most a run blocked on the disk at its timeout is given beyond it


def _waiting_on_disk(pgid: int) -> bool:
    """Whether a process of group ``pgid`` is in uninterruptible disk sleep (state D in /proc)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rfind(")") + 2:].split()  # after "pid (comm) ": state ppid pgrp ...
        if len(fields) > 2 and fields[0] == "D" and fields[2] == str(pgid):
            return True
    return False


def _hang_site(err: str) -> str:
    """'hung in FILE:LINE (function)': the innermost recon frame of faulthandler's dump, else the innermost."""
    frames = re.findall(r'File "([^"]+)", line (\d+) in (\S+)', err)
    if not frames:
        return "hung (no stack)"
    mine = [f for f in frames if str(ROOT) in f[0] and "tests/hostile" not in f[0]] or frames
    f = mine[0]
    return f"hung in {os.path.relpath(f[0], ROOT) if str(ROOT) in f[0] else f[0]}:{f[1]} ({f[2]})"


def _run_all(case: Case, run_dir: Path, as_limit, timeout: float) -> list[dict]:
    results = []
    for r in range(case.repeat):
        results += _run_once(case, run_dir, f"r{r}p", case.parallel, as_limit if case.mode == "fork" else None, timeout)
    return results


def _compile_once(case: Case, work: Path, as_limit, limit_s: float = 900.0) -> float:
    scratch = work / (case.name + ".compile")
    materialize(case, scratch)
    t0 = time.monotonic()
    _run_once(case, scratch, "c", 1, as_limit, limit_s)
    _force_rmtree(scratch)
    for f in work.glob(case.name + ".compile.*"):
        f.unlink()
    return round(time.monotonic() - t0, 1)


def _read(path: Path, limit: int = 1 << 20) -> str:
    try:
        with open(path, "rb") as fh:
            return fh.read(limit).decode("utf-8", "replace")
    except OSError:
        return ""


def _materialize_and_fingerprint(case: Case, run_dir: Path) -> tuple[dict, dict, dict]:
    """Write the case's files, and note what the run must not change (inputs) or change wholly (groups)."""
    materialize(case, run_dir)
    before_inputs = {rel: _fingerprint(run_dir / rel) for rel in case.inputs}
    before_mutable = {rel: _fingerprint(run_dir / rel) for rel in case.mutable}
    before_tree = _tree_state(run_dir)
    if case.signal and case.signal.get("when") == "renamed":
        target = run_dir / case.signal["file"]
        case.signal["_ino"] = os.stat(target).st_ino if target.exists() else None
    return before_inputs, before_mutable, before_tree


def run_case(case: Case, work: Path, *, as_limit: int | None = None, memory_limit_mib: float = 2048,
             timeout_scale: float = 1.0) -> dict:
    run_dir = work / case.name
    before_inputs, before_mutable, before_tree = _materialize_and_fingerprint(case, run_dir)
    results = _run_all(case, run_dir, as_limit, case.timeout * timeout_scale)
    compile_s = None
    if any(p["hang"] and "numba/core/compiler" in _read(p["stderr"]) for p in results):
        # not a hang of recon's: numba compiling a kernel specialisation the on-disk cache lacks
        # (minutes on a busy machine); let it finish once, so that the cache has it, and run again
        compile_s = _compile_once(case, work, as_limit)
        # fresh files have fresh inodes: fingerprint them again (else every input reads as replaced)
        before_inputs, before_mutable, before_tree = _materialize_and_fingerprint(case, run_dir)
        results = _run_all(case, run_dir, as_limit, case.timeout * timeout_scale)
    baseline = 0.0  # a forked child's ru_maxrss counts what it touches, not the parent's pages: use it as is
    res = {"name": case.name, "cls": case.cls, "argv": case.argv, "allowed": case.allowed, "runs": [],
           "failures": [], "numba_compile_s": compile_s}
    fails = res["failures"]
    stdout_all, stderr_all = "", ""
    for p in results:
        st = p["status"]
        code = os.waitstatus_to_exitcode(st)
        out, err = _read(p["stdout"]), _read(p["stderr"])
        stdout_all += out
        stderr_all += err
        peak = p["rusage"].ru_maxrss / 1024 if p["rusage"] else 0.0
        res["runs"].append({"exit": code, "hang": p["hang"], "io_wait_past_timeout": p["io_wait"],
                            "wall_s": round(p.get("wall", 0.0), 3),
                            "peak_rss_mib": round(peak, 1), "strays_killed": p["strays"],
                            "stderr_first": (_hang_site(err) if p["hang"] else
                                             next((ln for ln in err.splitlines() if ln.strip()), ""))[:300]})
        sent = case.signal["sig"] if case.signal else None
        if p["hang"]:
            fails.append("hang")
        elif code < 0 and -code != sent:
            fails.append("crash")
        elif code == 70:
            fails.append("exit70")
        elif code not in case.allowed:
            fails.append("wrong_exit")
        if "Traceback (most recent call last)" in err or "Traceback (most recent call last)" in out:
            fails.append("traceback")
        if peak - baseline > memory_limit_mib:
            fails.append("over_memory")
        if not p["hang"]:
            _check_stderr(case, code, err, fails)
            if case.must_mention and case.stdout == "file":
                if any(m not in out for m in case.must_mention):
                    fails.append("unreported")
    # inputs sacred
    modified = []
    for rel, fp in before_inputs.items():
        now = _fingerprint(run_dir / rel)
        if now != fp:
            modified.append(rel)
    if modified:
        fails.append("inputs_modified")
        res["inputs_modified"] = modified
    # partial outputs
    tmp = [os.path.relpath(os.path.join(d, f), run_dir) for d, _, fs in os.walk(run_dir) for f in fs
           if f.endswith(".tmp")]
    partial = list(tmp)
    for group in case.groups:
        present = [g for g in group if os.path.lexists(run_dir / g)]
        if 0 < len(present) < len(group):
            partial.append("half set: " + ", ".join(present))
        changed = [g for g in group if g in before_mutable and _fingerprint(run_dir / g) != before_mutable[g]]
        if changed and len(present) == len(group) and len(changed) < len([g for g in group if g in before_mutable]):
            partial.append("old and new mixed: changed " + ", ".join(changed))
    if partial:
        fails.append("partial_outputs")
        res["partial"] = partial
    # secrets: nothing the run printed or wrote
    if SECRET in stdout_all or SECRET in stderr_all:
        fails.append("leak")
        res["leak"] = "stdout/stderr"
    else:
        after_tree = _tree_state(run_dir)
        for rel, stt in after_tree.items():
            if before_tree.get(rel) == stt or stt[1] > 64 * 2**20:
                continue
            try:
                if SECRET.encode() in (run_dir / rel).read_bytes():
                    fails.append("leak")
                    res["leak"] = rel
                    break
            except OSError:
                pass
    if case.must_exist and not any(r["hang"] for r in results):
        if any(not os.path.lexists(run_dir / m) for m in case.must_exist):
            fails.append("unreported")
            res["missing"] = [m for m in case.must_exist if not os.path.lexists(run_dir / m)]
    if case.summaries:
        bad = _injections(run_dir / case.summaries)
        if bad:
            fails.append("injection")
            res["injection"] = bad
    if case.min_mesh_vertices and any(r["exit"] == 0 for r in res["runs"]):
        nv = _ply_vertex_count(run_dir / case.groups[0][0]) if case.groups else None
        if nv is not None and nv < case.min_mesh_vertices:
            res["mesh_vertices"] = nv
            if not case.expect_text or not _mentions(case, run_dir, stdout_all):
                fails.append("unreported")
    # a note where one is due
    elif case.expect_text and any(r["exit"] == 0 for r in res["runs"]) and not _mentions(case, run_dir, stdout_all):
        fails.append("unreported")
    res["failures"] = sorted(set(fails))
    res["exit"] = res["runs"][-1]["exit"] if res["runs"] else None
    res["stderr_first"] = res["runs"][-1]["stderr_first"] if res["runs"] else ""
    res["peak_rss_mib"] = max((r["peak_rss_mib"] for r in res["runs"]), default=0.0)
    res["wall_s"] = round(sum(r["wall_s"] for r in res["runs"]), 3)
    for p in results:
        for k in ("stdout", "stderr"):
            try:
                shutil.move(str(p[k]), str(run_dir / f".harness.{Path(p[k]).name.split('.', 1)[1]}"))
            except OSError:
                pass
    return res


def _injections(outdir: Path) -> list[str]:
    """Spreadsheet formulas in summary.csv cells, unescaped markup from file names in index.html."""
    import csv

    bad = []
    csv_path = outdir / "summary.csv"
    if csv_path.exists():
        with open(csv_path, newline="", errors="replace") as fh:
            for row in csv.reader(fh):
                bad += [f"summary.csv cell {c[:40]!r}" for c in row if c[:1] in ("=", "+", "-", "@", "\t", "\r")
                        and not re.fullmatch(r"[-+]?[0-9.eE+-]+", c)]
    html = outdir / "index.html"
    if html.exists() and "<img src=x onerror" in html.read_text(errors="replace"):
        bad.append("index.html: unescaped <img> from a file name")
    return bad


def _ply_vertex_count(path: Path) -> int | None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return None
    m = re.search(rb"element vertex (\d+)", head)
    return int(m.group(1)) if m else None


def _mentions(case: Case, run_dir: Path, stdout: str) -> bool:
    """stdout or a report names one of ``expect_text`` as a note (a word of a warning, not a key)."""
    text = stdout
    for rep in run_dir.rglob("*.report.json"):
        try:
            notes = json.loads(rep.read_text(errors="replace")).get("notes", [])
        except (OSError, ValueError, AttributeError):
            notes = []
        text += " ".join(map(str, notes)) if isinstance(notes, list) else str(notes)
    return any(re.search(t, text, re.IGNORECASE) for t in case.expect_text)


def _check_stderr(case: Case, code: int, err: str, fails: list) -> None:
    rule = case.stderr_rule
    if not rule or code not in (3, 4, 5, 6):  # the documented failures (70 is counted as exit70)
        return
    lines = [ln for ln in err.splitlines() if ln.strip()]
    # the file, or (a refusal about an argument) the option it is about
    named = (not case.names or code == 5) or any(any(n in ln for n in case.names) or
                                                 re.search(r"--[a-z]|\bresolution\b|voxel.size|max_memory", ln)
                                                 for ln in lines)
    if rule == "one_line":
        ok = len(lines) == 1 and lines[0].startswith("recon: ") and named
    else:
        ok = bool(lines) and all(ln.startswith("recon: ") for ln in lines) and named
    if not ok:
        fails.append("bad_stderr")


# ------------------------------------------------------------------------------------ the corpus


def _subreaper() -> None:
    try:  # orphaned grandchildren (batch / sweep workers) come back to us
        ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER
    except Exception:
        pass


def _run_sequential(cases, work, as_limit, memory_limit_mib, timeout_scale, progress, offset=0, total=None):
    results = []
    for i, case in enumerate(cases):
        r = run_case(case, work, as_limit=as_limit, memory_limit_mib=memory_limit_mib, timeout_scale=timeout_scale)
        results.append(r)
        if progress:
            progress(offset + i, total or len(cases), r)
        if not r["failures"]:
            _force_rmtree(work / case.name)
    return results


def run_cases(cases: list[Case], out_dir: Path, *, memory_limit_mib: float = 2048, timeout_scale: float = 1.0,
              progress=None, as_extra_gib: float = 4.0, jobs: int = 1) -> dict:
    """Run ``cases`` (``jobs`` shards at once, each a forked copy of this prepared parent)."""
    info = prepare_parent()
    work = Path(tempfile.mkdtemp(prefix="recon-hostile-"))
    os.chmod(work, 0o755)
    as_limit = int(info.get("vm_kib", 0) * 1024 + as_extra_gib * 2**30) if info.get("vm_kib") else None
    results = []
    t0 = time.monotonic()
    try:
        if jobs <= 1:
            results = _run_sequential(cases, work, as_limit, memory_limit_mib, timeout_scale, progress)
        else:
            # heavy cases (batch, sweep, long timeouts) dealt round-robin first, so shards finish together
            order = sorted(range(len(cases)), key=lambda i: -cases[i].timeout)
            shards = [order[k::jobs] for k in range(jobs)]
            pids = []
            sys.stdout.flush()
            for k, idx in enumerate(shards):
                pid = os.fork()
                if pid == 0:
                    code = 0
                    try:
                        _subreaper()
                        res = _run_sequential([cases[i] for i in idx], work, as_limit, memory_limit_mib,
                                              timeout_scale, progress, offset=k * 10**6, total=len(cases))
                        (work / f"shard{k}.json").write_text(json.dumps(res))
                    except BaseException:
                        traceback.print_exc()
                        code = 1
                    sys.stdout.flush()
                    os._exit(code)
                pids.append(pid)
            for pid in pids:
                os.waitpid(pid, 0)
            by_index = {}
            for k, idx in enumerate(shards):
                f = work / f"shard{k}.json"
                if not f.exists():
                    raise RuntimeError(f"harness shard {k} wrote no results")
                for i, r in zip(idx, json.loads(f.read_text())):
                    by_index[i] = r
            results = [by_index[i] for i in range(len(cases))]
    finally:
        if out_dir is not None:
            runs = Path(out_dir) / "runs"
            runs.mkdir(parents=True, exist_ok=True)
            for r in results:  # keep what the failing runs left, for reading
                src = work / r["name"]
                if r["failures"] and src.exists():
                    dst = runs / r["name"]
                    _force_rmtree(dst) if dst.exists() else None
                    try:
                        shutil.copytree(src, dst, symlinks=True,
                                        ignore=lambda d, names: [n for n in names if _special(os.path.join(d, n))])
                    except (OSError, shutil.Error):
                        pass
        _force_rmtree(work)
    return summarize(results, time.monotonic() - t0, info)


def _special(path: str) -> bool:
    try:
        st = os.lstat(path)
    except OSError:
        return True
    return not (stat.S_ISREG(st.st_mode) or stat.S_ISDIR(st.st_mode) or stat.S_ISLNK(st.st_mode)) or st.st_size > 64 * 2**20


def summarize(results: list[dict], seconds: float, info: dict | None = None) -> dict:
    by_class: dict = {}
    totals = {k: 0 for k in ("cases", "failed", *CHECKS)}
    for r in results:
        c = by_class.setdefault(r["cls"], {k: 0 for k in ("cases", "failed", *CHECKS)})
        for d in (c, totals):
            d["cases"] += 1
            d["failed"] += bool(r["failures"])
            for f in r["failures"]:
                d[f] += 1
    totals["max_peak_rss_mib"] = max((r["peak_rss_mib"] for r in results), default=0.0)
    totals["max_case_wall_s"] = max((r["wall_s"] for r in results), default=0.0)
    totals["seconds"] = round(seconds, 1)
    return {"totals": totals, "by_class": by_class, "cases": results,
            "parent": {k: v for k, v in (info or {}).items() if k != "done"}}


def format_table(summary: dict) -> str:
    cols = ("cases", "failed", *CHECKS)
    short = {"traceback": "tb", "exit70": "e70", "crash": "crash", "hang": "hang", "wrong_exit": "exit",
             "inputs_modified": "inmod", "partial_outputs": "part", "leak": "leak", "bad_stderr": "stderr",
             "unreported": "unrep", "over_memory": "mem", "cases": "cases", "failed": "failed", "injection": "inject"}
    rows = sorted(summary["by_class"].items())
    w = max([len("class")] + [len(k) for k, _ in rows] + [5])
    head = "class".ljust(w) + "".join(short[c].rjust(7) for c in cols)
    lines = [head, "-" * len(head)]
    for k, d in rows:
        lines.append(k.ljust(w) + "".join(str(d[c]).rjust(7) for c in cols))
    t = summary["totals"]
    lines.append("-" * len(head))
    lines.append("TOTAL".ljust(w) + "".join(str(t[c]).rjust(7) for c in cols))
    lines.append(f"max peak RSS {t['max_peak_rss_mib']:.0f} MiB (parent {summary['parent'].get('baseline_mib', 0):.0f} MiB), "
                 f"slowest case {t['max_case_wall_s']:.1f} s, {t['seconds']:.0f} s in all")
    return "\n".join(lines)


def format_failures(summary: dict, limit: int = 400) -> str:
    out = []
    for r in summary["cases"]:
        if r["failures"]:
            extra = ""
            for k in ("inputs_modified", "partial", "leak", "missing", "injection"):
                if k in r:
                    extra += f" {k}={r[k]}"
            out.append(f"{r['name']} [{r['cls']}] exit {r['exit']} (allowed {r['allowed']}): {','.join(r['failures'])}"
                       f"{extra} | {r['stderr_first'][:160]}")
    return "\n".join(out[:limit])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Run recon's hostile corpus (issue 16) and write DIR/summary.json.")
    ap.add_argument("--out", required=True, metavar="DIR")
    ap.add_argument("--only", metavar="REGEX", help="run the cases whose name or class matches")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fuzz-per-format", type=int, default=4)
    ap.add_argument("--memory-limit-mib", type=float, default=2048)
    ap.add_argument("--timeout-scale", type=float, default=1.0, help="multiply every case's timeout (slow machines)")
    ap.add_argument("--selftest", action="store_true",
                    help="run the harness's own cases instead (each misbehaviour caught by its check)")
    ap.add_argument("--jobs", type=int, default=1, help="cases at once (shards of forked runners; default 1)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = selftest_cases() if a.selftest else build_cases(a.seed, a.fuzz_per_format)
    if a.selftest:
        a.memory_limit_mib = min(a.memory_limit_mib, 400)
    if a.only:
        rx = re.compile(a.only)
        cases = [c for c in cases if rx.search(c.name) or rx.search(c.cls)]
    write_corpus(out / "corpus", cases)

    def progress(i, n, r):
        if not a.quiet:
            mark = "FAIL " + ",".join(r["failures"]) if r["failures"] else "ok"
            shard, j = divmod(i, 10**6)
            where = f"{j + 1}/{n}" if not shard and a.jobs <= 1 else f"shard {shard} #{j + 1} of {n}"
            print(f"[{where}] {r['name']}: exit {r['exit']} {r['wall_s']:.2f}s {mark}", flush=True)

    summary = run_cases(cases, out, memory_limit_mib=a.memory_limit_mib, timeout_scale=a.timeout_scale,
                        progress=progress, jobs=a.jobs)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(format_table(summary))
    if summary["totals"]["failed"]:
        print("\nfailing cases:\n" + format_failures(summary))
    return 1 if summary["totals"]["failed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
