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
    events { metadata_id: 2 offset_ps: 3000000 duration_ps: 4000000
             stats { metadata_id: 9 str_value: "custom-call.7" } }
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
  stat_metadata { key: 9 value { id: 9 name: "hlo_op" } }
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
    assert [e[3] for e in events if e[3]] == ["custom-call.7"]   # the GEMM's HLO op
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


# A compiled module's lines as XLA writes them: the fusion under policy_step's transposed fit,
# the GEMM under the TD target's a' inside critic_step, an op with no part, ops with no metadata:
# a parameter, a fusion of a named op (it takes that op's) and a copy of a loop value (none).
FIT = "jit(_epoch_impl)/while/body/vmap(policy_step)/vmap(transpose(jvp(fit)))/add"
TARGET = "jit(_epoch_impl)/while/body/critic_step/target/dot_general"
HLO = (
    '  %loop_add_fusion.3 = f32[8]{0} fusion(%p), kind=kLoop, calls=%fused, '
    f'metadata={{op_name="{FIT}"}}\n'
    '  ROOT %custom-call.7 = f32[8,8]{1,0} custom-call(%a, %b), '
    f'custom_call_target="__cublas$gemm", metadata={{op_name="{TARGET}" stack_frame_id=3}}\n'
    '  %copy.1 = f32[8]{0} copy(%x), metadata={op_name="jit(_epoch_impl)/while/body/concat"}\n'
    '  %param.2 = f32[8]{0} parameter(0)\n'
    '  %ynn_fusion.2 = f32[8]{0} fusion(%param.2, %loop_add_fusion.3), kind=kCustom, calls=%f2\n'
    '  %copy.9 = f32[8]{0} copy(%get-tuple-element.4)\n')


def test_kernels_are_told_apart_by_the_trainers_part():
    names = trace.op_names(HLO)
    assert names["custom-call.7"].endswith("critic_step/target/dot_general")
    assert names["loop_add_fusion_3"] == names["loop_add_fusion.3"]   # as a kernel spells it
    assert "param.2" not in names and "copy.9" not in names
    assert names["ynn_fusion.2"] == names["loop_add_fusion.3"]
    assert trace.part_of(names["loop_add_fusion.3"]) == "fit"          # the innermost part
    assert trace.part_of(names["custom-call.7"]) == "target"
    assert trace.part_of(names["copy.1"]) == "other"
    got = trace.census(trace.gpu_events(_space()), iters=2, traced_s=20e-6, names=names)
    # the fusion by its kernel name, the GEMM by its HLO op; the copy and Mosaic kernel by neither
    assert got["by_part"] == {
        "target": {"count_per_iter": 0.5, "ms_per_iter": pytest.approx(0.002)},
        "fit": {"count_per_iter": 1.0, "ms_per_iter": pytest.approx(0.00175)},
        "unattributed": {"count_per_iter": 1.0, "ms_per_iter": pytest.approx(0.0015)}}
    assert [(u["kernel_at_op"], u["count_per_iter"]) for u in got["unattributed_top"]] == [
        ("MemcpyD2D @ -", 0.5), ("my_kernel_mosaic_gpu @ -", 0.5)]
    assert "by_part" not in trace.census(trace.gpu_events(_space()), 2, 20e-6)


def test_the_trainers_program_names_every_part_and_a_trace_ties_its_ops_to_them(tmp_path):
    """The compiled ESAC epoch carries every part's scope; the ops a CPU trace runs (their
    hlo_op stats) are found in it and most of their time falls in named parts."""
    import jax
    from conftest import TINY, TINY_SIZES
    from jax.profiler import ProfileData

    from benchmarks.throughput import Prepared
    from esac_mjx import envs, presets
    from esac_mjx.train import make_train, seed_keys

    tr = make_train(presets.get("esac_flow", **TINY), envs.make_env(
        "point_mass_jax"), **TINY_SIZES)
    with trace.named_ops():  # not a program the test cache holds from before a scope changed
        ts = tr.init(seed_keys(0, 1))
        for _ in range(3):  # past the warm-up's 8 env steps, on the one program traced below
            ts = tr.epoch(ts, 2)[0]
        names = trace.op_names(trace.program_text(Prepared(tr, ts, 2, 0.0)))
    assert {trace.part_of(op) for op in names.values()} >= set(trace.PARTS)
    jax.profiler.start_trace(str(tmp_path))
    ts, m = tr.epoch(ts, 2)                                  # the jit's cache: the same program
    jax.block_until_ready(m)
    jax.profiler.stop_trace()
    events = [(e.start_ns, e.duration_ns, e.name, dict(e.stats)["hlo_op"])
              for f in tmp_path.glob("**/*.xplane.pb") for plane in ProfileData.from_file(
                  str(f)).planes for line in plane.lines for e in line.events
              if "hlo_op" in dict(e.stats)]
    parts = trace.census(events, 2, 1.0, names=names)["by_part"]
    ms = {k: v["ms_per_iter"] for k, v in parts.items()}
    assert {"act", "env_step", "critic_step", "policy_step", "fit"} <= set(ms)
    # What no part claims is data movement XLA adds itself: copies and lone broadcasts / iotas.
    # Their time share (~4% on an idle 2-core machine, 11% on a loaded one) would test the machine.
    loose = {op for _, _, name, op in events if trace.event_part(name, op, names) == "unattributed"}
    xla_own = ("copy", "wrapped_broadcast", "wrapped_iota")
    assert all(any(w in op for w in xla_own) for op in loose), sorted(loose)
    assert ms.get("unattributed", 0.0) < 0.25 * sum(ms.values())


def test_named_ops_keys_the_cache_on_op_names_and_restores_the_flag():
    import jax
    flag = "jax_compilation_cache_include_metadata_in_key"
    before = getattr(jax.config, flag)
    with trace.named_ops():
        assert getattr(jax.config, flag) is True
    assert getattr(jax.config, flag) == before
