"""Sub-commands for architecture search: search, nas-bench build | compare."""

from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

from penndyn._io import read_json
from penndyn.cli._args import count, output_file, positive, real
from penndyn.cli._learn import write_json
from penndyn.errors import PenndynError
from penndyn.nas import METHODS, ChildBudget, Constraint, Reward, SearchSpace, compare_methods

_SPACE, _BUDGET = SearchSpace(), ChildBudget()
_DEADLINE_MS = 1e3 * Constraint.__dataclass_fields__["deadline_s"].default
_COMPARE = {k: v.default for k, v in inspect.signature(compare_methods).parameters.items()}


def _listed(values) -> str:
    return ",".join(f"{v:g}" for v in values)


#: What --resume reads from search.json.
SEARCH_SETTINGS = {"space": dict, "budget": dict, "reward": dict, "data": str, "target": str,
                   "deadline_s": (int, float), "int8": bool, "method": str, "seed": int}


def add_parsers(sub) -> None:
    p = sub.add_parser("search", help="search PENN architectures under a latency constraint")
    p.add_argument("data", type=Path, nargs="?", help="data set (.npz) the children train on "
                   "(not needed with --resume DIR)")
    p.add_argument("--target", default="stm32f4")
    p.add_argument("--deadline-ms", type=positive(1e6), default=_DEADLINE_MS)
    p.add_argument("--int8", action="store_true", help="latency of the int8 build")
    p.add_argument("--trials", type=count(1), help="trials in all (default 50; on --resume, the "
                   "saved number)")
    p.add_argument("--method", default="rl", choices=list(METHODS))
    p.add_argument("--workers", type=count(1, 1024), default=1, help="parallel child trainings")
    p.add_argument("--widths", default=_listed(_SPACE.widths), help="neurons per layer (0 ends)")
    p.add_argument("--max-layers", type=count(1, 64), default=_SPACE.max_layers)
    p.add_argument("--alphas", default=_listed(_SPACE.alphas))
    p.add_argument("--child-steps", type=count(1), default=_BUDGET.steps,
                   help="a child's full training budget (optimizer steps)")
    p.add_argument("--rungs", type=count(1, 10), default=_BUDGET.rungs,
                   help="multi-fidelity: a child trains steps / eta^(rungs-1) steps first, "
                   "the best 1/eta of each rung eta times more (1: every child the full "
                   "budget)")
    p.add_argument("--eta", type=count(2, 100), default=_BUDGET.eta)
    p.add_argument("--epochs", type=count(1), help="a budget of epochs instead of steps "
                   "(single fidelity, the budget of searches before steps)")
    p.add_argument("--noise-seeds", type=count(0, 100), default=2, help="after the search, "
                   "train the best architecture with this many more seeds and report the "
                   "spread against the gaps between the best architectures")
    p.add_argument("--lam", type=real(0), default=Reward().lam,
                   help="reward: 100 - lam * error")
    p.add_argument("--seed", type=count(0), default=0)
    p.add_argument("--ray", metavar="ADDRESS", help="run trials on a Ray cluster")
    p.add_argument("--resume", nargs="?", const=True, default=False, metavar="DIR",
                   help="continue the search in DIR (its saved settings) or in --out")
    p.add_argument("--out", type=Path)
    p.add_argument("--force", action="store_true", help="replace an earlier search in --out "
                   "(after the new one ended; a folder penndyn did not write is never changed)")
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_search)

    bench = sub.add_parser("nas-bench", help="the tabular search benchmark")
    bsub = bench.add_subparsers(title="nas-bench commands", metavar="COMMAND")
    p = bsub.add_parser("build", help="train every architecture of a space within the "
                        "deadline (default: the search space, as the shipped default table)")
    p.add_argument("--out", type=Path, help="table file (default: the one penndyn ships)")
    p.add_argument("--robot", default="robot-f", help="the robot whose data the "
                   "children learn")
    p.add_argument("--workers", type=count(1, 1024), default=2)
    p.add_argument("--repeats", type=count(1), default=1, help="trainings per architecture "
                   "(child seeds); the table keeps their mean error")
    p.add_argument("--seed", type=count(0), default=0)
    p.add_argument("--widths", default=_listed(_SPACE.widths), help="layer widths of the "
                   "table's space (0 ends the network; the reduced tables': 0,8,32,128)")
    p.add_argument("--max-layers", type=count(1, 64), default=_SPACE.max_layers)
    p.add_argument("--reuse", type=Path, metavar="TABLE", help="take the runs of this table "
                   "(same robot, seed, repeats and child budget; a smaller space) instead "
                   "of training them again")
    p.add_argument("--train-over-deadline", action="store_true", help="train the "
                   "architectures over the deadline too (a search never does)")
    p.add_argument("--child-steps", type=count(1), help="train every child this many "
                   "optimizer steps as a search's full budget does (batch, learning rate "
                   "and patience of the search's children); default: the shipped tables' "
                   "80 epochs")
    p.add_argument("--trajectories", type=count(1), default=8, help="trajectories of 10 s at "
                   "50 Hz the children learn")
    p.set_defaults(handler=cmd_bench_build)
    p = bsub.add_parser("compare", help="trials each search method needs on the table")
    p.add_argument("--table", type=Path, help="table file (default: the one penndyn ships)")
    p.add_argument("--seeds", type=count(1), default=_COMPARE["seeds"])
    p.add_argument("--tolerance", type=real(0), default=_COMPARE["tolerance"],
                   help="relative, to the best error")
    p.add_argument("--methods", default=",".join(_COMPARE["methods"]))
    p.add_argument("--max-trials", type=count(1), help="a run not at the goal after this many "
                   "trials counts as unsolved (default: 3 x the table's architectures)")
    p.add_argument("--json", type=output_file, metavar="FILE")
    p.set_defaults(handler=cmd_bench_compare)


