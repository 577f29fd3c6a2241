"""The thread choice on shared machines: chosen from the free cores, applied, reported, overridable."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from robobert.runtime import threads
from robobert.runtime.threads import ThreadChoice, ThreadGovernor, choose_threads, free_cores

SPIN = "import time\nend = time.time() + float(__import__('sys').argv[1])\nwhile time.time() < end: pass\n"


def test_free_cores_from_the_load_of_other_processes():
    assert choose_threads(busy=0.1, cores=2).threads == 2
    assert choose_threads(busy=1.6, cores=2).threads == 1
    assert choose_threads(busy=7.0, cores=2).threads == 1       # never below one
    assert choose_threads(busy=0.0, cores=8, workers=3).threads == 2  # side-by-side workers share the cores
    assert free_cores(4, None) == 4  # load not measurable: every usable core
    assert free_cores(4, 1.4) == 3 and free_cores(4, 1.6) == 2


def test_requested_threads_win_and_bad_counts_are_refused():
    choice = choose_threads(3, busy=1.9, cores=2)
    assert choice.threads == 3 and "as asked with --threads" in choice.describe()
    with pytest.raises(ValueError, match="--threads must be >= 1"):
        choose_threads(0)


def test_load_sampler_sees_a_busy_process_beside_it():
    rival = subprocess.Popen([sys.executable, "-c", SPIN, "3"])
    try:
        time.sleep(0.5)
        sampler = threads.LoadSampler()
        time.sleep(1.0)
        busy = sampler.sample()
    finally:
        rival.kill()
        rival.wait()
    assert busy is not None and busy >= 0.5, busy  # the rival gets at least half a core, even on a shared machine


def test_load_sampler_leaves_out_its_own_process(monkeypatch):
    readings = iter([(1000, 4000, 300), (1150, 4200, 400)])  # (busy, total) jiffies of 2 CPUs, own jiffies
    monkeypatch.setattr(threads.LoadSampler, "_read", staticmethod(lambda: next(readings)))
    monkeypatch.setattr(threads.os, "cpu_count", lambda: 2)
    sampler = threads.LoadSampler()
    # 150 busy jiffies of 200, 100 of them this process's: the others kept 50 / 200 of 2 CPUs busy
    assert sampler.sample() == pytest.approx(0.5)


def test_governor_drops_threads_when_others_start():
    before = torch.get_num_threads()
    rival = subprocess.Popen([sys.executable, "-c", SPIN, "3"])
    try:
        governor = ThreadGovernor(ThreadChoice(threads=2, cores=2, busy=0.0, requested=None), every_s=0.0)
        time.sleep(1.0)
        changed = governor.tick()
    finally:
        rival.kill()
        rival.wait()
        torch.set_num_threads(before)
    assert changed is not None and changed.threads == 1, changed
    assert "one per free core" in changed.describe()
    fixed = ThreadGovernor(ThreadChoice(threads=2, cores=2, busy=None, requested=2), every_s=0.0)
    assert fixed.tick() is None  # --threads is never changed


def test_apply_sets_torch_threads():
    before = torch.get_num_threads()
    try:
        threads.apply(ThreadChoice(threads=1, cores=2, busy=None, requested=1))
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_cli_leaves_the_wait_policy_to_the_user_and_reports_the_choice(tmp_path):
    from robobert.train.testing import micro_setup

    setup = micro_setup(tmp_path / "data")
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "KMP_BLOCKTIME")}
    code = ("import sys, torch\nfrom robobert.cli import main\nrc = main(sys.argv[1:])\n"
            "print('THREADS', torch.get_num_threads())\nsys.exit(rc)\n")
    out = subprocess.run([sys.executable, "-c", code, "train", "--preset", "tiny", "--data", str(setup.store),
                          "--out", str(tmp_path / "run"), "--recipe", "stage1", "--steps", "1", "--batch-size", "2",
                          "--no-tensorboard", "--quiet", "--threads", "1"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "torch threads: 1" in out.stdout and "as asked with --threads" in out.stdout
    assert "OpenMP default (spinning)" in out.stdout  # PASSIVE made an idle 2-thread step 1.85x slower
    assert "THREADS 1" in out.stdout


def test_train_chooses_threads_itself_and_prints_them(tmp_path, capsys):
    from robobert.train import train
    from robobert.train.testing import micro_run_config, micro_setup

    setup = micro_setup(tmp_path / "data")
    before = torch.get_num_threads()
    try:
        train(micro_run_config(setup, tmp_path / "run", steps=1), progress=False)
        line = [ln for ln in capsys.readouterr().out.splitlines() if "torch threads:" in ln]
        assert line and "one per free core" in line[0], line
        chosen = int(line[0].split("torch threads: ")[1].split(",")[0].split()[0])
        assert torch.get_num_threads() == chosen
    finally:
        torch.set_num_threads(before)


def test_niced_background_work_is_not_counted_where_niceness_holds():
    """A rival started with ``nice 19`` shows in /proc/stat's nice column: counted as free cores when niced
    work yields to this process, as busy when it does not (autogroup scheduling, or this process niced)."""
    rival = subprocess.Popen([sys.executable, "-c", SPIN, "3"], preexec_fn=lambda: os.nice(19))

    def rival_ticks() -> int:  # utime + stime of the rival, in clock ticks (/proc/PID/stat fields 14 and 15)
        fields = Path(f"/proc/{rival.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])

    try:
        time.sleep(0.5)
        free0, busy0 = threads._cpu_jiffies(niced_yields=True), threads._cpu_jiffies(niced_yields=False)
        ran0 = rival_ticks()
        time.sleep(1.0)
        free1, busy1 = threads._cpu_jiffies(niced_yields=True), threads._cpu_jiffies(niced_yields=False)
        ran = rival_ticks() - ran0
    finally:
        rival.kill()
        rival.wait()
    niced = (busy1[0] - busy0[0]) - (free1[0] - free0[0])
    ticks = os.sysconf("SC_CLK_TCK")
    if ran < 0.3 * ticks:  # a niced process only runs where the cores have time left
        pytest.skip(f"the machine is busy: the niced rival ran {ran} of {ticks} ticks in the window")
    assert niced >= 0.8 * ran, (niced, ran)  # the rival's own time is in the nice column


def test_niced_work_yields_only_where_the_kernel_honours_niceness(monkeypatch, tmp_path):
    flag = tmp_path / "sched_autogroup_enabled"
    real_path = threads.Path
    monkeypatch.setattr(threads, "Path", lambda p: flag if p == "/proc/sys/kernel/sched_autogroup_enabled" else real_path(p))
    monkeypatch.setattr(threads.os, "getpriority", lambda *a: 0)
    flag.write_text("1\n")
    assert not threads.niced_work_yields()  # autogroup: a niced job in another session competes anyway
    flag.write_text("0\n")
    assert threads.niced_work_yields()
    flag.unlink()
    assert threads.niced_work_yields()  # no autogroup in this kernel
    monkeypatch.setattr(threads.os, "getpriority", lambda *a: 10)
    assert not threads.niced_work_yields()  # this process is niced itself: niced rivals are its peers
