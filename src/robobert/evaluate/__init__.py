"""CALVIN's long-horizon evaluation: symbolic initial states, fixed chains of 5 subtasks, the rollout
loop (policy reset before every subtask, at most 360 steps, stop at the first failure), reports, a
parallel resumable runner, the built-in play table's adapter and one for the real ``calvin_env``.

    from robobert.evaluate import EvalConfig, evaluate
    summary = evaluate(EvalConfig(policy="checkpoint", checkpoint="ckpt", chains=100, workers=2), "out")
    summary["avg_len"], summary["success_rates"]        # mean successes (0..5), rates at length 1..5
"""

from robobert._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    ".envs": ["EvalEnv", "PlayTableEvalEnv"],
    ".policies": ["CheckpointPolicy", "EvalPolicy", "ExpertPolicy", "NoopPolicy"],
    ".report": ["markdown_table", "summarize", "write_report"],
    ".rollout": ["EP_LEN", "ChainResult", "SubtaskResult", "run_chain", "run_subtask"],
    ".runner": ["EvalConfig", "evaluate"],
    ".sequences": ["EvalChain", "first_chains", "generate_chains"],
    "robobert.task_model": ["CALVIN", "SymbolicModel"],
})
