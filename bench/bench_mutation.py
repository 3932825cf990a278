"""Mutation testing (cosmic-ray) of the decoders, the models and the kernels: how many small
code changes (mutants) the selected tests notice.

    .venv/bin/pip install -e '.[mutation]'
    .venv/bin/python bench/bench_mutation.py --group decoders [--jobs 2] [--sample N] [--minutes M]
    .venv/bin/python bench/bench_mutation.py --group decoders --run-dir D --resume --rerun-survivors

Per group: its source files, and the test files that should kill its mutants (the ICD-derived
decoder tests, the model tests, the kernel tests). Each mutant is one cosmic-ray mutation of
one source file; tests run on it (``pytest -x``, fail fast, in a fork of a worker that has
the third-party modules imported) and

- killed: a test failed; timeout: the tests ran past the limit (4 x the clean run, at least
  60 s); both count as killed;
- survived: every test passed; a survivor judged equivalent (it cannot change behaviour)
  is listed in bench/mutation_equivalent.txt with its reason, and is not counted;
- incompetent: the mutant could not be run (cosmic-ray's own error).

kill rate = (killed + timeout) / (mutants - equivalent - incompetent); the target is 0.90.

Which tests: the clean run is under coverage (bench/mutation_coverage.py), which records the
tests that execute each statement. A mutant first runs only the tests that execute its
statement, the files whose selected tests are quickest first; one that survives them runs
the whole group's tests again, so that only the full set decides a survivor (a test can
depend on a line another test's fixture ran). A statement executed at import, or by no
test, runs the whole set at once.

The numba kernels run as Python (NUMBA_DISABLE_JIT=1): a compile per mutant would take
minutes, and numba's decorators are then the identity, so removing one is not a mutant.
Each worker mutates its own copy of the tree (cosmic-ray edits the file in place), under a
run directory of its own, with NUMBA_CACHE_DIR there: gateway/kernel_cache.py prunes the
other source keys' caches in its base directory, and a mutated source is another key, so
the tree's own cache (``__pycache__/numba-*``, the vehicle's /var/lib/kambara) is never
touched.

Operators: cosmic-ray's core set, with each binary operator replaced by its nearest
counterpart only (+ by -, * by /, & by |, ...), each comparison by its boundary and its
negation (< by <= and >=), a number by number + 1, and the unary operators deleted rather
than swapped; the full
set gives ~12 mutants per arithmetic operator, nearly all killed by the same test as the
nearest one. Module-level statements (array layouts, codes, signatures) are not mutated
for groups that declare them layout-only (``module_level=False``): a renumbered layout
constant is either a crash at import or the same program.

Results stay in ``<run dir>/<group>.sqlite`` (a cosmic-ray session: ``cr-report`` reads it);
``--resume`` continues a session, running only what has no result yet.
"""
from __future__ import annotations

import argparse
import ast
import concurrent.futures as cf
import contextlib
import dataclasses
import glob
import hashlib
import importlib
import json
import multiprocessing
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EQUIVALENT_FILE = REPO / "bench" / "mutation_equivalent.txt"
TARGET = 0.90


@dataclasses.dataclass(frozen=True)
class Group:
    sources: tuple[str, ...]     # repository paths or globs of the files to mutate
    tests: tuple[str, ...]       # pytest paths (node ids allowed) that should kill the mutants
    module_level: bool = True    # mutate module-level statements too


