"""Training never deletes what it did not write, says what a resume changes, refuses the rest, and
locks its run folder."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from robobert.cli import main
from robobert.config import ConfigError
from robobert.files import FolderBusyError
from robobert.train import load_run_config, train
from robobert.train.logging import read_metrics
from robobert.train.optim import lr_factor
from robobert.train.testing import micro_run_config, micro_setup

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    return micro_setup(tmp_path_factory.mktemp("train_safety_data"))


def _one_error(err: str) -> bool:
    """One ``error:`` line and no traceback (progress bars of model loading may share stderr)."""
    return sum(line.startswith("error:") for line in err.splitlines()) == 1 and "Traceback" not in err


def _tree(folder):
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_a_new_run_refuses_a_run_folder_or_a_foreign_folder_unless_overwrite(setup, tmp_path, capsys):
    run = tmp_path / "run"
    cfg = micro_run_config(setup, run, recipe="stage1", steps=2)
    train(cfg, progress=False)
    (run / "policy" / "eval-playtable-D").mkdir()
    (run / "policy" / "eval-playtable-D" / "chains.jsonl").write_text("{}\n")
    before = _tree(run)
    capsys.readouterr()
    rc = main(["train", "--config", str(run / "run_config.json"), "--out", str(run), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "holds a training run" in err and "--resume" in err and _one_error(err)
    assert _tree(run) == before
    train(cfg, progress=False, overwrite=True)
    err = capsys.readouterr().err
    assert "--overwrite: deleting" in err and "stage1" in err and "keeping 1 file" in err
    assert (run / "policy" / "eval-playtable-D" / "chains.jsonl").read_text() == "{}\n"

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    with pytest.raises(ConfigError, match="not empty and is not a training run"):
        train(micro_run_config(setup, foreign, recipe="stage1", steps=1), progress=False)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    train(micro_run_config(setup, foreign, recipe="stage1", steps=1), progress=False, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "keep" and (foreign / "policy" / "model.safetensors").is_file()


def test_resume_keeps_evaluations_in_the_policy_folder_and_extends_the_last_stage(setup, tmp_path, capsys):
    run = tmp_path / "run"
    train(micro_run_config(setup, run, recipe="two-stage", steps=2), progress=False)
    ev = run / "policy" / "eval-playtable-D"
    ev.mkdir()
    (ev / "results.json").write_text("{}")
    (run / "stage2" / "policy" / "eval-x").mkdir()
    weights = (run / "policy" / "model.safetensors").read_bytes()
    assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 0
    assert (ev / "results.json").is_file() and (run / "policy" / "model.safetensors").read_bytes() == weights
    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--quiet", "--steps-stage2", "4"]) == 0
    out = capsys.readouterr().out
    assert "stage2: resuming at step 2 of 4 with stage2.train.steps: 2 -> 4" in out and "stage2: 4 steps" in out
    assert (ev / "results.json").is_file() and (run / "stage2" / "policy" / "eval-x").is_dir()
    assert (run / "policy" / "model.safetensors").read_bytes() != weights
    assert json.loads((run / "stage2" / "DONE.json").read_text())["steps"] == 4
    rc = main(["train", "--out", str(run), "--resume", "--quiet", "--steps", "6"])  # stage 1 is done
    assert rc == 2 and "stage1 is finished" in capsys.readouterr().err
    # --lr applies to every stage; the finished stage 1 keeps the record of what it was trained with
    assert main(["train", "--out", str(run), "--resume", "--quiet", "--steps-stage2", "5", "--lr", "0.005"]) == 0
    captured = capsys.readouterr()
    assert "note: stage1 is finished" in captured.err and "stage2.train.lr: 0.001 -> 0.005" in captured.out
    saved = load_run_config(run)
    assert saved.stage1.train.lr == 0.001 and saved.stage2.train.lr == 0.005 and saved.stage2.train.steps == 5


def test_resume_applies_a_new_learning_rate_and_refuses_what_changes_the_run(setup, tmp_path, capsys):
    run = tmp_path / "run"
    cfg = micro_run_config(setup, run, recipe="stage1", steps=8, checkpoint_every=2, warmup_steps=2)
    assert not train(cfg, stop_after=3, progress=False).completed
    for option, value, field in (("--seed", "5", "stage1.train.seed"), ("--batch-size", "2", "stage1.train.batch_size"),
                                 ("--no-augment", None, "data.augment")):
        rc = main(["train", "--out", str(run), "--resume", "--quiet", option, *([value] if value else [])])
        err = capsys.readouterr().err
        assert rc == 2 and field in err and "start a new run folder" in err and _one_error(err)
    assert load_run_config(run).stage1.train.seed == 0  # nothing refused reached run_config.json
    rc = main(["train", "--out", str(run), "--resume", "--quiet", "--steps", "2"])
    assert rc == 2 and "already at step 3" in capsys.readouterr().err

    assert main(["train", "--out", str(run), "--resume", "--quiet", "--lr", "0.01"]) == 0
    assert "stage1.train.lr: 0.001 -> 0.01" in capsys.readouterr().out
    rows = {int(r["step"]): r for r in read_metrics(run / "stage1" / "metrics.csv")}
    tc = load_run_config(run).stage1.train
    assert tc.lr == 0.01
    # the rate logged at step k is the one the schedule sets for the step after it: base x lr_factor(k)
    lrs = [v for k, v in rows[4].items() if k.startswith("train/lr_")]
    assert lrs and all(abs(v - 0.01 * lr_factor(4, tc)) < 1e-12 for v in lrs)  # applied to every group
    assert all(abs(v - 0.001 * lr_factor(3, tc)) < 1e-12 for k, v in rows[3].items() if k.startswith("train/lr_"))


def test_an_edited_architecture_is_a_one_line_error(setup, tmp_path, capsys):
    run = tmp_path / "run"
    train(micro_run_config(setup, run, recipe="stage1", steps=6, checkpoint_every=2), stop_after=2, progress=False)
    path = run / "run_config.json"
    data = json.loads(path.read_text())
    data["policy"]["unet"]["down_dims"] = [16, 48]
    path.write_text(json.dumps(data))
    rc = main(["train", "--out", str(run), "--resume", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "policy.unet.down_dims" in err and _one_error(err)
    # a checkpoint of an earlier version records no config: the weights' load names the mismatch
    trainer = run / "stage1" / "checkpoints" / "step_0000002" / "state" / "trainer.json"
    state = json.loads(trainer.read_text())
    del state["extra"]["run_config"]
    trainer.write_text(json.dumps(state))
    rc = main(["train", "--out", str(run), "--resume", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "size mismatch" in err and "architecture cannot change" in err and _one_error(err)


def test_a_moved_run_folder_resumes_where_it_is(setup, tmp_path):
    old = tmp_path / "old"
    train(micro_run_config(setup, old, recipe="stage1", steps=4, checkpoint_every=2), stop_after=2, progress=False)
    new = tmp_path / "moved"
    shutil.move(old, new)
    result = train(load_run_config(new), resume=True, progress=False)
    assert result.completed and result.stages[0].resumed_from == 2 and not old.exists()
    assert load_run_config(new).out == str(new)


def test_first_loss_logged_after_a_resume_averages_the_same_steps(setup, tmp_path):
    common = dict(recipe="stage1", steps=8, checkpoint_every=8, log_every=4)
    train(micro_run_config(setup, tmp_path / "full", **common), progress=False)
    part = micro_run_config(setup, tmp_path / "part", **common)
    train(part, stop_after=2, progress=False)  # stopped mid-window: steps 1-2 of the window 1-4
    train(part, resume=True, progress=False)
    full = {r["step"]: r["train/loss"] for r in read_metrics(tmp_path / "full" / "stage1" / "metrics.csv")
            if "train/loss" in r}
    resumed = {r["step"]: r["train/loss"] for r in read_metrics(tmp_path / "part" / "stage1" / "metrics.csv")
               if "train/loss" in r}
    # equal up to float rounding: the resumed process may pick another thread count on a busy machine
    # (seen: 1.0486658 against 1.0486657); averaging other steps moves the figure by far more than 1e-5
    assert sorted(full) == [4, 8] and sorted(resumed) == [4, 8]
    assert [resumed[s] for s in (4, 8)] == pytest.approx([full[s] for s in (4, 8)], rel=1e-5)


_HOLD = ("import sys, time; from robobert.files import FolderLock; FolderLock(sys.argv[1], 'training').acquire(); "
         "print('held', flush=True); time.sleep(120)")


def test_a_second_training_on_the_same_folder_is_refused_and_a_dead_holder_is_stale(setup, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(run)], stdout=subprocess.PIPE, text=True,
                              env=dict(os.environ))
    try:
        assert holder.stdout.readline().strip() == "held"
        cfg = micro_run_config(setup, run, recipe="stage1", steps=1)
        with pytest.raises(FolderBusyError, match=f"pid {holder.pid}"):
            train(cfg, progress=False)
        rc = main(["train", "--config", _saved(cfg, tmp_path), "--out", str(run), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2 and "in use by another training process" in err and _one_error(err)
        assert sorted(p.name for p in run.iterdir()) == [".robobert.lock"]  # nothing written
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    time.sleep(0.1)
    assert train(cfg, progress=False).completed  # the dead holder's lock file is stale: taken over


def _saved(cfg, tmp_path) -> str:
    path = tmp_path / "cfg.json"
    cfg.save(path)
    return str(path)


def test_a_run_that_never_wrote_a_checkpoint_starts_anew_without_overwrite(setup, tmp_path):
    run = tmp_path / "run"
    cfg = micro_run_config(setup, run, recipe="stage1", steps=1)
    cfg.save(run / "run_config.json")  # what a run that failed while loading its encoders leaves
    (run / "notes.txt").write_text("keep")
    assert train(cfg, progress=False).completed
    assert (run / "notes.txt").read_text() == "keep"
