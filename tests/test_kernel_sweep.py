"""benchmarks/: the kernel sweep's rows against plain XLA and its variant names, and the
interpreter's ring check, on CPU (the kernels in Pallas' interpreter)."""
from __future__ import annotations

import json
import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # repo root


def test_kernel_sweep_rows_agree_with_plain_xla(tmp_path):
    """On CPU the sweep runs the interpreted kernel: every column tiling must compute the XLA
    path's function (tf32 here is exact f32 on CPU; bf16 within its rounding). One block size
    that does not divide the rows (the last block is partial); test_kernels covers others.
    The whole-chain rows say whether each equals the first to the bit: a stagger with one
    warpgroup is the same kernel, exact math is not approx_math."""
    from benchmarks import kernel_sweep
    out = tmp_path / "k.jsonl"
    assert kernel_sweep.main(["--rows", "40", "--fan-in", "11", "--out-dim", "3",
                              "--block-rows", "16", "--col-tiles", "64,0", "--num-warps", "8",
                              "--tile-loops", "1,0", "--chain-steps", "3", "--mosaic", "",
                              "--whole-chain", "1x2a,1x2as,1x2", "--out", str(out)]) == 0
    rows = [json.loads(l) for l in out.read_text().splitlines()]
    whole = [r for r in rows if r.get("path") == "mosaic_chain"]
    assert [r.get("bitwise_equal_first") for r in whole] == [None, True, False]
    assert all(r["max_abs_diff"] < 5e-2 for r in whole)
    fused = [r for r in rows if r.get("path") == "pallas"]
    assert [(r["precision"], r["col_tile"], r["tile_loop"], r["block_rows"]) for r in fused] == [
        (p, c, lp, b) for p in ("bf16", "tf32") for c, lp in ((64, True), (64, False), (0, False))
        for b in (16,)]
    assert all(r["max_abs_diff"] < (1e-4 if r["precision"] == "tf32" else 5e-2) for r in fused)
    assert all(r["ms"] > 0 for r in rows if r.get("path") == "xla")


def test_kernel_sweep_critic_read_agrees_with_plain_xla(tmp_path):
    """--critic-fan-in adds fused_critic's read: 2K critics through the interpreted Mosaic
    kernel against XLA bf16 (on a GPU, the same row is the read's parity check)."""
    from benchmarks import kernel_sweep
    from esac_mjx import presets
    out = tmp_path / "k.jsonl"
    assert kernel_sweep.main(["--rows", "16", "--fan-in", "11", "--out-dim", "3", "--block-rows",
                              "16", "--col-tiles", "0", "--tile-loops", "0", "--chain-steps", "1",
                              "--mosaic", "1x2", "--critic-fan-in", "5", "--out", str(out)]) == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    xla = [r for r in rows if r.get("path") == "xla_critic"]
    fused = [r for r in rows if r.get("path") == "mosaic_critic"]
    assert len(xla) == 1 and xla[0]["critics"] == 2 * presets.get("esac_flow").num_heads
    assert len(fused) == 1 and fused[0]["critic_fan_in"] == 5, fused
    assert fused[0]["max_abs_diff"] < 5e-2, fused  # bf16 roundings, summed in another order


def test_kernel_sweep_mosaic_variants_parsed_and_a_bad_one_refused(tmp_path, capsys,
                                                                   monkeypatch):
    from benchmarks import kernel_sweep

    class _Accepted:                    # a value wrongly let through fails here, before any sweep
        @staticmethod
        def get(name):
            raise AssertionError("a bad variant was accepted")
    assert kernel_sweep._mosaic_variant("2x3a") == (2, 3, True, False)
    assert kernel_sweep._mosaic_variant("1x2") == (1, 2, False, False)
    assert kernel_sweep._mosaic_variant("2x2an") == (2, 2, True, True)
    assert kernel_sweep._chain_variant("2x2a") == (2, 2, True, False, False, False)
    assert kernel_sweep._chain_variant("2x2ar") == (2, 2, True, True, False, False)
    assert kernel_sweep._chain_variant("2x3ap") == (2, 3, True, False, True, False)
    assert kernel_sweep._chain_variant("2x4ars") == (2, 4, True, True, False, True)
    assert kernel_sweep._chain_variant("2x2as") == (2, 2, True, False, False, True)
    monkeypatch.setattr(kernel_sweep, "presets", _Accepted)
    out = tmp_path / "k.jsonl"
    for flag, bad in (("--mosaic", "2x2o"), ("--whole-chain", "2x2an"), ("--whole-chain", "2x2o"),
                      ("--mosaic", "2x2ar"), ("--whole-chain", "2x2pr"),
                      ("--whole-chain", "2x2sr")):
        with pytest.raises(SystemExit) as e:
            kernel_sweep.main([flag, f"2x2,{bad}", "--out", str(out)])
        err = capsys.readouterr().err
        assert e.value.code == 2 and f"{flag} '{bad}'" in err and not out.exists(), err


def test_interpreter_rings_rows_and_a_bad_slot_refused(tmp_path, monkeypatch, capsys):
    from benchmarks import interpreter_rings as ir

    out = tmp_path / "rings.jsonl"
    assert ir.main(["--slots", "1,2", "--out", str(out)]) == 2
    assert "--slots '1,2'" in capsys.readouterr().err and not out.exists()
    # the case script itself needs two warpgroups in the interpreter (too slow for 2 cores):
    # stand-ins that report an error, print nothing, or hang check the rows around it
    for script, want in (("print(5e-4)", {"max_abs_err": 5e-4, "ok": True}),
                         ("print(0.5)", {"max_abs_err": 0.5, "ok": False}),
                         ("import sys; sys.exit(3)", {"error": "exit 3"}),
                         ("import time; time.sleep(5)", {"error": "no result in 0.5 s"})):
        monkeypatch.setattr(ir, "CASE", script)
        out.unlink(missing_ok=True)
        assert ir.main(["--slots", "2", "--timeout", "0.5" if "sleep" in script else "30",
                        "--out", str(out)]) == 0
        rows = [json.loads(line) for line in out.read_text().splitlines()]
        assert [(r["slots"], r["stagger"]) for r in rows] == [(2, False), (2, True)]
        for r in rows:
            assert {k: r[k] for k in want} == want, (script, r)