GROUPS = {
    "decoders": Group(
        sources=("drivers/can_kernel.py", "drivers/capture_kernel.py"),
        tests=("tests/test_can_decoder_icd.py", "tests/test_capture_reader.py", "tests/test_drivers_can.py"),
        module_level=False),
    "models": Group(
        # the one implementation of the models (ekf/kernels/models.py, quaternion.py) and the
        # Python API that packs their parameters and calls them
        sources=("ekf/kernels/models.py", "ekf/kernels/quaternion.py", "ekf/sensors.py", "ekf/dynamics.py",
                 "ekf/quat.py"),
        tests=("tests/test_models_sensors.py", "tests/test_models_dynamics.py", "tests/test_models_quat.py",
               "tests/test_ekf_kernels.py", "tests/test_ekf_whole_jacobians.py")),
    "kernels": Group(
        sources=("ekf/kernels/propagation.py", "ekf/kernels/updates.py", "ekf/kernels/censored_depth.py",
                 "ekf/kernels/outputs.py", "ekf/kernels/sparse.py"),
        tests=("tests/test_ekf_kernels.py", "tests/test_ekf_kernel_rows.py", "tests/test_ekf_whole_jacobians.py",
               "tests/test_models_sensors.py::test_gauge_posterior_is_the_censored_likelihood_times_the_prior",
               "tests/test_models_sensors.py::test_gauge_posterior_far_below_is_the_ordinary_update",
               "tests/test_models_sensors.py::test_log_ndtr_matches_scipy_into_the_far_tail", "tests/test_ekf_layout.py"),
        module_level=False),
}

# Which replacements of each operator are tried (cosmic-ray names).
_BINARY = {"Add": ("Sub",), "Sub": ("Add",), "Mul": ("Div",), "Div": ("Mul",), "FloorDiv": ("Div",),
           "Mod": ("FloorDiv",), "Pow": ("Mul",), "LShift": ("RShift",), "RShift": ("LShift",),
           "BitAnd": ("BitOr",), "BitOr": ("BitAnd",), "BitXor": ("BitOr",), "MatMul": ("Mul",)}
_COMPARISON = {"Lt": ("LtE", "GtE"), "LtE": ("Lt", "Gt"), "Gt": ("GtE", "LtE"), "GtE": ("Gt", "Lt"),
               "Eq": ("NotEq",), "NotEq": ("Eq",), "Is": ("IsNot",), "IsNot": ("Is",), "In": ("NotIn",),
               "NotIn": ("In",)}
_NUMBA_DECORATOR = re.compile(r"\s*@(njit|jit|_jit|_entry|numba\.)")


def kept_operator(name: str) -> bool:
    """Whether an operator (cosmic-ray's name) is in the bench's set."""
    op = name.removeprefix("core/")
    m = re.fullmatch(r"ReplaceBinaryOperator_(\w+?)_(\w+)", op)
    if m:
        return m.group(2) in _BINARY.get(m.group(1), ())
    m = re.fullmatch(r"ReplaceComparisonOperator_(\w+?)_(\w+)", op)
    if m:
        return m.group(2) in _COMPARISON.get(m.group(1), ())
    if op.startswith("ReplaceUnaryOperator_"):
        return op.startswith("ReplaceUnaryOperator_Delete_")
    return True


def group_sources(group: Group, root: Path = REPO) -> list[str]:
    out = []
    for pattern in group.sources:
        out += sorted(str(Path(p).relative_to(root)) for p in glob.glob(str(root / pattern)))
    return list(dict.fromkeys(out))


def load_equivalent(path: Path = EQUIVALENT_FILE) -> dict[tuple[str, ...], str]:
    """(file, operator, source line[, mutated line]) -> reason, from the equivalence list:
    ``file | operator | source line | [mutated line |] reason`` a line (stripped), # comments.
    Without the mutated line an entry covers every mutant of that operator on that line; the
    file as ``path:function`` covers that function's lines only (a line repeated elsewhere)."""
    out = {}
    if not path.exists():
        return out
    for ln in path.read_text().splitlines():
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        parts = [p.strip() for p in ln.split(" | ")]
        if len(parts) not in (4, 5):
            raise ValueError(f"{path}: expected 'file | operator | source line | [mutated line |] reason': {ln!r}")
        out[tuple(parts[:-1])] = parts[-1]
    return out


# ------------------------------------------------------------------ the run

def _copy_tree(dst: Path) -> None:
    """The working tree as it is (tracked and new files, not the ignored ones), and ../shared
    beside it as the tests expect."""
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           check=True, capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = REPO / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)
    shared = REPO.parent / "shared"
    if shared.exists() and not (dst.parent / "shared").exists():
        (dst.parent / "shared").symlink_to(shared.resolve())


