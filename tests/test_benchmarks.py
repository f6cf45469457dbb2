"""benchmarks/: the XLA flag sets are flags this jaxlib knows, and ratios pair each row with its
own baseline."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # repo root

from benchmarks import xla_flags  # noqa: E402


def test_every_flag_set_parses():
    # XLA aborts at backend start on an unknown flag (on CPU too: GPU flags are parsed everywhere),
    # so one process with every set's flags checks all names against this jaxlib.
    flags = " ".join(f for f in xla_flags.FLAG_SETS.values() if f and "command_buffer=" not in f)
    for cb in [f for f in xla_flags.FLAG_SETS.values() if "command_buffer=" in f]:
        env = dict(os.environ, XLA_FLAGS=f"{flags} {cb}")
        p = subprocess.run([sys.executable, "-c",
                            "import jax.numpy as j; print(float(j.ones(2).sum()))"],
                           env=env, capture_output=True, text=True, timeout=120)
        assert p.returncode == 0 and p.stdout.strip() == "2.0", p.stderr[-500:]


def test_bogus_flag_is_caught_by_the_same_check():
    env = dict(os.environ, XLA_FLAGS="--xla_gpu_no_such_flag_esac=1")
    p = subprocess.run([sys.executable, "-c", "import jax.numpy as j; j.ones(2).sum()"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "xla_gpu_no_such_flag_esac" in p.stderr


def test_ratios_pair_rows_with_their_own_baseline():
    base = {("paper", "sac"): 100.0, ("paper", "raw_mjx"): 1000.0}
    rows = [{"setting": "paper", "method": "sac", "env_steps_per_s": 150.0},
            {"setting": "paper", "method": "raw_mjx", "env_steps_per_s": 500.0},
            {"setting": "parallel", "method": "sac", "env_steps_per_s": 7.0},
            {"setting": "paper", "method": "sac", "error": "boom"}]
    out = xla_flags.add_ratios(rows, base)
    assert out[0]["vs_default"] == pytest.approx(1.5)
    assert out[1]["vs_default"] == pytest.approx(0.5)
    assert "vs_default" not in out[2] and "vs_default" not in out[3]


def test_flag_sets_run_throughput_with_the_epoch_length_asked():
    """Each flag set's run parses as benchmarks.throughput's own command line would."""
    from benchmarks import throughput
    argv = xla_flags.throughput_argv("ant", "parallel", "sac,sac_static", 100)
    assert argv[-2:] == ["--iters", "100"]
    assert "--iters" not in xla_flags.throughput_argv("ant", "parallel", "sac")
    a = throughput.parser().parse_args(argv + ["--out", "x.jsonl"])
    assert (a.iters, a.methods, a.settings, a.brax) == (100, "sac,sac_static", "parallel", False)


def test_flag_set_names_are_checked():
    with pytest.raises(SystemExit, match="no_such_set"):
        xla_flags.check_sets(["default", "no_such_set"])
    with pytest.raises(SystemExit, match="default"):
        xla_flags.check_sets(["graph_loops"])


def test_scaling_table_per_seed_speedup_and_paper_time():
    from benchmarks import table
    d = {"device": "H", "date": "D"}
    rows = [{"axis": "seeds", "num_seeds": 1, "num_envs": 5, "env_steps_per_s": 400.0,
             "iteration_ms": 12.5, **d},
            {"axis": "seeds", "num_seeds": 5, "num_envs": 5, "env_steps_per_s": 1000.0,
             "iteration_ms": 25.0, **d},
            {"axis": "seeds", "num_seeds": 5, "num_envs": 5, "precision": "bf16",
             "env_steps_per_s": 1250.0, "iteration_ms": 20.0, **d},
            {"axis": "num_envs", "num_seeds": 1, "num_envs": 64, "env_steps_per_s": 3000.0,
             "iteration_ms": 21.3, **d},
            {"axis": "num_envs", "num_seeds": 1, "num_envs": 4096, "error": "OOM", **d}]
    md = table.scaling_markdown(rows).splitlines()
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in md[2:]]
    # per seed 1000/5 = 200; 2.5x the 1-seed row; 200k iterations x 25 ms = 83.3 min
    assert cells[1][5:10] == ["1,000", "200", "2.5", "25", "83.3"], cells[1]
    # its own baseline: the first bf16 row
    assert cells[2][4] == "bf16" and cells[2][7] == "1", cells[2]
    assert cells[3][7] == "1" and cells[3][9] == ""  # num_envs axis: no paper time
    assert cells[4][-1] == "OOM"


def test_table_ratios_stay_within_one_run():
    from benchmarks import table
    rows = [{"setting": "paper", "method": "raw_mjx", "env_steps_per_s": 3000.0, "device": "H100",
             "date": "d"},
            {"setting": "paper", "method": "brax_sac", "env_steps_per_s": 500.0, "device": "H100",
             "date": "d"},
            {"setting": "paper", "method": "sac", "env_steps_per_s": 1500.0, "device": "H100",
             "date": "d"},
            {"setting": "paper", "method": "sac", "env_steps_per_s": 1500.0, "device": "H200",
             "date": "d"},
            {"setting": "paper", "method": "sdac", "error": "Boom | at\nline", "device": "H100",
             "date": "d"}]
    out = table.with_baselines(rows)
    assert (out[2]["vs_raw_mjx"] == pytest.approx(0.5)
            and out[2]["vs_brax_sac"] == pytest.approx(3.0))
    assert "vs_raw_mjx" not in out[3]          # another device: not the same run
    assert "vs_brax_sac" not in out[1]         # no ratio of a baseline to itself
    md = table.markdown(rows)
    assert md.count("\n") == 2 + len(rows) and "Boom / at line" in md
    assert "| paper | sac |" in md and "| 3 |" in md


@pytest.mark.parametrize("part", ["act_chains", "act_tide", "candidate_sampling", "policy_step"])
def test_counted_flops_match_xla_cost_analysis(part, profile_parts):
    # XLA counts a while body once, so the chains are unrolled (chain_unroll = T) for the check.
    # XLA also counts elementwise ops and the tiny time-embedding MLP that the count leaves out:
    # hence a little above 1, never below.
    fn, args, counted = profile_parts[part]
    ca = fn.lower(*args).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    assert 1.0 <= ca["flops"] / counted <= 1.35, (part, ca["flops"], counted)


@pytest.mark.parametrize("part", ["act", "critic_step", "policy_step", "alpha_step"])
def test_sac_counted_flops_match_xla_cost_analysis(part):
    from benchmarks import profile
    from esac_mjx import envs, presets
    fn, args, counted = profile.parts(presets.get("quick_sac"), envs.make_env("point_mass_jax"),
                                      3)[part]
    ca = fn.lower(*args).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    assert 1.0 <= ca["flops"] / counted <= 1.1, (part, ca["flops"], counted)


@pytest.fixture(scope="module")
def profile_parts():
    from benchmarks import profile
    from esac_mjx import envs, presets
    cfg = presets.get("quick", chain_unroll=4, batch_size=32, num_mc=8)
    return profile.parts(cfg, envs.make_env("point_mass_jax"), 3)


def test_step_flops_adds_the_update_share():
    from benchmarks import counts
    from esac_mjx import presets
    cfg = presets.get("esac_flow")
    f = counts.flop_counts(cfg, 27, 8, 5)
    want = f["act_tide"] + 3 * (f["critic_step"] + f["policy_step"] / cfg.policy_delay)
    assert counts.step_flops(cfg, 27, 8, 5, 3) == pytest.approx(want)
    # the paper protocol's hand-counted figure: ~73 PFLOP per 1M env steps per seed
    assert counts.step_flops(cfg, 27, 8, 5, 1) / 5 * 1e6 == pytest.approx(72.4e15, rel=0.01)


def test_byte_counts_are_the_unfused_traffic_of_the_flop_rows():
    from benchmarks import counts
    from esac_mjx import presets
    # 51 -> 256 -> 256 -> 8 with bf16 operands, by hand: each layer reads its 2-byte operand and
    # writes an f32 result; each activation reads that f32 and writes a 2-byte operand
    by_hand = (51 * 2 + 256 * 4) + 256 * 6 + (256 * 2 + 256 * 4) + 256 * 6 + (256 * 2 + 8 * 4)
    assert counts.mlp_bytes(51, (256, 256), 8, op_bytes=2) == by_hand
    for prec, op in (("bf16", 2), ("tf32", 4)):
        cfg = presets.get("esac_flow", precision=prec)
        rows = cfg.num_heads * cfg.batch_size * cfg.num_mc * cfg.denoise_steps
        got = counts.byte_counts(cfg, 27, 8, 5)["candidate_sampling"]
        assert got == rows * counts.mlp_bytes(27 + 8 + cfg.time_embed_dim, cfg.hidden, 8,
                                               op_bytes=op)
    assert (counts.byte_counts(presets.get("sac"), 27, 8, 5)["act"]
            == 5 * counts.mlp_bytes(27, (256, 256), 16))


def test_devices_benchmark_runs_and_compares(tmp_path):
    # In-process on this one CPU device (test_sharding covers 4 forced devices vs 1): the run, its
    # rows, and the comparison logic on the one-device result against itself and a perturbed copy.

    from conftest import TINY, TINY_SIZES

    from benchmarks import devices
    # the shared trainer's config and sizes: its 2-seed programs, which other tests compile too
    tiny = " ".join(f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"
                    for k, v in TINY.items())
    out = tmp_path / "devices.jsonl"
    devices.main(["--env", "point_mass_jax", "--preset", "quick", "--num-seeds", "2",
                  "--num-timesteps", str(TINY_SIZES["num_timesteps"]), "--num-envs", "2",
                  "--epochs", "2", "--episode-length", str(TINY_SIZES["episode_length"]),
                  "--override", tiny, "--out", str(out)])
    (row,) = [json.loads(x) for x in open(out)]
    assert row["num_devices"] == 1 and len(row["eval_return"]) == 2 and row["env_steps_per_s"] > 0
    assert row["env_steps_per_seed"] == TINY_SIZES["num_timesteps"]
    same = devices.compare(row, row, 1e-4)
    assert same["same_per_seed"] and same["speedup_wall"] == pytest.approx(1.0)
    off = {**row, "eval_return": [row["eval_return"][0], row["eval_return"][1] + 10.0],
           "wall_s": row["wall_s"] / 2, "env_steps_per_s": 3 * row["env_steps_per_s"]}
    diff = devices.compare(row, off, 1e-4)
    assert not diff["same_per_seed"] and diff["max_abs_diff_eval_return"] == pytest.approx(10.0)
    assert (diff["speedup_wall"] == pytest.approx(2.0)
            and diff["speedup_steady"] == pytest.approx(3.0))
    with pytest.raises(SystemExit, match="--num-seeds 3 must be a multiple of the 2 local devices"):
        devices.check_seeds(3, 2)


def test_overheads_rows(tmp_path):

    from benchmarks import overheads
    out = tmp_path / "o.jsonl"
    assert overheads.main(["--env", "point_mass_jax", "--num-envs", "2", "--iters", "4",
                           "--batch-size", "8", "--out", str(out)]) == 0
    rows = [json.loads(l) for l in out.read_text().splitlines()]
    assert [(r["part"], r["variant"]) for r in rows] == [
        ("env_step", "skip_idle_reset"), ("env_step", "always_reset"), ("env_step", "reset_pool"),
        ("sac_update", "vmap_1")]
    assert all(r["ms"] > 0 and r.get("vs_raw_step", r.get("vs_plain")) > 0 for r in rows)


def test_profile_times_each_named_kernel_where_it_runs(tmp_path, capsys):
    from benchmarks import profile
    assert [v[:2] for v in profile.profile_variants(["tf32", "bf16", "bf16_act"],
                                                    ["triton", "mosaic"], "flow")] == [
        ("tf32", None), ("bf16", None), ("bf16_act", None), ("tf32", "triton"), ("bf16", "triton"),
        ("bf16", "mosaic")]
    assert profile.profile_variants(["bf16"], ["mosaic"], "gaussian", True, True) == [
        ("bf16", None, False, False)]
    # fused_critic: each Mosaic variant once more with the critic reads fused, and no other
    assert profile.profile_variants(["bf16"], ["triton", "mosaic_approx"], "flow", True) == [
        ("bf16", None, False, False), ("bf16", "triton", False, False),
        ("bf16", "mosaic_approx", False, False), ("bf16", "mosaic_approx", True, False)]
    # fused_chain: each Mosaic variant so far (fused critic reads or not) again, flow only
    assert profile.profile_variants(["bf16"], ["triton", "mosaic"], "flow", True, True)[3:] == [
        ("bf16", "mosaic", True, False), ("bf16", "mosaic", False, True),
        ("bf16", "mosaic", True, True)]
    assert all(not v[3] for v in profile.profile_variants(["bf16"], ["mosaic"], "diffusion",
                                                          True, True))
    out = tmp_path / "p.jsonl"
    with pytest.raises(SystemExit) as e:
        profile.main(["--fused-kernel", "mosaic,cuda", "--out", str(out)])
    assert e.value.code == 2 and "cuda" in capsys.readouterr().err and not out.exists()


def test_prepare_all_compiles_ahead_and_keeps_errors_per_method():
    """The throughput/scaling benchmarks compile every method at once, then time each: the timed
    calls must not compile again (no compile event while measuring), and a bad method is its
    own error row."""
    import jax

    from benchmarks import throughput
    from esac_mjx import envs
    env = envs.make_env("point_mass_jax")
    tiny = {"num_envs": 2, "updates_per_step": 1, "batch_size": 8, "iters": 3}
    small = {"hidden": (16, 16), "critic_hidden": (16, 16)}
    done = throughput.prepare_all({"ok": (env, "quick_sac", small, tiny),
                                   "bad": (env, "quick_sac", {"num_heads": 0}, tiny)}, workers=2)
    assert isinstance(done["ok"], throughput.Prepared)
    assert "num_heads" in done["bad"]["error"]
    assert throughput.measure_or_error(done["bad"]) is done["bad"]
    events = []

    def listen(e, d, **k):
        if e.startswith("/jax/core/compile"):
            events.append(e)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        row = throughput.measure_or_error(done["ok"])
    finally:  # listeners are process-wide: leave none behind for the other tests
        jax.monitoring.unregister_event_duration_listener(listen)
    assert events == [], events
    assert row["finite"] and row["env_steps_per_s"] > 0 and row["iteration_ms"] > 0


def test_every_throughput_method_is_a_valid_config():
    """A bad field or value in a method would otherwise surface only on the GPU machine."""
    from benchmarks import throughput
    from esac_mjx import presets
    for name, (preset, overrides) in throughput.METHODS.items():
        cfg = presets.get(preset, **overrides).validate()
        assert all(getattr(cfg, k) == v for k, v in overrides.items()), name
    assert throughput.METHODS["esac_flow_tide_fastest"][1]["fused_chain"] is True


def test_every_lever_is_a_valid_config_alone_or_on_the_kernels():
    """Each lever is a valid config alone or beside the kernels (some need them: `chain`; some
    refuse them: `hoist`), as are the combinations the GPU jobs time: a bad field or value would
    otherwise surface only on the GPU machine."""
    from benchmarks import levers
    from esac_mjx import presets

    def valid(variant):
        overrides = levers.overrides_of(variant)
        try:
            cfg = presets.get("esac_flow", **overrides).validate()
        except ValueError:
            return False
        return all(getattr(cfg, k) == v for k, v in overrides.items())
    kernels = "chain+critic+mosaic_approx"
    assert [n for n in levers.LEVERS if not (valid(n) or valid(f"{n}+{kernels}"))] == []
    assert all(map(valid, ("mish_cf", "bf16_act+mish_cf", f"mish_cf+{kernels}", "wg2", "flat")))
    assert not valid("chain") and not valid(f"hoist+{kernels}")


def test_plain_stays_plain_on_a_hopper_gpu():
    """'plain' (and the plain throughput method) is the old default's baseline: the fast path,
    whatever its default, must not move it onto the kernels."""
    from benchmarks import levers, throughput
    from esac_mjx import fastpath, presets
    for preset, overrides in (("esac_flow", levers.LEVERS["plain"]),
                              throughput.METHODS["esac_flow_tide_plain"]):
        cfg = presets.get(preset, **overrides).validate()
        assert fastpath.resolve(cfg, True, 27, 8) == cfg
        assert fastpath.resolve(cfg.replace(fast_path="auto"), True, 27, 8) != cfg  # it would move


def test_seeded_parts_run_each_seed_as_one_seed_does(profile_parts):
    """--seeds N: each part vmapped over N copies of its inputs (training's seed axis), every
    seed's output the one-seed call's, the counted work N times one seed's."""
    import jax
    import numpy as np

    from benchmarks import profile
    two = profile.seeded(profile_parts, 2)
    assert profile.seeded(profile_parts, 1) is profile_parts
    for name in ("critic_step", "act_tide", "env_step"):
        fn, args, flops = profile_parts[name]
        fn2, args2, flops2 = two[name]
        assert flops2 == 2 * flops
        one, both = fn(*args), fn2(*args2)
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(both)):
            assert b.shape == (2, *a.shape), name
            np.testing.assert_allclose(b[1], a, rtol=1e-5, atol=1e-6, err_msg=name)
    with pytest.raises(SystemExit):
        profile.main(["--seeds", "0", "--out", "unused.jsonl"])


