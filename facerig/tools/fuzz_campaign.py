"""``python -m facerig.tools.fuzz_campaign``: coverage-guided fuzzing of every parser that takes bytes or
files from outside (issue 15 part 5), with atheris (libFuzzer for Python; ``pip install facerig[fuzz]``).

    python -m facerig.tools.fuzz_campaign --out DIR [--seconds 120] [--targets osc,midi,...] [--jobs 1]
                                          [--json FILE]
    python -m facerig.tools.fuzz_campaign --replay FILE --targets NAME   # run one saved input, show what happens

Each target (facerig/tools/fuzz_targets.py; ``--list`` names them) runs in a process of its own for
``--seconds``: facerig's modules are imported under atheris's instrumentation, the fuzzer starts from the
target's seeds (real, well-formed inputs) plus whatever ``DIR/corpus/NAME`` kept from earlier runs (a
campaign resumes where the last one left its corpus), and mutates them guided by the code's branch
coverage.  An input a parser handles wrongly (an exception other than its own documented error, a value
out of bounds, a counted internal error, a 5xx, a hang past ``--input-timeout``, memory past
``--rss-mb``) stops that target and is saved under ``DIR/crashes/NAME/`` with its traceback.  The table
gives, per target: inputs run, inputs/s, coverage (libFuzzer's ``cov``, the edges reached), the corpus
size, and the findings.  The exit status is 1 when anything was found.

Every finding becomes a regression test beside the parser's properties; ``--replay`` runs a saved input
through its target without atheris (the fix's check).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

INSTRUMENT = ["facerig", "facerig_controllers", "facerig_plugins"]
_STAT = re.compile(r"^stat::(\w+):\s+(\d+)", re.M)
_COV = re.compile(r"^#(\d+)\s+\w+\s+cov: (\d+) ft: (\d+) corp: (\d+)", re.M)


@dataclass
class TargetResult:
    name: str
    what: str
    seconds: float = 0.0
    inputs: int = 0
    coverage: int = 0
    features: int = 0
    corpus: int = 0
    new_inputs: int = 0
    peak_rss_mb: int = 0
    findings: list[dict[str, str]] = field(default_factory=list)
    error: str = ""

    @property
    def per_s(self) -> float:
        return self.inputs / self.seconds if self.seconds else 0.0


def parse_output(text: str, result: TargetResult) -> None:
    """libFuzzer's final statistics and last coverage line, and what a finding printed."""
    stats = {k: int(v) for k, v in _STAT.findall(text)}
    result.inputs = stats.get("number_of_executed_units", 0)
    result.new_inputs = stats.get("new_units_added", 0)
    result.peak_rss_mb = stats.get("peak_rss_mb", 0)
    cov = _COV.findall(text)
    if cov:
        n, c, f, k = (int(x) for x in cov[-1])
        result.inputs = max(result.inputs, n)
        result.coverage, result.features, result.corpus = c, f, k
    for kind, marker in (("exception", "=== Uncaught Python exception: ==="), ("timeout", "ERROR: libFuzzer: timeout"),
                         ("memory", "ERROR: libFuzzer: out-of-memory")):
        if marker in text:
            tail = text.split(marker, 1)[1]
            written = re.search(r"Test unit written to (\S+)", tail)
            summary = tail.strip().splitlines()
            last = next((line for line in reversed(summary[:40]) if re.match(r"^\w*(Error|Exception|Finding)\b", line)),
                        summary[0] if summary else kind)
            result.findings.append({"kind": kind, "what": last.strip(), "input": written.group(1) if written else "",
                                    "trace": "\n".join(summary[:40])})


def run_target(name: str, out: Path, seconds: float, input_timeout: float, rss_mb: int) -> TargetResult:
    from facerig.tools.fuzz_targets import TARGETS

    target = TARGETS[name]
    result = TargetResult(name, target.what)
    corpus = out / "corpus" / name
    crashes = out / "crashes" / name
    corpus.mkdir(parents=True, exist_ok=True)
    crashes.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "facerig.tools.fuzz_campaign", "--child", name, "--seconds", str(seconds),
           "--input-timeout", str(input_timeout), "--rss-mb", str(rss_mb), "--out", str(out)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, errors="replace", timeout=seconds * 3 + 120)
    result.seconds = round(time.monotonic() - t0, 1)
    text = proc.stdout + proc.stderr
    (out / "logs").mkdir(exist_ok=True)
    (out / "logs" / f"{name}.log").write_text(text)
    parse_output(text, result)
    if proc.returncode != 0 and not result.findings:
        result.error = f"exit {proc.returncode}: " + " | ".join(text.strip().splitlines()[-3:])
    return result


