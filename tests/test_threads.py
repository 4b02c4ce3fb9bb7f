"""--threads on every command that computes, and OpenMP set up before torch is imported."""
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from animateme.errors import AnimateMeError
from animateme.threads import (IDLE_SPINCOUNT, _threads_from_argv, check_threads, default_threads, openmp_env,
                               other_load, set_threads)

SRC = str(Path(__file__).resolve().parents[1] / "src")


def _env(**kw):
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OMP_WAIT_POLICY")}
    env["PYTHONPATH"] = SRC + os.pathsep + env.get("PYTHONPATH", "")
    env.update(kw)
    return env


def test_check_threads():
    assert check_threads(1) == 1 and check_threads("3") == 3
    for bad in (0, -2, "x", 1.5, None):
        with pytest.raises(AnimateMeError, match=r"--threads: expected an integer >= 1"):
            check_threads(bad)
    assert 1 <= default_threads() <= 8
    assert _threads_from_argv(["generate", "--threads", "3"]) == 3
    assert _threads_from_argv(["generate", "--threads=2", "-o", "x"]) == 2
    assert _threads_from_argv(["generate", "--threads", "0"]) is None
    assert _threads_from_argv(["generate"]) is None


def test_set_threads_applies_and_respects_the_environment(monkeypatch):
    n0 = torch.get_num_threads()
    try:
        assert set_threads(1) == 1 and torch.get_num_threads() == 1
        monkeypatch.setenv("OMP_NUM_THREADS", "2")
        assert set_threads(None) == 2 and torch.get_num_threads() == 2
        monkeypatch.delenv("OMP_NUM_THREADS")
        assert set_threads(None) == default_threads()
        with pytest.raises(AnimateMeError, match="--threads"):
            set_threads(0)
    finally:
        torch.set_num_threads(n0)


def test_openmp_env_from_the_command_line_the_environment_and_the_load():
    d = str(default_threads())
    # unknown load: the passive policy, all cores (the safe choice)
    assert openmp_env(["generate", "--threads", "1"], {"OMP_NUM_THREADS": "2"}) == \
        {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    assert openmp_env(["generate"], {"OMP_NUM_THREADS": "1"}) == {"OMP_WAIT_POLICY": "PASSIVE"}  # the user's
    assert openmp_env(["generate"], {}) == {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": d, "MKL_NUM_THREADS": d}
    assert openmp_env(["train", "--threads", "2"], {"OMP_WAIT_POLICY": "ACTIVE"}) == \
        {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}
    # idle: libgomp's own spin-then-sleep with a short spin, all cores
    assert openmp_env(["generate"], {}, load=0.1) == \
        {"GOMP_SPINCOUNT": IDLE_SPINCOUNT, "OMP_NUM_THREADS": d, "MKL_NUM_THREADS": d}
    assert openmp_env(["generate"], {"GOMP_SPINCOUNT": "5"}, load=0.0) == {"OMP_NUM_THREADS": d, "MKL_NUM_THREADS": d}
    # busy: passive, and only the cores left free unless --threads says otherwise
    free = str(max(1, min(int(d), round((os.cpu_count() or 1) - 1.0))))
    assert openmp_env(["generate"], {}, load=1.0) == \
        {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": free, "MKL_NUM_THREADS": free}
    assert openmp_env(["generate"], {}, load=64.0)["OMP_NUM_THREADS"] == "1"
    assert openmp_env(["generate", "--threads", "2"], {}, load=1.0) == \
        {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}


def test_other_load_sees_a_busy_process():
    if not os.path.exists("/proc/stat"):
        pytest.skip("no /proc/stat on this system")
    before = other_load(0.2)
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        import time

        time.sleep(0.3)
        during = other_load(0.3)
    finally:
        busy.kill()
        busy.wait()
    assert before is not None and 0.0 <= before <= (os.cpu_count() or 1) + 0.01
    assert during is not None and during >= 0.7, during  # one core's worth (at least)


CODE = ("import sys; from animateme.threads import early_configure; early_configure(sys.argv[1:]); import os, torch; "
        "print(torch.get_num_threads(), os.environ['OMP_NUM_THREADS'], os.environ['OMP_WAIT_POLICY'])")


def test_early_configure_sets_openmp_before_torch():
    """In a fresh process torch's intra-op pool takes the count (capped at the cores)."""
    out = subprocess.run([sys.executable, "-c", CODE, "generate", "--threads", "2"],
                         env=_env(OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE"),
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == [str(min(2, os.cpu_count())), "2", "PASSIVE"]


@pytest.mark.parametrize("argv", [
    ["generate", "--threads", "0"],
    ["demo", "--threads", "0"],
    ["evaluate", "--data", "missing.npz", "--threads", "0"],
    ["baseline", "train", "mean", "--data", "missing.npz", "--out", "o", "--threads", "-1"],
    ["generate-texture", "--threads", "0"],
    ["train-texture", "--data", "missing", "--out", "o", "--threads", "0"],
    ["train", "--data", "missing.npz", "--out", "o", "--threads", "-1"],
])
def test_every_computing_command_validates_threads_first(argv, tmp_path, monkeypatch, capsys):
    from animateme.cli import main

    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "error: --threads: expected an integer >= 1" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written


def test_generate_runs_with_the_requested_threads(monkeypatch, tmp_path):
    """The command hands torch the count before any work (the API call sees it)."""
    import animateme.generation as gen
    from animateme.cli import main

    seen = {}

    class Stop(Exception):
        pass

    def fake_generate(*a, **kw):
        seen["threads"] = torch.get_num_threads()
        raise Stop

    monkeypatch.setattr(gen, "generate", fake_generate)
    n0 = torch.get_num_threads()
    try:
        for n in (1, 2):
            with pytest.raises(Stop):
                main(["generate", "--threads", str(n), "-o", str(tmp_path / "o")])
            assert seen["threads"] == n
    finally:
        torch.set_num_threads(n0)


def test_early_configure_skips_the_load_probe_when_nothing_depends_on_it(monkeypatch):
    import animateme.threads as th

    calls = []
    monkeypatch.setattr(th, "other_load", lambda *a: calls.append(1) or 0.0)
    monkeypatch.setattr(th.sys, "modules", {k: v for k, v in sys.modules.items() if k != "torch"})
    env = {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}
    monkeypatch.setattr(th.os, "environ", env)   # (nothing leaks into this process's environment)
    th.early_configure(["generate"])
    assert calls == [] and env == {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"}  # no probe
    del env["OMP_WAIT_POLICY"]
    th.early_configure(["generate"])
    assert calls == [1] and env.get("GOMP_SPINCOUNT") == th.IDLE_SPINCOUNT   # the policy follows the load