def _test_env(tree: Path, cache: Path) -> dict:
    env = dict(os.environ)
    env.update(PYTHONPATH=str(tree), NUMBA_DISABLE_JIT="1", NUMBA_CACHE_DIR=str(cache),
               PYTHONDONTWRITEBYTECODE="1")
    return env


# Third-party modules a worker imports once; each mutant's test run is a fork of the worker,
# which imports the project (mutated) afresh. No project module is imported before the fork.
_PRELOAD = ("numpy", "scipy", "scipy.linalg", "numba", "can", "cantools", "serial", "pytest", "hypothesis",
            "filterpy.kalman")


def _worker_init(trees, cache: str) -> None:
    tree = Path(trees.get())
    os.chdir(tree)
    os.environ.update(_test_env(tree, Path(cache)))   # NUMBA_DISABLE_JIT before numba is imported
    sys.path.insert(0, str(tree))
    sys.dont_write_bytecode = True   # a mutant of the same size in the same second: no stale .pyc
    for name in _PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            pass


def _pytest_forked(args: list[str], timeout: float) -> int | None:
    """pytest.main(args) in a fork of this worker: its exit code, None on a timeout."""
    pid = os.fork()
    if pid == 0:  # the child: quiet, its own process group, then the tests
        code = 3
        try:
            os.setpgid(0, 0)
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.dup2(null, 2)
            import pytest
            code = int(pytest.main(args))
        finally:
            os._exit(code)
    deadline = time.monotonic() + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return os.waitstatus_to_exitcode(status)
        if time.monotonic() > deadline:
            try:
                os.killpg(pid, signal.SIGKILL)
            except OSError:
                os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return None
        time.sleep(0.02)


def _work(job_id: str, mutations, selected: list[str], args: list[str], timeout: float):
    """Apply the mutation (cosmic-ray), run the selected tests, and the whole set if the mutant
    survives those (or when none is selected); put the source back."""
    from cosmic_ray.mutating import _make_diff, use_mutation
    from cosmic_ray.plugins import get_operator
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult
    t = time.monotonic()
    try:
        with contextlib.ExitStack() as stack:
            diff = []
            for m in mutations:
                op = get_operator(m.operator_name)(**(m.operator_args or {}))
                before, after = stack.enter_context(use_mutation(m.module_path, op, m.occurrence))
                if after is None:
                    return job_id, WorkResult(worker_outcome=WorkerOutcome.NO_TEST), time.monotonic() - t
                diff += _make_diff(before, after, m.module_path)
            code = _pytest_forked(selected or args, timeout)
            if selected and code in (0, 4, 5):   # survived the selection (or pytest found no such test)
                code = _pytest_forked(args, timeout)
        result = WorkResult(worker_outcome=WorkerOutcome.NORMAL, diff="\n".join(diff),
                            test_outcome=TestOutcome.SURVIVED if code == 0 else TestOutcome.KILLED,
                            output="timeout" if code is None else f"pytest exit {code}")
    except Exception:
        result = WorkResult(worker_outcome=WorkerOutcome.EXCEPTION, output=traceback.format_exc(),
                            test_outcome=TestOutcome.INCOMPETENT)
    return job_id, result, time.monotonic() - t


def _source_lines(tree: Path, sources: list[str]) -> dict[str, list[str]]:
    return {s: (tree / s).read_text().splitlines() for s in sources}


def _skip_reason(mutation, group: Group, lines: dict[str, list[str]]) -> str | None:
    if not kept_operator(mutation.operator_name):
        return "operator not in the bench's set"
    if mutation.operator_name.endswith("NumberReplacer") and mutation.occurrence % 2:
        return "number - 1 (the bench tries number + 1)"  # cosmic-ray: occurrence 2n is +1, 2n + 1 is -1
    if not group.module_level and mutation.definition_name is None:
        return "module-level declaration"
    if mutation.operator_name.endswith("RemoveDecorator"):
        src = lines[str(mutation.module_path)][mutation.start_pos[0] - 1]
        if _NUMBA_DECORATOR.match(src):
            return "numba decorator (the identity with NUMBA_DISABLE_JIT)"
    return None


