"""End to end: ``robobert quickstart`` from nothing to results.json on a very small budget, then a
second run that resumes without redoing finished phases; and the ablation driver on the same data."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from robobert.ablation import VARIANTS, augment_config, store_camera_sizes, summarize
from robobert.config import ConfigError
from robobert.quickstart import (PHASES, QuickstartConfig, estimate_seconds, measured_speed, plan, planned_steps,
                                 replan, run_quickstart, train_policy)

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _tiny(out) -> QuickstartConfig:
    return plan(2.0, workers=1, out=str(out), tasks="open_drawer,turn_on_led", episodes_per_task=1, follow_up_tasks=0,
                steps_stage1=6, steps_stage2=4, batch_size=4, chains=2, max_steps=12, video_chains=1,
                grounding_frames=6, grounding_frames_per_batch=2)


def test_plan_scales_with_budget():
    small, large = plan(10), plan(60)
    assert large.episodes_per_task >= small.episodes_per_task
    assert large.steps_stage1 > small.steps_stage1 and large.steps_stage2 > small.steps_stage2
    assert large.chains > small.chains
    with pytest.raises(ConfigError):
        plan(0)
    with pytest.raises(ConfigError, match="unseen"):
        QuickstartConfig(train_scenes=["A", "D"], eval_scene="D")


def test_default_plan_is_the_measured_one():
    """The default budget records 5 demonstrations per task and scene and evaluates 100 chains (the README's
    run), in moved and traded layouts with the readout's target and gripper positions given to the action head,
    one observation frame per sample. Its estimate at the reference speed is 40 minutes; in the scenes' own
    layouts, which record faster, it keeps the steps and finishes sooner."""
    from robobert.quickstart.budget import JITTERED_DEMO_FACTOR

    cfg = plan(40)
    assert (cfg.episodes_per_task, cfg.steps_stage1, cfg.steps_stage2, cfg.chains) == (5, 2505, 1253, 100)
    assert cfg.instruction_contrast == 0.1  # its step costs INSTRUCTION_CONTRAST_STEP_FACTOR: fewer steps
    assert plan(40, instruction_contrast=0.0).steps_stage1 == pytest.approx(2505 * 1.07, abs=2)
    assert (cfg.pretrained_grounding, cfg.unet_widths) == ("playtable", [32, 64, 128])
    assert cfg.obs_steps == 1 and (cfg.augment, cfg.mixup) == (True, False)
    assert (cfg.fixture_swap, cfg.fixture_jitter, cfg.fixture_lights_apart, cfg.random_looks) == (0.5, 0.15, True, 0.5)
    assert (cfg.grounding_condition, cfg.grounding_target, cfg.grounding_weight) == ("target+gripper", "named", 0.2)
    own = plan(40, fixture_jitter=0.0, fixture_lights_apart=False)
    assert (own.steps_stage1, own.steps_stage2) == (cfg.steps_stage1, cfg.steps_stage2)
    assert 38 * 60 <= sum(estimate_seconds(own).values()) < 39 * 60
    moved, still = estimate_seconds(cfg)["collect"], estimate_seconds(own)["collect"]
    assert moved == pytest.approx(still * JITTERED_DEMO_FACTOR)
    assert 39.9 * 60 < sum(estimate_seconds(cfg).values()) < 40.1 * 60
    # the last default run (QF) recorded in 522.7 s and converted in 139.9 s where the probe had read 1.368:
    # the phases ran at 1.035, and training gets the steps that keep 40 minutes at that speed
    probed = plan(40, speed=1.368)
    done = {"collect": {"seconds": 522.7, "resumed": False}, "convert": {"seconds": 139.9, "resumed": False}}
    again = replan(probed, done)
    assert again.speed == pytest.approx(1.035, abs=0.002)
    assert (again.steps_stage1, again.steps_stage2) == planned_steps(probed, again.speed)
    assert again.steps_stage1 + again.steps_stage2 > 1.3 * (probed.steps_stage1 + probed.steps_stage2)
    assert sum(estimate_seconds(again).values()) == pytest.approx(40 * 60, rel=0.01)
    # the narrower head (0.805 of the step) and stage 1's frozen leading blocks (0.90 of a stage-2 step) buy
    # the steps of the same training time
    wide = plan(40, pretrained_grounding="none", unet_widths=[64, 128, 256])
    ratio = (cfg.steps_stage1 + cfg.steps_stage2) / (wide.steps_stage1 + wide.steps_stage2)
    assert ratio == pytest.approx(1 / (0.805 * (2 / 3 * 0.90 + 1 / 3)), rel=0.005)
    assert estimate_seconds(cfg)["train"] == pytest.approx(estimate_seconds(wide)["train"], rel=0.005)


@pytest.mark.slow
def test_quickstart_end_to_end_then_resume(tmp_path):
    cfg = _tiny(tmp_path / "qs")
    logs: list[str] = []
    results = run_quickstart(cfg, progress=False, log=logs.append)
    out = tmp_path / "qs"
    summary = results["summary"]
    assert summary["num_chains"] == 2
    assert 0.0 <= summary["avg_len"] <= 5.0
    assert len(summary["success_rates"]) == 5
    assert summary["per_task"], "per-task success counts are reported"
    assert set(PHASES[:-1]) <= set(results["quickstart"]["phase_seconds"])
    for name in ("results.md", "success_by_length.png", "success_by_task.png", "loss_curve_stage1.png",
                 "loss_curve_stage2.png",
                 "policy/config.json", "policy/model.safetensors", "policy/demonstrations.json"):
        assert (out / name).is_file(), name
    assert list(out.glob("rollout.*")), "a rollout video of the first chain"
    # grounding frames rendered beside the data, at the store's sizes, and drawn by both stages
    frames = json.loads((out / "grounding_frames" / "manifest.json").read_text())
    assert frames["n_frames"] == 6 and frames["sizes"] == {"rgb_static": [96, 96], "rgb_gripper": [84, 84]}
    run_cfg = json.loads((out / "train" / "run_config.json").read_text())
    assert run_cfg["data"]["grounding_frames"] == str(out / "grounding_frames")
    assert run_cfg["stage1"]["train"]["grounding_frames"] == run_cfg["stage2"]["train"]["grounding_frames"] == 2
    # cameras rendered at the sizes the tiny preset consumes, in collection and in evaluation alike
    assert store_camera_sizes(out / "store") == (cfg.static_size, cfg.gripper_size) == (96, 84)
    assert json.loads((out / "eval" / "results.json").read_text())["meta"]["config"]["static_size"] == [96, 96]
    # what the ablation compares: the last stage's final validation, read back on a finished run
    policy_dir, validation = train_policy(cfg, out / "store", out / "train", out / "policy", progress=False)
    done = json.loads((out / "train" / "stage2" / "DONE.json").read_text())
    assert validation["val/action_mse"] == done["validation"]["val/action_mse"]
    assert policy_dir == out / "policy" and (policy_dir / "model.safetensors").is_file()
    # the mirror (not in the paper) is switched on by the quickstart's option and saved with the run
    mirrored = cfg.replace(mirror=0.5, proprio_dim=0, steps_stage1=2, steps_stage2=2)  # it has no robot state
    mirror_dir, _ = train_policy(mirrored, out / "store", tmp_path / "mirror_run", tmp_path / "mirror_policy",
                                 progress=False)
    saved = json.loads((tmp_path / "mirror_run" / "run_config.json").read_text())["data"]["augment"]
    assert saved["mirror"] is True and saved["mirror_prob"] == 0.5
    # so is the readout as the action head's input, a grounding-only pre-stage before stage 1 and the
    # observation frames per sample
    other_obs = 1 if cfg.obs_steps != 1 else 2
    train_policy(cfg.replace(grounding_condition="target", grounding_target="named", steps_stage1=2, steps_stage2=2,
                             grounding_only_steps=2, obs_steps=other_obs),
                 out / "store", tmp_path / "cond_run", tmp_path / "cond_policy", progress=False)
    policy_cfg = json.loads((tmp_path / "cond_policy" / "config.json").read_text())
    assert policy_cfg["grounding"]["condition"] == "target" and policy_cfg["grounding"]["target"] == "named"
    assert policy_cfg["n_obs_steps"] == other_obs
    cond_run = json.loads((tmp_path / "cond_run" / "run_config.json").read_text())
    assert (cond_run["stage1"]["train"]["steps"], cond_run["stage1"]["train"]["grounding_only_steps"]) == (4, 2)
    assert (cond_run["stage2"]["train"]["steps"], cond_run["stage2"]["train"]["grounding_only_steps"]) == (2, 0)
    limits = json.loads((mirror_dir / "stats.json").read_text())
    for dim in (0, 3, 5):  # x, roll, yaw change sign in the mirror: the limits the policy learns cover both sides
        assert limits["min"][dim] == pytest.approx(-limits["max"][dim]), (dim, limits)
    # the per-dimension error diagnostic reads the finished run
    script = EXPERIMENTS / "action_error.py"
    diag = subprocess.run([sys.executable, str(script), str(out), "--batches", "1", "--batch-size", "4",
                           "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert diag.returncode == 0, diag.stderr[-2000:]
    assert sum(line.startswith("| ") and line[2].isdigit() for line in diag.stdout.splitlines()) == 7
    assert "gripper command with the demonstrated sign" in diag.stdout
    swapped = subprocess.run([sys.executable, str(script), str(out), "--batches", "1", "--batch-size", "4",
                              "--threads", "1", "--language", "other"], capture_output=True, text=True, timeout=300)
    assert swapped.returncode == 0 and "another task sentence" in swapped.stdout, swapped.stderr[-2000:]
    # single-subtask trials: the scripted experts solve them (the harness works), the checkpoint runs them
    trials = EXPERIMENTS / "single_task.py"
    for who, steps, tasks in (("expert", 360, "turn_on_led"), (str(out / "policy"), 6, "turn_on_led,lift_red_block_table")):
        tighter = [] if who == "expert" else ["--action-steps", "3"]  # re-plans after 3 actions of each chunk
        run = subprocess.run([sys.executable, str(trials), who, "--tasks", tasks, "--trials", "1",
                              "--max-steps", str(steps), "--threads", "1", *tighter],
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
        assert ("actions executed per plan: 3" in run.stdout) == bool(tighter), run.stdout
        row = next(line for line in run.stdout.splitlines() if line.startswith("| turn_on_led |"))
        assert row.split("|")[3].strip() == "1"  # trials
        if who == "expert":
            assert row.split("|")[2].strip() == "1", run.stdout
    # the instruction pairs: the connector's cosines and the first plans for both directions
    pairs = subprocess.run([sys.executable, str(EXPERIMENTS / "instruction_pairs.py"), str(out / "policy"),
                            "--states", "1", "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert pairs.returncode == 0, pairs.stderr[-2000:]
    assert "| push_pink_block_left | push_pink_block_right |" in pairs.stdout and "| rotate |" in pairs.stdout
    # after another task done by the expert, the arm raised first: the traces are written, the prior named
    saved = tmp_path / "traces.json"
    after = subprocess.run([sys.executable, str(trials), "expert", "--tasks", "open_drawer", "--trials", "1",
                            "--threads", "1", "--after", "expert", "--then", "rise", "--save-traces", str(saved)],
                           capture_output=True, text=True, timeout=300)
    assert after.returncode == 0 and "then the hand rises straight up" in after.stdout, after.stderr[-2000:]
    (trial,) = json.loads(saved.read_text())["trials"]
    assert trial["success"] and trial["prior"] not in (None, "open_drawer") and trial["tcp"][0][2] > 0.2, trial
    assert "open_drawer: 0 prior failed; done: " + trial["prior"] in after.stdout, after.stdout
    # the block-position probe reads the run, and says plainly that this run has no block task
    probe = subprocess.run([sys.executable, str(EXPERIMENTS / "block_probe.py"), str(out), "--threads", "1"],
                           capture_output=True, text=True, timeout=300)
    assert probe.returncode != 0 and "no window of a task that names a block" in probe.stderr, probe.stderr[-2000:]
    overlay = subprocess.run([sys.executable, str(EXPERIMENTS / "keypoint_overlay.py"), str(out), "--threads", "1",
                              "--out", str(tmp_path / "kp.png")], capture_output=True, text=True, timeout=300)
    assert overlay.returncode != 0 and "no held-out window of a task that names a block" in overlay.stderr, \
        overlay.stderr[-2000:]
    # 6 steps cannot lift a block: the failed trial is traced relative to the red block
    lift = next(line for line in run.stdout.splitlines() if line.startswith("| lift_red_block_table |")).split("|")
    assert lift[2].strip() == "0" and lift[5].strip().endswith(" cm") and lift[6].strip().endswith("/ 1"), run.stdout
    # more steps: one continuation cycle, trained and evaluated; a second call only reads it back
    curve = [sys.executable, str(EXPERIMENTS / "steps_curve.py"), str(out), "--cycles", "1", "--steps", "2",
             "--chains", "1", "--workers", "1", "--threads", "1", "--no-progress"]
    first = subprocess.run(curve, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    rows = [line for line in first.stdout.splitlines() if line.startswith(("| quickstart |", "| cycle 1 |"))]
    assert [r.split("|")[2].strip() for r in rows] == ["10", "12"], first.stdout
    done_file = out / "steps_curve" / "cycle_1" / "train" / "stage2" / "DONE.json"
    assert json.loads(done_file.read_text())["steps"] == 2 and (out / "steps_curve" / "steps_curve.png").is_file()
    mtime = done_file.stat().st_mtime_ns
    again_curve = subprocess.run(curve, capture_output=True, text=True, timeout=300)
    assert again_curve.returncode == 0 and "| cycle 1 | 12 |" in again_curve.stdout, again_curve.stderr[-2000:]
    assert done_file.stat().st_mtime_ns == mtime, "a finished cycle is not trained again"
    phases_before = json.loads((out / "phases.json").read_text())
    manifest_mtime = (out / "store" / "manifest.json").stat().st_mtime_ns

    logs.clear()
    again = run_quickstart(cfg, progress=False, log=logs.append)
    assert again["summary"] == summary
    skipped = [line for line in logs if "skipped" in line]
    assert len(skipped) == len(PHASES) - 1, logs
    phases_after = json.loads((out / "phases.json").read_text())
    assert {k: phases_after[k] for k in PHASES[:-1]} == {k: phases_before[k] for k in PHASES[:-1]}
    assert (out / "store" / "manifest.json").stat().st_mtime_ns == manifest_mtime

    # other settings in the same folder are refused, not silently mixed
    with pytest.raises(ConfigError, match="other settings"):
        run_quickstart(cfg.replace(chains=3), progress=False, log=logs.append)


def test_ablation_variants_switch_exactly_their_augmentations(tmp_path):
    for name, (recipe, enabled, _, _) in VARIANTS.items():
        aug = augment_config(enabled)
        assert recipe in ("two-stage", "direct")
        for flag in ("salt_pepper", "translate", "color_jitter", "mixup"):
            assert getattr(aug, flag) == (flag in enabled), (name, flag)
    rows = {"two-stage": [{"avg_len": 2.0, "first_subtask": 0.8, "val_action_mse": 0.1},
                          {"avg_len": 3.0, "first_subtask": 0.9, "val_action_mse": 0.2}],
            "nl-directly": [{"avg_len": 1.0, "first_subtask": 0.5, "val_action_mse": 0.3}]}
    text = summarize(tmp_path, rows)
    assert "2.50 +- 0.50" in text and "85.0 +- 5.0" in text and "0.150 +- 0.050" in text
    assert "3.79" in text and "1.25" in text
    assert json.loads((tmp_path / "ablation.json").read_text())["two-stage"][1]["avg_len"] == 3.0


def test_the_plan_gives_a_slower_machine_fewer_steps_and_keeps_the_data_and_the_benchmark():
    ref = plan(40)
    total = sum(estimate_seconds(ref).values())
    for speed in (0.7, 1.3, 1.6):  # at 2 the other phases alone leave training less than its floor
        cfg = plan(40, speed=speed)
        assert (cfg.episodes_per_task, cfg.chains, cfg.speed) == (ref.episodes_per_task, ref.chains, speed)
        assert ((cfg.steps_stage1 > ref.steps_stage1) == (speed < 1)) and cfg.steps_stage2 * 2 == pytest.approx(
            cfg.steps_stage1, abs=2)
        assert sum(estimate_seconds(cfg).values()) == pytest.approx(total, rel=0.01)  # the same wall time
    crawl = plan(40, speed=20.0)  # too slow to keep the time: a floor of the training share's steps
    assert crawl.steps_stage1 + crawl.steps_stage2 >= int(0.25 * (ref.steps_stage1 + ref.steps_stage2) / 20) - 1
    assert plan(40, speed=2.0, steps_stage1=7).steps_stage1 == 7  # explicit steps win
    with pytest.raises(ConfigError, match="speed"):
        plan(40, speed=0.0)


def test_training_is_replanned_for_the_speed_its_recording_and_conversion_ran_at(tmp_path, monkeypatch):
    """Once recording and conversion are timed, the planned steps are sized for the speed they ran at (not the
    probe's): what train_policy gets, what phases.json and results.json record. Explicit steps, a resumed phase
    and ``replan`` off keep the plan's steps."""
    import robobert.quickstart as qs
    import robobert.quickstart.phases as phases

    cfg = plan(40, out=str(tmp_path / "qs"), speed=2.0)
    reference = estimate_seconds(cfg.replace(speed=1.0))
    fast = {p: {"seconds": reference[p] * 0.8, "resumed": False} for p in ("collect", "convert")}
    assert measured_speed(cfg, fast) == pytest.approx(0.8)
    for resumed in ("collect", "convert"):
        assert measured_speed(cfg, {**fast, resumed: {**fast[resumed], "resumed": True}}) is None
    assert measured_speed(cfg, {"collect": fast["collect"]}) is None
    assert measured_speed(cfg, {p: {"seconds": v["seconds"]} for p, v in fast.items()}) is None  # recorded before
    assert replan(cfg.replace(replan=False), fast) == cfg.replace(replan=False)
    mixed = replan(cfg.replace(steps_stage1=7), fast)  # the stage given explicitly keeps its steps
    assert (mixed.steps_stage1, mixed.steps_stage2) == (7, planned_steps(cfg, 0.8)[1]) and mixed.speed == 0.8
    assert planned_steps(cfg, 0.8)[1] > 2 * cfg.steps_stage2

    seen = {}
    monkeypatch.setattr(phases, "_collect", lambda c, data, progress: {"frames": 1, "resumed": False})
    monkeypatch.setattr(phases, "_convert", lambda data, store, progress: {"frames": 1, "resumed": False})
    monkeypatch.setattr(phases.time, "perf_counter", iter(range(0, 10 ** 6, 10)).__next__)  # every phase takes 10 s

    def fake_train(c, store, run, policy_dir, **kw):
        seen["train"] = c
        return policy_dir, {}

    def fake_report(c, out, paths, phases, log):
        (out / "results.json").write_text(json.dumps({"phases": phases.done}))
        return {}

    monkeypatch.setattr(phases, "train_policy", fake_train)
    monkeypatch.setattr(phases, "evaluate_policy", lambda *a, **kw: {"avg_len": 0.0})
    monkeypatch.setattr(phases, "_report", fake_report)
    logs: list[str] = []
    done = run_quickstart(cfg, progress=False, log=logs.append)["phases"]
    speed = 20.0 / (reference["collect"] + reference["convert"])  # 10 s each
    trained = seen["train"]
    assert trained.speed == pytest.approx(speed, abs=1e-3) and trained.budget_minutes == cfg.budget_minutes
    assert (trained.steps_stage1, trained.steps_stage2) == planned_steps(cfg, trained.speed)
    assert done["train"]["steps"] == [trained.steps_stage1, trained.steps_stage2]
    assert done["train"]["speed"] == trained.speed
    assert any("training takes" in line for line in logs), logs
    assert qs.QuickstartConfig.load(tmp_path / "qs" / qs.QUICKSTART_CONFIG) == cfg  # the plan stays as it was made
    # recording resumed after an interruption: the plan's steps, and a line that says why
    seen.clear(), logs.clear()
    monkeypatch.setattr(phases, "_collect", lambda c, data, progress: {"frames": 1, "resumed": True})
    run_quickstart(cfg.replace(out=str(tmp_path / "again")), progress=False, log=logs.append)
    assert (seen["train"].steps_stage1, seen["train"].steps_stage2) == (cfg.steps_stage1, cfg.steps_stage2)
    assert any("keeps the plan's" in line for line in logs), logs


def test_the_cli_measures_the_speed_once_and_a_resume_keeps_it(tmp_path, monkeypatch):
    import argparse

    import robobert.quickstart as qs

    parser = argparse.ArgumentParser()
    qs.register(parser.add_subparsers())
    out = tmp_path / "qs"
    measured = []
    monkeypatch.setattr(qs.budget, "measure_speed", lambda threads=None: measured.append(threads) or 1.7)
    cfg = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(out), "--threads", "1"]))
    assert measured == [1] and cfg.speed == 1.7 and cfg.steps_stage1 < plan(40).steps_stage1
    out.mkdir()
    cfg.save(out / qs.QUICKSTART_CONFIG)
    again = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(out)]))
    assert measured == [1] and again.to_dict() == cfg.to_dict()  # a resume plans exactly as before
    given = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "b"), "--speed", "1"]))
    fixed = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "c"), "--steps-stage1", "5",
                                                   "--steps-stage2", "3"]))
    assert measured == [1] and given.to_dict() == {**plan(40).to_dict(), "out": str(tmp_path / "b"), "replan": False}
    assert cfg.replan and not given.replan  # a given speed is the plan's: no re-plan unless asked for
    asked = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "i"), "--speed", "1",
                                                   "--replan"]))
    assert asked.replan and measured == [1]
    assert (fixed.steps_stage1, fixed.steps_stage2, fixed.speed) == (5, 3, 1.0)
    named = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "d"), "--speed", "1",
                                                   "--grounding-condition", "target", "--grounding-target", "named"]))
    assert (named.grounding_condition, named.grounding_target) == ("target", "named")
    pre = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "e"), "--speed", "1",
                                                 "--grounding-only-steps", "40"]))
    assert pre.grounding_only_steps == 40 and given.grounding_only_steps == 0
    assert (given.grounding_target, given.fixture_lights_apart) == ("named", True)
    apart = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "f"), "--speed", "1",
                                                   "--fixture-jitter", "0.1", "--no-lights-apart"]))
    assert (apart.fixture_jitter, apart.fixture_lights_apart) == (0.1, False)
    still = qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "g"), "--speed", "1",
                                                   "--fixture-jitter", "0"]))
    assert (still.fixture_jitter, still.fixture_lights_apart) == (0.0, False)  # nothing moves the lights then
    with pytest.raises(ConfigError, match="fixture_lights_apart"):  # unless asked for explicitly
        qs.config_from_args(parser.parse_args(["quickstart", "--out", str(tmp_path / "h"), "--speed", "1",
                                               "--fixture-jitter", "0", "--lights-apart"]))


