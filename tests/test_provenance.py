"""provenance: the device and code a result row names."""
from __future__ import annotations

import json
import os
import subprocess

import jax
import pytest

from benchmarks.rows import emit_row
from esac_mjx import provenance

ZEN4 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse sse2 avx fma avx2 avx512f avx512bw
processor\t: 1
model name\t: AMD EPYC 9R14
flags\t\t: fpu sse sse2 avx fma avx2 avx512f avx512bw
"""
ZEN2 = "model name\t: AMD EPYC 7R32\nflags\t\t: fpu sse sse2 avx fma avx2\n"
GRAVITON = "processor\t: 0\nBogoMIPS\t: 243.75\nFeatures\t: fp asimd sve crc32\n"


@pytest.mark.parametrize("text,want", [(ZEN4, "cpu: AMD EPYC 9R14, avx512f"),
                                       (ZEN2, "cpu: AMD EPYC 7R32, avx2")])
def test_cpu_name_gives_the_model_and_its_widest_isa(text, want):
    assert provenance.cpu_name(text) == want


def test_cpu_name_without_a_model_line_still_names_the_isa():
    name = provenance.cpu_name(GRAVITON)
    assert name.startswith("cpu: ") and name.endswith(", sve") and len(name) > len("cpu: , sve")


def test_cpu_name_of_an_empty_cpuinfo_is_not_empty():
    assert provenance.cpu_name("").startswith("cpu: ") and len(provenance.cpu_name("")) > 5


def test_device_name_on_cpu_names_this_host():
    assert jax.devices()[0].platform == "cpu"
    assert provenance.device_name() == provenance.cpu_name()


@pytest.fixture
def no_commit_cache(monkeypatch):
    monkeypatch.delenv("ESAC_MJX_COMMIT", raising=False)
    provenance.code_commit.cache_clear()
    yield monkeypatch
    provenance.code_commit.cache_clear()


def test_code_commit_prefers_the_environment(no_commit_cache):
    no_commit_cache.setenv("ESAC_MJX_COMMIT", "abc1234")
    assert provenance.code_commit() == "abc1234"


def test_git_commit_is_head_and_says_when_the_tree_differs(tmp_path):
    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t",
                               "-c", "user.email=t@t", *args], capture_output=True, text=True,
                              check=True).stdout.strip()
    assert provenance.git_commit(str(tmp_path)) == ""  # not a checkout
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("commit", "-qm", "one")
    head = git("rev-parse", "--short", "HEAD")
    assert provenance.git_commit(str(tmp_path)) == head != ""
    (tmp_path / "new.py").write_text("")  # untracked files do not change what ran
    assert provenance.git_commit(str(tmp_path)) == head
    (tmp_path / "a.py").write_text("x = 2\n")
    assert provenance.git_commit(str(tmp_path)) == head + "-dirty"


def test_code_commit_is_the_packages_checkout(no_commit_cache):
    here = os.path.dirname(os.path.abspath(provenance.__file__))
    assert provenance.code_commit() == provenance.git_commit(here)


def test_emit_row_adds_the_commit_and_keeps_a_given_one(tmp_path, no_commit_cache):
    no_commit_cache.setenv("ESAC_MJX_COMMIT", "feed123")
    out = str(tmp_path / "rows.jsonl")
    emit_row(out, {"x": 1})
    emit_row(out, {"x": 2, "commit": "0ld0001"})
    with open(out) as f:
        rows = [json.loads(line) for line in f]
    assert rows == [{"x": 1, "commit": "feed123"}, {"x": 2, "commit": "0ld0001"}]