class TestSelection:
    """The tests that execute each statement of the sources, from the clean run's coverage
    (bench/mutation_coverage.py), as pytest arguments for a mutant."""

    def __init__(self, coverage_json: dict, tree: Path, sources: list[str]):
        self.lines = coverage_json["lines"]
        self.rank = {node: i for i, node in enumerate(coverage_json["order"])}
        self.seconds = coverage_json["seconds"]
        self.first_line = {s: _statement_first_lines((tree / s).read_text()) for s in sources}

    def tests_for(self, path: str, line: int) -> list[str]:
        """The node ids that run ``line``'s statement in ``path``, grouped by test file, the
        quickest file first (each in its run order); [] for all (import time, or none)."""
        contexts = self.lines.get(path, {}).get(str(self.first_line[path].get(line, line)), [])
        if not contexts or "" in contexts:
            return []
        files: dict[str, list[str]] = {}
        for node in sorted((c for c in contexts if c in self.rank), key=self.rank.get):
            files.setdefault(node.split("::")[0], []).append(node)
        ordered = sorted(files.values(), key=lambda nodes: sum(self.seconds[n] for n in nodes))
        return [node for nodes in ordered for node in nodes]


def _statement_first_lines(source: str) -> dict[int, int]:
    """Each line of a statement -> the statement's first line (the one coverage records),
    the innermost statement's for a line of a compound one."""
    out = {}
    for node in ast.walk(ast.parse(source)):   # breadth first: inner statements overwrite
        if isinstance(node, ast.stmt):
            for line in range(node.lineno, (node.end_lineno or node.lineno) + 1):
                out[line] = node.lineno
    return out


