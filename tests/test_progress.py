"""Progress: rich bars on a terminal, a plain line per stage otherwise, nothing with --quiet."""
import io

import pytest
import torch

from animateme.cli.progress import PlainReporter, progress_reporter
from animateme.diffusion import DiffusionSchedule, sample


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_plain_reporter_prints_one_line_per_stage_and_heartbeats_long_ones():
    out, clock = io.StringIO(), Clock()
    rep = PlainReporter(out, every_s=10.0, clock=clock)
    rep("sampling", 0, 4)
    for i in range(1, 5):
        clock.t += 1.0
        rep("sampling", i, 4)
    assert out.getvalue().splitlines() == ["sampling: 4/4 done in 4.0 s"]
    # a long stage: a line at most every 10 s with an ETA, then its final line
    out.seek(0), out.truncate()
    rep("evaluating items", 0, 100)
    for i in range(1, 101):
        clock.t += 0.5
        rep("evaluating items", i, 100)
    lines = out.getvalue().splitlines()
    assert lines[-1] == "evaluating items: 100/100 done in 50.0 s"
    assert lines[0] == "evaluating items: 20/100 (10.0 s, ETA 40.0 s)"
    assert len(lines) == 5  # 20, 40, 60, 80 and the final line
    # the same stage again (the demo's sampling, per expression) starts over
    out.seek(0), out.truncate()
    rep("sampling", 0, 2)
    clock.t += 3.0
    rep("sampling", 2, 2)
    assert out.getvalue().splitlines() == ["sampling: 2/2 done in 3.0 s"]


class FakeTTY(io.StringIO):
    def isatty(self):
        return True


def test_terminal_gets_rich_bars_with_eta_and_quiet_gets_nothing():
    tty = FakeTTY()
    with progress_reporter(stream=tty) as report:
        report("sampling", 0, 10)
        report("sampling", 10, 10)
        report("sampling", 0, 5)  # restarted: the bar resets, no second bar
        report("sampling", 5, 5)
    text = tty.getvalue()
    assert "sampling" in text and "ETA" in text and "5/5" in text
    plain = io.StringIO()
    with progress_reporter(stream=plain) as report:
        report("sampling", 0, 3)
        report("sampling", 3, 3)
    assert plain.getvalue().startswith("sampling: 3/3 done in")
    quiet = FakeTTY()
    with progress_reporter(True, stream=quiet) as report:
        report("sampling", 3, 3)
    assert quiet.getvalue() == ""


def _mock(x, t, cond):
    return 0.1 * x


@pytest.mark.parametrize("branch_step,expect", [(50, 50), (20, 70)])
def test_sampler_announces_its_calls_then_counts_each(branch_step, expect):
    seen = []
    sample(_mock, {"signal": torch.zeros(1, 3, 2)}, (4, 3), schedule=DiffusionSchedule(num_steps=50),
           branch_step=branch_step, progress=lambda d, t: seen.append((d, t)))
    assert seen[0] == (0, expect) and seen[-1] == (expect, expect)
    assert [d for d, _ in seen] == list(range(expect + 1))


def _run(capsys, *args):
    from animateme.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["generate", "--sampler", "dpm++2m", "--steps", "3", "--frames", "3", "--no-video", "--threads", "1",
              *args])
    assert exc.value.code == 0
    return capsys.readouterr()


def test_generate_reports_stages_when_not_a_terminal_and_quiet_silences_them(tmp_path, capsys):
    r = _run(capsys, "-o", str(tmp_path / "a"))
    lines = r.err.splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["sampling", "writing outputs"]
    assert lines[0].startswith("sampling: 3/3 done in ")
    assert "3 network calls" in r.out
    q = _run(capsys, "-o", str(tmp_path / "b"), "--quiet")
    assert q.err == "" and "3 network calls" in q.out
    assert (tmp_path / "b" / "animation.npz").is_file()