def test_lights_apart_reaches_the_demonstrations_and_the_frames(tmp_path, monkeypatch):
    """``fixture_lights_apart`` goes to the recorder (only with a jitter, which it needs there) and to the
    grounding frames; without either it is refused."""
    import robobert.quickstart as qs
    import robobert.sim.grounding_frames as gf
    import robobert.sim.recorder as recorder

    seen = {}

    def fake_collect(cfg, progress=True):
        seen["collect"] = cfg
        (tmp_path / "split").mkdir(exist_ok=True)
        return tmp_path / "split"

    def fake_render(cfg, out, progress=True):
        seen["frames"] = cfg
        return []

    monkeypatch.setattr(recorder, "collect", fake_collect)
    monkeypatch.setattr(gf, "render_grounding_frames", fake_render)
    for jitter, frames in ((0.1, 0), (0.0, 100), (0.1, 100)):
        seen.clear()
        cfg = QuickstartConfig(out=str(tmp_path / "q"), fixture_jitter=jitter, grounding_frames=frames,
                               fixture_lights_apart=True)
        qs.phases._collect(cfg, tmp_path / "q" / "data", progress=False)
        assert seen["collect"].fixture_lights_apart == (jitter > 0)
        assert ("frames" in seen) == (frames > 0) and (not frames or seen["frames"].lights_apart)
    with pytest.raises(ConfigError, match="fixture_lights_apart"):
        QuickstartConfig(fixture_jitter=0.0, fixture_lights_apart=True)


