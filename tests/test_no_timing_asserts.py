"""No test asserts a wall-clock duration (SPEC §8): machines are shared and noisy, so a time limit in a
unit test fails whenever another job takes a core.  Speed belongs in ``facerig bench``; a test checks the
event or the mechanism instead, and waits for it under a hang guard (tests/waiting.py).

The check reads every test file's syntax tree: a value is *clocked* if it comes from ``time.time()``,
``time.monotonic()``, ``time.perf_counter()`` (and their ``_ns`` forms, under any import alias), from a
clocked name (``elapsed = time.monotonic() - t0``, ``times.append(...)``, ``np.median(times)``) or from a
helper that returns one.  An ``assert`` on a clocked value fails the check, and so does an ``if`` on one
that raises or calls ``pytest.fail``, unless it names a hang guard (an identifier containing
``hang_guard``).  Waiting loops (``while time.monotonic() < deadline``) assert nothing and pass.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
CLOCKS = frozenset({"time", "time_ns", "monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns"})
HANG_GUARD = "hang_guard"
_SCOPES = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
_COLLECT = frozenset({"append", "appendleft", "extend", "insert", "add"})
_REDUCERS = frozenset({"float", "int", "round", "abs", "min", "max", "sum", "sorted", "list", "tuple"})
_NUMERIC_MODULES = frozenset({"np", "numpy", "statistics", "math"})


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return f"{base}.{node.attr}" if base else None
    return None


def _targets(node: ast.AST) -> list[str]:
    """Names bound by an assignment target (tuples unpacked; ``x[i] = ...`` binds ``x``)."""
    if isinstance(node, (ast.Tuple, ast.List)):
        return [n for e in node.elts for n in _targets(e)]
    if isinstance(node, ast.Starred):
        return _targets(node.value)
    if isinstance(node, ast.Subscript):
        return _targets(node.value)
    name = _dotted(node)
    return [name] if name else []


def _own_nodes(scope: ast.AST) -> list[ast.AST]:
    """A scope's nodes: a function's whole body (closures share its names), the module's outside functions."""
    if not isinstance(scope, ast.Module):
        return list(ast.walk(scope))
    out, todo = [], list(ast.iter_child_nodes(scope))
    while todo:
        node = todo.pop()
        if isinstance(node, _SCOPES):
            continue
        out.append(node)
        todo.extend(ast.iter_child_nodes(node))
    return out


def _names_hang_guard(node: ast.AST) -> bool:
    names = (getattr(n, "id", None) or getattr(n, "attr", None) or "" for n in ast.walk(node))
    return any(HANG_GUARD in name.lower() for name in names)


def _fails(body: list[ast.stmt]) -> bool:
    for node in (n for stmt in body for n in ast.walk(stmt)):
        if isinstance(node, ast.Raise):
            return True
        if isinstance(node, ast.Call) and (_dotted(node.func) or "").split(".")[-1] == "fail":
            return True
    return False


def timing_asserts(source: str, filename: str = "<test>") -> list[int]:
    """Line numbers of the assertions on clocked values in ``source`` (a test module's text)."""
    tree = ast.parse(source, filename)
    modules, clock_calls = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            modules.update(a.asname or a.name for a in node.names if a.name == "time")
        elif isinstance(node, ast.ImportFrom) and node.module == "time":
            clock_calls.update(a.asname or a.name for a in node.names if a.name in CLOCKS)

    def clocked(expr: ast.AST, tainted: set[str]) -> bool:
        """Whether ``expr``'s value derives from a clock reading: through arithmetic, comparisons,
        containers and numeric reductions (``float``, ``max``, ``np.median``, ...), not through other calls
        (``Frame(seq, time.time())`` is a frame, not a duration)."""
        if isinstance(expr, ast.Call):
            f, name = expr.func, _dotted(expr.func) or ""
            if isinstance(f, ast.Attribute) and f.attr in CLOCKS and _dotted(f.value) in modules:
                return True
            if name in clock_calls:
                return True
            if isinstance(f, ast.Attribute) and clocked(f.value, tainted):  # times.mean(), elapsed.total()
                return True
            if name in _REDUCERS or name.split(".")[0] in _NUMERIC_MODULES:
                return any(clocked(a, tainted) for a in [*expr.args, *(k.value for k in expr.keywords)])
            return False
        if isinstance(expr, (ast.Name, ast.Attribute)) and _dotted(expr) in tainted:
            return True
        if isinstance(expr, ast.Lambda):
            return False
        return any(clocked(c, tainted) for c in ast.iter_child_nodes(expr))

    scopes = [tree, *(n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))]
    found: set[int] = set()
    known = -1
    while known != len(clock_calls):  # until no more helpers are found to return clocked values
        known = len(clock_calls)
        found.clear()
        for scope in scopes:
            nodes = _own_nodes(scope)
            tainted: set[str] = set()
            size = -1
            while size != len(tainted):
                size = len(tainted)
                for n in nodes:
                    if isinstance(n, ast.Assign):
                        pairs = [(t, n.value) for t in n.targets]
                    elif isinstance(n, (ast.AnnAssign, ast.AugAssign, ast.NamedExpr)) and n.value is not None:
                        pairs = [(n.target, n.value)]
                    elif isinstance(n, (ast.For, ast.comprehension)):
                        pairs = [(n.target, n.iter)]
                    elif (isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
                          and n.func.attr in _COLLECT and n.args):
                        pairs = [(n.func.value, a) for a in n.args]
                    else:
                        continue
                    for target, value in pairs:
                        if clocked(value, tainted):
                            tainted.update(_targets(target))
            returns = [n.value for n in nodes if isinstance(n, ast.Return) and n.value is not None]
            if not isinstance(scope, ast.Module) and any(clocked(r, tainted) for r in returns):
                clock_calls.add(scope.name)
            for n in nodes:
                if isinstance(n, ast.Assert):
                    test = n.test
                elif isinstance(n, ast.If) and _fails(n.body):
                    test = n.test
                else:
                    continue
                if clocked(test, tainted) and not _names_hang_guard(test):
                    found.add(n.lineno)
    return sorted(found)


