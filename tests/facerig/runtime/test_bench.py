"""``facerig bench`` on the synthetic head: real ZeroMQ control in, real ZeroMQ out, SPEC §7 fields.

The figures themselves come from running the command (speed is never asserted in a unit test); these
tests check what the figures are made of: frames a subscriber received, latencies from the sender's own
stamps, publishing timed through the socket send, errors as mean and per-texel maximum.
"""

import json

import numpy as np
import pytest

from facerig.cli.main import main
from facerig.runtime import bench

SPEC_FIELDS = ("fps", "fps_rendered", "frame_ms_p50", "frame_ms_p99", "latency_ms_p50", "latency_ms_p99",
               "step_latency_ms_p50", "step_latency_ms_p99", "pipeline_depth", "stages", "machine")
STAGES = ("decode_ms", "texture_blend_ms", "geometry_blend_ms", "render_ms", "readback_ms", "publish_ms")


def _record(**kw):
    base = {"rendered": 100, "wall_s": 2.0, "received": [], "sent": [], "step_received": [], "step_sent": [],
            "frame_ms": [10.0] * 100, "stages": {k: [1.0] * 100 for k in STAGES}, "send_ms": [2.0] * 100,
            "pipeline_depth": 2}
    return bench.RunRecord(**{**base, **kw})


def test_fps_counts_the_frames_the_subscriber_received_not_the_ones_rendered():
    received = [(1000.0 + 0.03 * k, 2 * k, k) for k in range(60)]  # every other frame reached the subscriber
    s = bench.summarise(_record(received=received))
    assert s["fps_rendered"] == 50.0 and s["fps"] == 30.0
    assert s["fps"] < s["fps_rendered"]
    assert s["frames"] == 100 and s["frames_received"] == 60


def test_latency_runs_from_each_messages_own_send_stamp_to_the_first_received_frame_showing_it():
    # Messages 1..4 stamped by the sender at t = 0, 10, 20, 30 ms; frames received at 50 ms showing
    # control_seq 2 and at 80 ms showing 4 (message 3 was overtaken by 4 before any frame applied it).
    sent = [(1, 0.000), (2, 0.010), (3, 0.020), (4, 0.030), (5, 0.040)]
    received = [(0.050, 0, 2), (0.080, 1, 4)]
    lat = bench.shown_latencies_ms(sent, received)
    np.testing.assert_allclose(lat[:4], [50.0, 40.0, 60.0, 50.0])
    assert np.isnan(lat[4])  # message 5: no received frame shows it
    s = bench.summarise(_record(sent=sent, received=received))
    assert s["control_messages"] == 5 and s["control_messages_shown"] == 4 and s["control_interval_ms"] == 10.0
    assert s["latency_ms_p50"] == 50.0 and s["latency_ms_p99"] == pytest.approx(59.7)
    # A frame that was dropped on the way: the next received frame is the first to show the message.
    np.testing.assert_allclose(bench.shown_latencies_ms([(2, 0.010)], [(0.080, 1, 4)]), [70.0])


def test_publish_ms_is_the_sinks_send_call_not_the_hand_over_to_its_queue():
    stages = {k: [1.0] * 4 for k in STAGES}
    stages["publish_ms"] = [0.01] * 4  # what the loop spends putting the frame into the sink's queue
    s = bench.summarise(_record(stages=stages, send_ms=[5.0, 7.0, 5.0, 7.0]))
    assert s["stages"]["publish_ms"] == 6.0 and s["publish_enqueue_ms"] == 0.01
    assert s["stages_p99"]["publish_ms"] == pytest.approx(7.0)


def test_errors_report_the_largest_single_texel_beside_the_mean():
    exact = [np.full((4, 5, 3), 0.5), np.full((4, 5, 3), 0.5)]
    approx = [exact[0].copy(), exact[1] + 0.01]
    approx[0][2, 3, 1] += 0.6  # one texel far off: it barely moves the mean
    mae, worst = bench._errors(approx, exact)
    assert worst == pytest.approx(0.6)
    assert mae == pytest.approx((0.6 / 60 + 0.01) / 2)


def test_step_latency_and_missed_steps():
    step_sent = [(10, 5.0), (11, 7.0), (12, 9.0)]
    step_received = [(5.020, 40, 9), (5.030, 41, 10), (7.040, 90, 11)]  # step 12 never shown
    s = bench.summarise(_record(step_sent=step_sent, step_received=step_received))
    assert s["steps"] == 3 and s["steps_missed"] == 1
    assert s["step_latency_ms_p50"] == pytest.approx(35.0)


