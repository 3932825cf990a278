"""The clean run of bench/bench_mutation.py, under coverage: which tests execute each line of
the group's sources (each test in a coverage context of its own, its pytest node id), the
order the tests ran in and how long each took, written as JSON:

    python bench/mutation_coverage.py OUT.json SOURCE... -- PYTEST_ARGS...

Lines run while no test runs (at import, in collection) have the empty context. Exits with
pytest's exit code.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import coverage
import pytest


class _PerTest:
    """A pytest plugin: each test in its own coverage context, timed."""

    def __init__(self, cov: coverage.Coverage):
        self.cov = cov
        self.order: list[str] = []
        self.seconds: dict[str, float] = {}

    @pytest.hookimpl(wrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.cov.switch_context(item.nodeid)
        t = time.perf_counter()
        try:
            return (yield)
        finally:
            self.seconds[item.nodeid] = time.perf_counter() - t
            self.order.append(item.nodeid)
            self.cov.switch_context("")


def main() -> int:
    out, rest = sys.argv[1], sys.argv[2:]
    split = rest.index("--")
    sources, args = rest[:split], rest[split + 1:]
    paths = {s: str(Path(s).resolve()) for s in sources}
    cov = coverage.Coverage(data_file=None, include=list(paths.values()))
    plugin = _PerTest(cov)
    cov.start()
    try:
        code = int(pytest.main(args, plugins=[plugin]))
    finally:
        cov.stop()
    data = cov.get_data()
    lines = {s: {str(n): sorted(c) for n, c in data.contexts_by_lineno(p).items()} for s, p in paths.items()}
    Path(out).write_text(json.dumps(dict(code=code, order=plugin.order, seconds=plugin.seconds, lines=lines)))
    return code


if __name__ == "__main__":
    sys.exit(main())
