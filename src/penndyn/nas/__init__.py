"""Architecture search under a real-time latency constraint (the paper's Section V).

>>> from penndyn.nas import Constraint, search
>>> result = search("data.npz", "runs/s1", constraint=Constraint("stm32f4", 3, 5e-3),
...                 method="rl", trials=100, workers=2)              # doctest: +SKIP

Searchers share ``propose() -> Architecture`` and ``observe(arch, reward)``: the LSTM
controller (REINFORCE), random search, the controller without the latency term, and
Optuna's TPE; none proposes an architecture twice before the space is exhausted.
Counting rule: every proposal is a trial; proposals over the deadline are known from the
latency model before training, get reward -penalty and are not trained. Children train
by successive halving (``ChildBudget``: most stop after a short budget, the best go on to
the full one); a stopped child is rewarded with its calibrated full-budget estimate.
"""

from penndyn.nas._bench import (
    BENCH_BUDGET,
    BENCH_SPACE,
    DEFAULT_TABLE,
    TABLE_KEYS,
    build_table,
    compare_methods,
)
from penndyn.nas._ray import check_reachable
from penndyn.nas._run import ChildBudget, SearchResult, read_journal, search, train_child
from penndyn.nas._searchers import (
    METHODS,
    RandomSearch,
    RLController,
    Searcher,
    StatefulSearcher,
    TPESearch,
    make_searcher,
)
from penndyn.nas._space import Architecture, Constraint, Reward, SearchError, SearchSpace

__all__ = [
    "BENCH_BUDGET", "BENCH_SPACE", "DEFAULT_TABLE", "METHODS", "Architecture", "ChildBudget",
    "Constraint",
    "RLController", "RandomSearch", "Reward", "SearchError", "SearchResult", "SearchSpace",
    "Searcher", "StatefulSearcher", "TABLE_KEYS",
    "TPESearch", "build_table", "check_reachable", "compare_methods", "make_searcher",
    "read_journal", "search",
    "train_child",
]