def test_no_test_asserts_a_duration():
    bad = []
    for path in sorted(TESTS.rglob("*.py")):
        rel = path.relative_to(TESTS.parent)
        bad += [f"{rel}:{line}" for line in timing_asserts(path.read_text(), str(path))]
    assert not bad, ("tests asserting on a clock reading (SPEC §8: test the event or the mechanism, and wait "
                     "for it under a hang guard, tests/waiting.py):\n  " + "\n  ".join(bad))


# -- the check catches the forms that were in the suite, and lets waits through ---------------------------
@pytest.mark.parametrize("source", [
    # a shutdown measured against a limit
    "import time\ndef t():\n    t0 = time.monotonic()\n    stop()\n    elapsed = time.monotonic() - t0\n"
    "    assert elapsed < 1.0\n",
    # inline, with an alias
    "import time as clock\ndef t():\n    t0 = clock.perf_counter()\n    f()\n"
    "    assert clock.perf_counter() - t0 < 5\n",
    # a median of collected timings
    "import time\nimport numpy as np\ndef t():\n    times = []\n    for _ in range(30):\n"
    "        t0 = time.perf_counter()\n        f()\n        times.append(time.perf_counter() - t0)\n"
    "    assert np.median(times) < 0.01\n",
    # from-imported clock, derived through float()
    "from time import perf_counter\ndef t():\n    s = perf_counter()\n    f()\n"
    "    per_frame = float(perf_counter() - s)\n    assert per_frame < 0.3\n",
    # a helper that returns a duration
    "import time\ndef timed(fn):\n    t0 = time.time()\n    fn()\n    return time.time() - t0\n"
    "def t():\n    assert timed(f) < 1.0\n",
    # collected into an array, reduced by a method
    "import time\nimport numpy as np\ndef t():\n    ts = [time.perf_counter() for _ in range(3)]\n"
    "    assert np.diff(ts).max() < 0.1\n",
    # an if that fails the test
    "import time, pytest\ndef t():\n    t0 = time.monotonic()\n    f()\n    if time.monotonic() - t0 > 1:\n"
    "        pytest.fail('slow')\n",
])
def test_the_check_catches_duration_asserts(source):
    assert timing_asserts(source)


@pytest.mark.parametrize("source", [
    # polling for an event with a deadline, then asserting the event
    "import time\ndef t():\n    deadline = time.monotonic() + 60\n"
    "    while not done() and time.monotonic() < deadline:\n"
    "        time.sleep(0.01)\n    assert done()\n",
    # an explicit hang guard
    "import time\ndef t():\n    hang_guard_deadline = time.monotonic() + 60\n    wait()\n"
    "    assert time.monotonic() < hang_guard_deadline, 'hang guard: wait() never returned'\n",
    # clock readings used as data, not asserted
    "import time\ndef t():\n    frame = make(t=time.time())\n    assert frame.seq == 1\n",
    # a name that is clocked in another function only
    "import time\ndef a():\n    x = time.monotonic()\n    return None\n"
    "def b():\n    x = 3\n    assert x < 5\n",
])
def test_the_check_lets_waits_and_other_asserts_through(source):
    assert timing_asserts(source) == []