def run_group(name: str, group: Group, run_dir: Path, jobs: int, sample: int | None, seed: int, resume: bool,
              rerun_survivors: bool = False, minutes: float | None = None) -> dict:
    from cosmic_ray.commands.init import init
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

    sources = group_sources(group)
    if not sources:
        raise SystemExit(f"{name}: none of {group.sources} exists")
    trees = [run_dir / f"w{j}" / REPO.name for j in range(jobs)]
    for tree in trees:   # fresh copies: a run stopped mid-mutant leaves its file mutated
        shutil.rmtree(tree, ignore_errors=True)
        _copy_tree(tree)
    cache = run_dir / "numba-cache"
    tests = [t for t in group.tests if (trees[0] / t.split("::")[0]).exists()]
    base = ["-x", "-q", "-p", "no:cacheprovider", "--timeout", "600"]
    args = base + tests
    # The clean run: the tests must pass on the unmutated tree, as Python (under coverage:
    # the tests of each statement).
    t0 = time.monotonic()
    cover = run_dir / f"{name}.coverage.json"
    clean = subprocess.run([sys.executable, str(REPO / "bench" / "mutation_coverage.py"), str(cover), *sources, "--",
                            *args], cwd=trees[0], env=_test_env(trees[0], cache), capture_output=True, text=True)
    clean_s = time.monotonic() - t0
    if clean.returncode != 0:
        raise SystemExit(f"{name}: the tests fail on the unmutated tree:\n{clean.stdout[-4000:]}{clean.stderr[-2000:]}")
    timeout = max(60.0, 4.0 * clean_s)
    selection = TestSelection(json.loads(cover.read_text()), trees[0], sources)
    print(f"{name}: {', '.join(sources)}; tests {' '.join(tests)}; clean run {clean_s:.1f} s, "
          f"timeout {timeout:.0f} s", flush=True)

    lines = _source_lines(trees[0], sources)   # the copy's (the tree may change meanwhile)
    db_path = run_dir / f"{name}.sqlite"
    key_path = run_dir / f"{name}.sources"
    key = hashlib.sha256("".join(map(str, lines.values())).encode()).hexdigest()
    if resume and db_path.exists() and key_path.exists() and key_path.read_text() != key:
        raise SystemExit(f"{name}: the sources changed since the session began: start a new one (no --resume)")
    key_path.write_text(key)
    if not (resume and db_path.exists()):
        db_path.unlink(missing_ok=True)
        with use_db(str(db_path), WorkDB.Mode.create) as db:
            cwd = os.getcwd()
            os.chdir(trees[0])
            try:
                init([Path(s) for s in sources], db, {})
            finally:
                os.chdir(cwd)
            for item in list(db.pending_work_items):
                reason = _skip_reason(item.mutations[0], group, lines)
                if reason:
                    db.set_result(item.job_id, WorkResult(output=reason, worker_outcome=WorkerOutcome.SKIPPED))
    with use_db(str(db_path), WorkDB.Mode.open) as db:
        pending = list(db.pending_work_items)
        if rerun_survivors:   # only those not judged equivalent, again
            equivalent = load_equivalent()
            pending = [item for item, r in db.completed_work_items if r.test_outcome == TestOutcome.SURVIVED
                       and not _judged_equivalent(item.mutations[0], *_lines_of(item.mutations[0], r, lines), equivalent)]
        # In a random order: a run cut short (--sample, --minutes) is a random sample of the group.
        pending.sort(key=lambda it: it.job_id)
        random.Random(seed).shuffle(pending)
        if sample is not None:
            pending = pending[:sample]
        print(f"{name}: {len(pending)} mutants to run on {jobs} worker(s)", flush=True)
        queue = multiprocessing.Manager().Queue()
        for tree in trees:
            queue.put(str(tree))
        done, t_start = 0, time.monotonic()
        with cf.ProcessPoolExecutor(jobs, initializer=_worker_init, initargs=(queue, str(cache))) as pool:
            futures = []
            for it in pending:
                m = it.mutations[0]
                picked = selection.tests_for(str(m.module_path), m.start_pos[0])
                futures.append(pool.submit(_work, it.job_id, it.mutations, picked and base + picked, args, timeout))
            for fut in cf.as_completed(futures):
                job_id, result, _dt = fut.result()
                db.set_result(job_id, result)
                done += 1
                el = time.monotonic() - t_start
                if done % 25 == 0 or done == len(pending):
                    print(f"  {done}/{len(pending)} in {el:.0f} s ({el / done:.1f} s a mutant)", flush=True)
                if minutes is not None and el > 60 * minutes:
                    print(f"  stopped after {minutes:g} min: {done} of {len(pending)} run (a random sample)")
                    for f in futures:
                        f.cancel()
                    break
        return summarise(name, db, lines)


def _lines_of(mutation, result, lines: dict[str, list[str]]) -> tuple[str, str]:
    """The mutated source line, before and after (stripped)."""
    path = str(mutation.module_path)
    original = lines[path][mutation.start_pos[0] - 1].strip() if path in lines else ""
    mutated = next((d[1:].strip() for d in (result.diff or "").splitlines()
                    if d.startswith("+") and not d.startswith("+++")), "")
    return original, mutated


def _judged_equivalent(mutation, original: str, mutated: str, equivalent: dict) -> bool:
    path = str(mutation.module_path)
    keys = [(p, mutation.operator_name, original) for p in (path, f"{path}:{mutation.definition_name}")]
    return any(k + (mutated,) in equivalent or k in equivalent for k in keys)


