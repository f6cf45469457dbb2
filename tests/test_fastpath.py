"""fast_path: which fields it sets on a Hopper GPU, where it leaves a config alone, and its
refusals (one line, before a run directory exists)."""
from types import SimpleNamespace

import pytest

import esac_mjx
from esac_mjx import cli, envs, fastpath, presets
from esac_mjx.config import EXECUTION_ONLY

ANT = (27, 8)  # obs, action


def test_is_hopper_reads_compute_capability_then_device_kind():
    gpu = lambda **kw: SimpleNamespace(platform="gpu", **kw)
    assert fastpath.is_hopper(gpu(compute_capability="9.0", device_kind="NVIDIA H200"))
    assert not fastpath.is_hopper(gpu(compute_capability="8.0", device_kind="NVIDIA H100 (sic)"))
    assert fastpath.is_hopper(gpu(device_kind="NVIDIA H100 80GB HBM3"))
    assert not fastpath.is_hopper(gpu(device_kind="NVIDIA A100-SXM4-80GB"))
    assert not fastpath.is_hopper(SimpleNamespace(platform="cpu", device_kind="cpu"))


def test_on_a_hopper_gpu_it_is_the_fastest_measured_path():
    """The same fields as the benchmarks' fastest path (the levers' chain+critic+mosaic_approx,
    throughput's esac_flow_tide_fastest), whatever the config said about them."""
    from benchmarks import throughput
    asked = presets.get("esac_flow", fast_path="auto", precision="float32", hoist_first_layer=True)
    got = fastpath.resolve(asked, True, *ANT)
    fastest = throughput.METHODS["esac_flow_tide_fastest"][1]
    assert {k: getattr(got, k) for k in fastest} == fastest
    assert not got.hoist_first_layer and got.fast_path == "auto"
    # only execution fields and precision move
    moved = {k for k in fastest if getattr(got, k) != getattr(asked, k)} | {"hoist_first_layer"}
    assert moved - set(EXECUTION_ONLY) == {"precision"}
    assert fastpath.resolve(asked.replace(fast_path="on"), True, *ANT).fused_chain
    # bf16 activations, where asked, stay: the kernels beside them compute in bf16 either way
    act = fastpath.resolve(asked.replace(precision="bf16_act"), True, *ANT)
    assert act.precision == "bf16_act" and act.fused_chain and act.fused_critic


def test_it_leaves_alone_what_the_kernels_do_not_take():
    on = lambda preset="esac_flow", dims=ANT, **kw: fastpath.resolve(
        presets.get(preset, fast_path="on", **kw), True, *dims)
    for cfg in (presets.get("esac_flow", fast_path="off"), presets.get("sac", fast_path="on")):
        assert fastpath.resolve(cfg, True, *ANT) is cfg
    auto = presets.get("esac_flow", fast_path="auto")
    assert fastpath.resolve(auto, False, *ANT) is auto
    assert not on(hidden=(64, 32)).fused_sampling                 # widths the kernels refuse
    narrow_critic = on(critic_hidden=(320,))
    assert narrow_critic.fused_sampling and not narrow_critic.fused_critic
    assert not on(dims=(244, 17)).fused_chain and on(dims=(244, 17)).fused_sampling  # humanoid
    diffusion = on("esac_diffusion")
    assert diffusion.fused_sampling and diffusion.fused_critic and not diffusion.fused_chain
    # 'auto' only where the learning-curve parity ran: the flow backbone
    for preset in ("esac_diffusion", "sdac"):
        cfg = presets.get(preset, fast_path="auto")
        assert fastpath.resolve(cfg, True, *ANT) is cfg
    assert not on(prior_scale=0.5).fused_chain


def test_on_off_a_hopper_gpu_is_refused_by_every_entry_point(tmp_path, capsys):
    cfg = presets.get("quick", fast_path="on")
    with pytest.raises(ValueError, match="fast_path='on' runs Hopper GPU kernels"):
        fastpath.resolve(cfg, False, *ANT)
    with pytest.raises(ValueError, match="use fast_path='auto'"):
        esac_mjx.train("point_mass_jax", 256, config=cfg, num_envs=2, num_evals=1)
    stub = tmp_path / "run"
    assert cli.main(["--preset", "quick", "--fast-path", "on", "--logdir", str(stub)]) == 2
    err = capsys.readouterr().err
    assert "fast_path='on' runs Hopper GPU kernels" in err and len(err.strip().splitlines()) == 1
    assert not stub.exists()
    assert cli.main(["--preset", "quick", "--fast-path", "fast", "--logdir", str(stub)]) == 2
    assert "fast_path='fast' is not allowed" in capsys.readouterr().err and not stub.exists()


def test_auto_off_a_hopper_gpu_builds_the_config_as_set():
    from esac_mjx.train import make_train
    cfg = presets.get("quick", fast_path="auto")
    trainer = make_train(cfg, envs.make_env("point_mass_jax"), num_envs=2, episode_length=10,
                         num_timesteps=64, num_eval_envs=2)
    assert trainer.cfg == cfg
