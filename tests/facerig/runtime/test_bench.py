"""``facerig bench`` end to end on the synthetic head: real OSC in, real ZeroMQ out, SPEC §7 fields.

Only the shape and the consistency of the numbers are tested; the figures themselves come from running
the command (speed is never asserted in a unit test).
"""

import json

import pytest

from facerig.cli.main import main

pytestmark = pytest.mark.gl

SPEC_FIELDS = ("fps", "frame_ms_p50", "frame_ms_p99", "latency_ms_p50", "latency_ms_p99", "pipeline_depth", "stages")
STAGES = ("decode_ms", "texture_blend_ms", "geometry_blend_ms", "render_ms", "readback_ms", "publish_ms")


def test_bench_writes_the_spec_fields_for_both_pipelines(synthetic_head, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--head", str(synthetic_head), "--frames", "30", "--naive-frames", "5",
                 "--grid-cells", "5", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for part in (res, res["naive"]):
        for key in SPEC_FIELDS:
            assert key in part, key
        assert set(part["stages"]) == set(STAGES)
        assert part["fps"] > 0 and part["latency_ms_p99"] >= part["latency_ms_p50"] > 0
    assert res["pipeline_depth"] == 2 and res["naive"]["pipeline_depth"] == 1
    assert res["full"]["frames"] == 30 and res["naive"]["frames"] == 5
    assert res["naive"]["region_updates_per_frame"] == 1.0  # naive decodes every region every frame
    assert res["full"]["frames_received"] > 0
    assert res["speedup_vs_naive"] == pytest.approx(res["fps"] / res["naive"]["fps"], rel=0.05)
    m = res["machine"]
    assert m["cores"] >= 1 and m["gl_renderer"] and m["torch_threads"] >= 1
    q = res["quality"]["mouth"]
    assert q["grid"]["cells"] == 5 and q["grid"]["texture_mae"] >= 0
    assert q["poisson_dst_mae_vs_exact"] < 1e-4  # two exact solvers agree
    printed = capsys.readouterr().out
    assert "naive" in printed and "fps" in printed


def test_bench_refuses_a_folder_without_a_head(tmp_path, capsys):
    assert main(["bench", "--head", str(tmp_path)]) == 1
    assert "head.toml" in capsys.readouterr().err


def test_bench_on_cuda_without_a_gpu_is_one_clear_line(synthetic_head, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present: the CUDA benchmark runs for real")
    assert main(["bench", "--head", str(synthetic_head), "--device", "cuda", "--frames", "2"]) == 1
    err = capsys.readouterr().err
    assert "CUDA" in err and "Traceback" not in err
