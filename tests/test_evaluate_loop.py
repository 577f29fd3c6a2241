"""The rollout loop, the report and the resumable runner, on a small symbolic environment.

``CountingEnv`` implements the EvalEnv protocol (any benchmark can plug in): its "physics" is the
symbolic model, a task is done when the policy has emitted the task's code for ``work`` steps in a
row, and it counts resets and steps so the tests can check the protocol's bookkeeping.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from robobert.config import ConfigError
from robobert.evaluate.envs import EvalEnv
from robobert.evaluate.policies import EvalPolicy, NoopPolicy
from robobert.evaluate.report import markdown_table, summarize, write_report
from robobert.evaluate.rollout import ChainResult, SubtaskResult, run_chain
from robobert.evaluate.runner import RESULTS_FILE, EvalConfig, evaluate, load_finished
from robobert.evaluate.sequences import EvalChain
from robobert.task_model import CALVIN_TASK_ORDER

CODES = {t: i + 1 for i, t in enumerate(CALVIN_TASK_ORDER)}


class CountingEnv:
    def __init__(self, work: int = 3):
        self.work, self.resets, self.steps, self.streak, self.code = work, 0, 0, 0, 0
        self.done_tasks: list[str] = []

    def reset_to(self, initial_state, seed):
        self.resets += 1
        self.done_tasks, self.streak, self.code = [], 0, 0
        return self.get_obs()

    def get_obs(self):
        frame = np.full((8, 8, 3), self.steps % 255, np.uint8)
        return {"rgb_obs": {"rgb_static": frame}, "robot_obs": np.zeros(15, np.float32)}

    def step(self, action):
        assert action.shape == (7,) and action[-1] in (-1.0, 1.0)
        self.steps += 1
        code = int(round(float(action[0]) * 100))
        self.streak = self.streak + 1 if code == self.code and code else (1 if code else 0)
        self.code = code
        if code and self.streak >= self.work:
            self.done_tasks.append(CALVIN_TASK_ORDER[code - 1])
            self.streak = 0
        return self.get_obs(), 0.0, False, self.get_info()

    def get_info(self):
        return {"done": list(self.done_tasks)}

    def task_success(self, task, start_info, info):
        return info["done"].count(task) > start_info["done"].count(task)

    def eval_sentence(self, task):
        return f"please {task.replace('_', ' ')}"

    def render(self):
        return self.get_obs()["rgb_obs"]["rgb_static"]

    def close(self):
        pass


class SolverPolicy:
    """Solves every task it is asked, except those in ``fails``; counts resets."""

    def __init__(self, fails=(), interrupt_at_chain=None):
        self.fails, self.resets, self.interrupt_at_chain, self.started = set(fails), 0, interrupt_at_chain, 0

    def reset(self):
        self.resets += 1

    def act(self, obs, instruction):
        task = instruction.removeprefix("please ").replace(" ", "_")
        action = np.zeros(7, np.float32)
        action[-1] = 0.3  # the loop snaps the gripper to +-1
        if task not in self.fails:
            action[0] = CODES[task] / 100
        return action


STATE = {"led": 0, "lightbulb": 0, "slider": "left", "drawer": "closed", "red_block": "table",
         "blue_block": "slider_right", "pink_block": "slider_left", "grasped": 0}
TASKS = ("open_drawer", "push_into_drawer", "turn_on_led", "move_slider_right", "lift_red_block_drawer")


def test_protocol_types():
    """The real environments and policies satisfy the protocols the loop is written against."""
    from robobert.evaluate.calvin import CalvinEvalEnv
    from robobert.evaluate.envs import PlayTableEvalEnv
    from robobert.evaluate.policies import CheckpointPolicy, ExpertPolicy

    for env in (PlayTableEvalEnv, CalvinEvalEnv):
        assert issubclass(env, EvalEnv), env
    for policy in (CheckpointPolicy, ExpertPolicy, NoopPolicy):
        assert issubclass(policy, EvalPolicy), policy

    class Incomplete:  # a policy without reset/act is refused
        def step(self, obs, instruction): ...

    assert not issubclass(Incomplete, EvalPolicy)


def test_full_chain_resets_policy_before_every_subtask():
    env, policy = CountingEnv(work=3), SolverPolicy()
    res = run_chain(env, policy, EvalChain(0, STATE, TASKS))
    assert res.successes == 5 and [s.steps for s in res.subtasks] == [3] * 5
    assert policy.resets == 5 and env.resets == 1
    assert env.steps == 15  # success is detected at the step it happens: no extra steps
    assert res.subtasks[0].sentence == "please open drawer"


def test_chain_stops_at_first_failure_after_max_steps():
    env, policy = CountingEnv(), SolverPolicy(fails={"turn_on_led"})
    res = run_chain(env, policy, EvalChain(3, STATE, TASKS), max_steps=30)
    assert res.successes == 2 and len(res.subtasks) == 3
    assert res.subtasks[2] == SubtaskResult("turn_on_led", "please turn on led", False, 30)
    assert env.steps == 3 + 3 + 30 and policy.resets == 3


def test_noop_scores_zero():
    env = CountingEnv()
    res = run_chain(env, NoopPolicy(), EvalChain(0, STATE, TASKS), max_steps=30)
    assert res.successes == 0 and env.steps == 30


def test_invalid_action_is_reported():
    class NaNPolicy(SolverPolicy):
        def act(self, obs, instruction):
            return np.full(7, np.nan, np.float32)

    with pytest.raises(FloatingPointError, match="open_drawer"):
        run_chain(CountingEnv(), NaNPolicy(), EvalChain(0, STATE, TASKS))


def _result(index, successes):
    subs = [SubtaskResult(TASKS[i], "s", True, 5) for i in range(successes)]
    if successes < 5:
        subs.append(SubtaskResult(TASKS[successes], "s", False, 360))
    return ChainResult(index, STATE, TASKS, subs)


def test_summary_metrics(tmp_path):
    results = [_result(0, 0), _result(1, 1), _result(2, 5), _result(3, 3)]
    s = summarize(results)
    assert s["num_chains"] == 4 and s["avg_len"] == pytest.approx(2.25)
    assert s["success_rates"] == pytest.approx([0.75, 0.5, 0.5, 0.25, 0.25])
    assert s["per_task"]["open_drawer"] == {"attempts": 4, "successes": 3, "rate": 0.75}
    assert s["per_task"]["lift_red_block_drawer"]["successes"] == 1
    table = markdown_table(s)
    assert "| 4 | 75.0% | 50.0% | 50.0% | 25.0% | 25.0% | 2.25 |" in table
    write_report(tmp_path, results, {"note": "x"})
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["summary"]["avg_len"] == pytest.approx(2.25) and len(doc["chains"]) == 4
    assert (tmp_path / "success_by_length.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "2.25" in (tmp_path / "results.md").read_text()
    with pytest.raises(ValueError):
        summarize([])


def test_result_round_trip_checks_consistency():
    r = _result(7, 3)
    assert ChainResult.from_dict(r.to_dict()).to_dict() == r.to_dict()
    bad = r.to_dict()
    bad["successes"] = 5
    with pytest.raises(ValueError, match="disagree"):
        ChainResult.from_dict(bad)


# --- runner ------------------------------------------------------------------------------------

CHAINS = [EvalChain(i, STATE, TASKS) for i in range(6)]
ENV_LOG: list[CountingEnv] = []


def counting_env(cfg):
    env = CountingEnv()
    ENV_LOG.append(env)
    return env


def solver_policy(cfg, env):
    return SolverPolicy(fails={"turn_on_led"} if cfg.seed == 1 else ())


class Interrupting(SolverPolicy):
    def __init__(self, after_resets):
        super().__init__()
        self.after = after_resets

    def reset(self):
        super().reset()
        if self.resets > self.after:
            raise KeyboardInterrupt


def _cfg(**kw):
    return EvalConfig(policy="noop", chains=len(CHAINS), total_chains=1000, **kw)


def test_runner_resumes_without_rerunning(tmp_path):
    ENV_LOG.clear()
    s = evaluate(_cfg(), tmp_path, counting_env, solver_policy, chains=CHAINS[:2], progress=False)
    assert s["num_chains"] == 2 and s["avg_len"] == 5
    assert sum(e.resets for e in ENV_LOG) == 2
    ENV_LOG.clear()
    s = evaluate(_cfg(), tmp_path, counting_env, solver_policy, chains=CHAINS, progress=False)
    assert s["num_chains"] == 6 and sum(e.resets for e in ENV_LOG) == 4  # only the 4 new chains ran
    lines = (tmp_path / RESULTS_FILE).read_text().splitlines()
    assert sorted(json.loads(line)["index"] for line in lines) == list(range(6))
    ENV_LOG.clear()
    evaluate(_cfg(), tmp_path, counting_env, solver_policy, chains=CHAINS, progress=False)
    assert sum(e.resets for e in ENV_LOG) == 0


def test_interrupted_run_keeps_finished_chains(tmp_path):
    ENV_LOG.clear()
    with pytest.raises(KeyboardInterrupt):
        evaluate(_cfg(), tmp_path, counting_env, lambda cfg, env: Interrupting(after_resets=12),
                 chains=CHAINS, progress=False)
    done = load_finished(tmp_path / RESULTS_FILE)
    assert sorted(done) == [0, 1]  # 5 + 5 subtasks finished, the third chain was cut
    # a torn last line (killed mid-write) is dropped and that chain re-run
    with (tmp_path / RESULTS_FILE).open("a") as f:
        f.write('{"index": 2, "initial_st')
    ENV_LOG.clear()
    s = evaluate(_cfg(), tmp_path, counting_env, solver_policy, chains=CHAINS, progress=False)
    assert s["num_chains"] == 6 and sum(e.resets for e in ENV_LOG) == 4


def test_resume_refuses_other_settings(tmp_path):
    evaluate(_cfg(), tmp_path, counting_env, solver_policy, chains=CHAINS[:1], progress=False)
    with pytest.raises(ConfigError, match="max_steps"):
        evaluate(_cfg(max_steps=30), tmp_path, counting_env, solver_policy, chains=CHAINS[:1], progress=False)
    other = [EvalChain(0, STATE, TASKS[::-1])]
    with pytest.raises(ValueError, match="another chain list"):
        evaluate(_cfg(), tmp_path, counting_env, solver_policy, chains=other, progress=False)
    (tmp_path / RESULTS_FILE).write_text("garbage\n" + (tmp_path / RESULTS_FILE).read_text())
    with pytest.raises(ValueError, match="line 1"):
        evaluate(_cfg(), tmp_path, counting_env, solver_policy, chains=CHAINS[:1], progress=False)


def test_two_worker_processes_match_one(tmp_path):
    one = evaluate(_cfg(seed=1), tmp_path / "one", counting_env, solver_policy, chains=CHAINS, progress=False)
    two = evaluate(_cfg(seed=1, workers=2), tmp_path / "two", counting_env, solver_policy, chains=CHAINS,
                   progress=False)
    assert one["avg_len"] == two["avg_len"] == 2 and one["per_task"] == two["per_task"]
    assert len((tmp_path / "two" / RESULTS_FILE).read_text().splitlines()) == 6


def test_video_of_first_chains(tmp_path):
    import imageio.v3 as iio

    evaluate(_cfg(video_chains=1), tmp_path, counting_env, solver_policy, chains=CHAINS[:2], progress=False)
    videos = sorted((tmp_path / "videos").iterdir())
    assert [v.name for v in videos] == ["chain_0000.gif"]
    frames = iio.imread(videos[0], index=None)
    # per subtask: steps 0 and 3 of 0..3 (one step in 3), then its outcome held for 8 frames (0.8 s at 10 fps),
    # which the GIF stores as one longer frame
    assert frames.shape[0] == 5 * (2 + 1)
    cfg = _cfg(video_chains=1, video_format="mp4")
    evaluate(cfg, tmp_path / "mp4", counting_env, solver_policy, chains=CHAINS[:1], progress=False)
    mp4 = iio.imread(tmp_path / "mp4" / "videos" / "chain_0000.mp4", index=None, plugin="pyav")
    assert mp4.shape[0] == 5 * (2 + 8) and mp4.shape[1] % 2 == 0 and mp4.shape[2] % 2 == 0


def test_config_validation():
    with pytest.raises(ConfigError):
        EvalConfig(policy="checkpoint")
    with pytest.raises(ConfigError):
        EvalConfig(policy="noop", scene="E")
    with pytest.raises(ConfigError):
        EvalConfig(policy="noop", chains=0)
    with pytest.raises(ConfigError):
        EvalConfig(policy="expert", env="calvin", calvin_dataset="x")


def broken_env(cfg):
    raise RuntimeError("simulator failed to start")


def test_a_failing_worker_is_reported(tmp_path):
    with pytest.raises(RuntimeError, match="simulator failed to start"):
        evaluate(_cfg(workers=2), tmp_path, broken_env, solver_policy, chains=CHAINS[:2], progress=False)


def test_per_task_figure_draws_one_bar_per_attempted_task_grouped_by_category(tmp_path):
    from robobert.evaluate.report import per_task_bars, per_task_figure, plot_per_task

    results = [_result(0, 0), _result(1, 1), _result(2, 5), _result(3, 3)]
    summary = summarize(results)
    bars = per_task_bars(summary)
    # drawing order: CALVIN's categories in their order, counts from the chains
    assert [(b.category, b.task, b.successes, b.attempts) for b in bars] == [
        ("slider", "move_slider_right", 1, 2), ("drawer", "open_drawer", 3, 4),
        ("lift from drawer", "lift_red_block_drawer", 1, 1), ("lights", "turn_on_led", 2, 2),
        ("push into drawer", "push_into_drawer", 2, 3)]
    fig, drawn = per_task_figure(summary, "t")
    try:
        ax = fig.axes[0]
        widths = [round(p.get_width(), 6) for p in ax.patches]
        # per task, bottom to top: the attempts bar (100) then the successes bar (100 * rate)
        assert widths == [w for b in reversed(bars) for w in (100.0, round(100 * b.successes / b.attempts, 6))]
        labels = [t.get_text() for t in ax.get_yticklabels()]
        assert labels[::-1] == ["SLIDER", "move_slider_right", "DRAWER", "open_drawer", "LIFT FROM DRAWER",
                                "lift_red_block_drawer", "LIGHTS", "turn_on_led", "PUSH INTO DRAWER", "push_into_drawer"]
        assert sorted(t.get_text() for t in ax.texts) == sorted(f"{b.successes}/{b.attempts}" for b in bars)
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)
    assert drawn == bars
    assert plot_per_task(summary, tmp_path / "f.png") == bars
    write_report(tmp_path / "r", results)
    assert (tmp_path / "r" / "success_by_task.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    other = {"num_chains": 1, "per_task": {"fold_towel": {"attempts": 3, "successes": 1, "rate": 1 / 3},
                                           "turn_on_led": {"attempts": 0, "successes": 0, "rate": 0.0}}}
    assert [(b.category, b.task) for b in per_task_bars(other)] == [("other", "fold_towel")]
