"""CALVIN's long-horizon evaluation: symbolic initial states, fixed chains of 5 subtasks, the rollout
loop (policy reset before every subtask, at most 360 steps, stop at the first failure), reports, a
parallel resumable runner, the built-in play table's adapter and one for the real ``calvin_env``.

    from robobert.evaluate import EvalConfig, evaluate
    summary = evaluate(EvalConfig(policy="checkpoint", checkpoint="ckpt", chains=100, workers=2), "out")
    summary["avg_len"], summary["success_rates"]        # mean successes (0..5), rates at length 1..5
"""

from robobert.evaluate.envs import EvalEnv, PlayTableEvalEnv
from robobert.evaluate.policies import CheckpointPolicy, EvalPolicy, ExpertPolicy, NoopPolicy
from robobert.evaluate.report import markdown_table, summarize, write_report
from robobert.evaluate.rollout import EP_LEN, ChainResult, SubtaskResult, run_chain, run_subtask
from robobert.evaluate.runner import EvalConfig, evaluate
from robobert.evaluate.sequences import EvalChain, first_chains, generate_chains
from robobert.evaluate.symbolic import CALVIN, SymbolicModel

__all__ = [
    "CALVIN", "SymbolicModel", "EvalChain", "generate_chains", "first_chains", "EvalEnv", "PlayTableEvalEnv",
    "EvalPolicy", "CheckpointPolicy", "ExpertPolicy", "NoopPolicy", "EP_LEN", "ChainResult", "SubtaskResult",
    "run_chain", "run_subtask", "summarize", "markdown_table", "write_report", "EvalConfig", "evaluate",
]