def child(name: str, out: Path, seconds: float, input_timeout: float, rss_mb: int) -> None:
    """In the target's own process: instrument what it imports, seed the corpus, fuzz until the time is up."""
    import logging

    import atheris

    from facerig.tools.fuzz_targets import TARGETS

    logging.basicConfig(level=logging.CRITICAL)  # a parser's "dropped bad input" warnings, 10,000 times a second
    target = TARGETS[name]
    corpus = out / "corpus" / name
    scratch = Path(tempfile.mkdtemp(prefix=f"facerig-fuzz-{name}-"))
    with atheris.instrument_imports(include=INSTRUMENT):
        one = target.make(scratch)
    for i, seed in enumerate(target.seeds()):
        path = corpus / f"seed-{i}"
        if not path.exists():
            path.write_bytes(seed)
    largest = max([len(s) for s in target.seeds()] + [4096])
    argv = [sys.argv[0], f"-max_total_time={int(seconds)}", "-print_final_stats=1", f"-timeout={int(input_timeout)}",
            f"-rss_limit_mb={rss_mb}", f"-max_len={min(largest * 2, 1 << 20)}",
            f"-artifact_prefix={out / 'crashes' / name}/", str(corpus)]
    atheris.Setup(argv, one)
    atheris.Fuzz()


def replay(name: str, path: Path) -> int:
    from facerig.tools.fuzz_targets import TARGETS

    one = TARGETS[name].make(Path(tempfile.mkdtemp(prefix=f"facerig-replay-{name}-")))
    try:
        one(path.read_bytes())
    finally:
        getattr(one, "close", lambda: None)()
    print(f"{name}: {path} is handled (no finding)")
    return 0


def table(results: list[TargetResult]) -> str:
    lines = ["| target | what | inputs | inputs/s | coverage | corpus | findings |", "|---|---|---|---|---|---|---|"]
    for r in results:
        found = "; ".join(f"{f['kind']}: {f['what']}" for f in r.findings) or (f"error: {r.error}" if r.error else "none")
        lines.append(f"| {r.name} | {r.what} | {r.inputs:,} | {r.per_s:,.0f} | {r.coverage} | {r.corpus} | {found} |")
    total = sum(r.inputs for r in results)
    lines.append(f"| **all** | {len(results)} targets | {total:,} | | | | "
                 f"{sum(len(r.findings) for r in results)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from facerig.tools.fuzz_targets import TARGETS

    p = argparse.ArgumentParser(prog="python -m facerig.tools.fuzz_campaign", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="corpus, findings and logs (kept between runs: a campaign resumes)")
    p.add_argument("--targets", default="", help="comma-separated target names (default: all; --list)")
    p.add_argument("--seconds", type=float, default=120.0, help="fuzzing time per target (default 120)")
    p.add_argument("--jobs", type=int, default=1, help="targets fuzzed at once (default 1)")
    p.add_argument("--input-timeout", type=float, default=10.0, help="one input taking longer is a finding (s)")
    p.add_argument("--rss-mb", type=int, default=3072, help="a target's memory past this is a finding (MB)")
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--list", action="store_true", help="name the targets and stop")
    p.add_argument("--replay", type=Path, help="run this saved input through the one target of --targets")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    names = [n for n in a.targets.split(",") if n] or list(TARGETS)
    unknown = [n for n in names if n not in TARGETS]
    if unknown:
        p.error(f"--targets: unknown {', '.join(unknown)} (known: {', '.join(TARGETS)})")
    if a.list:
        for t in TARGETS.values():
            print(f"{t.name:20s} {t.what}")
        return 0
    if a.replay is not None:
        if len(names) != 1:
            p.error("--replay needs exactly one target in --targets")
        return replay(names[0], a.replay)
    if a.out is None:
        p.error("--out DIR is required")
    if a.child:
        child(a.child, a.out, a.seconds, a.input_timeout, a.rss_mb)
        return 0
    try:
        import atheris  # noqa: F401
    except ImportError:
        p.error("needs atheris (pip install 'facerig[fuzz]'; wheels for CPython 3.11-3.13 on Linux x86_64)")
    a.out.mkdir(parents=True, exist_ok=True)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
    print(f"fuzz campaign: {len(names)} targets x {a.seconds:g} s, {a.jobs} at a time, in {a.out}", flush=True)
    results: list[TargetResult] = []

    def one(name: str) -> TargetResult:
        r = run_target(name, a.out, a.seconds, a.input_timeout, a.rss_mb)
        print(f"  {name}: {r.inputs:,} inputs, cov {r.coverage}, corpus {r.corpus}, "
              f"{len(r.findings)} finding(s){' ' + r.error if r.error else ''}", flush=True)
        return r

    with ThreadPoolExecutor(max(1, a.jobs)) as pool:
        results = list(pool.map(one, names))
    text = table(results)
    print(text)
    for r in results:
        for f in r.findings:
            print(f"\n{r.name} ({f['kind']}), input {f['input']}:\n{f['trace']}")
    if a.json is not None:
        report = {"seconds_per_target": a.seconds, "cpus": os.cpu_count(),
                  "targets": [{**asdict(r), "inputs_per_s": round(r.per_s, 1)} for r in results],
                  "inputs": sum(r.inputs for r in results), "findings": sum(len(r.findings) for r in results)}
        a.json.write_text(json.dumps(report, indent=2) + "\n")
    return 1 if any(r.findings or r.error for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
