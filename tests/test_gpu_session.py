"""Every `python3 -m MODULE ARGS` in benchmarks/gpu_session.sh parses with MODULE's own argparse,
and every method / setting it names exists: a renamed flag must fail here, not in a GPU call
(device time is a few scarce minutes per session)."""
from __future__ import annotations

import argparse
import importlib
import pathlib
import re
import shlex

import pytest

SCRIPT = pathlib.Path(__file__).parents[1] / "benchmarks" / "gpu_session.sh"


class Parsed(Exception):
    def __init__(self, ns: argparse.Namespace):
        self.ns = ns


def commands(text: str) -> list[tuple[str, list[str]]]:
    """(module, argv) of each python3 -m call, shell values filled in with stand-ins."""
    text = text.replace("\\\n", " ")
    method_lists = re.findall(r"\bM=([\w,]+)", text)
    # Plain shell variables (d=runs/exp, common="--num-seeds 3 ..."): their first value, twice
    # over for one nested in another; loop variables and the script's own are filled in below.
    assigned: dict[str, str] = {}
    for name, quoted, bare in re.findall(r"\b([A-Za-z]\w*)=(?:\"([^\"]*)\"|([^\s;\"]+))", text):
        if name not in ("M", "m", "r", "out", "mode", "budget", "t0", "args", "share"):
            assigned.setdefault(name, quoted or bare)
    for _ in range(2):
        for name, value in assigned.items():
            text = re.sub(rf"\${name}\b", lambda _m, v=value: v, text)
    out = []
    for line in text.splitlines():
        for m in re.finditer(r"python3 -m ([\w.]+)(.*)", line):
            module, rest = m.group(1), m.group(2)
            rest = re.split(r"\s(?:2>&1|>|\||;|&&)", " " + rest)[0]
            rest = re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", rest)        # ${VAR:-default} -> default
            rest = re.sub(r"\$\(\(.*?\)\)", "100", rest.replace("$(left)", "100"))
            rest = rest.replace("$out", "/tmp/out").replace("$M", method_lists[0] if method_lists else "sac")
            rest = rest.replace("$m ", "shared ").replace("$m\"", "shared\"")
            if "$" in rest:  # assembled elsewhere in the script ($args, $sel): not checked here
                continue
            out.append((module, shlex.split(rest)))
    return out


def test_script_is_found_and_has_its_commands():
    cmds = commands(SCRIPT.read_text())
    assert len(cmds) >= 15, cmds
    assert {"benchmarks.throughput", "benchmarks.kernel_sweep", "benchmarks.scaling",
            "experiments.collapse", "esac_mjx.cli"} <= {m for m, _ in cmds}


@pytest.mark.parametrize("module,argv", commands(SCRIPT.read_text()),
                         ids=lambda v: v if isinstance(v, str) else " ".join(v)[:60])
def test_gpu_session_command_parses(module, argv, monkeypatch):
    original = argparse.ArgumentParser.parse_args

    def parse_only(self, args=None, namespace=None):
        ns = original(self, args, namespace)
        raise Parsed(ns)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_only)
    with pytest.raises(Parsed) as got:
        importlib.import_module(module).main(argv)
    ns = got.value.ns
    if module in ("benchmarks.throughput", "benchmarks.scaling"):
        from benchmarks.throughput import METHODS, SETTINGS
        assert set(getattr(ns, "methods", "sac").split(",")) <= set(METHODS)
        assert set(getattr(ns, "settings", "paper").split(",")) <= set(SETTINGS)


def test_every_method_list_exists():
    from benchmarks.throughput import METHODS
    for methods in re.findall(r"\bM=([\w,]+)", SCRIPT.read_text()) + re.findall(
            r"--methods ([\w,]+)", SCRIPT.read_text().replace("\\\n", " ")):
        assert set(methods.split(",")) <= set(METHODS), methods
