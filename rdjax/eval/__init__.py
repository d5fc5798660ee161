"""Closed-loop evaluation: the one metrics module (E_U, E_u, norm u(T), stabilised), Table 1
and test-split runs (``cases``), closed-loop validation during training, the robustness
study, the DeepONet-LTI stability certificate, reports and plots.

    from rdjax.eval import evaluate_cases, table1_cases
"""

from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.eval.metrics import Metrics, closed_loop_score, compare, rel_error, summary_stats

__all__ = ["Metrics", "closed_loop_score", "compare", "evaluate_cases", "rel_error",
           "summary_stats", "table1_cases"]