def _numbers(text: str, kind, what: str) -> tuple:
    try:
        return tuple(kind(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise PenndynError(f"--{what} takes numbers separated by commas, got {text!r}") from None


def _resume_settings(args: argparse.Namespace) -> None:
    """``--resume DIR``: every setting from DIR/search.json (``--trials`` may extend)."""
    folder = Path(args.resume)
    path = folder / "search.json"
    if not path.is_file():
        raise PenndynError(f"--resume {folder}: no search there (missing search.json)")
    saved = read_json(path, "a search's settings", SEARCH_SETTINGS)
    try:
        space, budget = saved["space"], saved["budget"]
        args.out, args.data = folder, Path(saved["data"])
        args.target, args.deadline_ms = saved["target"], 1e3 * saved["deadline_s"]
        args.int8, args.method, args.seed = saved["int8"], saved["method"], saved["seed"]
        args.widths = ",".join(str(w) for w in space["widths"])
        args.max_layers = space["max_layers"]
        args.alphas = ",".join(repr(a) for a in space["alphas"])
        args.lam = saved["reward"]["lam"]
        args.budget = budget
    except (KeyError, TypeError, ValueError) as exc:
        raise PenndynError(f"{path}: a setting is missing or mistyped ({exc!r}); it is not "
                           "a search's settings") from None
    args.trials = args.trials or saved.get("trials")
    args.resume = True


def _budget(args: argparse.Namespace):
    """The child budget: saved (--resume), epochs (single fidelity) or steps and rungs."""
    from penndyn.nas import ChildBudget  # noqa: PLC0415

    saved = getattr(args, "budget", None)
    if saved is not None:
        known = ChildBudget.__dataclass_fields__
        return ChildBudget(**{"steps": None, "rungs": 1,
                              **{k: v for k, v in saved.items() if k in known}})
    if args.epochs is not None:
        return ChildBudget(epochs=args.epochs, steps=None, rungs=1)
    return ChildBudget(steps=args.child_steps, rungs=args.rungs, eta=args.eta)


def cmd_search(args: argparse.Namespace) -> int:
    from penndyn.nas import Constraint, Reward, SearchSpace, search  # noqa: PLC0415

    if isinstance(args.resume, str):
        _resume_settings(args)
    if args.out is None or args.data is None:
        raise PenndynError("give the data set and --out DIR (or --resume DIR)")
    args.trials = args.trials or 50

    if args.ray:
        from penndyn.nas import check_reachable  # noqa: PLC0415

        check_reachable(args.ray)
    if not args.data.is_file():
        raise PenndynError(f"data set not found: {args.data}")
    from penndyn.data import Dataset  # noqa: PLC0415

    dof = Dataset.load(args.data).dof
    space = SearchSpace(_numbers(args.widths, int, "widths"), args.max_layers,
                        _numbers(args.alphas, float, "alphas"))
    constraint = Constraint(args.target, dof, args.deadline_ms / 1e3, int8=args.int8)
    reward = Reward(lam=args.lam, use_latency=args.method != "rl-no-latency")
    tty = sys.stderr.isatty()

    def show(event) -> None:
        if event.state != "running":
            return
        rec, result = event.info["record"], event.info["result"]
        best = result.best
        text = (f"trial {len(result.trials)}/{args.trials}: {rec['status']:<13} "
                f"{'x'.join(map(str, rec['hidden'])):<16} alpha {rec['alpha']:<7g} "
                f"{rec['latency_ms']:.3f} ms"
                + (f", error {rec['error_percent']:.3f} %" if rec["error_percent"] is not None
                   else "")
                + (f" | best {best['error_percent']:.3f} % at {best['latency_ms']:.3f} ms"
                   if best else ""))
        print(("\r" if tty else "") + text, file=sys.stderr, flush=True)

    result = search(args.data, args.out, constraint=constraint, space=space,
                    method=args.method, trials=args.trials, workers=args.workers,
                    seed=args.seed, budget=_budget(args), reward=reward,
                    resume=args.resume, progress=show, ray_address=args.ray,
                    force=args.force, noise_seeds=args.noise_seeds)
    summary = result.summary()
    best = summary["best"]
    print(f"{summary['trials']} trials ({summary['trained']} trained: "
          f"{summary['full_budget']} to the full budget, {summary['stopped']} stopped early; "
          f"{summary['over_deadline']} over the deadline and not trained, "
          f"{summary['cached']} repeats answered from the journal, {summary['failed']} failed)")
    fidelity = summary["fidelity"]
    if fidelity:
        quality = "; ".join(
            f"rung {q['rung']}: {q['median_error_percent']:.0f} % median"
            for q in fidelity["estimate"] if q["median_error_percent"] is not None)
        print(f"multi-fidelity: steps {fidelity['steps']}, trainings per rung "
              f"{fidelity['trainings_per_rung']}, {fidelity['child_steps']} child steps "
              f"({fidelity['saving']:.1f}x fewer than every child at the full budget); "
              f"full-budget error estimated from a lower rung within "
              f"{quality or 'n/a (too few children reached the top)'}")
    if best:
        print(f"best: {'x'.join(map(str, best['hidden']))} alpha {best['alpha']:g}: error "
              f"{best['error_percent']:.3f} %, {best['latency_ms']:.3f} ms on {args.target}; "
              f"model in {args.out / 'best'}")
    noise = summary.get("noise")
    if noise:
        print(f"noise: the best architecture over {len(noise['errors'])} seeds "
              f"{min(noise['errors']):.3f}-{max(noise['errors']):.3f} % (spread "
              f"{noise['spread']:.3f}); best to tenth-best architecture "
              + ("n/a" if noise["gap_to_tenth"] is None else f"{noise['gap_to_tenth']:.3f}")
              + f": the search ranks {noise['verdict']}")
    write_json(args.json, summary)
    return 0



def cmd_bench_build(args: argparse.Namespace) -> int:
    from penndyn.nas import DEFAULT_TABLE, TABLE_KEYS, SearchSpace, build_table  # noqa: PLC0415

    out = args.out or DEFAULT_TABLE
    space = SearchSpace(_numbers(args.widths, int, "widths"), args.max_layers)
    reuse = None
    if args.reuse is not None:
        try:
            reuse = read_json(args.reuse, "a nas-bench table", TABLE_KEYS)
        except OSError as err:
            raise PenndynError(f"--reuse {args.reuse}: not a readable table ({err})") from None
    from penndyn.nas import BENCH_BUDGET, ChildBudget  # noqa: PLC0415

    budget = (BENCH_BUDGET if args.child_steps is None
              else ChildBudget(steps=args.child_steps, rungs=1))
    table = build_table(out, robot=args.robot, workers=args.workers, seed=args.seed,
                        repeats=args.repeats, space=space, reuse=reuse,
                        train_over_deadline=args.train_over_deadline,
                        progress=_show_build, budget=budget,
                        trajectories=args.trajectories)
    entries = table["entries"]
    trained = sum(e["trained"] for e in entries)
    print(f"\n{len(entries)} architectures, {trained} trained {args.repeats} times "
          f"({len(entries) - trained} over the deadline not trained; "
          f"{table['reused_runs']} runs reused) in {table['seconds']:.0f} s; "
          f"written to {out}")
    return 0


def _show_build(event) -> None:
    if event.state == "running":
        e = event.info["record"]
        print(f"\r{event.done:.0f}/{event.total:.0f} {'x'.join(map(str, e['hidden']))} alpha "
              f"{e['alpha']:g}: {e['error_percent']:.3f} %", end="", file=sys.stderr, flush=True)


def _show_compare(event) -> None:
    if event.state == "running":
        method = event.task.removeprefix("compare ")
        print(f"\r{method}: {event.done:.0f}/{event.total:.0f} runs (last: "
              f"{event.info['trials']} trials)  ", end="", file=sys.stderr, flush=True)


def cmd_bench_compare(args: argparse.Namespace) -> int:
    from penndyn.nas import DEFAULT_TABLE, TABLE_KEYS, compare_methods  # noqa: PLC0415

    path = args.table or DEFAULT_TABLE
    if not Path(path).is_file():
        raise PenndynError(f"no benchmark table at {path}; run penndyn nas-bench build")
    table = read_json(path, "a nas-bench table", TABLE_KEYS)
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)  # tiny tensors; more threads oversubscribe a busy machine
    result = compare_methods(table, tuple(args.methods.split(",")), seeds=args.seeds,
                             tolerance=args.tolerance, max_trials=args.max_trials,
                             progress=_show_compare)
    print(file=sys.stderr)
    print(f"table: {result['architectures']} architectures, {result['feasible']} within "
          f"{table['deadline_ms']:g} ms on {table['target']}; best error "
          f"{result['best_error_percent']:.3f} %, goal <= {result['goal_error_percent']:.3f} % "
          f"({result['at_goal']} architectures reach it); {result['seeds']} seeds")
    print(f"  errors: mean of {table.get('repeats', 1)} trainings per architecture; counting "
          "rule: every proposal is a trial, those over the deadline included (they are not "
          "trained); no searcher repeats an architecture before the space is exhausted "
          "(random search: uniform without replacement); unsolved: not reached in "
          f"{result['max_trials']} trials")
    print(f"  {'method':<8} {'median':>7} {'IQR':>15} unsolved")
    for name, r in result["methods"].items():
        print(f"  {name:<8} {r['median']:>7.1f} {r['q25']:>7.1f}-{r['q75']:<7.1f} "
              f"{r['unsolved']:>3}")
    exact = result["random_exact_median"]
    print(f"  random search's exact median (no sampling noise): {exact}")
    ratio = result["random_over_rl"]
    if "rl" in result["methods"]:
        exact_ratio = exact / result["methods"]["rl"]["median"]
        sampled = "" if ratio is None else f"random / rl median trials: {ratio:.2f}; "
        verdict = "met" if min(exact_ratio, ratio or exact_ratio) >= 3 else "MISSED"
        print(f"{sampled}exact random median / rl: {exact_ratio:.2f} (the paper's claim, "
              f">= 3{'' if ratio is None else ' by both'}: {verdict})")
    write_json(args.json, result)
    return 0