def test_the_step_measurement_times_real_optimizer_steps_and_restores_the_threads(bert):
    import torch

    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import micro_config
    from robobert.train.speed import measure_step_seconds

    policy = RoboBERTPolicy(micro_config(text_encoder_path=bert))
    policy.set_action_stats({"min": -torch.ones(7).numpy(), "max": torch.ones(7).numpy()})
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    threads = torch.get_num_threads()
    seconds = measure_step_seconds(policy=policy, batch_size=2, image_sizes={"rgb_static": (32, 32),
                                                                           "rgb_gripper": (16, 16)},
                                   repeats=2, threads=1)
    assert 0 < seconds < 60 and torch.get_num_threads() == threads
    assert any(not torch.equal(before[k], v) for k, v in policy.state_dict().items())  # it stepped the optimizer
    with pytest.raises(ValueError, match="rgb_gripper"):
        measure_step_seconds(policy=policy, batch_size=2, image_sizes={"rgb_static": (32, 32)}, repeats=1, threads=1)
    with pytest.raises(ValueError, match="warmup"):
        measure_step_seconds(policy=policy, batch_size=2, image_sizes={"rgb_static": (32, 32)}, warmup=0)


def test_the_step_measurement_runs_its_untimed_warm_up_steps_before_the_timed_ones(bert, monkeypatch):
    """A fresh process's first steps are slow: ``warmup`` steps run untimed, then ``repeats`` timed ones."""
    import types

    import torch

    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import micro_config
    from robobert.train import speed

    policy = RoboBERTPolicy(micro_config(text_encoder_path=bert))
    policy.set_action_stats({"min": -torch.ones(7).numpy(), "max": torch.ones(7).numpy()})
    clock = [0.0]
    steps = []
    real_loss = policy.loss

    def loss(batch):  # step i (from 0) takes i + 1 clock seconds
        steps.append(1)
        clock[0] += len(steps)
        return real_loss(batch)

    monkeypatch.setattr(policy, "loss", loss)
    monkeypatch.setattr(speed, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    seconds = speed.measure_step_seconds(policy=policy, batch_size=2, image_sizes={"rgb_static": (32, 32),
                                                                                 "rgb_gripper": (16, 16)},
                                         repeats=3, warmup=2, threads=1)
    assert len(steps) == 5
    assert seconds == 4.0  # the steps 2, 3 and 4 (3, 4 and 5 s) timed; with no warm-up it would read 2.0
    # the rule the step-reading benchmark replays on recorded step times is this same one
    assert speed.step_reading([9.0, 9.0, 3.0, 4.0, 5.0, 1.0], warmup=2, repeats=3) == 4.0
    with pytest.raises(ValueError, match="cannot give a reading"):
        speed.step_reading([1.0, 2.0], warmup=2, repeats=1)


def test_observation_frames_cost_their_measured_share_of_the_training_step():
    """One observation frame per sample costs OBS_FRAME_SHARE less of the two-frame step: the plan gives it that
    many more steps in the same training time, and a bad frame count is refused by name."""
    from robobert.quickstart.budget import OBS_FRAME_SHARE

    one, two = plan(40, obs_steps=1), plan(40, obs_steps=2)
    steps = lambda c: c.steps_stage1 + c.steps_stage2  # noqa: E731
    assert steps(one) / steps(two) == pytest.approx(1 / (1 - OBS_FRAME_SHARE), rel=0.003)
    assert estimate_seconds(one)["train"] == pytest.approx(estimate_seconds(two)["train"], abs=2.0)
    with pytest.raises(ConfigError, match="obs_steps"):
        plan(40, obs_steps=0)
    plan(40, obs_steps=8)  # the most the tiny preset's horizon (16) holds beside its 9 executed actions
    with pytest.raises(ConfigError, match="between 1 and 8"):
        plan(40, obs_steps=9)


@pytest.mark.parametrize("field, then", [("obs_steps", 2), ("random_looks", 0.0), ("mixup", True),
                                         ("lr", 3e-4), ("pretrained_grounding", "none"),
                                         ("unet_widths", [64, 128, 256]), ("replan", False), ("proprio_dim", 0),
                                         ("proprio_dropout", 0.0), ("instruction_contrast", 0.0)])
def test_a_quickstart_saved_before_a_field_existed_resumes_only_as_it_ran(tmp_path, field, then):
    """A folder whose saved config lacks a newer field ran as the field's LEGACY_DEFAULTS value says (two
    observation frames; demonstrations in the scenes' own looks; robotic mixup; a peak learning rate of 3e-4; a CNN
    learnt from scratch; tiny's UNet widths; the plan's steps; no robot state, none dropped; no instruction contrast): it loads so, and
    resuming it with the new default is refused by name rather than changing the run under its finished phases."""
    old = _tiny(tmp_path).to_dict()
    assert old[field] != then  # the new default differs from what the old folders ran with
    del old[field]
    (tmp_path / "quickstart_config.json").write_text(json.dumps(old))
    assert getattr(QuickstartConfig.load(tmp_path / "quickstart_config.json"), field) == then
    with pytest.raises(ConfigError, match=field):
        run_quickstart(_tiny(tmp_path), progress=False)
    assert not (tmp_path / "phases.json").exists(), "nothing ran"


def test_the_grounding_objective_costs_its_measured_share_of_the_training_budget():
    plain, grounded = plan(40, grounding_weight=0.0), plan(40, grounding_frames=0)
    assert grounded.grounding_weight == 0.2 and plain.grounding_weight == 0.0, "the objective is on by default"
    steps = lambda c: c.steps_stage1 + c.steps_stage2  # noqa: E731
    assert steps(grounded) < steps(plain) and steps(grounded) / steps(plain) == pytest.approx(1 / 1.02, abs=0.002)
    assert abs(estimate_seconds(grounded)["train"] - estimate_seconds(plain)["train"]) < 5.0


def test_grounding_frames_cost_their_render_and_their_steps():
    plain, framed = plan(40, grounding_frames=0), plan(40, grounding_frames=20000)
    steps = lambda c: c.steps_stage1 + c.steps_stage2  # noqa: E731
    assert framed.grounding_frames == 20000 and plain.grounding_frames == 0
    assert steps(framed) < steps(plain) / 1.2  # the step's measured factor (16 frames) and the render's time
    assert estimate_seconds(framed)["collect"] - estimate_seconds(plain)["collect"] == pytest.approx(
        20000 * 0.020 / 2, rel=0.01)
    assert abs(sum(estimate_seconds(framed).values()) - sum(estimate_seconds(plain).values())) < 60
    with pytest.raises(ConfigError, match="grounding_weight"):
        QuickstartConfig(grounding_frames=10, grounding_weight=0.0)


def test_a_grounding_only_pre_stage_costs_its_measured_share_of_the_training_budget():
    from robobert.quickstart.budget import GROUNDING_ONLY_STEP_FACTOR, STAGE1_FROZEN_STEP_FACTOR

    plain, pre = plan(40, grounding_frames=10000), plan(40, grounding_frames=10000, grounding_only_steps=300)
    steps = lambda c: c.steps_stage1 + c.steps_stage2  # noqa: E731
    assert pre.grounding_only_steps == 300 and plain.grounding_only_steps == 0
    # a pre-stage step costs GROUNDING_ONLY_STEP_FACTOR of a stage-2 step; the plan's mix of stages, a third
    # in stage 2 and two thirds in the cheaper stage 1, costs (2/3 * STAGE1_FROZEN_STEP_FACTOR + 1/3) of one
    mix = 2 / 3 * STAGE1_FROZEN_STEP_FACTOR + 1 / 3
    assert steps(plain) - steps(pre) == pytest.approx(300 * GROUNDING_ONLY_STEP_FACTOR / mix, abs=2)
    assert abs(estimate_seconds(pre)["train"] - estimate_seconds(plain)["train"]) < 5.0  # the same budget
    with pytest.raises(ConfigError, match="grounding_weight"):
        QuickstartConfig(grounding_only_steps=10, grounding_weight=0.0)
    with pytest.raises(ConfigError, match=">= 0"):
        QuickstartConfig(grounding_only_steps=-1)


def _run_config_of(cfg: QuickstartConfig, tmp_path: Path, monkeypatch):
    """The run config the quickstart's training phase hands ``robobert.train.train`` for ``cfg`` (not run)."""
    import robobert.train as train_mod

    seen = {}

    def fake_train(run_cfg, **kwargs):
        seen["cfg"] = run_cfg
        raise RuntimeError("stop here")

    monkeypatch.setattr(train_mod, "train", fake_train)
    (tmp_path / "store").mkdir(parents=True)
    with pytest.raises(RuntimeError, match="stop here"):
        train_policy(cfg, tmp_path / "store", tmp_path / "run", tmp_path / "policy")
    return seen["cfg"]


@pytest.mark.parametrize("augment, mixup", [(True, True), (True, False), (False, True)])
def test_the_mixup_switch_reaches_the_run_config_and_leaves_the_other_augmentations(tmp_path, monkeypatch,
                                                                                   augment, mixup):
    """``QuickstartConfig.mixup`` turns robotic mixup alone off; the image augmentations keep their paper
    settings, and ``augment=False`` still turns everything off."""
    from robobert.data import AugmentConfig

    got = _run_config_of(QuickstartConfig(augment=augment, mixup=mixup), tmp_path, monkeypatch).data.augment
    want = AugmentConfig(mixup=mixup) if augment else AugmentConfig.none()
    assert got == want and got.mixup == (augment and mixup)
    if augment:  # everything else as the paper's defaults
        assert got.replace(mixup=True) == AugmentConfig() and AugmentConfig().salt_pepper


def test_the_cli_turns_mixup_off_and_on(tmp_path):
    import argparse

    import robobert.quickstart as qs

    parser = argparse.ArgumentParser()
    qs.register(parser.add_subparsers())
    for flags, want in (([], qs.config.DEFAULT_MIXUP), (["--no-mixup"], False), (["--mixup"], True)):
        args = parser.parse_args(["quickstart", "--out", str(tmp_path / "q"), "--speed", "1", *flags])
        assert qs.config_from_args(args).mixup is want


def test_the_learning_rate_reaches_both_stages_and_the_cli(tmp_path, monkeypatch):
    """``QuickstartConfig.lr`` is the peak learning rate of stage 1, stage 2 (and the direct recipe's one stage);
    ``--lr`` sets it, and a rate outside (0, 1) is refused by name."""
    import argparse

    import robobert.quickstart as qs

    run_cfg = _run_config_of(QuickstartConfig(lr=7e-4), tmp_path, monkeypatch)
    assert run_cfg.stage1.train.lr == run_cfg.stage2.train.lr == run_cfg.direct.train.lr == 7e-4
    parser = argparse.ArgumentParser()
    qs.register(parser.add_subparsers())
    for flags, want in (([], qs.config.LEARNING_RATE), (["--lr", "2e-4"], 2e-4)):
        args = parser.parse_args(["quickstart", "--out", str(tmp_path / "q"), "--speed", "1", *flags])
        assert qs.config_from_args(args).lr == want
    with pytest.raises(ConfigError, match="lr"):
        QuickstartConfig(lr=0.0)


def test_the_boundary_repeats_reach_the_run_config_and_the_command_line(tmp_path, monkeypatch):
    """``boundary_repeats`` (default 1: every window once) is the training data's ``DataConfig.boundary_repeats``;
    ``--boundary-repeats`` sets it and 0 is refused by name."""
    import argparse

    import robobert.quickstart as qs

    assert qs.config.DEFAULT_BOUNDARY_REPEATS == 1
    assert _run_config_of(QuickstartConfig(), tmp_path / "a", monkeypatch).data.boundary_repeats == 1
    assert _run_config_of(QuickstartConfig(boundary_repeats=3), tmp_path / "b", monkeypatch).data.boundary_repeats == 3
    parser = argparse.ArgumentParser()
    qs.register(parser.add_subparsers())
    for flags, want in (([], 1), (["--boundary-repeats", "2"], 2)):
        args = parser.parse_args(["quickstart", "--out", str(tmp_path / "q"), "--speed", "1", *flags])
        assert qs.config_from_args(args).boundary_repeats == want
    with pytest.raises(ConfigError, match="boundary_repeats"):
        QuickstartConfig(boundary_repeats=0)


def test_the_robot_state_reaches_the_policy_and_its_data(tmp_path, monkeypatch):
    """``proprio_dim`` (default 7: robot_obs[:7]) is the policy's ``proprio_dim`` and the data loads those values
    of ``robot_obs``; ``--proprio-dim 0`` trains on images and language alone, as the paper does."""
    import argparse

    import robobert.quickstart as qs

    run_cfg = _run_config_of(QuickstartConfig(), tmp_path / "a", monkeypatch)
    assert run_cfg.policy.proprio_dim == 7 and run_cfg.data.use_proprio
    assert list(run_cfg.data.proprio_indices) == list(range(7))
    none = _run_config_of(QuickstartConfig(proprio_dim=0), tmp_path / "b", monkeypatch)
    assert none.policy.proprio_dim == 0 and not none.data.use_proprio
    parser = argparse.ArgumentParser()
    qs.register(parser.add_subparsers())
    args = parser.parse_args(["quickstart", "--out", str(tmp_path / "q"), "--speed", "1", "--proprio-dim", "0"])
    assert qs.config_from_args(args).proprio_dim == 0
    args = parser.parse_args(["quickstart", "--out", str(tmp_path / "q"), "--speed", "1", "--proprio-indices",
                              "2,3,4,5,6"])
    height = qs.config_from_args(args)
    assert (height.proprio_dim, height.proprio_indices) == (5, [2, 3, 4, 5, 6])
    run_cfg = _run_config_of(height, tmp_path / "c", monkeypatch)
    assert run_cfg.policy.proprio_selection() == (2, 3, 4, 5, 6)
    assert list(run_cfg.data.proprio_indices) == [2, 3, 4, 5, 6]
    with pytest.raises(ConfigError, match="proprio_indices"):
        QuickstartConfig(proprio_dim=2, proprio_indices=[2, 3, 4])
    with pytest.raises(ConfigError, match="proprio_dim"):
        QuickstartConfig(proprio_dim=16)
    with pytest.raises(ConfigError, match="mirror"):  # refused before anything is recorded
        QuickstartConfig(mirror=0.5)


@pytest.mark.parametrize("field, option, default, given, bad", [
    ("proprio_dropout", "--proprio-dropout", 0.5, 0.25, 1.5),
    ("instruction_contrast", "--instruction-contrast", 0.1, 0.3, -0.1)])
def test_a_training_option_reaches_every_stage(tmp_path, monkeypatch, field, option, default, given, bad):
    """``--proprio-dropout P`` and ``--instruction-contrast W`` are every stage's ``TrainConfig`` field of the same
    name (defaults 0.5 and 0.1); values out of range are refused by name. Without a robot state there is nothing
    to drop and the stages get a dropout of 0."""
    import argparse

    import robobert.quickstart as qs

    stages = lambda run_cfg: tuple(getattr(getattr(run_cfg, s).train, field)  # noqa: E731
                                   for s in ("stage1", "stage2", "direct"))
    assert stages(_run_config_of(QuickstartConfig(), tmp_path / "a", monkeypatch))[:2] == (default, default)
    parser = argparse.ArgumentParser()
    qs.register(parser.add_subparsers())
    args = parser.parse_args(["quickstart", "--out", str(tmp_path / "q"), "--speed", "1", option, str(given)])
    cfg = qs.config_from_args(args)
    assert getattr(cfg, field) == given
    assert stages(_run_config_of(cfg, tmp_path / "b", monkeypatch)) == (given, given, given)
    with pytest.raises(ConfigError, match=field):
        QuickstartConfig(**{field: bad})
    if field == "proprio_dropout":
        assert stages(_run_config_of(QuickstartConfig(proprio_dim=0), tmp_path / "c", monkeypatch))[:2] == (0.0, 0.0)


def test_the_action_heads_widths_reach_the_run_config_and_the_command_line(tmp_path, monkeypatch):
    """``unet_widths`` (default 32, 64, 128) is the policy's ``unet.down_dims``; ``--unet-widths`` sets it and
    widths the UNet's group norms cannot split are refused by name before anything is recorded."""
    import argparse

    import robobert.quickstart as qs

    assert _run_config_of(QuickstartConfig(), tmp_path / "a", monkeypatch).policy.unet.down_dims == (32, 64, 128)
    run_cfg = _run_config_of(QuickstartConfig(unet_widths=[64, 128, 256]), tmp_path / "b", monkeypatch)
    assert run_cfg.policy.unet.down_dims == (64, 128, 256)
    parser = argparse.ArgumentParser()
    qs.register(parser.add_subparsers())
    args = parser.parse_args(["quickstart", "--out", str(tmp_path / "q"), "--speed", "1", "--unet-widths", "16,32"])
    assert qs.config_from_args(args).unet_widths == [16, 32]
    with pytest.raises(ConfigError, match="unet_widths"):
        QuickstartConfig(unet_widths=[12, 24])
    with pytest.raises(SystemExit):  # argparse's usage error, naming what it could not read
        parser.parse_args(["quickstart", "--unet-widths", "32,sixty-four"])


def test_training_asks_for_the_grounding_frames_it_is_configured_with(tmp_path):
    (tmp_path / "store").mkdir()  # a store from elsewhere, with no grounding frames beside it
    with pytest.raises(ConfigError, match="--grounding-frames 0"):
        train_policy(QuickstartConfig(grounding_frames=100), tmp_path / "store", tmp_path / "run", tmp_path / "policy")
    assert not (tmp_path / "run").exists()