def summarise(name: str, db, lines: dict[str, list[str]]) -> dict:
    """The group's counts (and each source file's), its kill rate and its survivors, printed."""
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    equivalent = load_equivalent()
    keys = ("mutants", "killed", "timeout", "survived", "equivalent", "incompetent", "not_run")
    n = dict.fromkeys(keys, 0)
    per_file: dict[str, dict] = {}
    survivors = []

    def count(path: str, outcome: str) -> None:
        f = per_file.setdefault(path, dict.fromkeys(keys, 0))
        for d in (n, f):
            d[outcome] += 1
            if outcome != "not_run":
                d["mutants"] += 1

    for item, result in db.completed_work_items:
        if result.worker_outcome in (WorkerOutcome.SKIPPED, WorkerOutcome.NO_TEST):
            continue
        m = item.mutations[0]
        path, line = str(m.module_path), m.start_pos[0]
        if result.test_outcome == TestOutcome.INCOMPETENT or result.worker_outcome != WorkerOutcome.NORMAL:
            count(path, "incompetent")
        elif result.test_outcome == TestOutcome.KILLED:
            count(path, "timeout" if result.output == "timeout" else "killed")
        else:
            original, mutated = _lines_of(m, result, lines)
            if _judged_equivalent(m, original, mutated, equivalent):
                count(path, "equivalent")
            else:
                count(path, "survived")
                survivors.append((path, line, m.operator_name, original, mutated))
    for item in db.pending_work_items:
        count(str(item.mutations[0].module_path), "not_run")
    for d in (n, *per_file.values()):
        counted = d["mutants"] - d["equivalent"] - d["incompetent"]
        d["kill_rate"] = (d["killed"] + d["timeout"]) / counted if counted else float("nan")
    print(f"\n{name}: mutants {n['mutants']}, killed {n['killed']}, timeout {n['timeout']}, "
          f"survived {n['survived']} (+{n['equivalent']} judged equivalent), incompetent {n['incompetent']}; "
          f"kill rate {n['kill_rate']:.3f} (target {TARGET:.2f})"
          + (f"; {n['not_run']} not run: the rate is a random sample's" if n["not_run"] else ""))
    print(f"  {'file':34s}{'mutants':>8s}{'killed':>8s}{'timeout':>8s}{'survived':>9s}{'equiv':>6s}{'not run':>8s}"
          f"{'kill rate':>10s}")
    for path, f in sorted(per_file.items()):
        print(f"  {path:34s}{f['mutants']:8d}{f['killed']:8d}{f['timeout']:8d}{f['survived']:9d}{f['equivalent']:6d}"
              f"{f['not_run']:8d}{f['kill_rate']:10.3f}")
    for path, line, op, original, mutated in sorted(survivors):
        print(f"  {path}:{line}  {op.removeprefix('core/')}:  {original}  ->  {mutated}")
    n["files"] = per_file
    return n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--group", action="append", choices=sorted(GROUPS), help="group(s) to run (default: all)")
    ap.add_argument("--jobs", type=int, default=2, help="mutants run at once (a tree copy each)")
    ap.add_argument("--sample", "--limit", type=int, help="run a random N of the pending mutants (an estimate)")
    ap.add_argument("--minutes", type=float, help="stop after this long (what ran is a random sample)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--run-dir", type=Path, help="keep the trees and sessions here (default: a temporary one)")
    ap.add_argument("--resume", action="store_true", help="continue the group's session in --run-dir")
    ap.add_argument("--rerun-survivors", action="store_true",
                    help="with --resume: run again only the survivors not judged equivalent (after the tests grew)")
    ap.add_argument("--report", action="store_true", help="only print the sessions in --run-dir")
    a = ap.parse_args()
    run_dir = a.run_dir or Path(tempfile.mkdtemp(prefix="kambara-mutation-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    results = {}
    for name in a.group or sorted(GROUPS):
        if a.report:
            from cosmic_ray.work_db import WorkDB, use_db
            lines = _source_lines(run_dir / "w0" / REPO.name, group_sources(GROUPS[name]))
            with use_db(str(run_dir / f"{name}.sqlite"), WorkDB.Mode.open) as db:
                results[name] = summarise(name, db, lines)
        else:
            results[name] = run_group(name, GROUPS[name], run_dir, a.jobs, a.sample, a.seed, a.resume,
                                      a.rerun_survivors, a.minutes)
    print(f"\n{'group':10s}{'mutants':>9s}{'killed':>8s}{'timeout':>9s}{'survived':>10s}{'equiv':>7s}"
          f"{'kill rate':>11s}")
    for name, n in results.items():
        print(f"{name:10s}{n['mutants']:9d}{n['killed']:8d}{n['timeout']:9d}{n['survived']:10d}"
              f"{n['equivalent']:7d}{n['kill_rate']:11.3f}")
    print(f"(run directory: {run_dir})")
    return 0 if all(n["kill_rate"] >= TARGET for n in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