needs_gl = pytest.mark.gl


@needs_gl
def test_bench_writes_the_spec_fields_for_both_pipelines(synthetic_head, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--head", str(synthetic_head), "--frames", "30", "--naive-frames", "5",
                 "--steps", "3", "--naive-steps", "2", "--quiet", "0.2", "--grid-cells", "5",
                 "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    for part in (res, res["full"], res["naive"]):
        for key in SPEC_FIELDS:
            assert key in part, key
        assert set(part["stages"]) == set(STAGES)
    for part in (res["full"], res["naive"]):
        assert 0 < part["frames_received"] <= part["frames"]
        assert part["latency_ms_p99"] >= part["latency_ms_p50"] > 0
        assert part["control_messages_shown"] > 0
        assert part["step_latency_ms_p99"] >= part["step_latency_ms_p50"] > 0 and part["steps_missed"] == 0
        assert part["stages"]["publish_ms"] > 0  # the sink timed its sends in the window
    full, naive = res["full"], res["naive"]
    assert res["pipeline_depth"] == 2 and naive["pipeline_depth"] == 1
    assert full["frames"] == 30 and naive["frames"] == 5 and full["steps"] == 3 and naive["steps"] == 2
    # The two pipelines are what they claim: grids and DST in one, every-frame decode and LU in the other.
    assert {g["cells"] for g in full["grids"].values()} == {5} and set(full["grids"]) == {"eyes", "mouth"}
    assert naive["grids"] == {} and naive["region_updates_per_frame"] == 1.0
    assert naive["settings"]["decode"]["cache"] == "none" and naive["settings"]["blend"]["poisson_solver"] == "exact"
    m = res["machine"]
    assert m["cores"] >= 1 and m["gl_renderer"] and m["torch_threads"] >= 1 and naive["machine"] == m
    assert res["head"]["random_weights"] is False
    q = res["quality"]["mouth"]
    assert q["grid"]["cells"] == 5 and 0 < q["grid"]["texture_mae"] < q["grid"]["texture_max"]
    assert q["poisson_dst_max_vs_exact"] < 1e-4  # two exact solvers agree at every texel
    assert 0 < q["poisson_jacobi_mae_vs_exact"] < q["poisson_jacobi_max_vs_exact"]
    printed = capsys.readouterr().out
    assert "fps_rendered" in printed and "step_latency_ms_p50" in printed and "per texel" in printed
    assert bench.RANDOM_WEIGHTS_NOTE not in printed
    res["head"]["random_weights"] = True  # what the bench records without --head
    assert bench.RANDOM_WEIGHTS_NOTE in bench.table(res)


@needs_gl
def test_latency_includes_time_the_sender_spent_between_stamping_and_sending(synthetic_head):
    """A message's latency starts at its own stamp, not when the server got it: a sender that stamps
    and then takes 50 ms to send shows at least 50 ms."""
    record, _, _ = bench.run_pipeline(synthetic_head, "full", frames=150, warmup=3, device="cpu", steps=2,
                                      quiet_s=0.1, options={"grid_cells": 3, "send_delay_s": 0.05})
    s = bench.summarise(record)
    assert s["control_messages_shown"] > 0 and s["steps_missed"] == 0
    assert s["latency_ms_p50"] >= 50 and s["step_latency_ms_p50"] >= 50


def test_bench_refuses_a_folder_without_a_head(tmp_path, capsys):
    assert main(["bench", "--head", str(tmp_path)]) == 1
    assert "head.toml" in capsys.readouterr().err


@needs_gl
def test_bench_on_cuda_without_a_gpu_is_one_clear_line(synthetic_head, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present: the CUDA benchmark runs for real")
    assert main(["bench", "--head", str(synthetic_head), "--device", "cuda", "--frames", "2"]) == 1
    err = capsys.readouterr().err
    assert "CUDA" in err and "Traceback" not in err


def test_bench_refuses_an_unwritable_json_path_before_the_run(synthetic_head, tmp_path, capsys):
    (tmp_path / "a_file").write_text("x")
    assert main(["bench", "--head", str(synthetic_head), "--json", str(tmp_path / "a_file" / "out.json")]) == 1
    err = capsys.readouterr().err
    assert "--json" in err and "cannot be written" in err and err.count("\n") == 1
    assert main(["bench", "--head", str(synthetic_head), "--json", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "--json" in err and "is a folder" in err and err.count("\n") == 1
