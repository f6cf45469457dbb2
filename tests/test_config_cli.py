"""Config validation (before any compile) and the CLI's refusals; its run directory: test_runlog."""
from __future__ import annotations

import dataclasses

import pytest

import esac_mjx
from esac_mjx import ESACConfig, cli, presets


def test_defaults_follow_spec():
    c = ESACConfig()
    assert (c.num_heads, c.backbone, c.exploration, c.num_particles, c.num_mc, c.denoise_steps) == \
        (5, "flow", "tide", 32, 64, 20)
    assert (c.redq_subset, c.tide_beta0, c.tide_window, c.ucb_beta, c.warmup_steps) == \
        (2, 2.0, 4096, 1.0, 30000)
    assert (c.batch_size, c.buffer_size, c.policy_delay, c.alpha_delay, c.reward_scale) == \
        (256, 10**6, 2, 250, 0.2)
    assert (c.gamma, c.tau, c.hidden, c.lr, c.lr_final, c.alpha_lr) == \
        (0.99, 0.005, (256, 256, 256), 3e-4, 3e-5, 7e-3)
    assert c.tide_points == (0, 5, 10, 15)
    assert presets.get("sdac").num_heads == 1 and presets.get("sdac").num_critics == 2


@pytest.mark.parametrize("over,needle", [
    (dict(num_heads=0), "num_heads=0"),
    (dict(backbone="vae"), "backbone='vae'"),
    (dict(exploration="eps"), "exploration='eps'"),
    (dict(batch_size=512, buffer_size=100), "batch_size=512"),
    (dict(redq_subset=6), "redq_subset=6"),
    (dict(tide_window=0), "tide_window=0"),
    (dict(bootstrap_p=1.5), "bootstrap_p=1.5"),
    (dict(num_heads=1, exploration="tide"), "num_heads >= 2"),
    (dict(backbone="gaussian", exploration="tide"), "exploration='tide'"),
])
def test_bad_config_names_field_and_allowed(over, needle):
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace("[", r"\[")):
        ESACConfig(**over).validate()


def test_unknown_preset_and_env_list_known():
    with pytest.raises(ValueError, match="esac_flow"):
        presets.get("nope")
    with pytest.raises(ValueError, match="point_mass"):
        esac_mjx.train("antt", 100, config=presets.get("quick"))
    with pytest.raises(ValueError, match="num_envs=0"):
        esac_mjx.train("point_mass", 100, config=presets.get("quick"), num_envs=0)
    with pytest.raises(ValueError, match="episode_length=0"):
        esac_mjx.train("point_mass", 100, config=presets.get("quick"), episode_length=0)


def test_help_lists_every_field(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    for name in ("--num-heads", "--tide-window", "--policy-candidates", "--hidden",
                 "--redq-subset"):
        assert name in out


def test_episode_length_default_follows_env():
    parse = cli.build_parser().parse_args
    assert cli.episode_length_of(parse([])) == 100  # point_mass, the embedded default
    assert cli.episode_length_of(parse(["--env", "ant"])) == 1000
    assert cli.episode_length_of(parse(["--env", "playground:CheetahRun"])) == 1000
    assert cli.episode_length_of(parse(["--env", "ant", "--episode-length", "50"])) == 50


def test_cli_rejects_bad_value(capsys, tmp_path):
    assert cli.main(["--num-heads", "0", "--logdir", str(tmp_path / "never")]) == 2
    assert "num_heads=0" in capsys.readouterr().err
    assert cli.main(["--resume", str(tmp_path / "missing")]) == 2
    assert "not a run directory" in capsys.readouterr().err
    started = tmp_path / "started"  # config written, cut before its first checkpoint
    (started / "checkpoints").mkdir(parents=True)
    (started / "config.json").write_text("{}")
    assert cli.main(["--resume", str(started)]) == 2
    assert "has no checkpoint yet" in capsys.readouterr().err
    assert (started / "config.json").read_text() == "{}"  # nothing of the run is touched


def test_cli_refuses_abbreviations_and_leaves_no_stub(capsys, tmp_path):
    for main, argv in ((cli.main, ["--num-timestep", "64"]),
                       (cli.eval_main, [str(tmp_path), "--episode", "3"])):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2 and "unrecognized arguments" in capsys.readouterr().err
    stub = tmp_path / "stub"  # checked by the trainer's own argument checks, before any disk write
    assert cli.main(["--num-envs", "0", "--logdir", str(stub)]) == 2
    assert "num_envs=0" in capsys.readouterr().err and not stub.exists()
    assert cli.main(["--num-evals", "99", "--num-timesteps", "8", "--logdir", str(stub)]) == 2
    assert "num_evals=99" in capsys.readouterr().err and not stub.exists()
    # a refusal that needs the env's sizes: Humanoid's 244-number observation is too wide for
    # the whole-chain kernel, said before the run directory exists
    chain = ["--preset", "esac_flow", "--fused-sampling", "--fused-kernel", "mosaic",
             "--precision", "bf16", "--fused-chain"]
    assert cli.main(["--env", "humanoid", *chain, "--logdir", str(stub)]) == 2
    err = capsys.readouterr().err
    assert "got obs 244, action 17" in err and len(err.strip().splitlines()) == 1
    assert not stub.exists()
    # the Mosaic kernels on a machine without a GPU: one line, before the run directory exists
    mosaic = ["--fused-sampling", "--fused-kernel", "mosaic_approx", "--precision", "bf16",
              "--hidden", "64,64", "--logdir", str(stub)]
    assert cli.main(mosaic) == 2
    err = capsys.readouterr().err
    assert ("fused_kernel='mosaic_approx' runs Hopper GPU kernels; this backend is 'cpu'" in err
            and len(err.strip().splitlines()) == 1 and not stub.exists())


def test_widths_given_as_lists_are_held_as_tuples():
    """A config rebuilt from config.json (lists) equals, and hashes as, the one saved."""
    listed, declared = presets.get("quick", hidden=[16, 16]), presets.get("quick", hidden=(16, 16))
    assert listed == declared and hash(listed) == hash(declared) and listed.hidden == (16, 16)
    assert ESACConfig(critic_hidden=[8]).critic_hidden == (8,)


def test_mosaic_kernels_refused_off_the_gpu_by_every_entry_point(monkeypatch):
    """train() and make_train refuse the Mosaic kernels on a CPU before building anything; the
    Triton kernel (Pallas' interpreter) and a GPU backend pass."""
    import jax

    from esac_mjx import envs, validation
    from esac_mjx.train import make_train
    cfg = presets.get("quick", fused_sampling=True, fused_kernel="mosaic", precision="bf16",
                      hidden=(64, 64))
    with pytest.raises(ValueError, match=r"fused_kernel='mosaic' runs Hopper GPU kernels; this "
                                         r"backend is 'cpu'"):
        esac_mjx.train("point_mass_jax", 256, config=cfg, num_envs=2, num_evals=1)
    with pytest.raises(ValueError, match="use fused_kernel='triton'"):
        make_train(cfg, envs.make_env("point_mass_jax"), num_envs=2, episode_length=10,
                   num_timesteps=64, num_eval_envs=2)
    validation.check_backend(cfg, "gpu")
    validation.check_backend(dataclasses.replace(cfg, fused_kernel="triton"), "cpu")
    validation.check_backend(dataclasses.replace(cfg, fused_sampling=False), "cpu")
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert make_train(cfg, envs.make_env("point_mass_jax"), num_envs=2, episode_length=10,
                      num_timesteps=64, num_eval_envs=2).agent is not None
