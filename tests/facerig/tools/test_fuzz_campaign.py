"""The coverage-guided fuzz campaign (issue 15 part 5): every target takes its seeds and odd bytes without a
finding (no atheris needed); the runner reads libFuzzer's report; and, where atheris is installed, a short
campaign through the CLI fuzzes, keeps a corpus and reports its counts."""

from __future__ import annotations

import json
import os
import random

import pytest

from facerig.tools import fuzz_campaign
from facerig.tools.fuzz_targets import TARGETS, Finding


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_each_target_takes_its_seeds_and_damaged_bytes_without_a_finding(name, tmp_path):
    target = TARGETS[name]
    one = target.make(tmp_path)
    rng = random.Random(name)
    try:
        seeds = target.seeds()
        assert seeds, "a target needs seeds to start from"
        for seed in seeds:
            one(seed)
            for _ in range(10):  # a few cut or flipped copies, as the fuzzer's first mutations would be
                b = bytearray(seed[: rng.randrange(len(seed) + 1)])
                if b:
                    b[rng.randrange(len(b))] = rng.randrange(256)
                one(bytes(b))
        for n in (0, 1, 7, 64):
            one(os.urandom(n))
    finally:
        getattr(one, "close", lambda: None)()


def test_a_target_reports_a_bad_value_as_a_finding(tmp_path):
    """The check behind the controller targets: a state outside the bounds is a finding, not a pass."""
    from facerig.tools import fuzz_targets

    state = fuzz_targets._state()
    fuzz_targets._check_state(state)
    bad = type("S", (), {"snapshot": lambda self: type("N", (), {"targets": {"eyes": (9.0, 0.0)}, "head": ()})()})()
    with pytest.raises(Finding, match="eyes holds 9.0"):
        fuzz_targets._check_state(bad)


LOG = """INFO: Seed: 1
#6	INITED cov: 170 ft: 202 corp: 5/34b exec/s: 0 rss: 59Mb
#4096	pulse  cov: 180 ft: 250 corp: 20/300b lim: 40 exec/s: 2048 rss: 60Mb
=== Uncaught Python exception: ===
IndexError: list index out of range
Traceback (most recent call last):
  File "x.py", line 1, in one
IndexError: list index out of range

==1== ERROR: libFuzzer: fuzz target exited
MS: 1 ChangeBit-; base unit: 0
artifact_prefix='out/'; Test unit written to out/crash-abc
stat::number_of_executed_units: 5000
stat::new_units_added: 15
stat::peak_rss_mb: 61
"""


def test_the_runner_reads_libfuzzers_report():
    r = fuzz_campaign.TargetResult("midi", "MIDI")
    fuzz_campaign.parse_output(LOG, r)
    assert (r.inputs, r.coverage, r.features, r.corpus, r.new_inputs, r.peak_rss_mb) == (5000, 180, 250, 20, 15, 61)
    assert r.findings == [{"kind": "exception", "what": "IndexError: list index out of range", "input": "out/crash-abc",
                           "trace": r.findings[0]["trace"]}]
    assert "Traceback" in r.findings[0]["trace"]


def test_unknown_targets_and_a_replay_without_one_target_are_clear_errors(capsys, tmp_path):
    with pytest.raises(SystemExit):
        fuzz_campaign.main(["--out", str(tmp_path), "--targets", "osc,nope"])
    assert "unknown nope" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        fuzz_campaign.main(["--replay", str(tmp_path / "x"), "--targets", "osc,midi"])
    assert "exactly one target" in capsys.readouterr().err


def test_replay_runs_a_saved_input_through_its_target(tmp_path, capsys):
    saved = tmp_path / "crash-midi"
    saved.write_bytes(bytes([0xE0, 0]))  # a short pitch bend: the campaign's first finding, fixed
    assert fuzz_campaign.main(["--replay", str(saved), "--targets", "midi"]) == 0
    assert "is handled" in capsys.readouterr().out


def test_a_short_campaign_fuzzes_keeps_a_corpus_and_reports_counts(tmp_path):
    pytest.importorskip("atheris", reason="atheris is not installed (pip install 'facerig[fuzz]')")
    out, report = tmp_path / "fz", tmp_path / "fuzz.json"
    rc = fuzz_campaign.main(["--out", str(out), "--targets", "osc,zmq_control", "--seconds", "3", "--jobs", "2",
                             "--json", str(report)])
    data = json.loads(report.read_text())
    assert rc == 0 and data["findings"] == 0, data
    for t in data["targets"]:
        assert t["inputs"] > 1000 and t["coverage"] > 10 and t["corpus"] >= 1, t
        assert len(list((out / "corpus" / t["name"]).iterdir())) >= t["corpus"]