def test_fit_cost_counts_each_variant_and_refuses_a_bad_one(tmp_path, capsys):
    """The fit's program at the quick preset's sizes: a row a variant, the closed-form Mish
    gradient's program reading fewer bytes than autodiff's; an unknown variant is refused."""
    from benchmarks import fit_cost
    from esac_mjx import presets
    out = tmp_path / "fit.jsonl"
    assert fit_cost.main(["--variants", "tf32,nope", "--out", str(out)]) == 2
    assert "--variants 'nope'" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit) as e:       # an unknown preset, or one with no fit
        fit_cost.main(["--preset", "sac", "--out", str(out)])
    assert e.value.code == 2 and "--preset: invalid choice: 'sac'" in capsys.readouterr().err
    assert not out.exists()
    assert fit_cost.main(["--preset", "quick", "--batch-size", "8", "--variants",
                          "tf32,tf32_mish_cf", "--time", "--out", str(out)]) == 0
    plain, closed = [json.loads(line) for line in out.read_text().splitlines()]
    assert (plain["variant"], closed["variant"]) == ("tf32", "tf32_mish_cf")
    assert 0 < closed["bytes_accessed_gb"] < plain["bytes_accessed_gb"]
    quick = presets.get("quick")
    assert plain["ms"] > 0 and plain["rows_per_seed"] == quick.num_heads * 8 * quick.num_mc
