"""Scoring submissions in twins: suites, the evaluator, results and reports (see DESIGN.md, "Submission and
evaluation")."""

from .results import compare, load_results, rate_difference, success_table, summarize, verdict, wilson
from .runner import EvalConfig, evaluate
from .submission import ServerPool, ServerProcess, for_checkpoint, serve_pool
from .suites import SUITES, Episode, Suite, SuiteEntry, get_suite, register_suite

__all__ = ["EvalConfig", "Episode", "SUITES", "ServerPool", "ServerProcess", "Suite", "SuiteEntry", "compare",
           "evaluate", "for_checkpoint", "get_suite", "load_results", "rate_difference", "register_suite",
           "serve_pool", "success_table", "summarize", "verdict", "wilson"]
