"""benchmarks.trace: the kernel census read from a profiler trace (a hand-written XSpace with two
GPU streams), and the command end to end on CPU, whose trace has no GPU kernels."""
from __future__ import annotations

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # repo root

from benchmarks import trace  # noqa: E402

# Two iterations' kernels (offsets and durations in ps) on two streams; stream 9's copy overlaps
# stream 7's GEMM by 1 us. The host plane's event is not a GPU kernel.
XSPACE = """
planes {
  id: 1 name: "/device:GPU:0"
  lines { id: 7 name: "Stream #7(Compute)" timestamp_ns: 1000
    events { metadata_id: 1 offset_ps: 0 duration_ps: 2000000 }
    events { metadata_id: 2 offset_ps: 3000000 duration_ps: 4000000 }
    events { metadata_id: 1 offset_ps: 10000000 duration_ps: 1500000 }
    events { metadata_id: 3 offset_ps: 13000000 duration_ps: 1000000 }
  }
  lines { id: 9 name: "Stream #9(MemcpyD2D)" timestamp_ns: 1000
    events { metadata_id: 4 offset_ps: 6000000 duration_ps: 2000000 }
  }
  lines { id: 11 name: "XLA Ops" timestamp_ns: 1000
    events { metadata_id: 1 offset_ps: 0 duration_ps: 14000000 }
  }
  event_metadata { key: 1 value { id: 1 name: "loop_add_fusion_3" } }
  event_metadata { key: 2 value { id: 2 name: "sm90_xmma_gemm_bf16bf16_f32" } }
  event_metadata { key: 3 value { id: 3 name: "my_kernel_mosaic_gpu" } }
  event_metadata { key: 4 value { id: 4 name: "MemcpyD2D" } }
}
planes {
  id: 2 name: "/host:CPU"
  lines { id: 1 name: "python" timestamp_ns: 0
    events { metadata_id: 1 offset_ps: 0 duration_ps: 5 } }
  event_metadata { key: 1 value { id: 1 name: "epoch" } }
}
"""


def _space():
    from jax.profiler import ProfileData
    return ProfileData.from_serialized_xspace(ProfileData.text_proto_to_serialized_xspace(XSPACE))


def test_census_counts_kernels_and_the_union_of_their_busy_time():
    events = trace.gpu_events(_space())
    assert len(events) == 5   # the "XLA Ops" line and the host plane are not kernels
    assert trace.busy_ns(events) == 2000 + 5000 + 1500 + 1000   # the copy overlaps by 1 us
    got = trace.census(events, iters=2, traced_s=20e-6)
    assert got["kernels_per_iter"] == 2.5 and got["busy_ms_per_iter"] == pytest.approx(0.00475)
    assert got["traced_ms_per_iter"] == pytest.approx(0.010)
    assert got["busy_fraction"] == pytest.approx(0.475)
    assert got["kernel_us_mean"] == pytest.approx(10.5 / 5)
    assert got["by_kind"] == {
        "copy": {"count_per_iter": 0.5, "ms_per_iter": pytest.approx(0.001)},
        "cublas": {"count_per_iter": 0.5, "ms_per_iter": pytest.approx(0.002)},
        "mosaic": {"count_per_iter": 0.5, "ms_per_iter": pytest.approx(0.0005)},
        "xla_fusion": {"count_per_iter": 1.0, "ms_per_iter": pytest.approx(0.00175)}}
    assert [t["name"] for t in got["top"]] == ["sm90_xmma_gemm_bf16bf16_f32", "loop_add_fusion_3",
                                               "MemcpyD2D", "my_kernel_mosaic_gpu"]
    assert trace.kernel_kind("triton_softmax_1") == "triton" and trace.kernel_kind("x") == "other"
    with pytest.raises(ValueError, match="no GPU kernels"):
        trace.census([], 2, 1.0)


def test_trace_runs_end_to_end_and_says_a_cpu_trace_has_no_kernels(tmp_path):
    out = tmp_path / "t.jsonl"
    assert trace.main(["--env", "point_mass_jax", "--methods", "sac", "--iters", "2",
                       "--out", str(out)]) == 0
    (row,) = [json.loads(line) for line in open(out)]
    assert row["method"] == "sac" and row["iteration_ms"] > 0 and row["iters"] == 2
    assert "no GPU kernels" in row["error"]


def test_a_bad_method_is_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "t.jsonl"
    with pytest.raises(SystemExit) as e:
        trace.main(["--methods", "sac,nope", "--out", str(out)])
    assert e.value.code == 2 and "'nope'" in capsys.readouterr().err and not out.exists()
